"""Writes the fixed generated test images the Rust tests and model cards use.

    python models/train/make_testdata.py --out models/testdata

`scene_<seed>.png` (RGB) and `scene_<seed>.json` (its boxes, with kinds: aircraft is the
held-out, out-of-distribution kind) for a few seeds, at 320 × 240 and 640 × 480; and
`boxes/scene_<n>.png` + `boxes/truth.json`, 12 more 320 × 240 scenes for the box detector's
precision, recall and covariance coverage tests (boxes clipped to the image, as the detector
learns them). Standard library + numpy only (PNG written by hand).
"""

import argparse
import json
import pathlib
import struct
import zlib

import numpy as np

import scenes


def write_png(path, rgb):
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="models/testdata")
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for seed, (w, h) in [(1, (320, 240)), (2, (320, 240)), (3, (640, 480))]:
        rng = np.random.default_rng(50_000 + seed)
        kinds = ("vehicle", "pedestrian", "aircraft")
        img, mask, boxes = scenes.scene(rng, w, h, kinds=kinds, objects=(4, 6))
        rgb = (np.transpose(img, (1, 2, 0)) * 255 + 0.5).astype(np.uint8)
        write_png(out / f"scene_{seed}.png", rgb)
        (out / f"scene_{seed}.json").write_text(
            json.dumps({"width": w, "height": h, "boxes": [
                {"kind": k, "box": [int(x1), int(y1), int(x2), int(y2)]} for k, x1, y1, x2, y2 in boxes
            ]}, indent=1) + "\n"
        )
        print(seed, w, h, [b[0] for b in boxes])
    boxes_dir = out / "boxes"
    boxes_dir.mkdir(exist_ok=True)
    truth = {}
    for n in range(12):
        rng = np.random.default_rng(60_000 + n)
        kinds = ("vehicle", "pedestrian", "aircraft")
        img, mask, boxes = scenes.scene(rng, 320, 240, kinds=kinds, objects=(3, 6))
        rgb = (np.transpose(img, (1, 2, 0)) * 255 + 0.5).astype(np.uint8)
        name = f"scene_{n:02}.png"
        write_png(boxes_dir / name, rgb)
        truth[name] = [
            {"kind": k, "box": [max(int(x1), 0), max(int(y1), 0), min(int(x2), 320), min(int(y2), 240)]}
            for k, x1, y1, x2, y2 in boxes
        ]
    (boxes_dir / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")


if __name__ == "__main__":
    main()
