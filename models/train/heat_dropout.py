"""Gives the shipped box detector a Monte-Carlo heatmap: fine-tunes its heatmap head with dropout
(issue #19) and exports backbone + a box head that also samples the heatmap.

    cd models/train && python heat_dropout.py --from ../detector --out ../detector [--steps 600]

Starting point: the weights of `detector.py`'s run (read back from the committed ONNX graphs,
whose initializer names are the PyTorch parameter names). The backbone and the box head are
frozen; only the heatmap head (3 × 3 conv to 32, ReLU, 1 × 1 conv to 2) is trained, from its
old weights, with dropout (p = `--p-heat`) in front of each of its two convolutions and the
same CenterNet focal loss. The features are unchanged, so the box head's outputs (and its seeded
dropout draws) are bit for bit those of the model before.

Export:
- `backbone.onnx`: as before (`heatmap`, `features`); its heatmap is the deterministic pass of
  the new head (dropout off: inverted dropout needs no rescaling at test time).
- `box_head.onnx`: as before plus a `heatmap` output [N, 2, h, w]: the heatmap head on the
  same feature crops, with its own dropout masks when `mc_dropout` is set. Its receptive field
  is 3 × 3 cells, so on the head's 5 × 5 crops the centre 3 × 3 cells are exact: the tracker
  tests in every Monte-Carlo sample whether the centre cell is still a peak (a 3 × 3 maximum at
  or above the score threshold). The heatmap branch's random ops come after the box branch's in
  the graph, so the box branch keeps its seeds 1 and 2 and draws what it drew before.

Evaluation (after fine-tuning, printed and written into `training.json`): the deterministic
precision/recall of `detector.py`, and membership on 60 test scenes with aircraft: for every
candidate peak (deterministic score >= 0.1) its frequency over 50 samples (share of samples in
which it is a peak >= 0.3), against whether it is a true detection (IoU >= 0.5 with a vehicle
or pedestrian), and AUROC of frequency and of the deterministic score for true vs false.
"""

import argparse
import hashlib
import json
import pathlib
import time

import numpy as np
import onnx
import onnx.numpy_helper
import torch
import torch.nn as nn
import torch.nn.functional as F

import detector as D
import scenes

P_HEAT = 0.2
CANDIDATE_SCORE = 0.1
HEAT_RF = 3
# A candidate is present in a sample when its 3 × 3 window still holds a cell >= the threshold
# (the peak may move by one cell), rather than only when the centre cell itself is still a peak.
WINDOW = True


def load_weights(module: nn.Module, path: pathlib.Path, prefix: str):
    model = onnx.load(path)
    found = {i.name: torch.from_numpy(onnx.numpy_helper.to_array(i).copy())
             for i in model.graph.initializer}
    state = {}
    for name in module.state_dict():
        key = prefix + name
        if key not in found:
            raise SystemExit(f"{path}: no initializer {key}")
        state[name] = found[key]
    module.load_state_dict(state)


def heat_forward(heat: nn.Sequential, f, drop):
    """The heatmap head's logits with `drop` in front of each convolution."""
    h = F.relu(heat[0][0](drop(f)))
    return heat[1](drop(h))


class BoxHeadGraph(nn.Module):
    """`detector.HeadGraph` plus the sampled heatmap (after the box branch, for the seeds)."""

    def __init__(self, head, heat):
        super().__init__()
        self.head = head
        self.heat = heat

    def forward(self, features, mc_dropout):
        def dropper(p):
            def drop(t):
                keep = (torch.rand_like(t) >= p).to(t.dtype) / (1.0 - p)
                return torch.where(mc_dropout, t * keep, t)
            return drop

        box, log_var = D.to_pixels(self.head(features, dropper(D.P_DROP)))
        heat = torch.sigmoid(heat_forward(self.heat, features, dropper(P_HEAT)))
        return box, log_var, heat


def auroc(pos, neg):
    """P(score of a positive > score of a negative), ties count half."""
    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    if pos.size == 0 or neg.size == 0:
        return None
    greater = (pos[:, None] > neg[None, :]).mean()
    ties = (pos[:, None] == neg[None, :]).mean()
    return float(greater + 0.5 * ties)


