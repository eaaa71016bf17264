#!/usr/bin/env python3
"""Hyperparameter search for the particle tracker and its baseline (standard library only).

The paper tuned both trackers by hyperparameter search; this is that search for this project.
Each trial writes a config, runs `tracker replay` over the tuning sequences and scores them with
`tracker eval --json`; the objective is HOTA + MOTA + IDF1 of the combined row. The search is
random sampling from the ranges below, then rounds of perturbing the best configs found so far
(seeded, so a rerun with the same seed proposes the same trials).

Tune only on sequences you do not report: for the shared KITTI data that is the ten sequences
other than 0006 0008 0010 0012 0013 (the default of --seqs).

    python3 tools/tune_particle.py --tracker particle --trials 200 \
        --calibration configs/calibration/kitti_pointrcnn_car.toml --output /tmp/best.toml

Prints one line per trial and writes the best section (TOML) to --output.
"""

import argparse
import json
import math
import os
import random
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor

TUNING_SEQS = "0000,0002,0003,0004,0005,0007,0009,0011,0017,0020"

# name: (low, high, scale) — scale "log" samples log-uniformly, "lin" uniformly, "int" integers.
SPACE = {
    "survival": (0.9, 0.999, "surv"),
    "detection": (0.5, 0.98, "lin"),
    "clutter_per_frame": (0.05, 10.0, "log"),
    "birth_per_frame": (0.01, 5.0, "log"),
    "gate_mahalanobis2": (9.0, 60.0, "log"),
    "measurement_std_position": (0.01, 0.2, "log"),
    "measurement_std_size": (0.01, 0.3, "log"),
    "measurement_outlier_share": (0.0, 0.5, "lin"),
    "measurement_outlier_scale": (1.5, 10.0, "log"),
    "acceleration_std_position": (0.05, 10.0, "log"),
    "acceleration_std_size": (0.05, 10.0, "log"),
    "birth_rate_std": (0.1, 5.0, "log"),
    "report_existence": (0.1, 0.95, "lin"),
    "report_max_missed": (0, 3, "int"),
    "report_min_hits": (1, 4, "int"),
    "report_detected_share": (0.02, 1.0, "log"),
    "label_memory_s": (0.0, 3.0, "lin"),
    "label_memory_iou": (0.1, 0.8, "lin"),
    "report_min_score": (-3.0, 6.0, "lin"),
    "score_decay": (0.0, 0.95, "lin"),
    "score_miss": (-5.0, 1.0, "lin"),
}
CHOICES = {
    "weighting": ["joint", "per_set"],
    "output": ["map_bin", "marginal"],
    "motion": ["constant_velocity", "perspective"],
    "cut_boxes": ["measured", "censored"],
}
# The tracker's built-in choices (src/core/particle/tracker.rs): a fixed choice the start does
# not set stays at these.
CHOICE_DEFAULTS = {
    "weighting": "per_set", "output": "map_bin", "motion": "constant_velocity", "cut_boxes": "measured",
}
assert set(CHOICE_DEFAULTS) == set(CHOICES)
# The tracker's built-in defaults (src/core/particle/tracker.rs), where the search starts.
DEFAULTS = {
    "survival": 0.99, "detection": 0.9, "clutter_per_frame": 1.0, "birth_per_frame": 0.2,
    "gate_mahalanobis2": 25.0, "measurement_std_position": 0.05, "measurement_std_size": 0.08,
    "measurement_outlier_share": 0.0, "measurement_outlier_scale": 3.0,
    "acceleration_std_position": 1.0, "acceleration_std_size": 1.0, "birth_rate_std": 1.0,
    "report_existence": 0.5, "report_max_missed": 0, "report_min_hits": 1, "report_detected_share": 0.5,
    "label_memory_s": 1.0, "label_memory_iou": 0.5, "score_decay": 0.8, "score_miss": -1.0,
    # Built in there is no score gate (report_min_score unset); the search starts at 0 log-odds.
    "report_min_score": 0.0,
}
BASELINE_SPACE = {"threshold": (0.3, 0.95, "lin")}


def sample(rng, name, spec):
    lo, hi, scale = spec
    if scale == "log":
        return math.exp(rng.uniform(math.log(lo), math.log(hi)))
    if scale == "surv":  # log-uniform in 1 - p
        return 1.0 - math.exp(rng.uniform(math.log(1.0 - hi), math.log(1.0 - lo)))
    if scale == "int":
        return rng.randint(lo, hi)
    return rng.uniform(lo, hi)


