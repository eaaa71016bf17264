#!/usr/bin/env python3
"""Reads a tracker recording with the reference Python readers, as an outside tool would.

Usage: mcap_read.py FILE

Decodes every message with `mcap` + `mcap-protobuf-support` (the schemas come from the file's
own descriptor sets; nothing of this project is imported) and prints one JSON object:
`complete` (the file read through its summary), `error` (why a cut file stopped), `metadata`
(by record name), `attachments` (names), `topics` (messages per topic), `schemas` (schema name
per topic), `updates` ([sequence, tracks, timestamp_ns] per track update), `frames` (the input
frames' sequence numbers), `uncertainty` (sequence numbers of uncertainty maps) and `raw`
(messages per topic of schemaless channels: JSON or raw bytes, which no protobuf decoder takes).

A file cut short (a killed service) has no footer: it is read linearly, and the messages of
every whole chunk before the cut are reported.
"""

import json
import sys

from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory


def collect(reader, out):
    factory = DecoderFactory()
    decoders = {}
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        topic = channel.topic
        out["topics"][topic] = out["topics"].get(topic, 0) + 1
        out["schemas"][topic] = schema.name if schema else ""
        if channel.id not in decoders:
            decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
        decode = decoders[channel.id]
        if decode is None:
            # Schemaless (JSON, raw bytes): no protobuf decoder applies.
            out["raw"][topic] = out["raw"].get(topic, 0) + 1
            continue
        decoded = decode(message.data)
        if topic.endswith("/out/tracks"):
            out["updates"].append(
                [decoded.sequence, len(decoded.tracks), decoded.timestamp_ns]
            )
        elif topic.endswith("/in/frames"):
            out["frames"].append(decoded.sequence)
        elif topic.endswith("/out/uncertainty"):
            out["uncertainty"].append(decoded.sequence)


def fresh():
    return {
        "complete": False,
        "error": None,
        "metadata": {},
        "attachments": [],
        "topics": {},
        "schemas": {},
        "updates": [],
        "frames": [],
        "uncertainty": [],
        "raw": {},
    }


def main(path):
    out = fresh()
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            reader.get_summary()  # raises on a file without its footer
            for m in reader.iter_metadata():
                out["metadata"][m.name] = dict(m.metadata)
            for a in reader.iter_attachments():
                out["attachments"].append(a.name)
            collect(reader, out)
            out["complete"] = True
        except Exception as e:  # a file cut short: read it linearly below
            out = fresh()
            out["error"] = f"summary: {type(e).__name__}: {e}"
    if not out["complete"]:
        with open(path, "rb") as f:
            reader = NonSeekingReader(f, validate_crcs=True)
            try:
                collect(reader, out)
            except Exception as e:
                out["error"] = f"{type(e).__name__}: {e}"
        with open(path, "rb") as f:
            try:
                for m in NonSeekingReader(f).iter_metadata():
                    out["metadata"][m.name] = dict(m.metadata)
            except Exception:
                pass
    json.dump(out, sys.stdout)
    print()


if __name__ == "__main__":
    main(sys.argv[1])
