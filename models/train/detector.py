"""Trains the project's small box detector (CenterNet-style) and exports it as backbone + box head.

    python models/train/detector.py --out models/detector [--steps 1000] [--seed 0]

Network (stride 4, no normalisation layers):
- backbone: image [1, 3, H, W] (RGB 0..1, H and W multiples of 16) -> `features` [1, 32, H/4, W/4]
  and `heatmap` [1, 2, H/4, W/4], the per-class centre probability (sigmoid) for vehicle and
  pedestrian;
- box head: `features` [N, 32, h, w] + `mc_dropout` (bool scalar) -> `box` [N, 4, h, w], the
  distances left, top, right, bottom in pixels from the cell's reference point
  ((j + 0.5)·4, (i + 0.5)·4), and `box_log_var` [N, 4, h, w], the log of the predicted
  (aleatoric) variance of each distance in pixels². Dropout (p = 0.2) sits only here: in front of
  each of the head's two 3 × 3 convolutions, so its receptive field is 5 × 5 cells and the Rust
  side can run it on 5 × 5 crops around heatmap peaks, K Monte-Carlo samples in one batch.
  Dropout is written as explicit random ops (RandomUniformLike, compare, Where on mc_dropout)
  which ONNX Runtime's optimiser cannot delete; with mc_dropout false the head is deterministic.

Training: `scenes.py` scenes with vehicles and pedestrians (aircraft held out as the
out-of-distribution kind), 320 × 240, CenterNet focal loss on Gaussian centre splats plus a
Laplace negative log-likelihood of the distances (predicted scale = the aleatoric noise) at each
object's centre cell, with dropout on (so the mean is trained under MC dropout, as it is used).

After training, one covariance scale c is fitted on validation scenes so that
c · (Var_MC + mean predicted variance) covers the truth at the nominal rate: c makes the 95th
percentile of |error| / σ equal to 1.96. It goes into the metadata (`tracker.covariance_scale`).
"""

import argparse
import hashlib
import json
import math
import pathlib
import time

import numpy as np
import onnx
import torch
import torch.nn as nn
import torch.nn.functional as F

import scenes

STRIDE = 4
FEATURES = 32
P_DROP = 0.2
CLASSES = ("vehicle", "pedestrian")
MC_SAMPLES = 50
SCORE_THRESHOLD = 0.3
# The smallest Laplace scale, in stride units (0.2 px): without a floor the NLL drives the
# scale of easy boxes towards zero and the gradients blow up (a first run diverged at step 1400).
LOG_B_MIN = -3.0
GRAD_CLIP = 5.0


def conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.ReLU(inplace=True))


class Backbone(nn.Module):
    def __init__(self):
        super().__init__()
        self.s2 = nn.Sequential(conv(3, 16, 2), conv(16, 16))
        self.s4 = nn.Sequential(conv(16, 32, 2), conv(32, 32))
        self.s8 = nn.Sequential(conv(32, 48, 2), conv(48, 48))
        self.s16 = nn.Sequential(conv(48, 64, 2), conv(64, 64))
        self.m8 = conv(64 + 48, 48)
        self.m4 = conv(48 + 32, FEATURES)
        self.heat = nn.Sequential(conv(FEATURES, 32), nn.Conv2d(32, len(CLASSES), 1))
        self.heat[1].bias.data.fill_(-2.19)

    def forward(self, x):
        a = self.s4(self.s2(x))
        b = self.s8(a)
        c = self.s16(b)
        b = self.m8(torch.cat([F.interpolate(c, scale_factor=2.0, mode="nearest"), b], 1))
        f = self.m4(torch.cat([F.interpolate(b, scale_factor=2.0, mode="nearest"), a], 1))
        return f, self.heat(f)


class BoxHead(nn.Module):
    """Raw outputs: 4 log-distances (in stride units) and 4 log Laplace scales (stride units)."""

    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(FEATURES, 32, 3, 1, 1)
        self.c2 = nn.Conv2d(32, 8, 3, 1, 1)

    def forward(self, f, drop):
        f = F.relu(self.c1(drop(f)))
        return self.c2(drop(f))


def to_pixels(raw):
    """Raw head output -> (distances px, log variance px²). Laplace scale b: variance 2b²."""
    dist = torch.exp(raw[:, :4].clamp(-6, 6)) * STRIDE
    log_b = raw[:, 4:].clamp(LOG_B_MIN, 6) + math.log(STRIDE)
    return dist, math.log(2.0) + 2.0 * log_b