def perturb(rng, name, spec, value):
    lo, hi, scale = spec
    if scale == "int":
        return min(hi, max(lo, value + rng.choice([-1, 0, 1])))
    if scale == "log":
        v = value * math.exp(rng.gauss(0.0, 0.25))
    elif scale == "surv":
        v = 1.0 - (1.0 - value) * math.exp(rng.gauss(0.0, 0.25))
    else:
        v = value + rng.gauss(0.0, 0.05 * (hi - lo))
    return min(hi, max(lo, v))


def toml_section(section, params, calibration):
    lines = [f"[{section}]"]
    if calibration:
        lines.append(f'calibration = "{calibration}"')
    for k, v in params.items():
        if isinstance(v, str):
            lines.append(f'{k} = "{v}"')
        elif isinstance(v, int):
            lines.append(f"{k} = {v}")
        else:
            lines.append(f"{k} = {v:.6g}")
    return "\n".join(lines) + "\n"


def run_trial(args, params, workdir, index):
    """The objective averaged over the tracker seeds `args.seed .. args.seed + args.seeds - 1`, and
    the mean combined metrics. A particle filter's output depends on its seed; scoring one seed
    only, the search picks configurations that were lucky with it."""
    runs = [run_seed(args, params, workdir, index, args.seed + k) for k in range(args.seeds)]
    score = sum(r[0] for r in runs) / len(runs)
    m = {k: sum(r[1][k] for r in runs) / len(runs) for k in ("hota", "mota", "idf1", "idsw", "fp", "fn")}
    return score, m


def run_seed(args, params, workdir, index, seed):
    d = os.path.join(workdir, f"t{index}s{seed}")
    os.makedirs(d, exist_ok=True)
    cfg = os.path.join(d, "config.toml")
    with open(cfg, "w") as f:
        f.write(toml_section(args.tracker, params, os.path.abspath(args.calibration) if args.calibration else None))
    out = os.path.join(d, "out")
    cmd = [args.tracker_bin, "replay", "--input", args.input, "--format", args.format, "--tracker", args.tracker,
           "--config", cfg, "--seed", str(seed), "--output", out, "--json"]
    if args.format == "kitti":
        cmd += ["--class", args.cls]
    subprocess.run(cmd, check=True, capture_output=True, timeout=args.trial_timeout)
    ev = [args.tracker_bin, "eval", "--gt", args.gt, "--results", out, "--format", args.format, "--json"]
    if args.format == "kitti":
        ev += ["--class", args.cls]
    if args.seqs:
        ev += ["--seqs", args.seqs]
    res = subprocess.run(ev, check=True, capture_output=True, text=True)
    scores = json.loads(res.stdout)
    m = scores["combined"]
    shutil.rmtree(d, ignore_errors=True)
    if args.objective == "sequences":
        # Every sequence with ground truth counts the same, however long: a configuration must
        # work on each kind of scene, not only on the longest ones.
        per = [s["metrics"] for s in scores["sequences"] if s["metrics"]["gt"] > 0]
        return sum(x["hota"] + x["mota"] + x["idf1"] for x in per) / len(per), m
    return m["hota"] + m["mota"] + m["idf1"], m


