#!/usr/bin/env python3
"""Verify backbone.onnx / box_head.onnx against the original TF.js graph.

    python check.py --model-json DIR/centernet.json --onnx-dir .models/centernet-coco \
        [--kitti /work/shared/data/kitti/images/training] [--draw OUT_DIR]

Needs, besides numpy and onnx: onnxruntime and pillow (only for this check; the set-up script
and the converter do not need them):  pip install onnxruntime==1.31.1 pillow

What it does:
  1. A small numpy interpreter of the TF.js graph (NHWC, float64, TF semantics: SAME padding,
     legacy ResizeBilinear, MaxPool, TopKV2 ...) is compared with ONNX Runtime on the converted
     graphs (mc_dropout false): a KITTI frame padded to a multiple of 32, and a 512x512 input.
  2. The contract decoding (3x3 max-pool peaks, score >= 0.3, top-100, box from box_head) is
     compared with the TF graph's own tower_0/detections on the 512x512 input.
  3. Detections on the KITTI frames at several input scales, the head's receptive field
     (crop test), Monte-Carlo spread with mc_dropout true, determinism with it false.
  4. Backbone timing with 2 threads.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import convert  # noqa: E402  (its weight loader and graph analysis; not its ONNX emission)

# --------------------------------------------------------------------------------------------
# numpy reference interpreter of the TF graph


def _b64(attr):
    import base64
    return base64.b64decode(attr["s"]).decode()


def _ints(attr):
    return [int(v) for v in (attr or {}).get("list", {}).get("i", [])]


def _tf_pads(size, k, s, d, padding):
    keff = (k - 1) * d + 1
    if padding == "SAME":
        out = -(-size // s)
        total = max((out - 1) * s + keff - size, 0)
        return out, total // 2, total - total // 2
    if padding == "VALID":
        return (size - keff) // s + 1, 0, 0
    raise NotImplementedError(padding)


def tf_conv(x, w, strides, dil, padding, depthwise):
    """x [N,H,W,C]; w [kh,kw,C,O] or depthwise [kh,kw,C,M]."""
    kh, kw = w.shape[:2]
    sh, sw = strides[1], strides[2]
    dh, dw = dil[1], dil[2]
    oh, pt, pb = _tf_pads(x.shape[1], kh, sh, dh, padding)
    ow, pl, pr = _tf_pads(x.shape[2], kw, sw, dw, padding)
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    n, c = x.shape[0], x.shape[3]
    if depthwise:
        out = np.zeros((n, oh, ow, c, w.shape[3]), x.dtype)
    else:
        out = np.zeros((n, oh, ow, w.shape[3]), x.dtype)
    for dy in range(kh):
        for dx in range(kw):
            patch = xp[:, dy * dh: dy * dh + (oh - 1) * sh + 1: sh, dx * dw: dx * dw + (ow - 1) * sw + 1: sw, :]
            if depthwise:
                out += patch[..., None] * w[dy, dx]
            else:
                out += patch @ w[dy, dx]
    if depthwise:
        out = out.reshape(n, oh, ow, -1)
    return out


def tf_resize_bilinear_legacy(x, size):
    """tf.image.resize_bilinear(align_corners=False, half_pixel_centers=False)."""
    n, h, w, c = x.shape
    oh, ow = size

    def axis(out, inn):
        src = np.arange(out) * (inn / out)
        lo = np.floor(src).astype(int)
        hi = np.minimum(lo + 1, inn - 1)
        return lo, hi, (src - lo).astype(x.dtype)

    y0, y1, fy = axis(oh, h)
    x0, x1, fx = axis(ow, w)
    top = x[:, y0][:, :, x0] * (1 - fx)[None, None, :, None] + x[:, y0][:, :, x1] * fx[None, None, :, None]
    bot = x[:, y1][:, :, x0] * (1 - fx)[None, None, :, None] + x[:, y1][:, :, x1] * fx[None, None, :, None]
    return top * (1 - fy)[None, :, None, None] + bot * fy[None, :, None, None]


def tf_maxpool_same(x, k, s):
    n, h, w, c = x.shape
    oh, pt, pb = _tf_pads(h, k, s, 1, "SAME")
    ow, pl, pr = _tf_pads(w, k, s, 1, "SAME")
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)), constant_values=-np.inf)
    out = np.full((n, oh, ow, c), -np.inf, x.dtype)
    for dy in range(k):
        for dx in range(k):
            out = np.maximum(out, xp[:, dy: dy + (oh - 1) * s + 1: s, dx: dx + (ow - 1) * s + 1: s, :])
    return out


def tf_strided_slice(x, begin, end, strides, attr):
    for m in ("ellipsis_mask", "new_axis_mask"):
        if int(attr.get(m, {}).get("i", 0)):
            raise NotImplementedError(m)
    bm = int(attr.get("begin_mask", {}).get("i", 0))
    em = int(attr.get("end_mask", {}).get("i", 0))
    sm = int(attr.get("shrink_axis_mask", {}).get("i", 0))
    idx = []
    for a in range(len(begin)):
        if sm >> a & 1:
            idx.append(int(begin[a]))
            continue
        b = None if bm >> a & 1 else int(begin[a])
        e = None if em >> a & 1 else int(end[a])
        idx.append(slice(b, e, int(strides[a])))
    return x[tuple(idx)]


class TfReference:
    """Evaluates TF graph tensors on demand, floats in `dtype` (float64 by default)."""

    def __init__(self, g: convert.TfGraph, dtype=np.float64):
        self.g = g
        self.dtype = dtype

    def run(self, image_nhwc: np.ndarray, targets: list[str]) -> dict[str, np.ndarray]:
        g = self.g
        need = convert.ancestors(g, targets)
        v: dict[str, np.ndarray] = {}
        for name, n in g.nodes.items():
            if name not in need:
                continue
            a = n.attr

            def inp(k):
                t = n.inputs[k]
                return v[t] if t in v else v[t.split(":")[0] if t.endswith(":0") else t]

            op = n.op
            if op == "Const":
                c = g.consts[name]
                v[name] = c.astype(self.dtype) if c.dtype == np.float32 else c
            elif op == "Placeholder":
                v[name] = image_nhwc.astype(self.dtype)
            elif op in ("_FusedConv2D", "Conv2D", "FusedDepthwiseConv2dNative", "DepthwiseConv2dNative"):
                fused = []
                if "fused_ops" in a:
                    import base64
                    fused = [base64.b64decode(s).decode() for s in a["fused_ops"]["list"].get("s", [])]
                y = tf_conv(inp(0), inp(1), _ints(a.get("strides")), _ints(a.get("dilations")) or [1, 1, 1, 1],
                            _b64(a["padding"]), depthwise="Depthwise" in op)
                for f in fused:
                    if f == "BiasAdd":
                        y = y + inp(2)
                    elif f == "Relu":
                        y = np.maximum(y, 0)
                    elif f == "Relu6":
                        y = np.clip(y, 0, 6)
                    else:
                        raise NotImplementedError(f)
                v[name] = y
            elif op == "Mul":
                v[name] = inp(0) * inp(1)
            elif op == "Add":
                v[name] = inp(0) + inp(1)
            elif op == "Sub":
                v[name] = inp(0) - inp(1)
            elif op == "Relu6":
                v[name] = np.clip(inp(0), 0, 6)
            elif op == "Relu":
                v[name] = np.maximum(inp(0), 0)
            elif op == "Sigmoid":
                v[name] = (1 / (1 + np.exp(-inp(0)))).astype(self.dtype)
            elif op == "Identity":
                v[name] = inp(0)
            elif op == "Mean":
                axes = tuple(int(x) for x in np.ravel(inp(1)))
                v[name] = inp(0).mean(axis=axes, keepdims=bool(a.get("keep_dims", {}).get("b", False)))
            elif op == "ConcatV2":
                v[name] = np.concatenate([inp(k) for k in range(len(n.inputs) - 1)], axis=int(inp(-1)))
            elif op == "ResizeBilinear":
                if a.get("align_corners", {}).get("b") or a.get("half_pixel_centers", {}).get("b"):
                    raise NotImplementedError("resize mode")
                # the graph's size is a constant for 512x512; at other sizes use the same 2x
                x = inp(0)
                size = [int(s) for s in inp(1)]
                nominal = convert.static_shapes(g)[n.inputs[0]]
                ry, rx = size[0] // nominal[1], size[1] // nominal[2]
                v[name] = tf_resize_bilinear_legacy(x, (x.shape[1] * ry, x.shape[2] * rx))
            elif op == "MaxPool":
                k = _ints(a["ksize"])
                s = _ints(a["strides"])
                assert _b64(a["padding"]) == "SAME" and k[1] == k[2] and s[1] == s[2]
                v[name] = tf_maxpool_same(inp(0), k[1], s[1])
            elif op == "Equal":
                v[name] = inp(0) == inp(1)
            elif op == "Cast":
                dst = a["DstT"]["type"]
                v[name] = inp(0).astype({"DT_FLOAT": self.dtype, "DT_INT32": np.int32}[dst])
            elif op == "Reshape":
                v[name] = inp(0).reshape([int(s) for s in inp(1)])
            elif op == "TopKV2":
                x = inp(0)
                k = int(inp(1))
                order = np.argsort(-x, axis=-1, kind="stable")[..., :k]  # ties: lower index first
                v[name] = np.take_along_axis(x, order, -1)
                v[name + ":1"] = order.astype(np.int32)
            elif op == "ExpandDims":
                v[name] = np.expand_dims(inp(0), int(inp(1)))
            elif op == "FloorDiv":
                v[name] = np.floor_divide(inp(0), inp(1))
            elif op == "FloorMod":
                v[name] = np.mod(inp(0), inp(1))
            elif op == "GatherV2":
                assert int(a.get("batch_dims", {}).get("i", 0)) == 0
                v[name] = np.take(inp(0), inp(1), axis=int(inp(2)))
            elif op == "StridedSlice":
                v[name] = tf_strided_slice(inp(0), inp(1), inp(2), inp(3), a)
            else:
                raise NotImplementedError(op)
        return {t: v[t] for t in targets}


# --------------------------------------------------------------------------------------------
# helpers


def load_rgb01(path: str) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0


def resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    from PIL import Image
    im = Image.fromarray(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8))
    return np.asarray(im.resize((w, h), Image.BILINEAR), dtype=np.float32) / 255.0


def pad_to(img: np.ndarray, h: int, w: int) -> np.ndarray:
    out = np.zeros((h, w, 3), np.float32)
    out[: img.shape[0], : img.shape[1]] = img
    return out


def pad_multiple(img: np.ndarray, m: int) -> np.ndarray:
    h, w = img.shape[:2]
    return pad_to(img, -(-h // m) * m, -(-w // m) * m)


def to_nchw(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None])


def maxpool3_nchw(x: np.ndarray) -> np.ndarray:
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    h, w = x.shape[2:]
    out = np.full_like(x, -np.inf)
    for dy in range(3):
        for dx in range(3):
            out = np.maximum(out, xp[:, :, dy: dy + h, dx: dx + w])
    return out


def decode_contract(heatmap, box, stride, thresh=0.3, top_k=100):
    """Contract decoding: 3x3 peak NMS, top-k, score threshold. Returns a list of
    (class, score, i, j, x1, y1, x2, y2). The flattening order (h, w, c) matches TF's."""
    hm = heatmap[0]
    keep = hm * (hm == maxpool3_nchw(heatmap)[0])
    c, h, w = hm.shape
    flat = keep.transpose(1, 2, 0).ravel()
    order = np.argsort(-flat, kind="stable")[:top_k]
    out = []
    for idx in order:
        s = float(flat[idx])
        if s < thresh:
            break
        cls = idx % c
        cell = idx // c
        i, j = cell // w, cell % w
        left, top, right, bottom = (float(v) for v in box[0, :, i, j])
        cx, cy = (j + 0.5) * stride, (i + 0.5) * stride
        out.append((int(cls), s, int(i), int(j), cx - left, cy - top, cx + right, cy + bottom))
    return out