def membership(backbone, rng, n, samples=D.MC_SAMPLES):
    """Per candidate peak: [class, deterministic score, row, col, frequency, mean sampled score
    when present, 0, 0, label], label 'true', 'aircraft' (a false one overlapping an aircraft)
    or 'false'."""
    rows = []
    drop = lambda t: F.dropout(t, P_HEAT, True)
    for _ in range(n):
        x, targets = D.scene_batch(rng, 1, 320, 240, kinds=(*scenes.KINDS_IN, scenes.KIND_OOD),
                                   objects=(3, 6))
        truth = [b for b in targets[0] if D.visible(b[1:])]
        with torch.no_grad():
            f, logits = backbone(x)
            heat = torch.sigmoid(logits)[0]
            # One class per cell, as the Rust side does.
            seen, kept = set(), []
            for c in D.peaks(heat, threshold=CANDIDATE_SCORE):
                if (c[2], c[3]) not in seen:
                    seen.add((c[2], c[3]))
                    kept.append(c)
            if not kept:
                continue
            fp = F.pad(f, (2, 2, 2, 2))
            crops = torch.stack([fp[0, :, i:i + 5, j:j + 5] for _, _, i, j in kept])
            # The box of the deterministic head labels the candidate.
            dist = D.to_pixels(HEAD(crops, lambda t: t))[0][:, :, 2, 2].numpy()
            for (c, s, i, j), d in zip(kept, dist):
                one = fp[:, :, i:i + 5, j:j + 5].expand(samples, -1, -1, -1)
                h = torch.sigmoid(heat_forward(backbone.heat, one, drop))[:, c, 1:4, 1:4]
                centre = h[:, 1, 1]
                top = h.flatten(1).max(1).values
                present = top >= D.SCORE_THRESHOLD if WINDOW else (centre >= D.SCORE_THRESHOLD) & (centre >= top)
                freq = float(present.float().mean())
                mean_q = float(top[present].mean()) if present.any() else 0.0
                rx, ry = (j + 0.5) * D.STRIDE, (i + 0.5) * D.STRIDE
                box = (rx - d[0], ry - d[1], rx + d[2], ry + d[3])
                ious = [(D.iou(box, b), k) for k, *b in truth]
                label = "false"
                if any(v >= 0.5 and k in scenes.KINDS_IN for v, k in ious):
                    label = "true"
                elif any(v > 0.0 and k == scenes.KIND_OOD for v, k in ious):
                    label = "aircraft"
                rows.append([c, s, i, j, freq, mean_q, 0, 0, label])
    return rows


def summarise(rows):
    out = {}
    for name, sel in (("score>=0.3", lambda r: r[1] >= D.SCORE_THRESHOLD),
                      ("all candidates (score>=0.1)", lambda r: True)):
        rs = [r for r in rows if sel(r)]
        t = [r for r in rs if r[8] == "true"]
        f = [r for r in rs if r[8] != "true"]
        a = [r for r in rs if r[8] == "aircraft"]
        out[name] = {
            "true": len(t), "false": len(f), "false_on_aircraft": len(a),
            "mean_frequency": {k: (round(float(np.mean([r[4] for r in v])), 4) if v else None)
                               for k, v in (("true", t), ("false", f), ("aircraft", a))},
            "mean_score": {k: (round(float(np.mean([r[1] for r in v])), 4) if v else None)
                           for k, v in (("true", t), ("false", f), ("aircraft", a))},
            "auroc_frequency": auroc([r[4] for r in t], [r[4] for r in f]),
            "auroc_score": auroc([r[1] for r in t], [r[1] for r in f]),
            "expected_members": {k: round(float(sum(r[4] for r in v)), 2)
                                 for k, v in (("true", t), ("false", f), ("aircraft", a))},
        }
    return out


HEAD = None


