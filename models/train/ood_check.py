"""Model-card figures of the occupancy network, measured through the Rust binary (ONNX Runtime).

    python models/train/ood_check.py --tracker target/release/tracker [--scenes 40] [--seed 7]

Generates scenes with all three kinds (aircraft held out of training), runs
`tracker detect --model occupancy` on each, and reports over in-distribution pixels the IoU of
p >= 0.5 with the mask, and per kind the mean u and mean p inside the objects' boxes.
Needs numpy and pillow (models/train/requirements.txt).
"""

import argparse
import json
import pathlib
import subprocess
import tempfile

import numpy as np
from PIL import Image

import scenes
from make_testdata import write_png


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracker", default="target/release/tracker")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    inter = union = 0
    per_kind = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for i in range(args.scenes):
            img, mask, boxes = scenes.scene(rng, 320, 240, kinds=("vehicle", "pedestrian", "aircraft"), objects=(3, 6))
            src = tmp / f"s{i}.png"
            write_png(src, (np.transpose(img, (1, 2, 0)) * 255 + 0.5).astype(np.uint8))
            u_path, p_path = tmp / f"u{i}.png", tmp / f"p{i}.png"
            subprocess.run(
                [args.tracker, "detect", "--model", "occupancy", "--image", str(src),
                 "--uncertainty", str(u_path), "--probability", str(p_path), "--json"],
                check=True, capture_output=True,
            )
            u = np.asarray(Image.open(u_path), dtype=np.float64) / 255.0
            p = np.asarray(Image.open(p_path), dtype=np.float64) / 255.0
            # In-distribution IoU, pixels of aircraft excluded from both sides.
            ood = np.zeros_like(mask, dtype=bool)
            for kind, x1, y1, x2, y2 in boxes:
                if kind == "aircraft":
                    ood[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = True
            pred = (p >= 0.5) & ~ood
            truth = (mask > 0.5) & ~ood
            inter += int((pred & truth).sum())
            union += int((pred | truth).sum())
            for kind, x1, y1, x2, y2 in boxes:
                sl = np.s_[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)]
                if u[sl].size == 0:
                    continue
                k = per_kind.setdefault(kind, {"u": [], "p": []})
                k["u"].append(float(u[sl].mean()))
                k["p"].append(float(p[sl].mean()))
            bg = ~(truth | ood)
            k = per_kind.setdefault("background", {"u": [], "p": []})
            k["u"].append(float(u[bg].mean()))
            k["p"].append(float(p[bg].mean()))
    report = {
        "scenes": args.scenes,
        "in_distribution_iou": round(inter / max(union, 1), 4),
        "per_kind": {
            kind: {"objects": len(v["u"]), "mean_u_in_box": round(float(np.mean(v["u"])), 4),
                   "mean_p_in_box": round(float(np.mean(v["p"])), 4)}
            for kind, v in sorted(per_kind.items())
        },
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
