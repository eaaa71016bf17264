#!/usr/bin/env python3
"""Multi-object-tracking metrics from the reference tools, in the schema of `tracker eval --json`.

    reference_eval.py --format mot|kitti --gt <file|dir> --results <file|dir>
                      [--class car|pedestrian] [--seqs 0006,0008] [--iou 0.5]
                      [--tool trackeval|motmetrics] [--verbose]

Prints one JSON object, {"sequences": [{"name", "metrics"}], "combined": {...}}, whose metric keys
are METRIC_KEYS below. The point of this script is to be an independent oracle for our Rust
metrics code, so it does as little arithmetic of its own as possible: every number comes straight
from TrackEval (HOTA, CLEAR, Identity, Count) or py-motmetrics, except the three ratios
miss/mismatch/fp_rate, gt (TP + FN) and frames (an input property, see below).

Sequence discovery and timestep counting are a contract shared with the Rust command; both
sides must implement exactly these rules:

* MOT `--gt` file: the sequence name is the grandparent directory's name when the (absolute)
  path ends in `gt/gt.txt`, else the file stem. MOT `--gt` dir: every `<dir>/<seq>/gt/gt.txt`
  and every `<dir>/<seq>.txt`; a name found both ways is an error.
* KITTI `--gt`: a `label_02`-style file (name = stem) or a dir of `<seq>.txt`.
* `--results` is a file (with a gt file: that sequence; with a gt dir: the sequence its name gives,
  by the gt-file naming rule) or a dir; a gt
  sequence is evaluated iff the dir has `<seq>.txt`. `--seqs` names must all be evaluable.
  Results are always MOT text (`frame,id,x,y,w,h,conf,...`, 1-based frames); for KITTI the
  results frame is the KITTI frame + 1 and every result box counts as the evaluated class.
* Timesteps: MOT uses `seqLength` from `<seq>/seqinfo.ini` (only for the `<seq>/gt/gt.txt`
  layout) when that file exists, else max(max gt frame, max results frame). KITTI uses
  max(max gt frame + 1, max results frame). Every row counts, DontCare and zero-marked ones too.
* Negative track ids: with TrackEval, MOT-format gt or results holding one are rejected (its MOT
  loader mishandles them, see _reject_negative_ids); KITTI results rows with one are dropped by
  Kitti2DBox itself.

TrackEval is driven through its own Evaluator on a temporary directory laid out the way its
MotChallenge2DBox / Kitti2DBox dataset classes expect, so its file parsing and preprocessing
(distractors, zero-marked gt, DontCare regions, the 25 px rule) are used unchanged.
"""

from __future__ import annotations

import argparse
import configparser
import contextlib
import io
import json
import math
import os
import re
import sys
import tempfile
import traceback
from dataclasses import dataclass
from pathlib import Path

METRIC_KEYS = (
    "mota", "motp", "miss", "mismatch", "fp_rate", "idf1", "idp", "idr", "recall", "precision",
    "hota", "deta", "assa", "loca", "gt", "tp", "fp", "fn", "idsw", "frag", "mt", "pt", "ml",
    "gt_ids", "frames",
)
COUNT_KEYS = frozenset(("gt", "tp", "fp", "fn", "idsw", "frag", "mt", "pt", "ml", "gt_ids", "frames"))

# TrackEval wants a tracker name for its folder layout; it never shows up in our output.
TRACKER_NAME = "ref"
KITTI_CLASS_NAMES = {"car": "Car", "pedestrian": "Pedestrian"}


class InputError(Exception):
    """Bad arguments or input files: reported as a usage error (exit 2), without a traceback."""


@dataclass
class Sequence:
    name: str
    gt: Path
    results: Path
    seqinfo: Path | None = None  # MOT `<seq>/seqinfo.ini`, when the layout has a sequence dir
    num_timesteps: int = 0


# ---------------------------------------------------------------------------------------------
# Reading the inputs (only as much as discovery and timestep counting need)


def _split_mot(line: str) -> list[str]:
    # MOT text is comma separated, but hand-made files often carry spaces after the commas.
    return [tok for tok in re.split(r"[,\s]+", line.strip()) if tok]


def _rows(path: Path, fmt: str) -> list[list[str]]:
    split = _split_mot if fmt == "mot" else str.split
    try:
        with open(path, encoding="utf-8") as fp:
            return [toks for toks in (split(line) for line in fp) if toks]
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror}") from err