def scene_batch(rng, n, w, h, kinds=scenes.KINDS_IN, objects=(2, 6)):
    imgs, targets = [], []
    for _ in range(n):
        img, _, boxes = scenes.scene(rng, w, h, kinds=kinds, objects=objects)
        imgs.append(img)
        targets.append([(k, *clip(b, w, h)) for k, *b in boxes])
    return torch.from_numpy(np.stack(imgs)), targets


def clip(b, w, h):
    x1, y1, x2, y2 = b
    return (float(max(x1, 0)), float(max(y1, 0)), float(min(x2, w)), float(min(y2, h)))


def visible(b, min_size=4):
    return b[2] - b[0] >= min_size and b[3] - b[1] >= min_size


def encode(targets, gh, gw):
    """Heatmap targets [N, C, gh, gw] and, per image, the centre cells with their distances."""
    heat = np.zeros((len(targets), len(CLASSES), gh, gw), np.float32)
    ys, xs = np.mgrid[0:gh, 0:gw]
    cells = []
    for n, boxes in enumerate(targets):
        for kind, x1, y1, x2, y2 in boxes:
            if kind not in CLASSES or not visible((x1, y1, x2, y2)):
                continue
            c = CLASSES.index(kind)
            cx, cy = (x1 + x2) / 2 / STRIDE, (y1 + y2) / 2 / STRIDE
            j, i = min(int(cx), gw - 1), min(int(cy), gh - 1)
            sx = max(0.6, (x2 - x1) / STRIDE / 6)
            sy = max(0.6, (y2 - y1) / STRIDE / 6)
            g = np.exp(-((xs - j) ** 2) / (2 * sx * sx) - ((ys - i) ** 2) / (2 * sy * sy))
            heat[n, c] = np.maximum(heat[n, c], g)
            rx, ry = (j + 0.5) * STRIDE, (i + 0.5) * STRIDE
            cells.append((n, i, j, (rx - x1, ry - y1, x2 - rx, y2 - ry)))
    return torch.from_numpy(heat), cells


