//! Recordings (`tracker serve --record`, `POST/DELETE …/recording`, `tracker record`,
//! `tracker replay --format mcap`), driven as a user would: the binary, curl, Zenoh, and the
//! MCAP project's own Python readers (`tools/mcap_read.py`) as the outside judge.
//!
//! Guarantees: a recording decodes in the Python readers with one track update per frame; its
//! replay is byte for byte the session's export (from the start, and from a recording started
//! mid-session); a killed service's recording reads up to its last whole chunk; a file cut at
//! any offset replays its whole chunks without a panic; `tracker record` records a session's
//! traffic from outside, raw bytes included.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::served::{clients_bin, Log, Served};
use serde_json::{json, Value};

fn boxes_frame(sequence: u64) -> String {
    let x = 200.0 + 6.0 * sequence as f64;
    json!({"sequence": sequence, "timestamp_ns": sequence * 100_000_000, "detections": [
        {"bbox": {"center_x": x, "center_y": 200.0, "size_x": 80.0, "size_y": 50.0}, "score": 4.0},
        {"bbox": {"center_x": 600.0 - x / 2.0, "center_y": 320.0, "size_x": 60.0, "size_y": 90.0}, "score": 3.0}
    ]})
    .to_string()
}

fn occupancy_frame(sequence: u64) -> String {
    let (w, h) = (96usize, 64usize);
    let x0 = 10 + 2 * sequence as usize;
    let mut p = vec![0.02f32; w * h];
    for y in 20..40 {
        for x in x0..x0 + 20 {
            p[y * w + x] = 0.95;
        }
        for x in 80..92 {
            p[y * w + x] = 0.5;
        }
    }
    json!({"sequence": sequence, "timestamp_ns": sequence * 100_000_000,
           "occupancy": {"width": w, "height": h, "probability": p}})
    .to_string()
}

fn json_of(body: &str) -> Value {
    serde_json::from_str(body).unwrap_or_else(|e| panic!("not JSON ({e}): {body}"))
}

fn send(s: &Served, id: &str, body: &str) {
    let (status, answer) = s.post(
        &format!("/v1/sessions/{id}/frames?wait=true"),
        "application/json",
        body.as_bytes(),
    );
    assert_eq!(status, 200, "{answer}\n{}", s.log());
}

fn create(s: &Served, spec: Value) {
    let (status, body) = s.post(
        "/v1/sessions",
        "application/json",
        spec.to_string().as_bytes(),
    );
    assert_eq!(status, 201, "{body}\n{}", s.log());
}

fn export(s: &Served, id: &str) -> String {
    let (status, body) = s.curl(&[&format!("/v1/sessions/{id}/export?format=mot")]);
    assert_eq!(status, 200, "{body}");
    body
}