def _max_frame(path: Path, fmt: str) -> int | None:
    frames = []
    for row in _rows(path, fmt):
        try:
            frames.append(int(float(row[0])))
        except ValueError as err:
            raise InputError(f"{path}: bad frame number {row[0]!r}") from err
    return max(frames, default=None)


def _fits_mot15(row: list[str]) -> bool:
    """Columns 8-10 as MOT15 world coordinates: absent, all -1, or three finite numbers."""
    try:
        tail = [float(v) for v in row[7:10]]
    except ValueError:
        return False
    if all(v == -1 for v in tail):
        return True
    return len(tail) == 3 and all(math.isfinite(v) for v in tail)


def _fits_mot16(row: list[str]) -> bool:
    """Column 8 a whole-number class >= 1, column 9 (if any) -1 or a visibility in [0, 1]."""
    try:
        cls = float(row[7])
        vis = float(row[8]) if len(row) > 8 else -1.0
    except (IndexError, ValueError):
        return False
    return cls.is_integer() and cls >= 1 and (vis == -1 or 0 <= vis <= 1)


def _mot_benchmark(gt: Path) -> str:
    """'MOT15' or 'MOT17' for a gt file, decided as `tracker eval --benchmark auto` does.

    The first row that fits only one layout decides; with none, 'MOT17' when a row has an 8th
    column, else 'MOT15'. MOT15 gt carries -1 or world coordinates in columns 8-10; TrackEval in
    MOT17 mode would read those as classes, while MOT15 mode skips class filtering and distractor
    removal altogether.
    """
    rows = _rows(gt, "mot")
    for row in rows:
        fits15, fits16 = _fits_mot15(row), _fits_mot16(row)
        if fits15 != fits16:
            return "MOT15" if fits15 else "MOT17"
    return "MOT17" if any(len(row) > 7 for row in rows) else "MOT15"


# ---------------------------------------------------------------------------------------------
# Sequence discovery (the contract with the Rust command, see the module docstring)


def _gt_sequences(fmt: str, gt: Path) -> dict[str, tuple[Path, Path | None]]:
    if gt.is_file():
        # abspath, not resolve(): a symlinked gt.txt keeps the name of the directory it sits in.
        parts = Path(os.path.abspath(gt)).parts
        if fmt == "mot" and len(parts) >= 4 and parts[-2:] == ("gt", "gt.txt"):
            seq_dir = Path(*parts[:-2])
            return {seq_dir.name: (gt, seq_dir / "seqinfo.ini")}
        return {gt.stem: (gt, None)}
    if not gt.is_dir():
        raise InputError(f"--gt {gt}: no such file or directory")
    found: dict[str, tuple[Path, Path | None]] = {}

    def add(name: str, path: Path, seqinfo: Path | None) -> None:
        if name in found:
            raise InputError(f"--gt {gt}: sequence {name!r} found twice ({found[name][0]} and {path})")
        found[name] = (path, seqinfo)

    for entry in sorted(gt.iterdir()):
        if fmt == "mot" and entry.is_dir() and (entry / "gt" / "gt.txt").is_file():
            add(entry.name, entry / "gt" / "gt.txt", entry / "seqinfo.ini")
        elif entry.is_file() and entry.suffix == ".txt":
            add(entry.stem, entry, None)
    return found


