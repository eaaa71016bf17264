#!/usr/bin/env bash
# Make sure Debian's Chromium and ChromeDriver are installed, for the ground-station page's
# browser test (tests/ground_station.rs). Installs the Debian packages `chromium` and
# `chromium-driver` with apt-get when either is missing (needs root, as on CI and the project's
# machines); does nothing when both are there.
#
# The last two lines of stdout are the paths of chromium and chromedriver.
set -euo pipefail

chromium=${TRACKER_CHROMIUM:-/usr/bin/chromium}
driver=${TRACKER_CHROMEDRIVER:-/usr/bin/chromedriver}
if [[ ! -x "$chromium" || ! -x "$driver" ]]; then
    echo "setup_browser: installing Debian's chromium and chromium-driver" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq chromium chromium-driver >&2
fi
"$chromium" --version >&2
echo "$chromium"
echo "$driver"
