//! Sessions survive the process: the real binary with `--state-dir`, killed with SIGKILL at
//! several points, restarted on the same folder, and fed again from `last_sequence` on, must
//! publish the same updates and export the same tracks, byte for byte, as a run never
//! interrupted. Also: graceful shutdown and DELETE, damaged state files, and moving a session
//! between two services by `GET`/`PUT …/snapshot`. Driven with curl.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::served::{clients_bin, Log, Served};
use common::Rng;
use serde_json::{json, Value};

const FRAMES: u64 = 36;
/// Snapshot period of the interrupted runs: kill points fall between and on snapshots.
const EVERY: u64 = 5;

/// The sessions of every run: each particle detection-set mode, the baseline, occupancy.
fn specs() -> Vec<(&'static str, Value)> {
    vec![
        (
            "stochastic",
            json!({"mode": "particle", "seed": 11, "config": {"detection_sets": "stochastic"}}),
        ),
        (
            "mc",
            json!({"mode": "particle", "seed": 12, "config": {"detection_sets": "mc"}}),
        ),
        (
            "threshold",
            json!({"mode": "particle", "seed": 13,
                   "config": {"detection_sets": "threshold", "threshold": 0.6}}),
        ),
        (
            "baseline",
            json!({"mode": "particle", "seed": 14, "config": {"variant": "baseline"}}),
        ),
        ("occupancy", json!({"mode": "occupancy", "seed": 15})),
    ]
}

/// Three objects crossing the image, one leaving and one entering, and low-score clutter.
fn boxes(rng: &mut Rng, k: u64) -> Vec<Value> {
    let t = k as f64;
    let mut out = Vec::new();
    let objects = [
        (100.0 + 9.0 * t, 180.0 + 1.5 * t, 1..=FRAMES),
        (900.0 - 7.0 * t, 220.0, 1..=24),
        (300.0 + 4.0 * t, 120.0 - 0.5 * t, 8..=FRAMES),
    ];
    for (x, y, alive) in objects {
        if alive.contains(&k) && !rng.chance(0.1) {
            out.push(
                json!({"bbox": {"center_x": x + rng.unit() * 3.0, "center_y": y + rng.unit() * 3.0,
                                     "size_x": 70.0, "size_y": 45.0},
                            "score": 1.0 + 4.0 * rng.unit()}),
            );
        }
    }
    if rng.chance(0.4) {
        out.push(
            json!({"bbox": {"center_x": 50.0 + 1000.0 * rng.unit(), "center_y": 300.0,
                                 "size_x": 30.0, "size_y": 30.0},
                        "score": -2.0 + rng.unit()}),
        );
    }
    out
}

/// Frame `k` (1-based) of session `name`, with its numbers.
fn frame(name: &str, k: u64) -> String {
    let mut rng = Rng::new(k * 7919 + name.len() as u64);
    let mut f = json!({"sequence": k, "timestamp_ns": 1_000_000_000 + k * 100_000_000});
    match name {
        "occupancy" => {
            let (w, h) = (128usize, 72usize);
            let mut p = vec![0.03f64; w * h];
            let x0 = (10 + 2 * k as usize).min(w - 20);
            for y in 20..40 {
                for x in x0..x0 + 16 {
                    // Some frames are uncertain about the object, not sure of its absence.
                    p[y * w + x] = if k % 9 == 4 { 0.5 } else { 0.95 };
                }
            }
            for v in p.iter_mut() {
                *v = (*v + 0.02 * (rng.unit() - 0.5)).clamp(0.0, 1.0);
            }
            f["occupancy"] = json!({"width": w, "height": h, "probability": p});
        }
        "mc" => {
            let sets: Vec<Value> = (0..4).map(|_| Value::from(boxes(&mut rng, k))).collect();
            f["samples"] = Value::from(sets);
        }
        _ => f["detections"] = Value::from(boxes(&mut rng, k)),
    }
    f.to_string()
}

