//! `tracker serve --foxglove`: the built binary, watched by a Foxglove WebSocket client written
//! against the protocol (`tools/foxglove_client.py`, `websockets` + `protobuf`, run with the
//! outside clients' python), which subscribes to every channel and decodes what arrives with the
//! schemas the channels advertise. What it sees must be what `GET /v1/sessions/{id}/tracks`
//! showed for the same frame; off by default; a taken port is a start-up error.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use base64::Engine;
use common::net::free_port;
use common::served::{clients_bin, Log, Served};
use prost::Message;
use serde_json::{json, Value};
use tracker::wire::pb;

const PREFIX: &str = "tracker/@v1/default/sessions";

/// The Python client as a child: its JSON lines arrive on `lines`; closing stdin stops it.
struct Client {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: mpsc::Receiver<Value>,
    seen: Vec<Value>,
}

impl Client {
    fn start(python: &Path, port: u16) -> Client {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/foxglove_client.py");
        let mut child = Command::new(python)
            .arg(script)
            .arg(format!("ws://127.0.0.1:{port}"))
            .args(["--max-s", "120", "--exact-floats"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the clients' python runs");
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let value = serde_json::from_str(&line)
                    .unwrap_or_else(|e| panic!("client line is not JSON ({e}): {line}"));
                if tx.send(value).is_err() {
                    break;
                }
            }
        });
        Client {
            stdin: child.stdin.take(),
            child,
            lines,
            seen: Vec::new(),
        }
    }

    /// Takes lines until `done` holds for everything seen so far, for up to `limit`; whether
    /// it came to hold.
    fn within(&mut self, limit: Duration, done: impl Fn(&[Value]) -> bool) -> bool {
        let deadline = Instant::now() + limit;
        while !done(&self.seen) {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(v) => self.seen.push(v),
                Err(_) => return false,
            }
        }
        true
    }

    /// Takes lines until `done` holds for everything seen so far, for up to 30 s.
    fn until(&mut self, what: &str, done: impl Fn(&[Value]) -> bool) {
        if !self.within(Duration::from_secs(30), done) {
            panic!(
                "the Foxglove client did not see {what} within 30 s; it saw: {:#?}",
                self.seen
                    .iter()
                    .map(|v| (v["event"].clone(), v["topic"].clone()))
                    .collect::<Vec<_>>()
            );
        }
    }

    /// Frames 1, 2, … through `send` (the frame, then `GET .../tracks`) until a message of
    /// each of `topics` has arrived (the protocol acknowledges no subscription, so the first
    /// frames may go out before the server has taken it; at most 10 such frames), then `more`
    /// frames: the tracks by sequence, and the frames every topic must show (those after).
    fn feed(
        &mut self,
        topics: &[String],
        more: u64,
        mut send: impl FnMut(u64) -> pb::TrackUpdate,
    ) -> (
        BTreeMap<u64, pb::TrackUpdate>,
        std::ops::RangeInclusive<u64>,
    ) {
        let mut tracks = BTreeMap::new();
        let mut k = 0;
        loop {
            k += 1;
            assert!(
                k <= 10,
                "no message of each of {topics:?} after 10 frames; the client saw {:#?}",
                self.seen
                    .iter()
                    .map(|v| (
                        v["event"].clone(),
                        v["topic"].clone(),
                        v["log_time"].clone()
                    ))
                    .collect::<Vec<_>>()
            );
            tracks.insert(k, send(k));
            let all = |seen: &[Value]| {
                topics.iter().all(|t| {
                    seen.iter()
                        .any(|v| v["event"] == "message" && &v["topic"] == t)
                })
            };
            if self.within(Duration::from_secs(2), all) {
                break;
            }
        }
        for j in k + 1..=k + more {
            tracks.insert(j, send(j));
        }
        (tracks, k + 1..=k + more)
    }

    /// Waits until each of `topics` has shown every frame of `required` (by log time).
    fn shown(&mut self, topics: &[String], required: &std::ops::RangeInclusive<u64>) {
        let want: BTreeSet<u64> = required.clone().map(|k| k * 100_000_000).collect();
        self.until(&format!("frames {required:?} on {topics:?}"), |seen| {
            topics.iter().all(|t| {
                let got: BTreeSet<u64> = seen
                    .iter()
                    .filter(|v| v["event"] == "message" && &v["topic"] == t)
                    .map(|v| u64_of(&v["log_time"]))
                    .collect();
                want.is_subset(&got)
            })
        });
    }

    fn subscribed(&mut self, topics: &[String]) {
        self.until(&format!("subscriptions to {topics:?}"), |seen| {
            topics.iter().all(|t| has_event(seen, "subscribed", t))
        });
    }

    /// Decoded messages of `topic`, in arrival order.
    fn messages(&self, topic: &str) -> Vec<&Value> {
        self.seen
            .iter()
            .filter(|v| v["event"] == "message" && v["topic"] == topic)
            .collect()
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        drop(self.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn has_event(seen: &[Value], event: &str, topic: &str) -> bool {
    seen.iter()
        .any(|v| v["event"] == event && v["topic"] == topic)
}

fn topic(session: &str, rest: &str) -> String {
    format!("{PREFIX}/{session}/{rest}")
}

/// proto3 JSON leaves out zeros; the client writes floats as exact text (`--exact-floats`).
fn f64_of(v: &Value) -> f64 {
    match v {
        Value::String(s) => s.parse().unwrap(),
        Value::Null => 0.0,
        v => panic!("a float as text expected, got {v}"),
    }
}

fn u64_of(v: &Value) -> u64 {
    match v {
        Value::String(s) => s.parse().unwrap(),
        Value::Null => 0,
        v => v.as_u64().unwrap(),
    }
}

fn metadata(v: &Value, key: &str) -> String {
    v["metadata"]
        .as_array()
        .unwrap()
        .iter()
        .find(|kv| kv["key"] == key)
        .map(|kv| kv["value"].as_str().unwrap_or_default().to_string())
        .unwrap_or_else(|| panic!("no metadata {key} in {v}"))
}

/// Two boxes that move right, strong enough to be tracks after a frame or two.
fn boxes_frame(k: u64) -> String {
    let x = 300.0 + 12.0 * k as f64;
    json!({"sequence": k, "timestamp_ns": k * 100_000_000, "detections": [
        {"bbox": {"center_x": x, "center_y": 200.0, "size_x": 80.0, "size_y": 50.0}, "score": 4.0},
        {"bbox": {"center_x": 900.0 - x, "center_y": 120.0, "size_x": 60.0, "size_y": 40.0}, "score": 4.0}
    ]})
    .to_string()
}

/// `GET /v1/sessions/{session}/tracks` as protobuf: the floats exactly as the service has them.
fn get_tracks(s: &Served, session: &str) -> pb::TrackUpdate {
    let out = Command::new("curl")
        .args(["-s", "--max-time", "20", "-f"])
        .arg(s.url(&format!("/v1/sessions/{session}/tracks?format=protobuf")))
        .output()
        .unwrap();
    assert!(out.status.success(), "GET tracks of {session}");
    pb::TrackUpdate::decode(out.stdout.as_slice()).unwrap()
}

/// Checks one session's annotations against the tracks `GET .../tracks` gave per sequence: the
/// box corners, ids, classes and existence probabilities (bit for bit), the log time, and that
/// every frame arrived. Returns how many boxes were compared.
fn check_annotations(
    client: &Client,
    session: &str,
    expected: &BTreeMap<u64, pb::TrackUpdate>,
    required: &std::ops::RangeInclusive<u64>,
    timestamp_ns: impl Fn(u64) -> u64,
) -> usize {
    let mut compared = 0;
    let mut sequences = BTreeSet::new();
    for m in client.messages(&topic(session, "out/annotations")) {
        assert_eq!(m["schema_name"], "foxglove.ImageAnnotations");
        let a = &m["message"];
        let sequence: u64 = metadata(a, "sequence").parse().unwrap();
        assert_eq!(metadata(a, "session"), session);
        assert_eq!(u64_of(&m["log_time"]), timestamp_ns(sequence), "{m}");
        let tracks = &expected[&sequence].tracks;
        let points = a["points"].as_array().cloned().unwrap_or_default();
        let texts = a["texts"].as_array().cloned().unwrap_or_default();
        assert_eq!(points.len(), tracks.len(), "sequence {sequence}: {a}");
        assert_eq!(texts.len(), tracks.len(), "sequence {sequence}: {a}");
        for ((p, text), track) in points.iter().zip(&texts).zip(tracks) {
            assert_eq!(p["type"], "LINE_LOOP");
            assert_eq!(metadata(p, "id"), track.id.to_string());
            assert_eq!(metadata(text, "id"), track.id.to_string());
            assert_eq!(metadata(p, "class_id"), track.class_id);
            let existence: f64 = metadata(p, "existence_probability").parse().unwrap();
            assert_eq!(existence, track.existence_probability, "track {}", track.id);
            let b = track.bbox.as_ref().unwrap();
            let (cx, cy, w, h) = (b.center_x, b.center_y, b.size_x, b.size_y);
            let corners: Vec<(f64, f64)> = p["points"]
                .as_array()
                .unwrap()
                .iter()
                .map(|q| (f64_of(&q["x"]), f64_of(&q["y"])))
                .collect();
            let (x0, y0, x1, y1) = (cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0);
            assert_eq!(
                corners,
                [(x0, y0), (x1, y0), (x1, y1), (x0, y1)],
                "{track:?}"
            );
            compared += 1;
        }
        sequences.insert(sequence);
    }
    assert!(
        required.clone().all(|k| sequences.contains(&k)),
        "{session}: an annotation per frame of {required:?}, got {sequences:?}"
    );
    compared
}

#[test]
fn a_foxglove_client_sees_what_get_tracks_shows_images_and_uncertainty_maps() {
    let Some(bin) = clients_bin("a_foxglove_client_sees_what_get_tracks_shows") else {
        return;
    };
    let port = free_port();
    let s = Served::start(
        &["--foxglove", &format!("127.0.0.1:{port}")],
        &[],
        Log::File,
    );
    assert!(
        s.log()
            .contains(&format!("Foxglove WebSocket on ws://127.0.0.1:{port}")),
        "{}",
        s.log()
    );
    for spec in [
        json!({"id": "boxes", "mode": "particle"}),
        json!({"id": "cam", "mode": "occupancy"}),
    ] {
        s.create(&spec);
    }
    let mut client = Client::start(&bin.join("python"), port);
    // Advertised when the sessions open, before their first frame.
    client.subscribed(&[
        topic("boxes", "out/annotations"),
        topic("boxes", "out/tracks"),
        topic("cam", "out/annotations"),
        topic("cam", "out/tracks"),
        topic("cam", "out/uncertainty"),
    ]);

    // A particle session fed with boxes.
    let boxes_topics = [
        topic("boxes", "out/annotations"),
        topic("boxes", "out/tracks"),
    ];
    let (boxes, boxes_required) = client.feed(&boxes_topics, 6, |k| {
        let (status, body) = s.post(
            "/v1/sessions/boxes/frames?wait=true",
            "application/json",
            boxes_frame(k).as_bytes(),
        );
        assert_eq!(status, 200, "{body}");
        let tracks = get_tracks(&s, "boxes");
        assert_eq!(tracks.sequence, k);
        tracks
    });

    // An occupancy session fed with camera images: the first frame advertises the image
    // channel.
    let png =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/scene_1.png"))
            .unwrap();
    let cam_topics = [
        topic("cam", "out/annotations"),
        topic("cam", "out/tracks"),
        topic("cam", "out/uncertainty"),
        topic("cam", "in/image"),
    ];
    let (cam, cam_required) = client.feed(&cam_topics, 3, |k| {
        let path = format!(
            "/v1/sessions/cam/frames?wait=true&sequence={k}&timestamp_ns={}",
            k * 100_000_000
        );
        let (status, body) = s.post(&path, "image/png", &png);
        assert_eq!(status, 200, "{body}");
        let tracks = get_tracks(&s, "cam");
        assert_eq!(tracks.sequence, k);
        tracks
    });
    let last_cam = *cam_required.end();
    let out = Command::new("curl")
        .args(["-s", "--max-time", "20"])
        .arg(s.url("/v1/sessions/cam/uncertainty.png"))
        .output()
        .unwrap();
    let uncertainty_png = out.stdout;
    client.shown(&boxes_topics, &boxes_required);
    client.shown(&cam_topics, &cam_required);

    // Boxes, ids and existence probabilities as GET /tracks showed them, frame by frame.
    let compared = check_annotations(&client, "boxes", &boxes, &boxes_required, |k| {
        k * 100_000_000
    });
    assert!(compared >= 6, "the boxes became tracks: {boxes:?}");
    let cam_boxes = check_annotations(&client, "cam", &cam, &cam_required, |k| k * 100_000_000);
    assert!(cam_boxes > 0, "the scene's vehicles became tracks: {cam:?}");

    // The project's own TrackUpdate channel, decoded with the advertised descriptor set.
    for m in client.messages(&topic("boxes", "out/tracks")) {
        assert_eq!(m["schema_name"], "tracker.v1.TrackUpdate");
        let u = &m["message"];
        let expected = &boxes[&u64_of(&u["sequence"])];
        assert_eq!(u["session"], "boxes");
        let ids: Vec<u64> = u["tracks"]
            .as_array()
            .cloned()
            .unwrap_or_default()
            .iter()
            .map(|t| u64_of(&t["id"]))
            .collect();
        let want: Vec<u64> = expected.tracks.iter().map(|t| t.id).collect();
        assert_eq!(ids, want);
    }

    // The uncertainty map: mono8 at the frame's size, the latest one equal to the PNG served.
    let maps = client.messages(&topic("cam", "out/uncertainty"));
    for m in &maps {
        let r = &m["message"];
        assert_eq!(m["schema_name"], "foxglove.RawImage");
        assert_eq!(r["encoding"], "mono8");
        assert_eq!(
            (r["width"].as_u64(), r["height"].as_u64()),
            (Some(320), Some(240))
        );
        assert_eq!(r["step"].as_u64(), Some(320));
        assert_eq!(r["frame_id"], "cam");
    }
    let last = maps.last().unwrap();
    assert_eq!(u64_of(&last["log_time"]), last_cam * 100_000_000);
    let data = base64::engine::general_purpose::STANDARD
        .decode(last["message"]["data"].as_str().unwrap())
        .unwrap();
    let served = image::load_from_memory(&uncertainty_png)
        .unwrap()
        .to_luma8();
    assert_eq!(data, served.into_raw());

    // The camera frame, with the bytes that were sent.
    for m in client.messages(&topic("cam", "in/image")) {
        assert_eq!(m["schema_name"], "foxglove.CompressedImage");
        let image = &m["message"];
        assert_eq!(image["format"], "png");
        assert_eq!(image["frame_id"], "cam");
        let data = base64::engine::general_purpose::STANDARD
            .decode(image["data"].as_str().unwrap())
            .unwrap();
        assert!(data == png, "the image's bytes differ from those sent");
    }
    // A session of boxes shows no image topic.
    assert!(!has_event(
        &client.seen,
        "subscribed",
        &topic("boxes", "in/image")
    ));

    // A deleted session's channels go away.
    let (status, _) = s.curl(&["/v1/sessions/boxes", "-X", "DELETE"]);
    assert!(status == 200 || status == 204, "DELETE: {status}");
    client.until("the deleted session's channels unadvertised", |seen| {
        has_event(seen, "unadvertised", &topic("boxes", "out/annotations"))
            && has_event(seen, "unadvertised", &topic("boxes", "out/tracks"))
    });
    assert!(!has_event(
        &client.seen,
        "unadvertised",
        &topic("cam", "out/annotations")
    ));
    drop(client);
    let (status, _, log) = s.terminate(Duration::from_secs(20));
    assert!(status.success(), "{log}");
}

/// The loopback TCP ports a process listens on (its socket inodes matched with
/// `/proc/net/tcp`'s listening sockets).
fn listening_ports(pid: u32) -> BTreeSet<u16> {
    let inodes: BTreeSet<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|l| {
            let l = l.to_string_lossy().into_owned();
            Some(l.strip_prefix("socket:[")?.strip_suffix(']')?.to_string())
        })
        .collect();
    let mut ports = BTreeSet::new();
    for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
        let Ok(text) = std::fs::read_to_string(table) else {
            continue;
        };
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            // local_address is "ADDR:PORT" in hex; state 0A is LISTEN; field 9 the inode.
            if f.len() > 9 && f[3] == "0A" && inodes.contains(f[9]) {
                let port = f[1].rsplit(':').next().unwrap();
                ports.insert(u16::from_str_radix(port, 16).unwrap());
            }
        }
    }
    ports
}

#[test]
fn without_the_flag_nothing_listens_but_http_and_zenoh() {
    let s = Served::start(&[], &[], Log::File);
    assert_eq!(listening_ports(s.pid()), BTreeSet::from([s.http, s.zenoh]));
    assert!(!s.log().contains("Foxglove"), "{}", s.log());
    let port = free_port();
    let f = Served::start(
        &["--foxglove", &format!("127.0.0.1:{port}")],
        &[],
        Log::File,
    );
    assert_eq!(
        listening_ports(f.pid()),
        BTreeSet::from([f.http, f.zenoh, port])
    );
}

#[test]
fn a_taken_foxglove_port_is_a_clear_start_up_error() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("serve.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tracker"))
        .current_dir(dir.path())
        .args(["serve", "--http", &format!("127.0.0.1:{}", free_port())])
        .args(["--zenoh-listen", &format!("tcp/127.0.0.1:{}", free_port())])
        .args(["--foxglove", &format!("127.0.0.1:{port}")])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("tracker serve kept running on a taken Foxglove port");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "cannot start the Foxglove WebSocket server on 127.0.0.1:{port}"
        )),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    drop(taken);
}