def focal(logits, target):
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1 - pos
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * neg
    return -(pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def peaks(heat, threshold=SCORE_THRESHOLD, top=50):
    """[C, gh, gw] probabilities -> [(class, score, i, j)], 3 × 3 max-pool suppression."""
    pooled = F.max_pool2d(heat[None], 3, 1, 1)[0]
    keep = (heat == pooled) & (heat >= threshold)
    c, i, j = torch.nonzero(keep, as_tuple=True)
    s = heat[c, i, j]
    order = torch.argsort(s, descending=True)[:top]
    return [(int(c[k]), float(s[k]), int(i[k]), int(j[k])) for k in order]


def iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def detect(backbone, head, img, samples=MC_SAMPLES):
    """Detections of one image [3, H, W]: (class, score, mean box, corner std (MC), predicted
    std, MC corner samples [K, 4])."""
    with torch.no_grad():
        f, logits = backbone(img[None])
        heat = torch.sigmoid(logits)[0]
        out = []
        drop = lambda t: F.dropout(t, P_DROP, True)
        for c, s, i, j in peaks(heat):
            # The head's receptive field is 5 × 5 cells: a zero-padded crop gives the same
            # centre output as the full map (this is what the Rust side runs).
            crop = F.pad(f, (2, 2, 2, 2))[:, :, i:i + 5, j:j + 5].expand(samples, -1, -1, -1)
            dist, log_var = to_pixels(head(crop, drop)[:, :, 2, 2, None, None])
            dist, var = dist[:, :, 0, 0], log_var[:, :, 0, 0].exp()
            rx, ry = (j + 0.5) * STRIDE, (i + 0.5) * STRIDE
            corners = torch.stack(
                [rx - dist[:, 0], ry - dist[:, 1], rx + dist[:, 2], ry + dist[:, 3]], 1
            ).numpy()
            out.append((c, s, corners.mean(0), corners, var.mean(0).numpy()))
        return out


def evaluate(backbone, head, rng, n, kinds):
    """Precision/recall at IoU 0.5 (in-distribution kinds; aircraft boxes count neither way),
    corner errors normalised by the MC and predicted spreads, and spreads by matched kind."""
    tp = fp = fn = 0
    errors = []  # (err [4], mc_var [4], pred_var [4])
    spread = {k: [] for k in (*CLASSES, scenes.KIND_OOD, "false")}
    ood_hits = ood_total = 0
    for _ in range(n):
        x, targets = scene_batch(rng, 1, 320, 240, kinds=kinds, objects=(3, 6))
        truth = [b for b in targets[0] if visible(b[1:])]
        dets = detect(backbone, head, x[0])
        used = set()
        for c, s, mean, corners, pvar in dets:
            best, best_iou = None, 0.5
            for t, (kind, *box) in enumerate(truth):
                if t in used:
                    continue
                v = iou(mean, box)
                if v >= best_iou:
                    best, best_iou = t, v
            size = math.sqrt(max((mean[2] - mean[0]) * (mean[3] - mean[1]), 1.0))
            rel = float(np.sqrt(corners.var(0).mean() + pvar.mean()) / size)
            if best is None:
                # Overlapping an aircraft counts as an out-of-distribution detection.
                if any(k == scenes.KIND_OOD and iou(mean, b) >= 0.5 for k, *b in truth):
                    spread[scenes.KIND_OOD].append(rel)
                    continue
                fp += 1
                spread["false"].append(rel)
                continue
            used.add(best)
            kind, *box = truth[best]
            if kind == scenes.KIND_OOD:
                spread[kind].append(rel)
                continue
            tp += 1
            spread[kind].append(rel)
            errors.append((np.array(box) - mean, corners.var(0), pvar))
        for t, (kind, *box) in enumerate(truth):
            if kind == scenes.KIND_OOD:
                ood_total += 1
                ood_hits += any(iou(d[2], box) >= 0.5 for d in dets)
            elif t not in used:
                fn += 1
    return {
        "tp": tp, "fp": fp, "fn": fn,
        "precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1),
        "errors": errors, "spread": spread,
        "ood_detected": ood_hits, "ood_total": ood_total,
    }


class BackboneGraph(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        f, logits = self.net(image)
        return torch.sigmoid(logits), f


class HeadGraph(nn.Module):
    def __init__(self, head):
        super().__init__()
        self.head = head

    def forward(self, features, mc_dropout):
        def drop(t):
            keep = (torch.rand_like(t) >= P_DROP).to(t.dtype) / (1.0 - P_DROP)
            return torch.where(mc_dropout, t * keep, t)

        return to_pixels(self.head(features, drop))


def finalize(out, meta):
    """Writes the metadata into both graphs and gives every RandomUniformLike a fixed seed:
    ONNX Runtime then draws the same masks for the same calls of a freshly loaded head, so a
    stream's Monte-Carlo samples repeat run to run (the service and `replay` load one head per
    session or sequence)."""
    for name in ("backbone.onnx", "box_head.onnx"):
        model = onnx.load(out / name)
        del model.metadata_props[:]
        for k, v in meta.items():
            model.metadata_props.add(key=k, value=v)
        random_ops = [n for n in model.graph.node if n.op_type == "RandomUniformLike"]
        for i, node in enumerate(random_ops):
            kept = [a for a in node.attribute if a.name != "seed"]
            del node.attribute[:]
            node.attribute.extend(kept)
            node.attribute.append(onnx.helper.make_attribute("seed", float(1 + i)))
        onnx.checker.check_model(model)
        onnx.save(model, out / name)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="models/detector")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    rng = np.random.default_rng(args.seed)
    backbone, head = Backbone(), BoxHead()
    params = list(backbone.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=2e-3)
    train_drop = lambda t: F.dropout(t, P_DROP, True)
    started = time.time()
    for step in range(args.steps):
        x, targets = scene_batch(rng, args.batch, 320, 240)
        f, logits = backbone(x)
        heat, cells = encode(targets, logits.shape[2], logits.shape[3])
        loss_heat = focal(logits, heat)
        raw = head(f, train_drop)
        n = torch.tensor([c[0] for c in cells])
        i = torch.tensor([c[1] for c in cells])
        j = torch.tensor([c[2] for c in cells])
        d = torch.tensor([c[3] for c in cells], dtype=torch.float32) / STRIDE
        r = raw[n, :, i, j]
        mu = torch.exp(r[:, :4].clamp(-6, 6))
        log_b = r[:, 4:].clamp(LOG_B_MIN, 6)
        # Laplace NLL in stride units; the distance error is relative to the box's size.
        loss_box = ((d - mu).abs() / log_b.exp() + log_b).mean()
        loss = loss_heat + 0.5 * loss_box
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
        opt.step()
        if step == int(args.steps * 0.6):
            for g in opt.param_groups:
                g["lr"] = 5e-4
        if step % 50 == 0:
            print(f"step {step} heat {loss_heat.item():.3f} box {loss_box.item():.3f} "
                  f"({time.time() - started:.0f} s)", flush=True)
    train_seconds = time.time() - started
    backbone.eval()
    head.eval()

    # Covariance scale on validation scenes (in-distribution only).
    val = evaluate(backbone, head, np.random.default_rng(10_000 + args.seed), 60, scenes.KINDS_IN)
    err = np.array([e for e, _, _ in val["errors"]])
    sd = np.sqrt(np.array([m + p for _, m, p in val["errors"]]))
    z = np.abs(err / sd).ravel()
    if z.size == 0:
        print("warning: no true detection in validation (train longer); covariance scale 1")
        scale = 1.0
    else:
        scale = float((np.quantile(z, 0.95) / 1.96) ** 2)
    print(f"validation: precision {val['precision']:.3f} recall {val['recall']:.3f}; "
          f"covariance scale {scale:.3f}")

    # Held-out test with aircraft present.
    test = evaluate(backbone, head, np.random.default_rng(20_000 + args.seed), 60,
                    (*scenes.KINDS_IN, scenes.KIND_OOD))
    terr = np.array([e for e, _, _ in test["errors"]])
    tsd = np.sqrt(scale * np.array([m + p for _, m, p in test["errors"]]))
    tz = np.abs(terr / tsd).ravel() if terr.size else np.zeros(0)
    spread = {k: (round(float(np.mean(v)), 4) if v else None, len(v))
              for k, v in test["spread"].items()}
    print(f"test: precision {test['precision']:.3f} recall {test['recall']:.3f}; "
          f"within 1σ {np.mean(tz <= 1):.3f}, 2σ {np.mean(tz <= 2):.3f}; spread {spread}; "
          f"aircraft detected {test['ood_detected']}/{test['ood_total']}")

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "tracker.classes": ",".join(CLASSES),
        "tracker.stride": str(STRIDE),
        "tracker.input_multiple": "16",
        "tracker.head_receptive_field": "5",
        "tracker.box_dropout": str(P_DROP),
        "tracker.covariance_scale": f"{scale:.6f}",
        "tracker.source": "uncertainty-tracker models/train/detector.py",
    }
    dummy = torch.zeros(1, 3, 240, 320)
    torch.onnx.export(
        BackboneGraph(backbone), (dummy,), out / "backbone.onnx",
        input_names=["image"], output_names=["heatmap", "features"],
        dynamic_axes={"image": {2: "height", 3: "width"},
                      "heatmap": {2: "gh", 3: "gw"}, "features": {2: "gh", 3: "gw"}},
        opset_version=17, dynamo=False,
    )
    torch.onnx.export(
        HeadGraph(head), (torch.zeros(8, FEATURES, 5, 5), torch.tensor(False)),
        out / "box_head.onnx",
        input_names=["features", "mc_dropout"], output_names=["box", "box_log_var"],
        dynamic_axes={"features": {0: "n", 2: "h", 3: "w"}, "box": {0: "n", 2: "h", 3: "w"},
                      "box_log_var": {0: "n", 2: "h", 3: "w"}},
        opset_version=17, dynamo=False,
    )
    finalize(out, meta)
    info = {
        "parameters": sum(p.numel() for p in params),
        "steps": args.steps,
        "batch": args.batch,
        "seed": args.seed,
        "train_seconds": round(train_seconds, 1),
        "validation": {"precision": round(val["precision"], 4), "recall": round(val["recall"], 4),
                       "tp": val["tp"], "fp": val["fp"], "fn": val["fn"]},
        "test_with_aircraft": {
            "precision": round(test["precision"], 4), "recall": round(test["recall"], 4),
            "tp": test["tp"], "fp": test["fp"], "fn": test["fn"],
            "corner_within_1sigma": round(float(np.mean(tz <= 1)), 4),
            "corner_within_2sigma": round(float(np.mean(tz <= 2)), 4),
            "relative_spread_by_kind": spread,
            "aircraft_detected": test["ood_detected"], "aircraft_total": test["ood_total"],
        },
        "covariance_scale": round(scale, 6),
        "mc_samples": MC_SAMPLES,
        "score_threshold": SCORE_THRESHOLD,
        "p_drop": P_DROP,
        "torch": torch.__version__,
        "metadata": meta,
        "sha256": {
            name: hashlib.sha256((out / name).read_bytes()).hexdigest()
            for name in ("backbone.onnx", "box_head.onnx")
        },
    }
    (out / "training.json").write_text(json.dumps(info, indent=2) + "\n")
    print(json.dumps(info, indent=2))


if __name__ == "__main__":
    main()