def main():
    global HEAD
    ap = argparse.ArgumentParser()
    ap.add_argument("--from", dest="src", default="../detector")
    ap.add_argument("--out", default="../detector")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--p-heat", type=float, default=P_HEAT)
    args = ap.parse_args()
    globals()["P_HEAT"] = args.p_heat
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    rng = np.random.default_rng(30_000 + args.seed)
    src = pathlib.Path(args.src)
    source_sha = {n: hashlib.sha256((src / n).read_bytes()).hexdigest()
                  for n in ("backbone.onnx", "box_head.onnx")}
    old_training = json.loads((src / "training.json").read_text())
    backbone, head = D.Backbone(), D.BoxHead()
    load_weights(backbone, src / "backbone.onnx", "net.")
    load_weights(head, src / "box_head.onnx", "head.")
    HEAD = head.eval()
    for p in backbone.parameters():
        p.requires_grad_(False)
    params = list(backbone.heat.parameters())
    for p in params:
        p.requires_grad_(True)
    before = summarise(membership(backbone, np.random.default_rng(20_000), 60))
    print("membership before fine-tuning:", json.dumps(before))
    opt = torch.optim.Adam(params, lr=5e-4)
    drop = lambda t: F.dropout(t, P_HEAT, True)
    started = time.time()
    for step in range(args.steps):
        x, targets = D.scene_batch(rng, args.batch, 320, 240)
        with torch.no_grad():
            a = backbone.s4(backbone.s2(x))
            b = backbone.s8(a)
            c = backbone.s16(b)
            b = backbone.m8(torch.cat([F.interpolate(c, scale_factor=2.0, mode="nearest"), b], 1))
            f = backbone.m4(torch.cat([F.interpolate(b, scale_factor=2.0, mode="nearest"), a], 1))
        logits = heat_forward(backbone.heat, f, drop)
        heat, _ = D.encode(targets, logits.shape[2], logits.shape[3])
        loss = D.focal(logits, heat)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, D.GRAD_CLIP)
        opt.step()
        if step == int(args.steps * 0.6):
            for g in opt.param_groups:
                g["lr"] = 2e-4
        if step % 50 == 0:
            print(f"step {step} heat {loss.item():.3f} ({time.time() - started:.0f} s)", flush=True)
    train_seconds = time.time() - started
    backbone.eval()

    val = D.evaluate(backbone, head, np.random.default_rng(10_000), 60, scenes.KINDS_IN)
    test = D.evaluate(backbone, head, np.random.default_rng(20_000), 60,
                      (*scenes.KINDS_IN, scenes.KIND_OOD))
    after = summarise(membership(backbone, np.random.default_rng(20_000), 60))
    print(f"validation: precision {val['precision']:.3f} recall {val['recall']:.3f}")
    print(f"test: precision {test['precision']:.3f} recall {test['recall']:.3f}")
    print("membership after:", json.dumps(after, indent=1))

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(old_training["metadata"])
    meta["tracker.heatmap_dropout"] = str(P_HEAT)
    meta["tracker.heatmap_receptive_field"] = str(HEAT_RF)
    meta["tracker.mc_membership"] = "heatmap"
    meta["tracker.source"] = ("uncertainty-tracker models/train/detector.py, heatmap head "
                              "fine-tuned with dropout by models/train/heat_dropout.py")
    dummy = torch.zeros(1, 3, 240, 320)
    torch.onnx.export(
        D.BackboneGraph(backbone), (dummy,), out / "backbone.onnx",
        input_names=["image"], output_names=["heatmap", "features"],
        dynamic_axes={"image": {2: "height", 3: "width"},
                      "heatmap": {2: "gh", 3: "gw"}, "features": {2: "gh", 3: "gw"}},
        opset_version=17, dynamo=False,
    )
    torch.onnx.export(
        BoxHeadGraph(head, backbone.heat), (torch.zeros(8, D.FEATURES, 5, 5), torch.tensor(False)),
        out / "box_head.onnx",
        input_names=["features", "mc_dropout"], output_names=["box", "box_log_var", "heatmap"],
        dynamic_axes={"features": {0: "n", 2: "h", 3: "w"}, "box": {0: "n", 2: "h", 3: "w"},
                      "box_log_var": {0: "n", 2: "h", 3: "w"},
                      "heatmap": {0: "n", 2: "h", 3: "w"}},
        opset_version=17, dynamo=False,
    )
    D.finalize(out, meta)
    info = dict(old_training)
    info["heatmap_dropout_finetune"] = {
        "script": "models/train/heat_dropout.py",
        "from_sha256": source_sha,
        "steps": args.steps, "batch": args.batch, "seed": args.seed,
        "trained": "heatmap head only (backbone and box head frozen)",
        "p_heat": P_HEAT, "train_seconds": round(train_seconds, 1),
        "validation": {"precision": round(val["precision"], 4),
                       "recall": round(val["recall"], 4),
                       "tp": val["tp"], "fp": val["fp"], "fn": val["fn"]},
        "test_with_aircraft": {"precision": round(test["precision"], 4),
                               "recall": round(test["recall"], 4),
                               "tp": test["tp"], "fp": test["fp"], "fn": test["fn"]},
        "membership_test_60_scenes_50_samples": {"before": before, "after": after},
    }
    info["metadata"] = meta
    info["sha256"] = {n: hashlib.sha256((out / n).read_bytes()).hexdigest()
                      for n in ("backbone.onnx", "box_head.onnx")}
    (out / "training.json").write_text(json.dumps(info, indent=2) + "\n")
    print(json.dumps(info["heatmap_dropout_finetune"], indent=2))


if __name__ == "__main__":
    main()