def ort_session(path, threads=2):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


class Detector:
    def __init__(self, onnx_dir, threads=2):
        self.bb = ort_session(os.path.join(onnx_dir, "backbone.onnx"), threads)
        self.head = ort_session(os.path.join(onnx_dir, "box_head.onnx"), threads)
        meta = self.bb.get_modelmeta().custom_metadata_map
        self.meta = meta
        self.stride = int(meta["tracker.stride"])
        self.multiple = int(meta["tracker.input_multiple"])
        self.rf = int(meta["tracker.head_receptive_field"])
        self.classes = meta["tracker.classes"].split(",")

    def backbone(self, img_nchw):
        hm, ft = self.bb.run(["heatmap", "features"], {"image": img_nchw})
        return hm, ft

    def box(self, features, mc=False):
        return self.head.run(["box"], {"features": features, "mc_dropout": np.array(mc)})[0]

    def detect(self, img01_hwc, thresh=0.3):
        x = to_nchw(pad_multiple(img01_hwc, self.multiple))
        hm, ft = self.backbone(x)
        bx = self.box(ft)
        return decode_contract(hm, bx, self.stride, thresh), hm, ft, bx

    def crop(self, ft, i, j, size):
        """size x size crop of the feature map centred on (i, j), zero outside."""
        r = size // 2
        f = np.pad(ft, ((0, 0), (0, 0), (r, r), (r, r)))
        return f[:, :, i: i + size, j: j + size]


