//! The product as a user meets it: the built `tracker` binary started the way the README says,
//! driven by clients nobody here wrote (curl; the Zenoh project's Python binding; schemathesis
//! in `tests/contract.rs`), and stopped with SIGTERM. Nothing here runs the service inside the
//! test process.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::served::{clients_bin, Log, Served};
use prost::Message;
use serde_json::{json, Value};
use tracker::wire::pb;

/// A detections frame without numbers: the service numbers it in arrival order.
fn unnumbered_boxes(x: f64) -> String {
    json!({"detections": [
        {"bbox": {"center_x": x, "center_y": 200.0, "size_x": 80.0, "size_y": 50.0}, "score": 4.0}
    ]})
    .to_string()
}

/// A grayscale PNG occupancy map (value / 255 = P(occupied)) with one bright block.
fn map_png(x0: u32) -> Vec<u8> {
    let map = image::GrayImage::from_fn(96, 64, |x, y| {
        image::Luma([if (x0..x0 + 20).contains(&x) && (20..40).contains(&y) {
            240
        } else {
            8
        }])
    });
    let mut png = Vec::new();
    map.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    png
}

fn json_of(body: &str) -> Value {
    serde_json::from_str(body).unwrap_or_else(|e| panic!("not JSON ({e}): {body}"))
}

/// Every route answers (the status each must give, with the sessions that exist by then).
fn every_route_answers(s: &Served, session: &str) {
    for (path, status) in [
        ("/healthz".to_string(), 200),
        ("/readyz".to_string(), 200),
        ("/metrics".to_string(), 200),
        ("/openapi.json".to_string(), 200),
        ("/v1/sessions".to_string(), 200),
        (format!("/v1/sessions/{session}"), 200),
        (format!("/v1/sessions/{session}/tracks"), 200),
        (format!("/v1/sessions/{session}/export?format=mot"), 200),
        // A particle session has no uncertainty map: no content, not "no such thing".
        (format!("/v1/sessions/{session}/uncertainty.png"), 204),
        ("/v1/sessions/nobody".to_string(), 404),
        ("/no/such/route".to_string(), 404),
    ] {
        let (got, body) = s.curl(&[&path]);
        assert_eq!(got, status, "GET {path}: {body}\n{}", s.log());
    }
}

