#!/usr/bin/env bash
# Create (or reuse) the venv holding the reference metric tools, TrackEval and py-motmetrics.
#
#   tools/setup_reference.sh            # venv at <repo>/.venv-ref
#   TRACKER_REF_VENV=/tmp/v tools/setup_reference.sh
#
# Idempotent: pip runs only when the venv's marker file does not list exactly the pins of
# requirements-reference.txt. The last line of stdout is the venv's python, so callers can do
#   PY=$(tools/setup_reference.sh | tail -n1)
set -euo pipefail

tools_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo_dir=$(dirname "$tools_dir")
venv=${TRACKER_REF_VENV:-$repo_dir/.venv-ref}
requirements=$tools_dir/requirements-reference.txt
marker=$venv/.tracker-reference-pins
python=$venv/bin/python

# TrackEval's pin lives in a comment of the requirements file (see there for why it is separate).
no_deps=$(sed -n 's/^# *no-deps: *//p' "$requirements")
if [[ -z "$no_deps" ]]; then
    echo "setup_reference: no '# no-deps:' line in $requirements" >&2
    exit 1
fi
# What the marker must say: every pin, in file order.
wanted=$(grep -v '^[[:space:]]*#' "$requirements" | sed '/^[[:space:]]*$/d'; echo "--no-deps $no_deps")

if [[ ! -x "$python" ]]; then
    echo "setup_reference: creating venv $venv" >&2
    python3 -m venv "$venv"
    rm -f "$marker"  # a marker without a working interpreter means nothing
fi

if [[ -f "$marker" && "$(cat "$marker")" == "$wanted" ]]; then
    echo "setup_reference: pins already installed in $venv" >&2
else
    echo "setup_reference: installing reference tools into $venv" >&2
    rm -f "$marker"  # so an interrupted install is retried next time
    "$python" -m pip install --quiet --disable-pip-version-check -r "$requirements"
    # shellcheck disable=SC2086  # $no_deps is a single requirement specifier
    "$python" -m pip install --quiet --disable-pip-version-check --no-deps $no_deps
    printf '%s\n' "$wanted" > "$marker"
fi

echo "$python"
