#!/usr/bin/env python3
"""A Foxglove WebSocket client (subprotocol `foxglove.sdk.v1`) for checking `tracker serve
--foxglove` from outside: written against the protocol, with the `websockets` package only, and
protobuf payloads decoded with the descriptor set each channel advertises.

    foxglove_client.py ws://127.0.0.1:8765 [--topic-prefix P] [--max-s 60] [--count-only]
                       [--exact-floats]

It connects (retrying for up to 20 s while the server starts), subscribes to every channel
advertised whose topic starts with the prefix, also those advertised later, and prints one JSON
object a line on stdout:

    {"event": "server_info", "name": ...}
    {"event": "subscribed", "topic": ..., "schema_name": ..., "encoding": ...}
    {"event": "message", "topic": ..., "schema_name": ..., "log_time": ns, "message": {...}}
    {"event": "unadvertised", "topic": ...}

`message` is proto3 JSON (`MessageToDict`, field names as in the .proto; bytes in base64,
64-bit integers as strings; with `--exact-floats` every float too, in Python's shortest exact
form, for readers whose JSON floats may be off in the last bit). With `--count-only` nothing is decoded and one line
`{"event": "counts", "messages": {topic: n}, "bytes": n}` is printed at the end (for load runs).
It stops when stdin closes, after --max-s, or on SIGTERM/SIGINT.
"""

import argparse
import asyncio
import base64
import json
import signal
import struct
import sys
import threading
import time

import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


def emit(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


_classes = {}


def message_class(schema_name, schema_b64):
    """The protobuf class of `schema_name` in an advertised FileDescriptorSet (base64)."""
    key = (schema_name, schema_b64)
    if key not in _classes:
        files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64)).file
        pool = descriptor_pool.DescriptorPool()
        added = set()
        pending = list(files)
        # Dependencies first, whatever order the set lists them in.
        while pending:
            ready = [f for f in pending if all(d in added for d in f.dependency)]
            if not ready:
                raise ValueError(f"{schema_name}: unresolved imports in the descriptor set")
            for f in ready:
                pool.Add(f)
                added.add(f.name)
                pending.remove(f)
        _classes[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    return _classes[key]


def floats_as_text(value):
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict):
        return {k: floats_as_text(v) for k, v in value.items()}
    if isinstance(value, list):
        return [floats_as_text(v) for v in value]
    return value


async def connect(url, deadline):
    while True:
        try:
            return await websockets.connect(
                url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=5
            )
        except (OSError, websockets.exceptions.InvalidHandshake, asyncio.TimeoutError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def run(args, stop):
    ws = await connect(args.url, time.monotonic() + 20)
    if ws.subprotocol != SUBPROTOCOL:
        sys.exit(f"the server chose subprotocol {ws.subprotocol!r}")
    channels = {}  # channel id -> advertisement
    subscriptions = {}  # subscription id -> channel id
    next_sub = 1
    counts = {}
    total_bytes = 0
    try:
        while not stop.is_set():
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, bytes):
                if len(frame) < 13 or frame[0] != OP_MESSAGE_DATA:
                    continue
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                payload = frame[13:]
                channel = channels.get(subscriptions.get(sub_id))
                if channel is None:
                    continue
                topic = channel["topic"]
                if args.count_only:
                    counts[topic] = counts.get(topic, 0) + 1
                    total_bytes += len(payload)
                    continue
                decoded = None
                if channel.get("encoding") == "protobuf":
                    cls = message_class(channel["schemaName"], channel["schema"])
                    decoded = MessageToDict(
                        cls.FromString(payload), preserving_proto_field_name=True
                    )
                    if args.exact_floats:
                        decoded = floats_as_text(decoded)
                emit(
                    {
                        "event": "message",
                        "topic": topic,
                        "schema_name": channel["schemaName"],
                        "log_time": log_time,
                        "message": decoded,
                    }
                )
                continue
            msg = json.loads(frame)
            op = msg.get("op")
            if op == "serverInfo":
                if not args.count_only:
                    emit({"event": "server_info", "name": msg.get("name")})
            elif op == "advertise":
                wanted = []
                for c in msg["channels"]:
                    if not c["topic"].startswith(args.topic_prefix):
                        continue
                    channels[c["id"]] = c
                    subscriptions[next_sub] = c["id"]
                    wanted.append({"id": next_sub, "channelId": c["id"]})
                    next_sub += 1
                if wanted:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": wanted}))
                    if not args.count_only:
                        for w in wanted:
                            c = channels[w["channelId"]]
                            emit(
                                {
                                    "event": "subscribed",
                                    "topic": c["topic"],
                                    "schema_name": c["schemaName"],
                                    "encoding": c["encoding"],
                                }
                            )
            elif op == "status" and msg.get("message", "").startswith("Unknown channel ID: "):
                # foxglove 0.30.3 queues an advertisement before it records the channel for
                # the connection, so a quick subscribe to a channel advertised while we are
                # connected can be refused as unknown: ask again.
                cid = int(msg["message"].rsplit(" ", 1)[1])
                if cid in channels:
                    await asyncio.sleep(0.05)
                    subscriptions[next_sub] = cid
                    await ws.send(
                        json.dumps(
                            {"op": "subscribe", "subscriptions": [{"id": next_sub, "channelId": cid}]}
                        )
                    )
                    next_sub += 1
                    if not args.count_only:
                        emit({"event": "resubscribed", "topic": channels[cid]["topic"]})
            elif op == "unadvertise":
                for cid in msg["channelIds"]:
                    c = channels.pop(cid, None)
                    if c is not None and not args.count_only:
                        emit({"event": "unadvertised", "topic": c["topic"]})
    except websockets.exceptions.ConnectionClosed:
        pass
    finally:
        await ws.close()
    if args.count_only:
        emit({"event": "counts", "messages": counts, "bytes": total_bytes})


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("url")
    parser.add_argument("--topic-prefix", default="")
    parser.add_argument("--max-s", type=float, default=60.0)
    parser.add_argument("--count-only", action="store_true")
    parser.add_argument("--exact-floats", action="store_true")
    args = parser.parse_args()
    stop = threading.Event()

    def watch_stdin():
        sys.stdin.read()
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    timer = threading.Timer(args.max_s, stop.set)
    timer.daemon = True
    timer.start()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    asyncio.run(run(args, stop))


if __name__ == "__main__":
    main()