# --------------------------------------------------------------------------------------------


def section(title):
    print(f"\n=== {title}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model-json", required=True)
    ap.add_argument("--onnx-dir", required=True)
    ap.add_argument("--kitti", default="/work/shared/data/kitti/images/training")
    ap.add_argument("--draw", help="write annotated PNGs here")
    ap.add_argument("--skip-timing", action="store_true")
    args = ap.parse_args()

    import onnxruntime as ort
    print(f"onnxruntime {ort.__version__}, numpy {np.__version__}")
    g = convert.load_tfjs(args.model_json)
    ref = TfReference(g)
    ref32 = TfReference(g, np.float32)
    det = Detector(args.onnx_dir)
    s = det.stride
    print("metadata:", {k: (v if len(v) < 60 else v[:57] + "...") for k, v in det.meta.items()})
    hm_meta = det.head.get_modelmeta().custom_metadata_map
    assert hm_meta == det.meta, "backbone and box_head metadata differ"
    scale = convert.INPUT_SCALE
    features_tensor, _ = convert.find_box_branch(g)
    offsets = np.array([s / 2, s / 2, -s / 2, -s / 2]).reshape(1, 4, 1, 1)

    frames = sorted(glob.glob(os.path.join(args.kitti, "0001", "*.png"))) + \
        sorted(glob.glob(os.path.join(args.kitti, "0016", "*.png")))
    if not frames:
        sys.exit(f"no KITTI frames under {args.kitti}")

    # ---------------------------------------------------------------- 1. numerical parity
    section("1. TF reference (numpy, float64) vs ONNX Runtime (mc_dropout false)")
    kitti = load_rgb01(frames[0])
    inputs = {
        f"KITTI {os.path.basename(os.path.dirname(frames[0]))}/{os.path.basename(frames[0])} "
        f"{kitti.shape[1]}x{kitti.shape[0]} padded": pad_multiple(kitti, det.multiple),
        "512x512 (KITTI frame resized)": resize(kitti, 512, 512),
        "640x480 (KITTI frame resized to 640 wide, padded)": pad_to(resize(kitti, 640, 193), 480, 640),
    }
    ref512 = None
    for label, img in inputs.items():
        t0 = time.time()
        r = ref.run(img[None] * scale, [convert.TF_HEATMAP, convert.TF_WH, features_tensor])
        t_ref = time.time() - t0
        hm, ft = det.backbone(to_nchw(img))
        bx = det.box(ft)
        r_hm = r[convert.TF_HEATMAP].transpose(0, 3, 1, 2)
        r_box = r[convert.TF_WH].transpose(0, 3, 1, 2) + offsets
        r_ft = r[features_tensor].transpose(0, 3, 1, 2)
        print(f"{label}: input {img.shape[1]}x{img.shape[0]}, heatmap {list(hm.shape)}, features {list(ft.shape)}")
        rel = (np.abs(bx - r_box) / np.maximum(np.abs(r_box), 1.0)).max()
        r32 = ref32.run(img[None] * scale, [convert.TF_HEATMAP, convert.TF_WH])
        d32_box = np.abs(r32[convert.TF_WH].transpose(0, 3, 1, 2) + offsets - r_box).max()
        d32_hm = np.abs(r32[convert.TF_HEATMAP].transpose(0, 3, 1, 2) - r_hm).max()
        print(f"  max|d heatmap| = {np.abs(hm - r_hm).max():.3g}   max|d box| = {np.abs(bx - r_box).max():.3g} px"
              f" (max|box| {np.abs(r_box).max():.0f} px, max relative {rel:.2g})"
              f"   max|d features| = {np.abs(ft - r_ft).max():.3g} (|features| max {np.abs(r_ft).max():.3g})"
              f"   [reference {t_ref:.1f} s]")
        print(f"  for scale: the same numpy reference in float32 vs float64: max|d heatmap| = {d32_hm:.3g}, "
              f"max|d box| = {d32_box:.3g} px")
        if img.shape[:2] == (512, 512):
            ref512 = (img, hm, bx)

    # ---------------------------------------------------------------- 2. decoding parity
    section("2. contract decoding vs the TF graph's own tower_0/detections (512x512)")
    # a 512x512 letterbox of a KITTI frame, like the upstream training (zeros around), plus the
    # plain resize from above
    for label, img in (("KITTI resized to 512x512", ref512[0]),
                       ("KITTI letterboxed into 512x512", pad_to(resize(kitti, 512, round(512 * kitti.shape[0] / kitti.shape[1])), 512, 512))):
        r = ref.run(img[None] * scale, [convert.TF_DETECTIONS])[convert.TF_DETECTIONS][0]
        ref_dets = [d for d in r if d[4] >= 0.3]
        hm, ft = det.backbone(to_nchw(img))
        ours = decode_contract(hm, det.box(ft), s)
        n_match, worst_box, worst_score = 0, 0.0, 0.0
        used = set()
        for d in ref_dets:
            best = None
            for k, o in enumerate(ours):
                if k in used or o[0] != int(d[5]):
                    continue
                dist = max(abs(o[4 + q] - d[q]) for q in range(4))
                if best is None or dist < best[0]:
                    best = (dist, k)
            if best is not None and best[0] < 0.5:
                used.add(best[1])
                n_match += 1
                worst_box = max(worst_box, best[0])
                worst_score = max(worst_score, abs(ours[best[1]][1] - d[4]))
        print(f"{label}: TF detections with score >= 0.3: {len(ref_dets)}; ours: {len(ours)}; "
              f"matched (same class, all corners < 0.5 px): {n_match}; max corner diff {worst_box:.2g} px; "
              f"max score diff {worst_score:.2g}")
        for d in ref_dets[:5]:
            print(f"    TF  {det.classes[int(d[5])]:>10s} {d[4]:.3f} [{d[0]:7.2f} {d[1]:7.2f} {d[2]:7.2f} {d[3]:7.2f}]")
        for o in ours[:5]:
            print(f"    ONNX{det.classes[o[0]]:>10s} {o[1]:.3f} [{o[4]:7.2f} {o[5]:7.2f} {o[6]:7.2f} {o[7]:7.2f}]")

    # ---------------------------------------------------------------- preprocessing experiment
    section("preprocessing experiment (KITTI frames, native size): detections >= 0.3 / mean top score")
    variants = {
        "RGB x255 (chosen)": lambda im: im,
        "RGB 0..1 (no x255)": lambda im: im / scale,
        "BGR x255": lambda im: im[..., ::-1],
        "RGB x255, mean-centred (-0.5)": lambda im: im - 0.5,
    }
    for label, f in variants.items():
        counts, tops = [], []
        for path in frames:
            d, *_ = det.detect(np.ascontiguousarray(f(load_rgb01(path))))
            counts.append(len(d))
            tops.append(d[0][1] if d else 0.0)
        print(f"  {label:32s} detections per frame {counts}  mean top score {np.mean(tops):.3f}")

    # ---------------------------------------------------------------- 3. KITTI detections
    section("3. detections on KITTI frames (score >= 0.3)")
    scales = {
        "squash to 512x512 (like human's JS)": (512, 512),
        "letterbox x0.41 512x155 -> pad 512x160": 512 / 1242,
        "native 1242x375 -> pad 1248x384": 1.0,
        "x0.5 621x188 -> pad 640x192": 0.5,
        "x0.75 932x281 -> pad 960x288": 0.75,
        "x1.5 1863x563 -> pad 1888x576": 1.5,
    }
    summary = {}
    for path in frames:
        img = load_rgb01(path)
        name = f"{os.path.basename(os.path.dirname(path))}/{os.path.basename(path)}"
        for label, f in scales.items():
            h, w = img.shape[:2]
            if isinstance(f, tuple):
                fx, fy = f[0] / w, f[1] / h
                im = resize(img, f[0], f[1])
            else:
                fx = fy = f
                im = img if f == 1.0 else resize(img, round(w * f), round(h * f))
            d, hm, ft, bx = det.detect(im)
            d = [(c, sc, i, j, x1 / fx, y1 / fy, x2 / fx, y2 / fy) for (c, sc, i, j, x1, y1, x2, y2) in d]
            cls = [det.classes[x[0]] for x in d]
            summary.setdefault(label, []).append((len(d), cls.count("car"), cls.count("person"),
                                                   np.mean([x[1] for x in d]) if d else 0))
            if f == 1.0:
                print(f"{name} ({label}): {len(d)} detections")
                for (c, sc, i, j, x1, y1, x2, y2) in d:
                    print(f"    {det.classes[c]:>12s} {sc:.2f}  [{x1:6.1f} {y1:6.1f} {x2:6.1f} {y2:6.1f}]  "
                          f"{x2 - x1:5.1f}x{y2 - y1:5.1f}")
            if args.draw:
                tag = f"{f[0]}x{f[1]}" if isinstance(f, tuple) else f"x{f:.2f}"
                draw(args.draw, name.replace("/", "_")[:-4] + f"_{tag}.png", img, d, det.classes)
    print("\nper scale (frames in order): (detections, cars, persons, mean score); boxes in original pixels")
    for label, rows in summary.items():
        tot = np.sum([r[:3] for r in rows], axis=0)
        print(f"  {label:34s} total det {tot[0]:3d} car {tot[1]:3d} person {tot[2]:3d}   "
              + " ".join(f"({a},{b},{c},{m:.2f})" for a, b, c, m in rows))

    # ---------------------------------------------------------------- receptive field, MC
    section("box head: receptive field, determinism, MC dropout spread")
    img = load_rgb01(frames[0])
    d, hm, ft, bx = det.detect(img)
    P = det.rf
    worst_p, worst_small = 0.0, 0.0
    for (c, sc, i, j, *_) in d:
        full = bx[0, :, i, j]
        cp = det.box(det.crop(ft, i, j, P))[0, :, P // 2, P // 2]
        worst_p = max(worst_p, np.abs(cp - full).max())
        if P > 1:
            cs = det.box(det.crop(ft, i, j, P - 2))[0, :, (P - 2) // 2, (P - 2) // 2]
            worst_small = max(worst_small, np.abs(cs - full).max())
    print(f"P = {P}: centre of a {P}x{P} crop vs the full map, max diff {worst_p:.3g} px "
          f"(a {P - 2}x{P - 2} crop differs by up to {worst_small:.3g} px)")
    b1, b2 = det.box(ft), det.box(ft)
    print(f"mc_dropout false: two runs bit-identical: {np.array_equal(b1, b2)}")
    m1, m2 = det.box(ft, True), det.box(ft, True)
    print(f"mc_dropout true: two runs differ: {not np.array_equal(m1, m2)}; "
          f"mean |change| of box {np.abs(m1 - b1).mean():.3g} px")
    K = 50
    print(f"MC spread, K={K} samples of a {P}x{P} crop tiled (std of box corners x1 y1 x2 y2, px), frame {frames[0]}:")
    for (c, sc, i, j, x1, y1, x2, y2) in d[:8]:
        crop = np.repeat(det.crop(ft, i, j, P), K, axis=0)
        out = det.box(crop, True)[:, :, P // 2, P // 2]
        cx, cy = (j + 0.5) * s, (i + 0.5) * s
        corners = np.stack([cx - out[:, 0], cy - out[:, 1], cx + out[:, 2], cy + out[:, 3]], 1)
        sd = corners.std(0)
        mean = corners.mean(0)
        print(f"    {det.classes[c]:>10s} {sc:.2f} box [{x1:6.1f} {y1:6.1f} {x2:6.1f} {y2:6.1f}] "
              f"MC mean [{mean[0]:6.1f} {mean[1]:6.1f} {mean[2]:6.1f} {mean[3]:6.1f}] "
              f"std [{sd[0]:4.2f} {sd[1]:4.2f} {sd[2]:4.2f} {sd[3]:4.2f}]")
    # which ops survived ORT's optimiser
    import onnxruntime as ort
    import onnx
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opt = os.path.join(args.onnx_dir, ".box_head.optimized.onnx")
    so.optimized_model_filepath = opt
    so.log_severity_level = 3  # no warning about saving an NCHWc-optimised model
    ort.InferenceSession(os.path.join(args.onnx_dir, "box_head.onnx"), so, providers=["CPUExecutionProvider"])
    ops = [n.op_type for n in onnx.load(opt).graph.node]
    os.remove(opt)
    print(f"box_head after ORT's ENABLE_ALL optimiser: {ops}")

    # ---------------------------------------------------------------- 4. timing
    if not args.skip_timing:
        section("4. backbone timing, ONNX Runtime CPU, 2 intra-op threads")
        for w, h in ((640, 480), (1248, 384), (512, 512)):
            x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
            for _ in range(2):
                det.backbone(x)
            ts = []
            for _ in range(10):
                t0 = time.perf_counter()
                det.backbone(x)
                ts.append(time.perf_counter() - t0)
            hm, ft = det.backbone(x)
            f = np.repeat(det.crop(ft, 10, 10, P), K, axis=0)
            th = []
            for _ in range(20):
                t0 = time.perf_counter()
                det.box(f, True)
                th.append(time.perf_counter() - t0)
            print(f"  {w}x{h}: backbone median {1000 * np.median(ts):.1f} ms (min {1000 * min(ts):.1f}); "
                  f"box head on {K} {P}x{P} crops median {1000 * np.median(th):.2f} ms")
        print(f"  load average now: {os.getloadavg()}")
    return 0


def draw(out_dir, name, img, dets, classes):
    from PIL import Image, ImageDraw
    os.makedirs(out_dir, exist_ok=True)
    im = Image.fromarray((img * 255).astype(np.uint8))
    dr = ImageDraw.Draw(im)
    for (c, sc, i, j, x1, y1, x2, y2) in dets:
        col = {"car": (255, 0, 0), "person": (0, 255, 0)}.get(classes[c], (255, 255, 0))
        dr.rectangle([x1, y1, x2, y2], outline=col, width=2)
        dr.text((x1 + 2, y1 + 1), f"{classes[c]} {sc:.2f}", fill=col)
    im.save(os.path.join(out_dir, name))


if __name__ == "__main__":
    sys.exit(main())