/// Sends samples over Zenoh with the Zenoh project's own Python binding: four that cannot be
/// taken, two good frames without numbers, and a bare PNG map for the occupancy session.
fn zenoh_samples(s: &Served, python: &std::path::Path) {
    let script = common::served::PYTHON_ZENOH_PEER.to_string()
        + r#"
time.sleep(0.5)
key = "tracker/@v1/default/sessions/{}/in/frames"
good = json.dumps({"detections": [{"bbox": {"center_x": 300, "center_y": 200, "size_x": 80, "size_y": 50}, "score": 4.0}]})
session.put(key.format("a"), b"\xff\xff\xff", encoding=zenoh.Encoding.APPLICATION_PROTOBUF)
session.put(key.format("a"), b"{\"detections\": [", encoding=zenoh.Encoding.APPLICATION_JSON)
session.put(key.format("a"), b"1,2,3", encoding=zenoh.Encoding.TEXT_CSV)
session.put(key.format("a"), json.dumps({"detections": [{"bbox": {"center_x": 1, "center_y": 1, "size_x": -5, "size_y": 1}, "score": 1}]}), encoding=zenoh.Encoding.APPLICATION_JSON)
session.put(key.format("z"), good, encoding=zenoh.Encoding.APPLICATION_JSON)
session.put(key.format("z"), good, encoding=zenoh.Encoding.APPLICATION_JSON)
session.put(key.format("map"), open(sys.argv[2], "rb").read(), encoding=zenoh.Encoding.IMAGE_PNG)
time.sleep(0.5)
session.close()
"#;
    let png = s.dir.path().join("map.png");
    std::fs::write(&png, map_png(28)).unwrap();
    let out = Command::new(python)
        .args(["-c", &script, &format!("tcp/127.0.0.1:{}", s.zenoh)])
        .arg(&png)
        .output()
        .expect("the clients' python runs");
    assert!(
        out.status.success(),
        "python zenoh client: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Waits until `check` holds, for up to `limit`.
fn eventually(limit: Duration, what: &str, mut check: impl FnMut() -> bool) {
    let start = Instant::now();
    while !check() {
        assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Everything a user does in a first hour, against the binary with a given log setting.
fn a_served_binary_stays_up(
    env: &[(&str, &str)],
    log: Log,
) -> (Served, Option<std::path::PathBuf>) {
    let bin = clients_bin("a_served_binary_stays_up");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("service.toml");
    std::fs::write(&config, "[sessions]\nidle_timeout_s = 8\n").unwrap();
    let s = Served::start(&["--config", config.to_str().unwrap()], env, log);
    let frames = |id: &str| format!("/v1/sessions/{id}/frames?wait=true");

    // An explicit session, then JSON frames without numbers: 1, 2 in arrival order.
    let (status, body) = s.post(
        "/v1/sessions",
        "application/json",
        br#"{"id": "a", "mode": "particle"}"#,
    );
    assert_eq!(status, 201, "{body}\n{}", s.log());
    for (k, x) in [(1, 300.0), (2, 305.0)] {
        let (status, body) = s.post(
            &frames("a"),
            "application/json",
            unnumbered_boxes(x).as_bytes(),
        );
        assert_eq!(status, 200, "{body}");
        assert_eq!(json_of(&body)["sequence"], k, "{body}");
    }
    // A numbered protobuf frame jumps ahead; an unnumbered one follows it.
    let numbered = pb::Frame {
        session: String::new(),
        sequence: Some(10),
        timestamp_ns: None,
        payload: Some(pb::frame::Payload::Detections(pb::DetectionSet {
            detections: vec![pb::Detection {
                bbox: Some(pb::BoundingBox2D {
                    center_x: 310.0,
                    center_y: 200.0,
                    size_x: 80.0,
                    size_y: 50.0,
                }),
                class_id: String::new(),
                score: 4.0,
                covariance: Vec::new(),
            }],
        })),
    };
    let (status, body) = s.post(
        &frames("a"),
        "application/protobuf",
        &numbered.encode_to_vec(),
    );
    assert_eq!(
        (status, json_of(&body)["sequence"].as_u64()),
        (200, Some(10)),
        "{body}"
    );
    let (status, body) = s.post(
        &frames("a"),
        "application/json",
        unnumbered_boxes(315.0).as_bytes(),
    );
    assert_eq!(
        (status, json_of(&body)["sequence"].as_u64()),
        (200, Some(11)),
        "{body}"
    );
    // A late explicit number is still refused, and changes nothing.
    let late = json!({"sequence": 3, "detections": []}).to_string();
    let (status, body) = s.post(&frames("a"), "application/json", late.as_bytes());
    assert_eq!(
        (status, json_of(&body)["error"]["code"].as_str()),
        (409, Some("sequence_conflict")),
        "{body}"
    );

    // An implicit session: its first frame makes it.
    let (status, body) = s.post(
        "/v1/sessions/b/frames",
        "application/json",
        unnumbered_boxes(500.0).as_bytes(),
    );
    assert_eq!(status, 202, "{body}");
    assert_eq!(json_of(&body)["sequence"], 1, "{body}");
    assert_eq!(s.curl(&["/v1/sessions/b"]).0, 200);

    // Bare PNG maps with no query string, into an occupancy session; then its uncertainty map.
    let (status, body) = s.post(
        "/v1/sessions",
        "application/json",
        br#"{"id": "map", "mode": "occupancy"}"#,
    );
    assert_eq!(status, 201, "{body}");
    for (k, x0) in [(1, 20), (2, 24)] {
        let (status, body) = s.post(&frames("map"), "image/png", &map_png(x0));
        assert_eq!(status, 200, "{body}\n{}", s.log());
        let update = json_of(&body);
        assert_eq!(update["sequence"], k, "{body}");
        assert!(
            update["timestamp_ns"].as_u64().unwrap() > 1_700_000_000_000_000_000,
            "arrival clock: {body}"
        );
    }
    let (status, _) = s.curl(&["/v1/sessions/map/uncertainty.png"]);
    assert_eq!(status, 200);

    // SSE: a stream opened with curl gets the latest update, then live ones.
    let sse = Command::new("curl")
        .args(["-sN", "--max-time", "4", &s.url("/v1/sessions/a/events")])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    let (status, _) = s.post(
        &frames("a"),
        "application/json",
        unnumbered_boxes(320.0).as_bytes(),
    );
    assert_eq!(status, 200);
    let events = String::from_utf8_lossy(&sse.wait_with_output().unwrap().stdout).into_owned();
    assert!(
        events.contains("event: track_update")
            && events.contains("id: 11")
            && events.contains("id: 12"),
        "{events}"
    );

    // Samples over Zenoh that cannot be taken are counted drops; good ones without numbers go in.
    if let Some(bin) = &bin {
        let dropped = |reason: &str| {
            s.metric(&format!(
                "tracker_frames_dropped_total{{transport=\"zenoh\",reason=\"{reason}\"}}"
            ))
        };
        zenoh_samples(&s, &bin.join("python"));
        eventually(Duration::from_secs(10), "Zenoh drops counted", || {
            dropped("malformed_frame") == 2.0
                && dropped("unsupported_media_type") == 1.0
                && dropped("invalid_detection") == 1.0
        });
        eventually(
            Duration::from_secs(10),
            "Zenoh frames without numbers",
            || {
                let (_, body) = s.curl(&["/v1/sessions/z"]);
                serde_json::from_str::<Value>(&body)
                    .is_ok_and(|v| v["last_sequence"] == 2 && v["frames_processed"] == 2)
            },
        );
        eventually(
            Duration::from_secs(10),
            "a bare PNG over Zenoh, numbered",
            || {
                let (_, body) = s.curl(&["/v1/sessions/map"]);
                serde_json::from_str::<Value>(&body)
                    .is_ok_and(|v| v["last_sequence"] == 3 && v["frames_processed"] == 3)
            },
        );
        // Session a kept its state through the bad samples.
        let (_, body) = s.curl(&["/v1/sessions/a"]);
        assert_eq!(json_of(&body)["last_sequence"], 12, "{body}");
    }
    every_route_answers(&s, "a");

    // Idle sessions expire (idle_timeout_s = 8) and the service logs it from its timer task.
    eventually(Duration::from_secs(25), "sessions expire", || {
        s.curl(&["/v1/sessions"]) == (200, "[]".to_string())
    });
    assert_eq!(s.curl(&["/v1/sessions/b"]).0, 404);
    let (status, body) = s.curl(&["/healthz"]);
    assert_eq!((status, body.as_str()), (200, "ok\n"));
    (s, Some(config))
}

fn stops_cleanly(s: Served) -> String {
    let (status, took, log) = s.terminate(Duration::from_secs(15));
    assert!(status.success(), "exit status {status}: {log}");
    assert!(took < Duration::from_secs(5), "SIGTERM took {took:?}");
    log
}

#[test]
fn the_binary_with_default_logging_answers_every_route_and_stops_on_sigterm() {
    let (s, _) = a_served_binary_stays_up(&[], Log::File);
    let log = stops_cleanly(s);
    // Worker threads and the timer task logged, and nothing waited on stderr for it.
    for line in [
        "session created",
        "closed",
        "idle sessions",
        "shutting down",
        "stopped",
    ] {
        assert!(log.contains(line), "no \"{line}\" in the log:\n{log}");
    }
    assert!(!log.contains("DEBUG"), "info level by default:\n{log}");
}

#[test]
fn the_binary_at_debug_level_with_an_unread_stderr_keeps_serving() {
    // A log reader that never reads: the pipe fills within the first seconds at debug level.
    let (s, _) = a_served_binary_stays_up(&[("RUST_LOG", "debug")], Log::UnreadPipe);
    stops_cleanly(s);
}

#[test]
fn json_logs_are_one_object_a_line() {
    let s = Served::start(&["--log-format", "json"], &[], Log::File);
    let (status, _) = s.post("/v1/sessions", "application/json", br#"{"id": "j"}"#);
    assert_eq!(status, 201);
    let log = stops_cleanly(s);
    let lines: Vec<Value> = log.lines().map(json_of).collect();
    assert!(
        lines
            .iter()
            .all(|l| l["level"].is_string() && l["fields"]["message"].is_string()),
        "{log}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l["fields"]["message"] == "session created" && l["fields"]["session"] == "j"),
        "{log}"
    );
}

#[test]
fn a_session_whose_calibration_does_not_fit_its_scores_says_so_once() {
    // The KITTI PointRCNN calibration, fed MOT15-like scores (probabilities in [0, 1]).
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("service.toml");
    let kitti =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/kitti_pointrcnn.toml");
    std::fs::write(
        &config,
        format!(
            "[sessions]\ntracker_config = {:?}\n",
            kitti.display().to_string()
        ),
    )
    .unwrap();
    let s = Served::start(&["--config", config.to_str().unwrap()], &[], Log::File);
    let frame = |score: f64| {
        json!({"detections": [{"bbox": {"center_x": 300, "center_y": 200, "size_x": 80, "size_y": 50}, "score": score}]}).to_string()
    };
    for k in 0..30 {
        let (status, body) = s.post(
            "/v1/sessions/mot/frames?wait=true",
            "application/json",
            frame(0.5 + 0.01 * f64::from(k)).as_bytes(),
        );
        assert_eq!(status, 200, "{body}");
        // PointRCNN-like scores (logits of a few units) fit it.
        let (status, body) = s.post(
            "/v1/sessions/kitti/frames?wait=true",
            "application/json",
            frame(6.0).as_bytes(),
        );
        assert_eq!(status, 200, "{body}");
    }
    let (_, mot) = s.curl(&["/v1/sessions/mot"]);
    let misfit = json_of(&mot)["score_misfit"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(
        misfit.contains("20 of 20 boxes")
            && misfit.contains("scores 0.5000 to 0.6900")
            && misfit.contains("kitti_pointrcnn_car.toml"),
        "{mot}"
    );
    let (_, kitti) = s.curl(&["/v1/sessions/kitti"]);
    assert!(json_of(&kitti).get("score_misfit").is_none(), "{kitti}");
    let log = stops_cleanly(s);
    assert_eq!(log.matches("no track can start").count(), 1, "{log}");
}