def discover(fmt: str, gt: Path, results: Path, wanted: list[str] | None) -> list[Sequence]:
    gt_seqs = _gt_sequences(fmt, gt)
    if not gt_seqs:
        raise InputError(f"--gt {gt}: no ground-truth sequences found")
    if wanted:
        missing = [s for s in wanted if s not in gt_seqs]
        if missing:
            raise InputError(f"--seqs: not in the ground truth: {', '.join(missing)}")
        gt_seqs = {s: gt_seqs[s] for s in wanted}

    if results.is_file():
        if gt.is_file():
            # Two files are one sequence, whatever the results file is called.
            ((name, (gt_file, seqinfo)),) = gt_seqs.items()
        else:
            # A single results file next to a gt directory names its sequence like a gt file.
            name = next(iter(_gt_sequences(fmt, results)))
            if name not in gt_seqs:
                raise InputError(f"--results {results}: no ground-truth sequence {name!r}")
            if wanted and any(s != name for s in wanted):
                raise InputError(f"--seqs: no results for: {', '.join(s for s in wanted if s != name)}")
            gt_file, seqinfo = gt_seqs[name]
        seqs = [Sequence(name, gt_file, results, seqinfo)]
    elif results.is_dir():
        seqs = [Sequence(name, gt_file, results / f"{name}.txt", seqinfo)
                for name, (gt_file, seqinfo) in gt_seqs.items()
                if (results / f"{name}.txt").is_file()]
        if wanted:
            have = {s.name for s in seqs}
            missing = [s for s in wanted if s not in have]
            if missing:
                raise InputError(f"--seqs: no results in {results} for: {', '.join(missing)}")
        if not seqs:
            raise InputError(f"--results {results}: no <seq>.txt for any ground-truth sequence")
    else:
        raise InputError(f"--results {results}: no such file or directory")
    return sorted(seqs, key=lambda s: s.name)


def count_timesteps(fmt: str, seq: Sequence) -> int:
    max_res = _max_frame(seq.results, "mot")
    if fmt == "mot":
        if seq.seqinfo is not None and seq.seqinfo.is_file():
            ini = configparser.ConfigParser()
            ini.read(seq.seqinfo)
            try:
                return int(ini["Sequence"]["seqLength"])
            except (KeyError, ValueError) as err:
                raise InputError(f"{seq.seqinfo}: no integer [Sequence] seqLength") from err
        max_gt = _max_frame(seq.gt, "mot")
        return max(max_gt or 0, max_res or 0)
    max_gt = _max_frame(seq.gt, "kitti")  # KITTI frames are 0-based, results frames 1-based
    return max(0 if max_gt is None else max_gt + 1, max_res or 0)


# ---------------------------------------------------------------------------------------------
# Output rows


def _num(value) -> float | None:
    # py-motmetrics yields nan/inf where a ratio is undefined (no gt, no matches); JSON has
    # no such numbers, and null makes compare_eval skip the value instead of failing on it.
    value = float(value)
    return value if math.isfinite(value) else None


def make_row(tp, fn, fp, idsw, **values) -> dict:
    """One metrics object in METRIC_KEYS order; derives gt and the three ratios from the counts."""
    tp, fn, fp, idsw = int(tp), int(fn), int(fp), int(idsw)
    gt = tp + fn
    values.update(tp=tp, fn=fn, fp=fp, idsw=idsw, gt=gt,
                  miss=fn / max(1, gt), mismatch=idsw / max(1, gt), fp_rate=fp / max(1, gt))
    row = {}
    for key in METRIC_KEYS:
        value = values[key]
        if value is None:
            row[key] = None
        elif key in COUNT_KEYS:
            row[key] = int(value)
        else:
            row[key] = _num(value)
    return row


# ---------------------------------------------------------------------------------------------
# TrackEval


def _trackeval_row(res: dict, frames: int) -> dict:
    import numpy as np

    clear, ident, hota, count = res["CLEAR"], res["Identity"], res["HOTA"], res["Count"]
    return make_row(
        clear["CLR_TP"], clear["CLR_FN"], clear["CLR_FP"], clear["IDSW"],
        mota=clear["MOTA"], motp=clear["MOTP"], recall=clear["CLR_Re"], precision=clear["CLR_Pr"],
        frag=clear["Frag"], mt=clear["MT"], pt=clear["PT"], ml=clear["ML"],
        idf1=ident["IDF1"], idp=ident["IDP"], idr=ident["IDR"],
        # The arrays hold one value per alpha in 0.05..0.95; the headline number is their mean.
        hota=np.mean(hota["HOTA"]), deta=np.mean(hota["DetA"]), assa=np.mean(hota["AssA"]),
        loca=np.mean(hota["LocA"]),
        gt_ids=count["GT_IDs"],
        # Not CLEAR's CLR_Frames: TrackEval leaves that at 0 when a sequence has no tracker or
        # no gt boxes. This is the length we handed TrackEval, which is what it iterated over.
        frames=frames,
    )


def _metrics(iou: float) -> list:
    import trackeval

    quiet = {"PRINT_CONFIG": False}
    return [trackeval.metrics.HOTA(),
            trackeval.metrics.CLEAR({**quiet, "THRESHOLD": iou}),
            trackeval.metrics.Identity({**quiet, "THRESHOLD": iou})]


