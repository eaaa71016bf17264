"""Trains the project's small occupancy network and exports its two ONNX graphs.

    python models/train/occupancy.py --out models/occupancy [--steps 600] [--seed 0]

Network: a three-level U-Net (about 60k parameters) from an RGB image (0..1, any size that is a
multiple of 16) to one occupancy logit per pixel, computed at half resolution and upsampled
(nearest). The one dropout layer sits after the last
upsampling stage, right before the 1 × 1 output convolution, as FINDINGS.md advises.

Exports:
- `occupancy_mc.onnx`: image [1, 3, H, W], mc_dropout (bool scalar), samples (int64 [K], only
  its length counts) -> logit [K, 1, H, W]. The backbone runs once; K dropout masks are drawn
  over its features. Dropout is written as explicit random ops (RandomUniformLike, compare,
  Where on mc_dropout), which ONNX Runtime's optimiser cannot delete; with mc_dropout false
  the graph is deterministic.
- `occupancy_vp.onnx`: image [1, 3, H, W] -> logit_mean, logit_var [1, 1, H, W]: sample-free
  variance propagation. Before the dropout everything is deterministic, so with features f,
  keep probability q and output weights w: mean = w·f + b and var = Σ_c w_c² f_c² (1 − q)/q,
  exact for independent Bernoulli masks (no approximation in this placement).

Trained on `scenes.py` scenes with vehicles and pedestrians only (aircraft held out), BCE with
label smoothing 0.05 (targets 0.05 / 0.95) + Dice.
"""

import argparse
import hashlib
import json
import pathlib
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import scenes

P_DROP = 0.2
LABEL_SMOOTHING = 0.05


def block(cin, cout):
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1), nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.e1, self.e2, self.e3 = block(3, 12), block(12, 24), block(24, 40)
        self.d2, self.d1 = block(40 + 24, 24), block(24 + 12, 16)
        self.head = nn.Conv2d(16, 1, 1)

    def features(self, x):
        # The network works at half the image's resolution (a quarter of the cost); its
        # logits are brought back to full size by nearest upsampling, which keeps variance
        # propagation exact (each output pixel is one logit).
        x = F.avg_pool2d(x, 2)
        a = self.e1(x)
        b = self.e2(F.max_pool2d(a, 2))
        c = self.e3(F.max_pool2d(b, 2))
        u = F.interpolate(c, scale_factor=2.0, mode="nearest")
        d = self.d2(torch.cat([u, b], 1))
        u = F.interpolate(d, scale_factor=2.0, mode="nearest")
        return self.d1(torch.cat([u, a], 1))

    def forward(self, x):
        return up(self.head(F.dropout(self.features(x), P_DROP, self.training)))


def up(t):
    return F.interpolate(t, scale_factor=2.0, mode="nearest")


class McGraph(nn.Module):
    """Dropout as explicit random ops, switched by a bool input; the backbone runs once and K
    dropout masks (K = the length of the `samples` input) go over its features."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image, mc_dropout, samples):
        f = self.net.features(image)
        f = f.expand(samples.shape[0], -1, -1, -1)
        keep = (torch.rand_like(f) >= P_DROP).to(f.dtype) / (1.0 - P_DROP)
        f = torch.where(mc_dropout, f * keep, f)
        return up(self.net.head(f))


class VpGraph(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        f = self.net.features(image)
        w = self.net.head.weight  # [1, C, 1, 1]
        mean = self.net.head(f)
        var = F.conv2d(f * f, w * w) * (P_DROP / (1.0 - P_DROP))
        return up(mean), up(var)


def batch(rng, n, w, h):
    xs, ys = zip(*(scenes.scene(rng, w, h)[:2] for _ in range(n)))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))[:, None]


def iou(logits, masks):
    pred = logits > 0
    inter = (pred & (masks > 0.5)).sum().item()
    union = (pred | (masks > 0.5)).sum().item()
    return inter / max(union, 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="models/occupancy")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    rng = np.random.default_rng(args.seed)
    net = UNet()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    started = time.time()
    for step in range(args.steps):
        x, y = batch(rng, args.batch, 160, 120)
        logits = net(x)
        p = torch.sigmoid(logits)
        dice = 1 - (2 * (p * y).sum() + 1) / (p.sum() + y.sum() + 1)
        # Smoothed targets keep the logits near ±3 instead of saturating at ±20 and beyond:
        # p stays a usable probability, so u and probability-space variance carry information
        # everywhere (with saturated logits they vanish to 0 away from object edges).
        soft = y * (1 - 2 * LABEL_SMOOTHING) + LABEL_SMOOTHING
        loss = F.binary_cross_entropy_with_logits(logits, soft) + dice
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step == int(args.steps * 0.7):
            for g in opt.param_groups:
                g["lr"] = 1e-3
        if step % 50 == 0:
            print(f"step {step} loss {loss.item():.4f} ({time.time() - started:.0f} s)", flush=True)
    net.eval()
    val = np.random.default_rng(10_000 + args.seed)
    with torch.no_grad():
        x, y = batch(val, 32, 320, 240)
        val_iou = iou(net(x), y)
    print(f"validation IoU (320x240, 32 scenes): {val_iou:.3f}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, 3, 240, 320)
    axes = {"image": {2: "height", 3: "width"}, "samples": {0: "k"},
            "logit": {0: "k", 2: "height", 3: "width"}}
    torch.onnx.export(
        McGraph(net), (dummy, torch.tensor(False), torch.zeros(4, dtype=torch.int64)),
        out / "occupancy_mc.onnx",
        input_names=["image", "mc_dropout", "samples"], output_names=["logit"],
        dynamic_axes=axes, opset_version=17, dynamo=False,
    )
    torch.onnx.export(
        VpGraph(net), (dummy,), out / "occupancy_vp.onnx",
        input_names=["image"], output_names=["logit_mean", "logit_var"],
        dynamic_axes={"image": {2: "height", 3: "width"},
                      "logit_mean": {2: "height", 3: "width"},
                      "logit_var": {2: "height", 3: "width"}},
        opset_version=17, dynamo=False,
    )
    params = sum(p.numel() for p in net.parameters())
    info = {
        "parameters": params,
        "steps": args.steps,
        "batch": args.batch,
        "seed": args.seed,
        "train_seconds": round(time.time() - started, 1),
        "validation_iou_320x240": round(val_iou, 4),
        "p_drop": P_DROP,
        "label_smoothing": LABEL_SMOOTHING,
        "torch": torch.__version__,
        "sha256": {
            name: hashlib.sha256((out / name).read_bytes()).hexdigest()
            for name in ("occupancy_mc.onnx", "occupancy_vp.onnx")
        },
    }
    (out / "training.json").write_text(json.dumps(info, indent=2) + "\n")
    print(json.dumps(info, indent=2))


if __name__ == "__main__":
    main()