fn start(dir: &Path, state: Option<&Path>) -> Served {
    let config = dir.join("service.toml");
    std::fs::write(
        &config,
        format!("[state]\nsnapshot_every_frames = {EVERY}\n"),
    )
    .unwrap();
    let config = config.display().to_string();
    let mut args = vec!["--config".to_string(), config];
    if let Some(state) = state {
        args.extend(["--state-dir".to_string(), state.display().to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    Served::start(&args, &[], Log::File)
}

fn create(s: &Served, name: &str, spec: &Value) {
    let mut spec = spec.clone();
    spec["id"] = json!(name);
    let (status, body) = s.post(
        "/v1/sessions",
        "application/json",
        spec.to_string().as_bytes(),
    );
    assert_eq!(status, 201, "{name}: {body}");
}

/// Posts frame `k` and waits for its update: the update's JSON text, as published.
fn send(s: &Served, name: &str, k: u64) -> (u16, String) {
    s.post(
        &format!("/v1/sessions/{name}/frames?wait=true"),
        "application/json",
        frame(name, k).as_bytes(),
    )
}

fn export(s: &Served, name: &str) -> String {
    let (status, body) = s.curl(&[&format!("/v1/sessions/{name}/export?format=mot")]);
    assert_eq!(status, 200, "{body}");
    body
}

fn info(s: &Served, name: &str) -> Value {
    let (status, body) = s.curl(&[&format!("/v1/sessions/{name}")]);
    assert_eq!(status, 200, "{name}: {body}\n{}", s.log());
    serde_json::from_str(&body).unwrap()
}

/// The SSE backlog after `after` (the resumption buffer), as (sequence, data) pairs.
fn resumed(s: &Served, name: &str, after: u64) -> Vec<(u64, String)> {
    let out = Command::new("curl")
        .args(["-sN", "--max-time", "2", "-H"])
        .arg(format!("Last-Event-ID: {after}"))
        .arg(s.url(&format!("/v1/sessions/{name}/events")))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let mut events = Vec::new();
    let mut id = None;
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("id: ") {
            id = v.trim().parse().ok();
        } else if let Some(data) = line.strip_prefix("data: ") {
            events.push((id.take().expect("an id before the data"), data.to_string()));
        }
    }
    events
}

/// `last_sequence` of every session, as a Zenoh query on `…/sessions/*/info` answers it, asked
/// by the Zenoh project's Python binding.
fn zenoh_last_sequences(s: &Served, python: &Path) -> BTreeMap<String, Option<u64>> {
    let script = common::served::PYTHON_ZENOH_PEER.to_string()
        + r#"
out = {}
for reply in session.get("tracker/@v1/default/sessions/*/info", timeout=10):
    info = json.loads(reply.ok.payload.to_bytes())
    out[info["id"]] = info["last_sequence"]
print(json.dumps(out))
session.close()
"#;
    let out = Command::new(python)
        .args(["-c", &script, &format!("tcp/127.0.0.1:{}", s.zenoh)])
        .output()
        .expect("the clients' python runs");
    assert!(
        out.status.success(),
        "python zenoh client: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The run never interrupted: every session's updates by sequence, and its export.
struct Reference {
    updates: BTreeMap<(String, u64), String>,
    exports: BTreeMap<String, String>,
}

fn reference() -> Reference {
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path(), None);
    let mut updates = BTreeMap::new();
    let mut exports = BTreeMap::new();
    for (name, spec) in specs() {
        create(&s, name, &spec);
        for k in 1..=FRAMES {
            let (status, body) = send(&s, name, k);
            assert_eq!(status, 200, "{name} {k}: {body}");
            updates.insert((name.to_string(), k), body);
        }
        exports.insert(name.to_string(), export(&s, name));
    }
    let tracked = exports.values().filter(|e| e.lines().count() > 20).count();
    assert_eq!(tracked, specs().len(), "every session tracks something");
    Reference { updates, exports }
}

/// After a restart: resends the frames after each session's `last_sequence` and checks the
/// updates, the SSE resumption buffer and the export against the reference.
fn resume_and_compare(s: &Served, reference: &Reference, sent: &BTreeMap<String, u64>) -> u64 {
    let mut restored_frames = 0;
    for (name, _) in specs() {
        let last = info(s, name)["last_sequence"].as_u64().unwrap_or(0);
        let sent = sent[name];
        assert!(last <= sent, "{name}: restored {last} of {sent} sent");
        assert!(
            last % EVERY == 0,
            "{name}: a snapshot is taken every {EVERY} frames, restored {last}"
        );
        restored_frames += last;
        // The resumption buffer came back with the state.
        let events = resumed(s, name, 0);
        assert_eq!(
            events.len() as u64,
            last.min(128),
            "{name}: resumption buffer"
        );
        for (k, data) in events {
            assert!(k <= last, "{name}: event {k} after the restored {last}");
            assert_eq!(
                data,
                reference.updates[&(name.to_string(), k)],
                "{name}: resumed event {k}"
            );
        }
        for k in last + 1..=FRAMES {
            let (status, body) = send(s, name, k);
            assert_eq!(status, 200, "{name} {k}: {body}");
            assert_eq!(
                body,
                reference.updates[&(name.to_string(), k)],
                "{name}: update {k} after restoring at {last} (sent {sent})"
            );
        }
        assert_eq!(
            export(s, name),
            reference.exports[name],
            "{name}: export after restoring at {last} (sent {sent})"
        );
    }
    restored_frames
}

#[test]
fn a_killed_service_restarted_on_its_state_dir_continues_byte_for_byte() {
    let reference = reference();
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");

    // Kill point 1: each session at its own frame (before, on and after a snapshot), once the
    // service is quiet.
    let stops = [3u64, 5, 12, 21, 33];
    let s = start(dir.path(), Some(&state));
    let mut sent = BTreeMap::new();
    for ((name, spec), &stop) in specs().iter().zip(&stops) {
        create(&s, name, spec);
        for k in 1..=stop {
            let (status, body) = send(&s, name, k);
            assert_eq!(status, 200, "{body}");
            assert_eq!(body, reference.updates[&(name.to_string(), k)]);
        }
        sent.insert(name.to_string(), stop);
    }
    // Once written, each session's snapshot_sequence is its last snapshot point.
    let started = Instant::now();
    for ((name, _), &stop) in specs().iter().zip(&stops) {
        let point = stop / EVERY * EVERY;
        while info(&s, name)["snapshot_sequence"].as_u64().unwrap_or(0) != point {
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "{name}: {}",
                info(&s, name)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    drop(s); // SIGKILL
    let s = start(dir.path(), Some(&state));
    if let Some(bin) = clients_bin("zenoh info after a restore") {
        let by_zenoh = zenoh_last_sequences(&s, &bin.join("python"));
        assert_eq!(by_zenoh.len(), specs().len(), "{by_zenoh:?}");
        for (name, last) in by_zenoh {
            assert_eq!(last, info(&s, &name)["last_sequence"].as_u64(), "{name}");
        }
    }
    for (name, _) in specs() {
        let i = info(&s, name);
        assert_eq!(i["snapshot_sequence"], i["last_sequence"], "{name}");
    }
    let restored = resume_and_compare(&s, &reference, &sent);
    assert_eq!(
        restored,
        5 + 10 + 20 + 30,
        "every written snapshot was restored"
    );
    drop(s);

    // Kill point 2: mid-stream, while frames are being sent to every session.
    std::fs::remove_dir_all(&state).unwrap();
    let s = Arc::new(start(dir.path(), Some(&state)));
    for (name, spec) in specs() {
        create(&s, name, &spec);
    }
    let progress = Arc::new(Mutex::new(BTreeMap::<String, u64>::new()));
    let failed = Arc::new(AtomicBool::new(false));
    let sender = {
        let (s, progress, failed) = (s.clone(), progress.clone(), failed.clone());
        std::thread::spawn(move || {
            for k in 1..=FRAMES {
                for (name, _) in specs() {
                    let (status, _) = send(&s, name, k);
                    if status != 200 {
                        failed.store(true, Ordering::SeqCst);
                        return;
                    }
                    progress.lock().unwrap().insert(name.to_string(), k);
                }
            }
        })
    };
    let started = Instant::now();
    while progress.lock().unwrap().values().sum::<u64>() < 5 * 17 {
        assert!(started.elapsed() < Duration::from_secs(60), "no progress");
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = s.pid().to_string();
    assert!(Command::new("kill")
        .args(["-KILL", &pid])
        .status()
        .unwrap()
        .success());
    sender.join().unwrap();
    assert!(
        failed.load(Ordering::SeqCst),
        "the kill interrupted the sender"
    );
    let sent = progress.lock().unwrap().clone();
    drop(s);
    let s = start(dir.path(), Some(&state));
    resume_and_compare(&s, &reference, &sent);
    assert_eq!(s.metric("tracker_snapshots_rejected_total"), 0.0);
}

#[test]
fn shutdown_keeps_sessions_delete_forgets_them_and_damaged_files_are_set_aside() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let s = start(dir.path(), Some(&state));
    create(&s, "stochastic", &specs()[0].1);
    create(&s, "occupancy", &specs()[4].1);
    for k in 1..=7 {
        assert_eq!(send(&s, "stochastic", k).0, 200);
        assert_eq!(send(&s, "occupancy", k).0, 200);
    }
    let (status, _) = s.curl(&["/v1/sessions/occupancy", "-X", "DELETE"]);
    assert_eq!(status, 204);
    let (code, _, log) = s.terminate(Duration::from_secs(20));
    assert!(code.success(), "{log}");
    assert!(state.join("stochastic.snap").exists());
    assert!(
        !state.join("occupancy.snap").exists(),
        "DELETE removes the file"
    );

    // Damaged copies beside the good file.
    let good = std::fs::read(state.join("stochastic.snap")).unwrap();
    std::fs::write(state.join("truncated.snap"), &good[..good.len() / 2]).unwrap();
    let mut flipped = good.clone();
    let at = flipped.len() - 40;
    flipped[at] ^= 0x04;
    std::fs::write(state.join("flipped.snap"), &flipped).unwrap();
    let mut future = good.clone();
    future[8..12].copy_from_slice(&9u32.to_le_bytes());
    std::fs::write(state.join("future.snap"), &future).unwrap();
    std::fs::write(state.join("junk.snap"), b"{\"not\": \"a snapshot\"}").unwrap();
    std::fs::write(state.join("renamed.snap"), &good).unwrap();

    let s = start(dir.path(), Some(&state));
    let kept = info(&s, "stochastic");
    assert_eq!(
        kept["last_sequence"], 7,
        "the shutdown snapshot holds every frame"
    );
    assert_eq!(kept["frames_processed"], 7);
    for name in [
        "truncated",
        "flipped",
        "future",
        "junk",
        "renamed",
        "occupancy",
    ] {
        assert_eq!(s.curl(&[&format!("/v1/sessions/{name}")]).0, 404, "{name}");
        assert!(
            !state.join(format!("{name}.snap")).exists(),
            "{name} moved aside"
        );
    }
    let aside = std::fs::read_dir(state.join("rejected")).unwrap().count();
    assert_eq!(aside, 5);
    let rejected = |reason: &str| {
        s.metric(&format!(
            "tracker_snapshots_rejected_total{{reason=\"{reason}\"}}"
        ))
    };
    assert_eq!(rejected("invalid_snapshot"), 4.0);
    assert_eq!(rejected("snapshot_version"), 1.0);
    let log = s.log();
    assert!(
        log.contains("snapshot not restored") && log.contains("checksum"),
        "{log}"
    );
    // The restored session goes on; a repeated frame is still refused, and frames the client
    // numbered but that never came are counted as missing.
    assert_eq!(send(&s, "stochastic", 7).0, 409);
    let (status, body) = send(&s, "stochastic", 8);
    assert_eq!(status, 200, "{body}");
    assert_eq!(send(&s, "stochastic", 11).0, 200);
    let after = info(&s, "stochastic");
    assert_eq!(
        (&after["frames_processed"], &after["frames_missing"]),
        (&json!(9), &json!(2))
    );
    assert_eq!(
        s.metric("tracker_frames_missing_total{transport=\"http\"}"),
        2.0
    );
}

/// `GET …/snapshot` into a file, `PUT` of a file: (status, body text).
fn transfer(s: &Served, method: &str, name: &str, file: &Path) -> (u16, String) {
    let mut c = Command::new("curl");
    c.args([
        "-s",
        "--max-time",
        "20",
        "-w",
        "\n%{http_code}",
        "-X",
        method,
    ]);
    if method == "GET" {
        c.arg("-o").arg(file);
    } else {
        c.args(["-H", "content-type: application/octet-stream"])
            .arg("--data-binary")
            .arg(format!("@{}", file.display()));
    }
    let out = c
        .arg(s.url(&format!("/v1/sessions/{name}/snapshot")))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let (body, status) = text.rsplit_once('\n').unwrap_or(("", &text));
    (status.trim().parse().unwrap_or(0), body.to_string())
}

#[test]
fn a_session_moves_between_services_by_get_and_put_of_its_snapshot() {
    let reference = reference();
    let dir = tempfile::tempdir().unwrap();
    let first = start(dir.path(), None);
    let second = start(dir.path(), None);
    let file = dir.path().join("moving.snap");
    for (name, spec) in specs() {
        create(&first, name, &spec);
        for k in 1..=17 {
            assert_eq!(send(&first, name, k).0, 200);
        }
        assert_eq!(transfer(&first, "GET", name, &file).0, 200);
        let (status, body) = transfer(&second, "PUT", name, &file);
        assert_eq!(status, 201, "{body}");
        let moved: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(moved["last_sequence"], 17);
        assert_eq!(moved["frames_processed"], 17);
        for k in 18..=FRAMES {
            let (status, body) = send(&second, name, k);
            assert_eq!(status, 200);
            assert_eq!(
                body,
                reference.updates[&(name.to_string(), k)],
                "{name} {k}"
            );
        }
        assert_eq!(export(&second, name), reference.exports[name], "{name}");
        let (status, body) = transfer(&second, "PUT", name, &file);
        assert_eq!((status, body.contains("session_exists")), (409, true));
    }
    // Under another id, damaged, or not a snapshot: 422 with the code.
    let (status, body) = transfer(&second, "PUT", "elsewhere", &file);
    assert_eq!(
        (status, body.contains("invalid_snapshot")),
        (422, true),
        "{body}"
    );
    let mut bytes = std::fs::read(&file).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 1;
    std::fs::write(&file, &bytes).unwrap();
    let (status, body) = transfer(&second, "PUT", "occupancy2", &file);
    assert_eq!((status, body.contains("invalid_snapshot")), (422, true));
    assert_eq!(
        transfer(&second, "GET", "nobody", &dir.path().join("x")).0,
        404
    );
}