def _evaluate(dataset, metrics: list) -> dict:
    """Run TrackEval's Evaluator; returns res[seq or 'COMBINED_SEQ'][class][metric][field]."""
    import trackeval

    evaluator = trackeval.Evaluator({
        "USE_PARALLEL": False, "BREAK_ON_ERROR": True, "RETURN_ON_ERROR": False,
        "LOG_ON_ERROR": None,  # its default appends to a file inside site-packages
        "PRINT_RESULTS": False, "PRINT_ONLY_COMBINED": False, "PRINT_CONFIG": False,
        "TIME_PROGRESS": False, "DISPLAY_LESS_PROGRESS": True,
        "OUTPUT_SUMMARY": False, "OUTPUT_EMPTY_CLASSES": False, "OUTPUT_DETAILED": False,
        "PLOT_CURVES": False,  # would need matplotlib, which the --no-deps install lacks
    })
    output_res, output_msg = evaluator.evaluate([dataset], metrics)
    name = dataset.get_name()
    if output_msg[name][TRACKER_NAME] != "Success":
        raise RuntimeError(f"TrackEval: {output_msg[name][TRACKER_NAME]}")
    return output_res[name][TRACKER_NAME]


def _link(target: Path, link: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(os.path.abspath(target))


def _mot_to_kitti(src: Path, dst: Path, class_name: str) -> None:
    """Rewrite MOT text results as KITTI tracking lines for Kitti2DBox.

    x2 = x + w is computed in float64 and written with repr() so that TrackEval reads back
    exactly the corners our Rust side computes from the same MOT text.
    """
    lines = []
    for row in _rows(src, "mot"):
        if len(row) < 6:
            raise InputError(f"{src}: need at least frame,id,x,y,w,h per line, got {','.join(row)}")
        frame, track_id = int(float(row[0])) - 1, int(float(row[1]))
        x, y, w, h = (float(v) for v in row[2:6])
        conf = float(row[6]) if len(row) > 6 else 1.0
        lines.append(f"{frame} {track_id} {class_name} -1 -1 -10 {x!r} {y!r} {x + w!r} {y + h!r} "
                     f"-1 -1 -1 -1 -1 -1 -1 {conf!r}\n")
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("".join(lines))


def _trackeval_kitti(seqs: list[Sequence], cls: str, iou: float, root: Path) -> tuple[dict, dict]:
    import trackeval

    gt_root, trackers = root / "gt", root / "trackers"
    for s in seqs:
        _link(s.gt, gt_root / "label_02" / f"{s.name}.txt")
        _mot_to_kitti(s.results, trackers / TRACKER_NAME / "data" / f"{s.name}.txt", KITTI_CLASS_NAMES[cls])
    # Kitti2DBox reads the sequence length from the 4th column (frames 0..n-1).
    (gt_root / "evaluate_tracking.seqmap.training").write_text(
        "".join(f"{s.name} empty 000000 {s.num_timesteps}\n" for s in seqs))
    dataset = trackeval.datasets.Kitti2DBox({
        "GT_FOLDER": str(gt_root), "TRACKERS_FOLDER": str(trackers), "OUTPUT_FOLDER": str(root / "out"),
        "TRACKERS_TO_EVAL": [TRACKER_NAME], "CLASSES_TO_EVAL": [cls], "SPLIT_TO_EVAL": "training",
        "PRINT_CONFIG": False,
    })
    res = _evaluate(dataset, _metrics(iou))
    return {s.name: res[s.name][cls] for s in seqs}, res["COMBINED_SEQ"][cls]


def _reject_negative_ids(path: Path) -> None:
    """MotChallenge2DBox keeps negative ids and then relabels ids by numpy indexing, so id -1
    aliases the largest id: two tracks silently merge, or it fails with a bogus "same ID more
    than once". (Kitti2DBox drops negative ids instead, which is well defined.)"""
    for row in _rows(path, "mot"):
        if len(row) > 1 and float(row[1]) < 0:
            raise InputError(f"{path}: negative id {row[1]} in frame {row[0]}; TrackEval's MOT loader "
                             "would alias it to the largest id")


def _trackeval_mot(seqs: list[Sequence], iou: float, root: Path) -> tuple[dict, dict]:
    import trackeval

    groups: dict[str, list[Sequence]] = {}
    for s in seqs:
        _reject_negative_ids(s.gt)
        _reject_negative_ids(s.results)
        groups.setdefault(_mot_benchmark(s.gt), []).append(s)
    per_seq, combined = {}, None
    for bench, group in groups.items():
        gt_root, trackers = root / bench / "gt", root / bench / "trackers"
        for s in group:
            _link(s.gt, gt_root / s.name / "gt" / "gt.txt")
            (gt_root / s.name / "seqinfo.ini").write_text(
                f"[Sequence]\nname={s.name}\nseqLength={s.num_timesteps}\n")
            _link(s.results, trackers / TRACKER_NAME / "data" / f"{s.name}.txt")
        seqmap = root / bench / "seqmap.txt"
        seqmap.write_text("name\n" + "".join(f"{s.name}\n" for s in group))  # first line is a header
        dataset = trackeval.datasets.MotChallenge2DBox({
            "GT_FOLDER": str(gt_root), "TRACKERS_FOLDER": str(trackers),
            "OUTPUT_FOLDER": str(root / bench / "out"),
            "TRACKERS_TO_EVAL": [TRACKER_NAME], "CLASSES_TO_EVAL": ["pedestrian"], "BENCHMARK": bench,
            "SPLIT_TO_EVAL": "train", "SKIP_SPLIT_FOL": True, "SEQMAP_FILE": str(seqmap),
            "DO_PREPROC": True, "PRINT_CONFIG": False,
        })
        res = _evaluate(dataset, _metrics(iou))
        per_seq.update({s.name: res[s.name]["pedestrian"] for s in group})
        combined = res["COMBINED_SEQ"]["pedestrian"]
    if len(groups) > 1:
        # MOT15- and MOT17-style gt need separate TrackEval datasets; combine the way the
        # Evaluator does (each metric's combine_sequences; Count is added by the Evaluator).
        metrics = _metrics(iou) + [trackeval.metrics.Count()]
        combined = {m.get_name(): m.combine_sequences({n: r[m.get_name()] for n, r in per_seq.items()})
                    for m in metrics}
    return per_seq, combined


def run_trackeval(fmt: str, seqs: list[Sequence], cls: str, iou: float, log: io.StringIO) -> dict:
    # TrackEval talks on stdout (and, when it fails, prints its own traceback on stderr); keep
    # stdout for our JSON and replay the chatter only when asked or when something unexpected fails.
    with (tempfile.TemporaryDirectory(prefix="reference_eval.") as tmp,
          contextlib.redirect_stdout(log), contextlib.redirect_stderr(log)):
        if fmt == "kitti":
            per_seq, combined = _trackeval_kitti(seqs, cls, iou, Path(tmp))
        else:
            per_seq, combined = _trackeval_mot(seqs, iou, Path(tmp))
    return {
        "sequences": [{"name": s.name, "metrics": _trackeval_row(per_seq[s.name], s.num_timesteps)}
                      for s in seqs],
        "combined": _trackeval_row(combined, sum(s.num_timesteps for s in seqs)),
    }


# ---------------------------------------------------------------------------------------------
# py-motmetrics

MM_COLUMNS = ["X", "Y", "Width", "Height", "Confidence", "ClassId", "Visibility"]


def _mm_load(path: Path):
    import motmetrics as mm
    import pandas as pd

    if not _rows(path, "mot"):  # pandas refuses empty files
        index = pd.MultiIndex.from_arrays([[], []], names=["FrameId", "Id"])
        return pd.DataFrame(columns=MM_COLUMNS, index=index, dtype=float)
    return mm.io.loadtxt(str(path), fmt="mot15-2D")


def run_motmetrics(seqs: list[Sequence], iou: float) -> dict:
    import motmetrics as mm

    accs = []
    for s in seqs:
        gt = _mm_load(s.gt)
        # Drop zero-marked gt the way TrackEval does (int() of column 7 == 0), not with
        # motmetrics' own min_confidence=1, which would also drop rows marked -1.
        gt = gt[gt["Confidence"].astype(int) != 0]
        if _mot_benchmark(s.gt) == "MOT17":
            gt = gt[gt["ClassId"] == 1]
            print(f"reference_eval: warning: {s.name}: MOT17-style gt; py-motmetrics keeps class-1 gt "
                  "but has no distractor handling, so tracker boxes on distractors count as FP",
                  file=sys.stderr)
        # max_iou is a distance bound: pairs with 1 - IoU above it may not match.
        accs.append(mm.utils.compare_to_groundtruth(gt, _mm_load(s.results), "iou", distth=1 - iou))

    metric_names = mm.metrics.motchallenge_metrics + ["num_objects", "num_detections"]
    names = [s.name for s in seqs]
    summary = mm.metrics.create().compute_many(accs, metrics=metric_names, names=names,
                                               generate_overall=True)

    def row(r, frames: int) -> dict:
        return make_row(
            r["num_detections"], r["num_misses"], r["num_false_positives"], r["num_switches"],
            mota=r["mota"], motp=1 - r["motp"],  # motmetrics reports the mean distance 1 - IoU
            recall=r["recall"], precision=r["precision"], frag=r["num_fragmentations"],
            mt=r["mostly_tracked"], pt=r["partially_tracked"], ml=r["mostly_lost"],
            idf1=r["idf1"], idp=r["idp"], idr=r["idr"],
            hota=None, deta=None, assa=None, loca=None,
            gt_ids=r["num_unique_objects"],
            # motmetrics' num_frames counts only frames with a gt or result box; the schema's
            # frames is the sequence length.
            frames=frames,
        )

    return {
        "sequences": [{"name": s.name, "metrics": row(summary.loc[s.name], s.num_timesteps)} for s in seqs],
        "combined": row(summary.loc["OVERALL"], sum(s.num_timesteps for s in seqs)),
    }


# ---------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Reference MOT metrics (TrackEval or py-motmetrics) as `tracker eval --json` JSON.",
        allow_abbrev=False)
    parser.add_argument("--format", required=True, choices=("mot", "kitti"))
    parser.add_argument("--gt", required=True, type=Path, help="ground-truth file or directory")
    parser.add_argument("--results", required=True, type=Path, help="MOT text results file or directory")
    parser.add_argument("--class", dest="cls", choices=("car", "pedestrian"),
                        help="evaluated class (default: car for kitti, pedestrian for mot)")
    parser.add_argument("--seqs", help="comma-separated sequence names to evaluate")
    parser.add_argument("--iou", type=float, default=0.5, help="IoU threshold of CLEAR and Identity")
    parser.add_argument("--tool", choices=("trackeval", "motmetrics"), default="trackeval")
    parser.add_argument("--verbose", action="store_true", help="pass TrackEval's own output to stderr")
    args = parser.parse_args(argv)
    if args.cls is None:
        args.cls = "car" if args.format == "kitti" else "pedestrian"
    if args.format == "mot" and args.cls != "pedestrian":
        parser.error("--format mot only evaluates --class pedestrian")
    if args.tool == "motmetrics" and args.format != "mot":
        parser.error("--tool motmetrics supports --format mot only (it has no KITTI preprocessing)")
    if not 0.0 < args.iou <= 1.0:
        parser.error("--iou must be in (0, 1]")
    args.seqs = [s.strip() for s in (args.seqs or "").split(",") if s.strip()] or None
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    log = io.StringIO()
    try:
        seqs = discover(args.format, args.gt, args.results, args.seqs)
        for s in seqs:
            s.num_timesteps = count_timesteps(args.format, s)
        if args.tool == "trackeval":
            out = run_trackeval(args.format, seqs, args.cls, args.iou, log)
        else:
            out = run_motmetrics(seqs, args.iou)
    except InputError as err:
        print(f"reference_eval: error: {err}", file=sys.stderr)
        return 2
    except Exception as err:
        # TrackEvalException is how TrackEval reports bad input data: its message says it all.
        # Anything else is a bug here or in a tool, where its output and the traceback matter.
        if args.verbose or type(err).__name__ != "TrackEvalException":
            sys.stderr.write(log.getvalue())
            traceback.print_exc()
        print(f"reference_eval: error: {args.tool} failed: {err}", file=sys.stderr)
        return 1
    if args.verbose:
        sys.stderr.write(log.getvalue())
    sys.stdout.write(json.dumps(out, indent=2, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
