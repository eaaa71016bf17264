#!/usr/bin/env bash
# Fetch the ONNX Runtime shared library from the PyPI wheel onnxruntime==1.31.1 into
# <repo>/.ort/ (idempotent). The last line of stdout is the library's path, so callers can do
#   export ORT_DYLIB_PATH=$(scripts/setup_onnxruntime.sh | tail -n1)
# Needs python3 with pip, and the package registry; nothing is installed system-wide, and no
# Python is needed at run time (the wheel is only unzipped).
# `tracker setup` runs this script (compiled into the binary) with TRACKER_ORT_DIR set to the
# data directory: keep TRACKER_ORT_DIR and the last line of stdout as they are.
set -euo pipefail

version=1.31.1
repo_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out_dir=${TRACKER_ORT_DIR:-$repo_dir/.ort}
lib=$out_dir/libonnxruntime.so.$version

if [[ ! -f "$lib" ]]; then
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' EXIT
    echo "setup_onnxruntime: fetching onnxruntime==$version from PyPI" >&2
    python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
        "onnxruntime==$version" -d "$tmp" >&2
    wheel=$(ls "$tmp"/onnxruntime-"$version"-*.whl)
    mkdir -p "$out_dir"
    python3 - "$wheel" "onnxruntime/capi/libonnxruntime.so.$version" "$lib" <<'PY'
import shutil, sys, zipfile
wheel, member, target = sys.argv[1:]
with zipfile.ZipFile(wheel) as z, z.open(member) as src, open(target + ".part", "wb") as dst:
    shutil.copyfileobj(src, dst)
shutil.move(target + ".part", target)
PY
fi
echo "$lib"
