#!/usr/bin/env bash
# Create (or reuse) the venv holding the outside clients the black-box tests use
# (tools/requirements-clients.txt: schemathesis, eclipse-zenoh).
#
#   tools/setup_clients.sh              # venv at <repo>/.venv-clients
#   TRACKER_CLIENTS_VENV=/tmp/v tools/setup_clients.sh
#
# Idempotent: pip runs only when the venv's marker file does not hold exactly the pins of the
# requirements file. The last line of stdout is the venv's bin directory.
set -euo pipefail

tools_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=${TRACKER_CLIENTS_VENV:-$(dirname "$tools_dir")/.venv-clients}
requirements=$tools_dir/requirements-clients.txt
marker=$venv/.tracker-client-pins
wanted=$(grep -v '^[[:space:]]*#' "$requirements" | sed '/^[[:space:]]*$/d')

if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup_clients: creating venv $venv" >&2
    python3 -m venv "$venv"
    rm -f "$marker"
fi
if [[ -f "$marker" && "$(cat "$marker")" == "$wanted" ]]; then
    echo "setup_clients: pins already installed in $venv" >&2
else
    echo "setup_clients: installing the outside clients into $venv" >&2
    rm -f "$marker"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$requirements"
    printf '%s\n' "$wanted" > "$marker"
fi
echo "$venv/bin"
