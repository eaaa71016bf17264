#!/usr/bin/env python3
"""Diff `tracker eval --json` against the reference tools, value by value.

    compare_eval.py --tracker-bin PATH [--tool trackeval|motmetrics] [--tolerance 1e-9]
                    [--json] [--all] [--ref-python PY] <eval args>

<eval args> (--format, --gt, --results, --class, --seqs, --iou) go unchanged to both
`PATH eval <eval args> --json` and reference_eval.py. Counts must be equal integers; fractions
must agree within --tolerance (absolute). A key the reference reports as null (HOTA family under
py-motmetrics, or a ratio a tool leaves undefined) is skipped and listed as such.

Exit status: 0 when nothing differs, 1 when something does, 2 on usage errors or when either
side fails or prints something that is not the expected JSON.

This file needs only the standard library: the reference runs in its own interpreter (the venv
made by setup_reference.sh), so it can be called from any Python 3.11.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

TOOLS_DIR = Path(__file__).resolve().parent
REFERENCE_SCRIPT = TOOLS_DIR / "reference_eval.py"

# Kept in step with reference_eval.METRIC_KEYS / COUNT_KEYS (not imported: that module's
# dependencies live in the reference venv, not necessarily in this interpreter).
METRIC_KEYS = (
    "mota", "motp", "miss", "mismatch", "fp_rate", "idf1", "idp", "idr", "recall", "precision",
    "hota", "deta", "assa", "loca", "gt", "tp", "fp", "fn", "idsw", "frag", "mt", "pt", "ml",
    "gt_ids", "frames",
)
COUNT_KEYS = frozenset(("gt", "tp", "fp", "fn", "idsw", "frag", "mt", "pt", "ml", "gt_ids", "frames"))
COMBINED = "(combined)"


class ToolError(Exception):
    """One side could not produce a result (exit status 2)."""


def default_ref_python() -> str:
    if os.environ.get("TRACKER_REF_PYTHON"):
        return os.environ["TRACKER_REF_PYTHON"]
    venv = Path(os.environ.get("TRACKER_REF_VENV", TOOLS_DIR.parent / ".venv-ref"))
    python = venv / "bin" / "python"
    return str(python) if python.exists() else sys.executable


def run_json(cmd: list[str], what: str) -> dict:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as err:
        raise ToolError(f"{what}: cannot run {cmd[0]}: {err.strerror}") from err
    if proc.returncode != 0:
        raise ToolError(f"{what} exited with status {proc.returncode}: {' '.join(cmd)}\n"
                        f"{proc.stderr.rstrip()}")
    try:
        doc = json.loads(proc.stdout)
    except json.JSONDecodeError as err:
        raise ToolError(f"{what} did not print JSON ({err}): {' '.join(cmd)}\n"
                        f"{proc.stdout[:500]}") from err
    if proc.stderr.strip():
        # Warnings (e.g. py-motmetrics on MOT17-style gt) bear on how to read the diff.
        sys.stderr.write(f"[{what}] {proc.stderr}")
    return doc


def rows_by_sequence(doc: dict, what: str) -> dict[str, dict]:
    """{sequence name or COMBINED: metrics}, checking the top-level schema."""
    try:
        rows = {entry["name"]: entry["metrics"] for entry in doc["sequences"]}
        rows[COMBINED] = doc["combined"]
    except (KeyError, TypeError) as err:
        raise ToolError(f"{what}: JSON lacks sequences[].name/metrics or combined ({err!r})") from err
    if len(rows) != len(doc["sequences"]) + 1:
        raise ToolError(f"{what}: duplicate sequence names")
    return rows


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def compare_value(key: str, ours, ref, tolerance: float) -> tuple[str, float | None, str]:
    """(status 'ok' | 'differ' | 'skipped', delta, note explaining a difference)."""
    if ref is None:
        return "skipped", None, ""
    if not is_number(ours) or not is_number(ref):
        return "differ", None, "not a number"
    delta = ours - ref
    if key in COUNT_KEYS:
        # A count written as 7.0 breaks the schema even though it equals 7.
        if not (isinstance(ours, int) and isinstance(ref, int)):
            return "differ", delta, "count not an integer"
        return ("ok" if ours == ref else "differ"), delta, ""
    ok = math.isfinite(delta) and abs(delta) <= tolerance
    return ("ok" if ok else "differ"), delta, ""


def diff(ours_doc: dict, ref_doc: dict, tolerance: float) -> list[dict]:
    ours, ref = rows_by_sequence(ours_doc, "tracker"), rows_by_sequence(ref_doc, "reference")
    # Reference order first (sorted by name, combined last), then anything only we reported.
    names = [n for n in ref if n != COMBINED] + [n for n in ours if n not in ref] + [COMBINED]
    out = []
    for name in names:
        if name not in ours or name not in ref:
            out.append({"sequence": name, "key": "(sequence)",
                        "ours": "present" if name in ours else "missing",
                        "reference": "present" if name in ref else "missing",
                        "delta": None, "status": "differ", "note": "sequence sets differ"})
            continue
        extra = sorted(set(ours[name]) - set(METRIC_KEYS))
        if extra:
            print(f"compare_eval: note: {name}: keys outside the schema ignored: {', '.join(extra)}",
                  file=sys.stderr)
        for key in METRIC_KEYS:
            if key not in ours[name] or key not in ref[name]:
                status, delta, note = "differ", None, "key missing"
                o = ours[name].get(key, "missing")
                r = ref[name].get(key, "missing")
            else:
                o, r = ours[name][key], ref[name][key]
                status, delta, note = compare_value(key, o, r, tolerance)
            out.append({"sequence": name, "key": key, "ours": o, "reference": r, "delta": delta,
                        "status": status, "note": note})
    return out


def fmt(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, float):
        # repr keeps a float count recognisable as one (13.0, not 13).
        return repr(value) if value.is_integer() else f"{value:.12g}"
    return str(value)


def print_table(rows: list[dict], show_all: bool) -> None:
    shown = [r for r in rows if show_all or r["status"] == "differ"]
    if not shown:
        return
    table = [("sequence", "key", "ours", "reference", "delta", "")]
    for r in shown:
        delta = "" if r["delta"] is None else f"{r['delta']:+.3e}"
        mark = {"differ": "DIFF", "skipped": "skip", "ok": ""}[r["status"]]
        if r["note"]:
            mark += f" ({r['note']})"
        table.append((r["sequence"], r["key"], fmt(r["ours"]), fmt(r["reference"]), delta, mark))
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    for row in table:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Diff `tracker eval --json` against TrackEval or py-motmetrics.",
        epilog="Unrecognised arguments are eval arguments, passed to both sides.",
        allow_abbrev=False)  # so that e.g. --gt is never mistaken for one of ours
    parser.add_argument("--tracker-bin", required=True, help="our tracker binary")
    parser.add_argument("--tool", choices=("trackeval", "motmetrics"), default="trackeval")
    parser.add_argument("--tolerance", type=float, default=1e-9, help="absolute tolerance for fractions")
    parser.add_argument("--json", action="store_true", help="print the diff as JSON")
    parser.add_argument("--all", action="store_true", help="list every compared value, not only differences")
    parser.add_argument("--ref-python", default=default_ref_python(),
                        help="interpreter with TrackEval and py-motmetrics "
                             "(default: $TRACKER_REF_PYTHON, else the setup_reference.sh venv)")
    args, eval_args = parser.parse_known_args(argv)
    if not eval_args:
        parser.error("no eval arguments given (e.g. --format mot --gt ... --results ...)")
    if not args.tolerance >= 0:
        parser.error("--tolerance must be >= 0")

    try:
        ours = run_json([args.tracker_bin, "eval", *eval_args, "--json"], "tracker")
        ref = run_json([args.ref_python, str(REFERENCE_SCRIPT), *eval_args, "--tool", args.tool], "reference")
        rows = diff(ours, ref, args.tolerance)
    except ToolError as err:
        print(f"compare_eval: error: {err}", file=sys.stderr)
        return 2

    compared = sum(r["status"] != "skipped" for r in rows)
    differ = sum(r["status"] == "differ" for r in rows)
    skipped = len(rows) - compared
    if args.json:
        listed = rows if args.all else [r for r in rows if r["status"] != "ok"]
        json.dump({"tool": args.tool, "tolerance": args.tolerance, "compared": compared,
                   "differ": differ, "skipped": skipped, "rows": listed}, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print_table(rows, args.all)
        if skipped:
            keys = sorted({r["key"] for r in rows if r["status"] == "skipped"}, key=METRIC_KEYS.index)
            print(f"not compared (reference null): {skipped} values ({', '.join(keys)})")
        print(f"agreement: {compared} values compared, {differ} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
