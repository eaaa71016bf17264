#!/usr/bin/env bash
# The service in containers, end to end, with no container registry: podman on this machine,
# a Debian base made with debootstrap, the host's release binary and ONNX Runtime library.
#
#   sudo deploy/test-containers.sh          (root: rootful podman, apt-get, debootstrap)
#
# Builds localhost/uncertainty-tracker:test from deploy/Dockerfile (the runtime stage shared
# with the registry build: BASE=localhost/tracker-base:bookworm, ARTIFACTS=prebuilt), then on a
# private `podman network create --internal` network runs a Zenoh router (`tracker router`,
# network alias zenohd), the service as a Zenoh client of it with a named volume at its state
# directory, and client containers (`tracker load`) over Zenoh and HTTP. The host reaches the
# service's HTTP at its container address (the host has an address on the bridge, even for an
# internal network). One line a check, `ok   <check>` or `FAIL <check>: <why>`; exit 1 if any
# failed. Containers, the network and the volume are removed on exit, also on failure.
#
# Cached between runs: the base image (`podman rmi localhost/tracker-base:bookworm` rebuilds it),
# the image's layers, the ONNX Runtime library (.ort/) and cargo's build.
#
# Environment:
#   CARGO_TARGET_DIR   where cargo builds (default <repo>/target)
#   TRACKER_BIN        use this binary instead of running cargo build
#   ORT_DYLIB_PATH     an existing libonnxruntime.so.<version> instead of scripts/setup_onnxruntime.sh
#   TRACKER_CT_WORK    work folder (default /var/tmp/tracker-containers)
#   DEBIAN_MIRROR      for debootstrap (default http://deb.debian.org/debian)
#   TRACKER_CT_CUT_S   seconds the service is off the network (default 12: past Zenoh's 10 s lease)
set -uo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
work=${TRACKER_CT_WORK:-/var/tmp/tracker-containers}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
cut_s=${TRACKER_CT_CUT_S:-12}
base_image=localhost/tracker-base:bookworm
image=localhost/uncertainty-tracker:test
run=trkct-$$
net=$run-net
vol=$run-state
router=$run-router
svc=$run-svc
client=$run-client
state_dir=/var/lib/tracker/state
started=$SECONDS

failures=0
ok() { printf 'ok   %s\n' "$1"; }
fail() {
    printf 'FAIL %s: %s\n' "$1" "$2"
    failures=$((failures + 1))
}
note() { printf '  .. %s\n' "$*" >&2; }
# A failure after which nothing else can be checked.
fatal() {
    fail "$1" "$2"
    exit 1
}

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    if command -v podman >/dev/null 2>&1; then
        podman rm -f -t 0 "$client" "$svc" "$router" >/dev/null 2>&1
        podman volume rm -f "$vol" >/dev/null 2>&1
        podman network rm -f "$net" >/dev/null 2>&1
    fi
    [[ -n ${rootfs:-} ]] && rm -rf "$rootfs"
    note "$((SECONDS - started)) s in all"
    if ((failures > 0)); then
        printf '%d check(s) failed\n' "$failures"
        exit 1
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

[[ $(id -u) == 0 ]] || fatal "root" "run as root (rootful podman, apt-get, debootstrap)"

# --- Tools ----------------------------------------------------------------------------------
# podman (with its own buildah inside, so no separate buildah), runc (crun cannot set up
# cgroups here), debootstrap for the base, curl and jq for the checks.
need=()
for tool in podman:podman runc:runc debootstrap:debootstrap curl:curl jq:jq; do
    command -v "${tool%%:*}" >/dev/null 2>&1 || need+=("${tool#*:}")