def write_best(args, score, params, m):
    """The best section so far (rewritten on every improvement, so an interrupted search keeps it)."""
    with open(args.output, "w") as f:
        f.write(f"# tuned by tools/tune_particle.py on {args.seqs or 'all sequences'}, tracker seeds "
                f"{args.seed}..{args.seed + args.seeds - 1}: score {score:.4f} "
                f"(HOTA {m['hota']:.4f} MOTA {m['mota']:.4f} IDF1 {m['idf1']:.4f})\n")
        f.write(toml_section(args.tracker, params, None))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tracker", choices=["particle", "baseline"], required=True)
    ap.add_argument("--tracker-bin", default="target/release/tracker")
    ap.add_argument("--input", default="../shared/data/kitti/detections/pointrcnn_Car")
    ap.add_argument("--gt", default="../shared/data/kitti/label_02")
    ap.add_argument("--format", default="kitti", choices=["kitti", "mot"])
    ap.add_argument("--class", dest="cls", default="car")
    ap.add_argument("--seqs", default=TUNING_SEQS, help="sequences scored (comma-separated); '' for all")
    ap.add_argument("--calibration", help="calibration file the configs refer to")
    ap.add_argument("--objective", choices=["combined", "sequences"], default="sequences",
                    help="HOTA + MOTA + IDF1 of all sequences together, or their mean over sequences")
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--random", type=int, default=None, help="initial random trials (default: trials / 3)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--trial-timeout", type=float, default=30.0, help="seconds; slower configs are discarded")
    ap.add_argument("--search-seed", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="first tracker seed")
    ap.add_argument("--seeds", type=int, default=2, help="tracker seeds each trial is scored on (mean)")
    ap.add_argument("--start", help="a config section (TOML) to start from; its keys are the first trial")
    ap.add_argument("--fix", default="", help="comma-separated keys held at their starting values (not"
                    " searched): e.g. the ones that set how many boxes each track is gated against, to keep"
                    " a speed budget, or a choice such as cut_boxes")
    ap.add_argument("--output", required=True)
    args = ap.parse_args()

    space = dict(SPACE)
    # The same tracker either way; only how sets are weighted means nothing for threshold sets.
    choices = dict(CHOICES)
    if args.tracker == "baseline":
        space.update(BASELINE_SPACE)
        del choices["weighting"]
    fixed = [k for k in args.fix.split(",") if k]
    unknown = [k for k in fixed if k not in space and k not in choices]
    if unknown:
        ap.error(f"--fix: not searched keys: {', '.join(unknown)}")
    for k in fixed:
        space.pop(k, None)
        choices.pop(k, None)
    rng = random.Random(args.search_seed)
    n_random = args.random if args.random is not None else max(1, args.trials // 3)
    # Only the sequences being tuned on are replayed.
    workdir = tempfile.mkdtemp(prefix="tune-")
    inputs = os.path.join(workdir, "inputs")
    os.makedirs(inputs)
    wanted = set(args.seqs.split(",")) if args.seqs else None
    src = args.input
    for name in sorted(os.listdir(src)):
        stem = name[:-4] if name.endswith(".txt") else name
        if wanted is None or stem in wanted:
            os.symlink(os.path.abspath(os.path.join(src, name)), os.path.join(inputs, name))
    args.input = inputs

    start = {}
    if args.start:
        import tomllib
        with open(args.start, "rb") as f:
            data = tomllib.load(f)
        start = {k: v for k, v in data.get(args.tracker, data).items()
                 if k in space or k in choices or k in fixed}

    def random_params():
        p = {k: sample(rng, k, s) for k, s in space.items()}
        p.update({k: rng.choice(v) for k, v in choices.items()})
        p.update({k: start.get(k, DEFAULTS.get(k, CHOICE_DEFAULTS.get(k))) for k in fixed})
        return p



    results = []  # (score, params, metrics)
    # The first trial is the starting point: the built-in defaults, overridden by --start.
    first = dict(DEFAULTS, **({"threshold": 0.7} if args.tracker == "baseline" else {"weighting": CHOICE_DEFAULTS["weighting"]}))
    first.update(start)
    proposals = [first]
    index = 0
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        while index < args.trials:
            batch = []
            while len(batch) < args.jobs and index + len(batch) < args.trials:
                if proposals:
                    batch.append(proposals.pop(0))
                elif index + len(batch) < n_random or not results:
                    batch.append(random_params())
                else:
                    top = sorted(results, key=lambda r: -r[0])[:5]
                    parent = dict(rng.choice(top)[1])
                    keys = rng.sample(sorted(space), k=rng.randint(1, 3))
                    for k in keys:
                        parent[k] = perturb(rng, k, space[k], parent[k])
                    for name, options in choices.items():
                        if rng.random() < 0.1:
                            parent[name] = rng.choice(options)
                    batch.append(parent)
            futures = [pool.submit(run_trial, args, p, workdir, index + k) for k, p in enumerate(batch)]
            for p, fut in zip(batch, futures):
                try:
                    score, m = fut.result()
                except subprocess.CalledProcessError as e:
                    print(f"trial {index}: failed: {e.stderr.decode(errors='replace')[:200]}", file=sys.stderr)
                    index += 1
                    continue
                except subprocess.TimeoutExpired:
                    print(f"trial {index}: slower than --trial-timeout, discarded", file=sys.stderr)
                    index += 1
                    continue
                results.append((score, p, m))
                best = max(r[0] for r in results)
                if score == best:
                    write_best(args, score, p, m)
                print(f"trial {index:4d} score {score:.4f} HOTA {m['hota']:.4f} MOTA {m['mota']:.4f} IDF1 {m['idf1']:.4f}"
                      f" IDSW {m['idsw']:.1f} FP {m['fp']:.1f} FN {m['fn']:.1f} best {best:.4f}", flush=True)
                index += 1
    shutil.rmtree(workdir, ignore_errors=True)
    score, params, m = max(results, key=lambda r: r[0])
    print(f"best: score {score:.4f} HOTA {m['hota']:.4f} MOTA {m['mota']:.4f} IDF1 {m['idf1']:.4f} -> {args.output}")


if __name__ == "__main__":
    main()