/// `tracker replay --format mcap`: (success, stdout, stderr); the output is `out/<id>.txt`.
fn replay(file: &Path, out: &Path) -> (bool, String, String) {
    let o = common::run(&[
        "replay",
        "--format",
        "mcap",
        "--input",
        file.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    let stderr = common::stderr(&o);
    assert!(!stderr.contains("panicked"), "replay panicked: {stderr}");
    (o.status.success(), common::stdout(&o), stderr)
}

/// The Python readers' view of a file (`tools/mcap_read.py`).
fn python_read(bin: &Path, file: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/mcap_read.py");
    let out = Command::new(bin.join("python"))
        .arg(&script)
        .arg(file)
        .output()
        .expect("the clients' python runs");
    assert!(
        out.status.success(),
        "mcap_read.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    json_of(&String::from_utf8_lossy(&out.stdout))
}

fn sequences(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

fn update_sequences(v: &Value) -> Vec<u64> {
    v["updates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u[0].as_u64().unwrap())
        .collect()
}

/// MOT lines whose frame (first field) is at most `last`.
fn lines_up_to(text: &str, last: u64) -> String {
    text.lines()
        .filter(|l| {
            l.split(',')
                .next()
                .and_then(|f| f.trim().parse::<u64>().ok())
                .is_some_and(|f| f <= last)
        })
        .map(|l| format!("{l}\n"))
        .collect()
}

#[test]
fn a_recorded_session_decodes_in_python_and_replays_to_its_export() {
    let Some(bin) = clients_bin("a_recorded_session_decodes_in_python_and_replays_to_its_export")
    else {
        return;
    };
    let s = Served::start(&["--record", "rec"], &[], Log::File);
    let rec = s.dir.path().join("rec");
    create(&s, json!({"id": "boxes", "mode": "particle", "seed": 7}));
    create(&s, json!({"id": "maps", "mode": "occupancy", "seed": 3}));
    for k in 1..=40 {
        send(&s, "boxes", &boxes_frame(k));
    }
    for k in 1..=12 {
        send(&s, "maps", &occupancy_frame(k));
    }
    // A session recorded from its start cannot be started twice.
    let (status, body) = s.curl(&["/v1/sessions/boxes/recording", "-X", "POST"]);
    assert_eq!(status, 409, "{body}");
    assert_eq!(json_of(&body)["error"]["code"], "recording_active");
    let (status, body) = s.curl(&["/v1/sessions/boxes/recording"]);
    assert_eq!(status, 200, "{body}");
    // DELETE finishes the file before it answers.
    for (id, frames) in [("boxes", 40), ("maps", 12)] {
        let (status, body) = s.curl(&[&format!("/v1/sessions/{id}/recording"), "-X", "DELETE"]);
        assert_eq!(status, 200, "{body}\n{}", s.log());
        let info = json_of(&body);
        assert_eq!(info["frames_recorded"], frames, "{body}");
        assert_eq!(info["frames_dropped"], 0, "{body}");
        assert_eq!(info["finished"], true, "{body}");
    }
    let (status, body) = s.curl(&["/v1/sessions/boxes/recording", "-X", "DELETE"]);
    assert_eq!(status, 404, "{body}");
    assert_eq!(json_of(&body)["error"]["code"], "not_recording");

    let file = rec.join("boxes.mcap");
    let read = python_read(&bin, &file);
    assert_eq!(read["complete"], true, "{read}");
    assert_eq!(
        update_sequences(&read),
        (1..=40).collect::<Vec<_>>(),
        "one update a frame"
    );
    assert_eq!(sequences(&read["frames"]), (1..=40).collect::<Vec<_>>());
    let prefix = "tracker/@v1/default/sessions/boxes";
    assert_eq!(
        read["schemas"][format!("{prefix}/out/tracks")],
        "tracker.v1.TrackUpdate"
    );
    assert_eq!(
        read["schemas"][format!("{prefix}/in/frames")],
        "tracker.v1.Frame"
    );
    let meta = &read["metadata"]["tracker.session"];
    assert_eq!(meta["id"], "boxes", "{read}");
    assert_eq!(meta["mode"], "particle");
    assert_eq!(meta["seed"], "7");
    assert_eq!(meta["resumed"], "false");
    assert_eq!(
        read["metadata"]["tracker.recording_end"]["frames_recorded"],
        "40"
    );
    assert!(
        read["updates"]
            .as_array()
            .unwrap()
            .iter()
            .any(|u| u[1].as_u64().unwrap() > 0),
        "tracks were recorded: {read}"
    );
    let maps = python_read(&bin, &rec.join("maps.mcap"));
    assert_eq!(update_sequences(&maps), (1..=12).collect::<Vec<_>>());
    assert_eq!(
        sequences(&maps["uncertainty"]),
        (1..=12).collect::<Vec<_>>()
    );

    // Replays equal the exports, byte for byte.
    let out = s.dir.path().join("replayed");
    for id in ["boxes", "maps"] {
        let (ok, stdout, stderr) = replay(&rec.join(format!("{id}.mcap")), &out);
        assert!(ok, "{stderr}");
        assert!(
            stdout.contains("updates differing from the recorded ones: 0"),
            "{stdout}"
        );
        let replayed = std::fs::read_to_string(out.join(format!("{id}.txt"))).unwrap();
        let exported = export(&s, id);
        assert!(!exported.is_empty());
        assert_eq!(replayed, exported, "{id}: replay = export");
    }

    // Started again mid-session: a new file (the old one stays), carrying the snapshot.
    let (status, body) = s.curl(&["/v1/sessions/boxes/recording", "-X", "POST"]);
    assert_eq!(status, 201, "{body}\n{}", s.log());
    assert!(
        json_of(&body)["path"]
            .as_str()
            .unwrap()
            .ends_with("boxes-2.mcap"),
        "{body}"
    );
    for k in 41..=60 {
        send(&s, "boxes", &boxes_frame(k));
    }
    let (status, body) = s.curl(&["/v1/sessions/boxes/recording", "-X", "DELETE"]);
    assert_eq!(status, 200, "{body}");
    assert_eq!(json_of(&body)["frames_recorded"], 20, "{body}");
    let second = rec.join("boxes-2.mcap");
    let read = python_read(&bin, &second);
    assert_eq!(update_sequences(&read), (41..=60).collect::<Vec<_>>());
    assert_eq!(read["metadata"]["tracker.session"]["resumed"], "true");
    assert_eq!(read["attachments"], json!(["tracker.snapshot"]));
    let (ok, stdout, stderr) = replay(&second, &out);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("updates differing from the recorded ones: 0"),
        "{stdout}"
    );
    let replayed = std::fs::read_to_string(out.join("boxes.txt")).unwrap();
    assert_eq!(
        replayed,
        export(&s, "boxes"),
        "mid-session recording: replay = export"
    );
    assert!(
        std::fs::metadata(&file).unwrap().len() > 0,
        "the first file stays"
    );
}

#[test]
fn recordings_over_http_need_a_record_folder_and_name_their_errors() {
    let s = Served::start(&[], &[], Log::File);
    create(&s, json!({"id": "a"}));
    let (status, body) = s.curl(&["/v1/sessions/a/recording", "-X", "POST"]);
    assert_eq!(status, 409, "{body}");
    assert_eq!(json_of(&body)["error"]["code"], "recording_unavailable");
    let (status, body) = s.curl(&["/v1/sessions/nobody/recording", "-X", "DELETE"]);
    assert!(status == 409 || status == 404, "{status} {body}");

    // Only on request: nothing is recorded until the POST.
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("service.toml");
    std::fs::write(&config, "[record]\ndir = \"rec\"\nevery_session = false\n").unwrap();
    let s = Served::start(&["--config", config.to_str().unwrap()], &[], Log::File);
    create(&s, json!({"id": "b"}));
    send(&s, "b", &boxes_frame(1));
    let rec = dir.path().join("rec");
    assert_eq!(
        std::fs::read_dir(&rec).unwrap().count(),
        0,
        "nothing before the POST"
    );
    let (status, body) = s.curl(&["/v1/sessions/b/recording", "-X", "DELETE"]);
    assert_eq!(status, 404, "{body}");
    assert_eq!(json_of(&body)["error"]["code"], "not_recording");
    let (status, body) = s.curl(&["/v1/sessions/nobody/recording", "-X", "POST"]);
    assert_eq!(status, 404, "{body}");
    assert_eq!(json_of(&body)["error"]["code"], "unknown_session");
    let (status, body) = s.curl(&["/v1/sessions/b/recording", "-X", "POST"]);
    assert_eq!(status, 201, "{body}");
    for k in 2..=5 {
        send(&s, "b", &boxes_frame(k));
    }
    // A graceful stop finishes the file.
    let (status, _, log) = s.terminate(Duration::from_secs(20));
    assert!(status.success(), "{log}");
    let out = dir.path().join("out");
    let (ok, stdout, stderr) = replay(&rec.join("b.mcap"), &out);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("4 frames"), "{stdout}");
    assert!(!stderr.contains("warning"), "a finished file: {stderr}");
}

#[test]
fn a_killed_service_leaves_a_recording_read_to_its_last_chunk() {
    let bin = clients_bin("a_killed_service_leaves_a_recording_read_to_its_last_chunk");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("service.toml");
    std::fs::write(&config, "[record]\ndir = \"rec\"\nchunk_interval_s = 0.2\n").unwrap();
    let s = Served::start(&["--config", config.to_str().unwrap()], &[], Log::File);
    create(&s, json!({"id": "k", "mode": "particle", "seed": 1}));
    for k in 1..=30 {
        send(&s, "k", &boxes_frame(k));
    }
    let exported = export(&s, "k");
    // Past a chunk interval: frames 1-30 are in finished chunks.
    std::thread::sleep(Duration::from_millis(800));
    for k in 31..=34 {
        send(&s, "k", &boxes_frame(k));
    }
    let kill = Command::new("kill")
        .args(["-KILL", &s.pid().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    std::thread::sleep(Duration::from_millis(300));
    let file = dir.path().join("rec/k.mcap");
    let out = dir.path().join("out");
    let (ok, stdout, stderr) = replay(&file, &out);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("warning"), "the cut is reported: {stderr}");
    let replayed = std::fs::read_to_string(out.join("k.txt")).unwrap();
    assert_eq!(
        lines_up_to(&replayed, 30),
        exported,
        "frames 1-30: replay = export"
    );
    assert!(
        stdout.contains("updates differing from the recorded ones: 0"),
        "{stdout}"
    );
    if let Some(bin) = bin {
        let read = python_read(&bin, &file);
        assert_eq!(read["complete"], false, "{read}");
        let got = update_sequences(&read);
        assert!(
            got.len() >= 30,
            "the Python reader reads the whole chunks: {read}"
        );
        assert_eq!(got, (1..=got.len() as u64).collect::<Vec<_>>());
        assert_eq!(read["metadata"]["tracker.session"]["id"], "k");
    }
}

#[test]
fn a_recording_cut_anywhere_replays_its_whole_chunks_without_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("service.toml");
    // Short chunks: many cut points fall between and inside them.
    std::fs::write(
        &config,
        "[record]\ndir = \"rec\"\nchunk_interval_s = 0.05\n",
    )
    .unwrap();
    let s = Served::start(&["--config", config.to_str().unwrap()], &[], Log::File);
    create(&s, json!({"id": "c", "mode": "particle", "seed": 2}));
    for k in 1..=40 {
        send(&s, "c", &boxes_frame(k));
        if k % 5 == 0 {
            std::thread::sleep(Duration::from_millis(120));
        }
    }
    let exported = export(&s, "c");
    let (status, body) = s.curl(&["/v1/sessions/c/recording", "-X", "DELETE"]);
    assert_eq!(status, 200, "{body}");
    let whole = std::fs::read(dir.path().join("rec/c.mcap")).unwrap();
    let all = tracker::formats::mcap::read(&whole).unwrap();
    assert!(all.chunks >= 5, "{} chunks", all.chunks);
    assert_eq!(all.damage, None);

    let cut_file = dir.path().join("cut/c.mcap");
    std::fs::create_dir_all(cut_file.parent().unwrap()).unwrap();
    let out = dir.path().join("out");
    let mut last_frames = 0;
    let cuts: Vec<usize> = (1..=24).map(|i| whole.len() * i / 25).collect();
    for cut in cuts {
        // The library reader: only whole chunks, never more with less.
        let r = tracker::formats::mcap::read(&whole[..cut]).unwrap();
        // A cut in the summary (after the data end) loses nothing.
        let whole_data = r.messages.len() == all.messages.len();
        assert!(r.damage.is_some() || whole_data, "cut at {cut}");
        assert!(r.messages.len() <= all.messages.len());
        assert_eq!(
            r.messages[..],
            all.messages[..r.messages.len()],
            "cut at {cut}"
        );
        // The binary: a warning and the frames of the whole chunks, or a clear error when
        // the cut comes before the session's description.
        std::fs::write(&cut_file, &whole[..cut]).unwrap();
        let _ = std::fs::remove_file(out.join("c.txt"));
        let (ok, stdout, stderr) = replay(&cut_file, &out);
        if !ok {
            assert!(stderr.contains("tracker.session"), "cut at {cut}: {stderr}");
            assert_eq!(
                last_frames, 0,
                "cut at {cut}: a longer file fails after a shorter read"
            );
            continue;
        }
        assert!(
            stderr.contains("warning") || whole_data,
            "cut at {cut}: {stderr}"
        );
        let frames: u64 = stdout
            .split_whitespace()
            .zip(stdout.split_whitespace().skip(1))
            .find(|(_, w)| *w == "frames,")
            .and_then(|(n, _)| n.parse().ok())
            .unwrap_or_else(|| panic!("{stdout}"));
        assert!(frames >= last_frames, "cut at {cut}");
        last_frames = frames;
        let replayed = std::fs::read_to_string(out.join("c.txt")).unwrap();
        assert_eq!(
            replayed,
            lines_up_to(&exported, frames),
            "cut at {cut}: a prefix of the export"
        );
    }
    assert!(last_frames > 0, "some cut kept frames");
    // Not an MCAP file at all: a clear error.
    std::fs::write(&cut_file, b"not a recording").unwrap();
    let (ok, _, stderr) = replay(&cut_file, &out);
    assert!(!ok);
    assert!(stderr.contains("not an MCAP file"), "{stderr}");
}

#[test]
fn tracker_record_records_a_session_from_outside_raw_bytes_included() {
    let Some(bin) = clients_bin("tracker_record_records_a_session_from_outside_raw_bytes_included")
    else {
        return;
    };
    let s = Served::start(&[], &[], Log::File);
    let file: PathBuf = s.dir.path().join("outside.mcap");
    let mut recorder = Command::new(env!("CARGO_BIN_EXE_tracker"))
        .args(["record", "--zenoh", &format!("tcp/127.0.0.1:{}", s.zenoh)])
        .args(["--key", "tracker/@v1/default/sessions/ext/**", "--output"])
        .arg(&file)
        .args(["--duration-s", "8"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Let the recorder join the service's Zenoh peer.
    std::thread::sleep(Duration::from_millis(2500));
    create(&s, json!({"id": "ext", "mode": "particle"}));
    for k in 1..=10 {
        send(&s, "ext", &boxes_frame(k));
    }
    // Bytes that are no frame, on the frames key, from another Zenoh peer (the Python one).
    let script = common::served::PYTHON_ZENOH_PEER.to_string()
        + r#"
time.sleep(0.5)
session.put("tracker/@v1/default/sessions/ext/in/frames", b"\xff\xff\xff", encoding=zenoh.Encoding.APPLICATION_PROTOBUF)
time.sleep(0.5)
session.close()
"#;
    let out = Command::new(bin.join("python"))
        .args(["-c", &script, &format!("tcp/127.0.0.1:{}", s.zenoh)])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let started = Instant::now();
    let status = loop {
        if let Some(status) = recorder.try_wait().unwrap() {
            break status;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "tracker record does not stop"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let output = recorder.wait_with_output().unwrap();
    assert!(
        status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let read = python_read(&bin, &file);
    assert_eq!(read["complete"], true, "{read}");
    assert_eq!(
        update_sequences(&read),
        (1..=10).collect::<Vec<_>>(),
        "{read}"
    );
    assert_eq!(
        read["raw"]["tracker/@v1/default/sessions/ext/in/frames"], 1,
        "the undecodable sample is kept raw: {read}"
    );
    assert_eq!(
        read["metadata"]["tracker.recorder"]["key"],
        "tracker/@v1/default/sessions/ext/**"
    );
}