done
if ((${#need[@]})); then
    note "apt-get install ${need[*]}"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
        "${need[@]}" >"$work.apt.log" 2>&1 || fatal "tools" "apt-get install ${need[*]} failed ($work.apt.log)"
fi

mkdir -p "$work"
# crun's "cgroups in hybrid mode not supported" and setrlimit EPERM (no CAP_SYS_RESOURCE) are
# what this machine's podman hits without these; events and logs in files (no journald here);
# the host's proxy variables stay out of the containers (their traffic is internal).
cat >"$work/containers.conf" <<'EOF'
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=4096:4096"]
log_driver = "k8s-file"
http_proxy = false
[engine]
runtime = "runc"
events_logger = "file"
EOF
export CONTAINERS_CONF=$work/containers.conf

# --- Base image: Debian's packages, no registry ----------------------------------------------
if podman image exists "$base_image"; then
    note "base $base_image cached"
else
    t=$SECONDS
    note "debootstrap bookworm (minbase + ca-certificates) from $mirror"
    rootfs=$(mktemp -d "$work/rootfs.XXXXXX")
    debootstrap --variant=minbase --include=ca-certificates bookworm "$rootfs" "$mirror" \
        >"$work/debootstrap.log" 2>&1 || fatal "base image" "debootstrap failed ($work/debootstrap.log)"
    # What debian:bookworm-slim leaves out too: apt's caches and lists, manuals, docs (but
    # not the copyright files), locales.
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
        "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* "$rootfs"/usr/share/locale/*
    find "$rootfs/usr/share/doc" -type f ! -name copyright -delete
    tar -C "$rootfs" -c . | podman import -q - "$base_image" >/dev/null ||
        fatal "base image" "podman import failed"
    rm -rf "$rootfs"
    rootfs=
    note "base $base_image made in $((SECONDS - t)) s"
fi

# --- Binary and ONNX Runtime library -----------------------------------------------------------
ort_version=$(sed -n 's/^version=//p' "$repo/scripts/setup_onnxruntime.sh")
if [[ -n ${TRACKER_BIN:-} ]]; then
    bin=$TRACKER_BIN
else
    t=$SECONDS
    (cd "$repo" && cargo build --release --locked --bin tracker) >"$work/cargo.log" 2>&1 ||
        fatal "release binary" "cargo build failed ($work/cargo.log)"
    target_dir=${CARGO_TARGET_DIR:-target}
    [[ $target_dir == /* ]] || target_dir=$repo/$target_dir # cargo reads it relative to $repo
    bin=$target_dir/release/tracker
    note "cargo build --release: $((SECONDS - t)) s"
fi
[[ -x $bin ]] || fatal "release binary" "$bin is not an executable"
if [[ -f ${ORT_DYLIB_PATH:-} && $(basename "$ORT_DYLIB_PATH") == "libonnxruntime.so.$ort_version" ]]; then
    ort=$ORT_DYLIB_PATH
else
    ort=$("$repo/scripts/setup_onnxruntime.sh" | tail -n 1) || fatal "onnx runtime" "scripts/setup_onnxruntime.sh failed"
fi

# --- Image ------------------------------------------------------------------------------------
# The build context: what the runtime stage copies, laid out as in the repository, plus
# deploy/prebuilt/ (the ARTIFACTS=prebuilt stage).
t=$SECONDS
ctx=$work/context
rm -rf "$ctx"
mkdir -p "$ctx/deploy/prebuilt" "$ctx/models"
cp -r "$repo/configs" "$ctx/configs"
cp -r "$repo/models/occupancy" "$ctx/models/occupancy"
cp -r "$repo/deploy/config" "$repo/deploy/zenoh" "$ctx/deploy/"
cp "$bin" "$ctx/deploy/prebuilt/tracker"
cp "$ort" "$ctx/deploy/prebuilt/libonnxruntime.so.$ort_version"
if podman build --isolation=chroot --format docker -f "$repo/deploy/Dockerfile" \
    --build-arg BASE="$base_image" --build-arg ARTIFACTS=prebuilt \
    --build-arg ORT_VERSION="$ort_version" -t "$image" "$ctx" >"$work/build.log" 2>&1; then
    ok "image builds ($image from $base_image, $((SECONDS - t)) s)"
else
    tail -n 20 "$work/build.log" >&2
    fatal "image builds" "podman build failed ($work/build.log)"
fi

# --- Helpers ----------------------------------------------------------------------------------
# The image's service config names the state directory ([state] dir); a binary without the
# snapshot feature makes the state checks fail with this reason.
has_state=0
serve_help=$(podman run --rm "$image" serve --help 2>>"$work/podman.log")
[[ $serve_help == *--state-dir* ]] && has_state=1
no_state="this tracker has no --state-dir (the snapshot feature is not on this branch)"

svc_ip=
ip_of() { podman inspect -f "{{(index .NetworkSettings.Networks \"$net\").IPAddress}}" "$1" 2>/dev/null; }
# The service as compose runs it: read-only root, no capabilities, the image's config (a
# client of tcp/zenohd:7447, the router's alias), the named volume at the state directory.
start_service() {
    podman rm -f -t 0 "$svc" >/dev/null 2>&1
    pm run -d --name "$svc" --network "$net" --read-only --cap-drop all \
        --security-opt no-new-privileges -v "$vol:$state_dir" "$image" \
        serve --config /etc/tracker/service.toml >/dev/null || return 1
    svc_ip=$(ip_of "$svc")
}
# `podman healthcheck run` (the image's HEALTHCHECK, tracker healthcheck → /readyz) until it
# passes: no systemd timers here to run it on schedule.
wait_healthy() {
    local i
    for ((i = 0; i < 60; i++)); do
        podman healthcheck run "$svc" >/dev/null 2>&1 && return 0
        [[ $(podman inspect -f '{{.State.Running}}' "$svc" 2>/dev/null) == true ]] || return 1
        sleep 0.5
    done
    return 1
}
health_status() { podman inspect -f '{{.State.Health.Status}}' "$svc" 2>/dev/null; }
# GET/DELETE from the host at the service's container address: prints the body, then the status.
http() {
    curl -s --noproxy '*' -m 5 -X "$1" -w '\n%{http_code}' "http://$svc_ip:8080$2"
}
status_of() { tail -n 1 <<<"$1"; }
body_of() { sed '$d' <<<"$1"; }
# One frame of one detection, with its sequence number and a timestamp from it (10 frames/s, as
# `tracker load --rate 10` numbers them); processed before the answer (wait=true). Prints the
# status.
post_frame() {
    local k=$2
    curl -s --noproxy '*' -m 5 -o /dev/null -w '%{http_code}' \
        -H 'content-type: application/json' \
        -d "{\"sequence\":$k,\"timestamp_ns\":$((k * 100000000)),\"detections\":[{\"bbox\":{\"center_x\":$((200 + k % 50)),\"center_y\":150,\"size_x\":40,\"size_y\":80},\"score\":0.9}]}" \
        "http://$svc_ip:8080/v1/sessions/$1/frames?wait=true"
}
vol_dir=
snapshot() { echo "$vol_dir/$1.snap"; }
in_volume() { (cd "$vol_dir" && echo *); }
# `tracker load` in a client container: frames over $1 (zenoh or http), updates back over Zenoh
# through the router; its --json report on stdout, its errors (and podman's) in load.err.
load() {
    local transport=$1
    shift
    podman run --rm --network "$net" "$image" load --transport "$transport" \
        --zenoh tcp/zenohd:7447 --http "$svc:8080" --json "$@" 2>"$work/load.err" | grep '^{'
}
# podman without the noise: with no systemd here, every container with a HEALTHCHECK makes
# podman log that it cannot set up the check's timer (harmless: the checks are run by hand).
pm() { podman "$@" 2>>"$work/podman.log"; }
session_field() { jq -r ".$2 // \"absent\"" <<<"$1"; }

# --- Network, router, service -----------------------------------------------------------------
podman network create --internal "$net" >/dev/null || fatal "network" "podman network create --internal failed"
podman volume create "$vol" >/dev/null || fatal "volume" "podman volume create failed"
vol_dir=$(podman volume inspect -f '{{.Mountpoint}}' "$vol")
# The router: the same image, `tracker router`; no HTTP, so no health check.
pm run -d --name "$router" --network "$net" --network-alias zenohd --read-only \
    --cap-drop all --security-opt no-new-privileges --no-healthcheck "$image" \
    router --listen tcp/0.0.0.0:7447 >/dev/null || fatal "router" "podman run failed"
start_service || fatal "service starts" "podman run failed"
if wait_healthy && [[ $(health_status) == healthy ]]; then
    ok "service healthy (podman healthcheck: $(health_status))"
else
    podman logs --tail 20 "$svc" >&2
    fatal "service healthy" "health $(health_status), running $(podman inspect -f '{{.State.Running}}' "$svc")"
fi
r=$(http GET /readyz)
if [[ $(status_of "$r") == 200 ]]; then
    ok "readyz 200 from the host at $svc_ip"
else
    fail "readyz 200" "got $(status_of "$r")"
fi

# --- Frames in, updates out -------------------------------------------------------------------
# 2 sessions (load_0, load_1) × 10 frames/s × 3 s = 30 frames each, numbered 1..30.
check_load() {
    local transport=$1 report
    report=$(load "$transport" --sessions 2 --rate 10 --duration-s 3)
    if [[ -z $report ]]; then
        fail "frames over $transport → updates" "tracker load gave no report: $(tail -n 3 "$work/load.err")"
        return
    fi
    local sent updates processed dropped
    read -r sent updates processed dropped < <(jq -r '"\(.frames_sent) \(.updates_received) \(.processed) \(.dropped)"' <<<"$report")
    if [[ $sent == 60 && $updates == "$sent" && $processed == "$sent" && $dropped == 0 ]]; then
        ok "frames over $transport → updates back over Zenoh via the router (sent $sent, processed $processed, updates $updates, lost 0)"
    else
        fail "frames over $transport → updates" "sent $sent, processed $processed, dropped $dropped, updates received $updates"
    fi
}
delete_load_sessions() {
    http DELETE /v1/sessions/load_0 >/dev/null
    http DELETE /v1/sessions/load_1 >/dev/null
}
check_load zenoh
delete_load_sessions
check_load http

# --- SIGTERM: drain, snapshot ------------------------------------------------------------------
r=$(http GET /v1/sessions/load_0)
last_before=$(session_field "$(body_of "$r")" last_sequence)
pm stop -t 20 "$svc" >/dev/null
code=$(podman inspect -f '{{.State.ExitCode}}' "$svc")
if [[ $code == 0 ]]; then
    ok "podman stop (SIGTERM): exit code 0"
else
    fail "podman stop (SIGTERM): exit code 0" "exit code $code; $(podman logs --tail 3 "$svc" 2>&1 | tr '\n' ' ')"
fi
if ((!has_state)); then
    fail "snapshot in the volume after stop" "$no_state"
elif [[ -s $(snapshot load_0) ]]; then
    ok "snapshot in the volume after stop ($(in_volume))"
else
    fail "snapshot in the volume after stop" "no $(basename "$(snapshot load_0)") in the volume (has: $(in_volume))"
fi

# --- Restart on the same volume: restored -----------------------------------------------------
start_service && wait_healthy || fatal "service restarts" "not healthy; $(podman logs --tail 5 "$svc" 2>&1 | tr '\n' ' ')"
r=$(http GET /v1/sessions/load_0)
got=$(session_field "$(body_of "$r")" last_sequence)
if [[ $(status_of "$r") == 200 && $got == "$last_before" && $last_before == 30 ]]; then
    ok "restart on the volume: load_0 restored, last_sequence $got = last frame sent before stop"
else
    why="GET /v1/sessions/load_0 answered $(status_of "$r"), last_sequence $got (30 sent, $last_before before stop)"
    ((has_state)) || why="$why; $no_state"
    fail "restart on the volume: session restored" "$why"
fi

# --- SIGKILL mid-stream ------------------------------------------------------------------------
# Session ct_kill: 45 frames, answered one by one (a snapshot every 30 frames by default), then
# a stream that is cut by `podman kill`. $work/kill.sent holds the last sequence number sent.
bad=0
for ((k = 1; k <= 45; k++)); do
    [[ $(post_frame ct_kill "$k") == 200 ]] || bad=$((bad + 1))
done
((bad == 0)) || fail "frames 1..45 to ct_kill" "$bad not answered 200"
(
    for ((k = 46; k <= 2000; k++)); do
        echo "$k" >"$work/kill.sent"
        [[ $(post_frame ct_kill "$k") == 200 ]] || break
        sleep 0.01
    done
) &
streamer=$!
sleep 1.5
pm kill "$svc" >/dev/null
wait "$streamer"
sent_max=$(cat "$work/kill.sent")
note "SIGKILL after frame $sent_max of ct_kill was sent (exit code $(podman inspect -f '{{.State.ExitCode}}' "$svc"))"
start_service && wait_healthy || fatal "service restarts after SIGKILL" "not healthy; $(podman logs --tail 5 "$svc" 2>&1 | tr '\n' ' ')"
r=$(http GET /v1/sessions/ct_kill)
kill_last=$(session_field "$(body_of "$r")" last_sequence)
r0=$(http GET /v1/sessions/load_0)
if [[ $(status_of "$r") == 200 && $(status_of "$r0") == 200 && $kill_last =~ ^[0-9]+$ ]] &&
    ((kill_last >= 1 && kill_last <= sent_max)); then
    ok "SIGKILL mid-stream, restart: ct_kill and load_0 restored, last_sequence $kill_last ≤ $sent_max sent"
else
    why="GET ct_kill $(status_of "$r") (last_sequence $kill_last, $sent_max sent), GET load_0 $(status_of "$r0")"
    ((has_state)) || why="$why; $no_state"
    fail "SIGKILL mid-stream, restart: sessions restored" "$why"
fi
if [[ $kill_last =~ ^[0-9]+$ ]]; then
    answers=()
    for ((k = kill_last + 1; k <= kill_last + 5; k++)); do
        answers+=("$(post_frame ct_kill "$k")")
    done
    r=$(http GET /v1/sessions/ct_kill)
    now_last=$(session_field "$(body_of "$r")" last_sequence)
    if [[ ${answers[*]} == "200 200 200 200 200" && $now_last == $((kill_last + 5)) ]]; then
        ok "frames $((kill_last + 1))..$((kill_last + 5)) after the restored last_sequence accepted (200 each)"
    else
        fail "frames after the restored last_sequence accepted" "answers ${answers[*]}, last_sequence now $now_last"
    fi
else
    fail "frames after the restored last_sequence accepted" "no last_sequence to resend after"
fi

# --- Off the network and back: reconnect, frames counted --------------------------------------
# A fresh load_0 (DELETE also removes its snapshot), then 1 session × 20 frames/s for 26 s over
# Zenoh, numbered 1..520. The service is taken off the network $cut_s s from 5 s in, and put
# back with its address, so that the client's HTTP connection (for /metrics at the end) lives.
r=$(http DELETE /v1/sessions/load_0)
http DELETE /v1/sessions/load_1 >/dev/null
if ((!has_state)); then
    fail "DELETE removes the snapshot" "$no_state"
elif [[ $(status_of "$r") == 204 && ! -e $(snapshot load_0) ]]; then
    ok "DELETE removes the snapshot (load_0.snap gone)"
else
    fail "DELETE removes the snapshot" "DELETE answered $(status_of "$r"); $(in_volume)"
fi
pm run -d --name "$client" --network "$net" "$image" load --transport zenoh \
    --zenoh tcp/zenohd:7447 --http "$svc:8080" --json --sessions 1 --rate 20 --duration-s 26 >/dev/null
sleep 5
pm network disconnect "$net" "$svc" || fail "network disconnect" "podman network disconnect failed"
sleep "$cut_s"
pm network connect --ip "$svc_ip" "$net" "$svc" || fail "network connect" "podman network connect failed"
note "service off the network for $cut_s s"
timeout 90 podman wait "$client" >/dev/null
report=$(podman logs "$client" 2>/dev/null | grep '^{')
[[ -n $report ]] || report='{}'
r=$(http GET /v1/sessions/load_0)
info=$(body_of "$r")
sent=$(jq -r '.frames_sent // "absent"' <<<"$report")
updates=$(jq -r '.updates_received // "absent"' <<<"$report")
processed=$(session_field "$info" frames_processed)
dropped=$(session_field "$info" frames_dropped)
missing=$(session_field "$info" frames_missing)
last=$(session_field "$info" last_sequence)
if [[ $sent =~ ^[0-9]+$ && $last == "$sent" && $updates =~ ^[0-9]+$ ]] && ((updates > 0)); then
    ok "reconnect after $cut_s s off the network: frames flow again (last frame $last of $sent processed, $updates updates back)"
else
    fail "reconnect after $cut_s s off the network" "sent $sent, last_sequence $last, updates back $updates; $(podman logs --tail 3 "$client" 2>&1 | tr '\n' ' ')"
fi
if [[ $missing == absent ]]; then
    fail "processed + dropped + missing = sent" "no frames_missing in GET /v1/sessions/load_0 (not on this branch); processed $processed, dropped $dropped, sent $sent"
elif [[ $sent =~ ^[0-9]+$ ]] && ((processed + dropped + missing == sent)); then
    ok "processed + dropped + missing = sent ($processed + $dropped + $missing = $sent)"
else
    fail "processed + dropped + missing = sent" "$processed + $dropped + $missing ≠ $sent"
fi
pm rm -f "$client" >/dev/null 2>&1

# --- The router stops cleanly -----------------------------------------------------------------
pm stop -t 10 "$router" >/dev/null
code=$(podman inspect -f '{{.State.ExitCode}}' "$router")
if [[ $code == 0 ]]; then
    ok "podman stop of the router (SIGTERM): exit code 0"
else
    fail "podman stop of the router (SIGTERM): exit code 0" "exit code $code"
fi
