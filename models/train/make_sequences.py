"""Writes generated camera image sequences with ground truth, for `tracker replay --format images`
and `tracker eval` (the full frames → detector → tracker path, scored). Not committed: run it
where you measure.

    python models/train/make_sequences.py --out DIR [--sequences 4] [--frames 60]
        [--width 320] [--height 240] [--seed 0] [--aircraft 0.25]

Each sequence is a fixed `scenes.py` background with 3–6 objects that move at constant speed
(in x, and in depth: their scale follows their foot row, as in the training scenes); nearer
objects hide farther ones. A share of the objects (`--aircraft`) are aircraft, the kind the
detectors never saw while training.

Layout (as `tracker synth occupancy` writes): `DIR/<seq>/000000.png, …` and
`DIR/<seq>/gt/gt.txt` in MOTChallenge text `frame,id,x,y,w,h,consider,class,visibility`, frame
1-based, boxes clipped to the image. Vehicles and pedestrians are class 1 (`consider = 1`);
aircraft, and objects more than 70 % hidden, are class 8 ("distractor", `consider = 0`): scoring
neither asks for them nor counts a track on them as a false positive, so the figures are about
the in-distribution kinds while the unknown kind is present in the frames.
"""

import argparse
import pathlib

import numpy as np

import scenes
from make_testdata import write_png


def sequence(rng, width, height, frames, aircraft_share):
    background, horizon = scenes._background(rng, width, height)
    objects = []
    for oid in range(1, int(rng.integers(3, 7)) + 1):
        kind = "aircraft" if rng.uniform() < aircraft_share else scenes.KINDS_IN[int(rng.integers(2))]
        objects.append({
            "id": oid,
            "kind": kind,
            "x": rng.uniform(-0.1, 1.1) * width,
            "y": rng.uniform(horizon + 10, height),
            "vx": rng.uniform(-2.0, 2.0) * width / 320,
            "vy": rng.uniform(-0.4, 0.4) * height / 240,
            "seed": int(rng.integers(1 << 31)),
        })
    out = []
    for f in range(frames):
        img = background.copy()
        mask = np.zeros((height, width), np.float32)
        drawn = []
        for o in sorted(objects, key=lambda o: o["y"] + o["vy"] * f):
            x, y = o["x"] + o["vx"] * f, o["y"] + o["vy"] * f
            y = float(np.clip(y, horizon + 5, height + 40))
            s = (0.4 + 1.1 * (y - horizon) / max(height - horizon, 1)) * width / 320
            owner = np.zeros_like(mask)
            # The object's own generator each frame: the same colours every frame.
            box = scenes.DRAW[o["kind"]](img, owner, np.random.default_rng(o["seed"]), int(x), int(y), s)
            if o["kind"] == "aircraft":
                x1, y1, x2, y2 = box
                owner[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = 1.0
            # Nearer objects are drawn later: they take the pixels they cover.
            for d in drawn:
                d["visible"] &= owner == 0
            drawn.append({"o": o, "box": box, "visible": owner > 0})
        rows = []
        for d in drawn:
            x1, y1, x2, y2 = d["box"]
            cx1, cy1, cx2, cy2 = max(x1, 0), max(y1, 0), min(x2, width), min(y2, height)
            if cx2 - cx1 < 2 or cy2 - cy1 < 2:
                continue
            full = max((x2 - x1) * (y2 - y1), 1)
            visibility = float(d["visible"].sum()) / full
            consider = d["o"]["kind"] != "aircraft" and visibility >= 0.3
            rows.append((f + 1, d["o"]["id"], cx1, cy1, cx2 - cx1, cy2 - cy1,
                         1 if consider else 0, 1 if consider else 8, round(min(visibility, 1.0), 3)))
        out.append((np.clip(img, 0, 1), rows))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--aircraft", type=float, default=0.25)
    args = ap.parse_args()
    root = pathlib.Path(args.out)
    for n in range(args.sequences):
        rng = np.random.default_rng((args.seed << 16) + n)
        seq = root / f"cam{n:02}"
        (seq / "gt").mkdir(parents=True, exist_ok=True)
        lines = []
        for f, (img, rows) in enumerate(sequence(rng, args.width, args.height, args.frames, args.aircraft)):
            rgb = (np.transpose(img, (1, 2, 0)) * 255 + 0.5).astype(np.uint8)
            write_png(seq / f"{f:06}.png", rgb)
            lines += [",".join(str(v) for v in r) for r in rows]
        (seq / "gt" / "gt.txt").write_text("\n".join(lines) + "\n")
        print(seq, len(lines), "boxes")


if __name__ == "__main__":
    main()
