//! The ground-station page (`GET /`) in a real browser: Debian's headless Chromium, driven
//! over WebDriver (chromedriver, the `fantoccini` client) while frames arrive at the real
//! binary. The page's track table must say what `GET /v1/sessions/{id}/tracks` says, a camera
//! session must show its frame and uncertainty map, a click must select a session, and the
//! page must carry on by itself after the service restarts. Screenshots go to
//! `$CARGO_TARGET_TMPDIR/ground-station/`.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::net::free_port;
use common::served::{Log, Served};
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

/// Chromium and chromedriver: `TRACKER_CHROMIUM` / `TRACKER_CHROMEDRIVER` (tools/setup_browser.sh,
/// which scripts/test.sh runs), else Debian's paths. Missing under CI fails the test; elsewhere
/// it is skipped with a message.
fn browser(test: &str) -> Option<(PathBuf, PathBuf)> {
    let path = |var: &str, default: &str| {
        std::env::var_os(var).map_or_else(|| PathBuf::from(default), PathBuf::from)
    };
    let chromium = path("TRACKER_CHROMIUM", "/usr/bin/chromium");
    let driver = path("TRACKER_CHROMEDRIVER", "/usr/bin/chromedriver");
    if chromium.exists() && driver.exists() {
        return Some((chromium, driver));
    }
    if std::env::var_os("CI").is_some() {
        panic!("{test}: no Chromium at {chromium:?} or chromedriver at {driver:?}; run tools/setup_browser.sh");
    }
    eprintln!("SKIPPED {test}: no Chromium/chromedriver (run tools/setup_browser.sh)");
    None
}

/// chromedriver as a child, killed with the test.
struct Driver {
    child: Child,
    port: u16,
}

impl Driver {
    fn start(path: &Path) -> Driver {
        let port = free_port();
        let child = Command::new(path)
            .arg(format!("--port={port}"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        Driver { child, port }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn open_browser(chromium: &Path, driver: &Driver, profile: &Path) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": chromium,
            // As FINDINGS says: without the background-networking flags Chromium keeps trying
            // hosts this closed network refuses.
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                     "--no-first-run", "--disable-background-networking",
                     "--disable-component-update", "--disable-sync",
                     format!("--user-data-dir={}", profile.display()),
                     "--window-size=1400,1000"],
        }),
    );
    let started = Instant::now();
    loop {
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        match ClientBuilder::new(connector)
            .capabilities(caps.clone())
            .connect(&format!("http://127.0.0.1:{}", driver.port))
            .await
        {
            Ok(client) => return client,
            Err(e) if started.elapsed() < Duration::from_secs(30) => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("no WebDriver session after 30 s: {e}"),
        }
    }
}

/// Polls `script` (a function body returning JSON) in the page until `ready` holds for its
/// result, for at most `limit`; returns the last result.
async fn wait_for(
    client: &Client,
    script: &str,
    limit: Duration,
    what: &str,
    ready: impl Fn(&Value) -> bool,
) -> Value {
    let started = Instant::now();
    loop {
        let value = client.execute(script, vec![]).await.expect("script runs");
        if ready(&value) {
            return value;
        }
        assert!(
            started.elapsed() < limit,
            "{what}: not after {limit:?}; the page shows {value}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The page's track table: its sequence number and rows as the page shows them.
const TABLE: &str = r##"
    const table = document.getElementById("tracks");
    return {
      sequence: Number(table.dataset.sequence || 0),
      rows: [...table.tBodies[0].rows].map((r) => ({
        id: Number(r.dataset.trackId), class_id: r.dataset.classId,
        existence: Number(r.dataset.existence), cells: [...r.cells].map((c) => c.textContent),
      })),
      status: document.getElementById("status").dataset.state,
      drawn: document.querySelectorAll("#drawing g[data-track-id]").length,
      ellipses: document.querySelectorAll("#drawing ellipse").length,
    };"##;

/// Sends frames to a session from a thread until stopped: (sent so far, stop).
struct Feeder {
    sent: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Feeder {
    /// Frames `first..` to `session`, each made by `body(k)` (content type `kind`), about 20 a
    /// second, at most `limit` frames.
    fn start(
        url: String,
        kind: &'static str,
        first: u64,
        limit: u64,
        body: impl Fn(u64) -> Vec<u8> + Send + 'static,
    ) -> Feeder {
        let sent = Arc::new(AtomicU64::new(first - 1));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st) = (sent.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let file = tempfile::NamedTempFile::new().unwrap();
            for k in first..first + limit {
                if st.load(Ordering::SeqCst) {
                    break;
                }
                std::fs::write(file.path(), body(k)).unwrap();
                let out = Command::new("curl")
                    .args([
                        "-s",
                        "--max-time",
                        "20",
                        "-o",
                        "/dev/null",
                        "-w",
                        "%{http_code}",
                    ])
                    .args(["-X", "POST", "-H", &format!("content-type: {kind}")])
                    .arg("--data-binary")
                    .arg(format!("@{}", file.path().display()))
                    .arg(&url)
                    .output()
                    .unwrap();
                let status = String::from_utf8_lossy(&out.stdout).into_owned();
                if status == "000" {
                    // The service is away (restarting): try the same frame again.
                    std::thread::sleep(Duration::from_millis(200));
                    continue;
                }
                assert!(status.starts_with('2'), "frame {k}: HTTP {status}");
                s.store(k, Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        Feeder {
            sent,
            stop,
            thread: Some(thread),
        }
    }

    /// Stops and returns the last frame sent.
    fn finish(mut self) -> u64 {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().expect("the feeder does not panic");
        }
        self.sent.load(Ordering::SeqCst)
    }
}

/// Frame `k` of three cars driving across a 640 × 360 view.
fn boxes_frame(k: u64) -> Vec<u8> {
    let f = k as f64;
    let cars = [
        (100.0, 150.0, 4.0),
        (500.0, 220.0, -3.0),
        (300.0, 90.0, 2.0),
    ];
    let detections: Vec<Value> = cars
        .iter()
        .enumerate()
        .map(|(i, &(x, y, vx))| {
            json!({"bbox": {"center_x": x + vx * f, "center_y": y + 4.0 * (f / 5.0 + i as f64).sin(),
                            "size_x": 60.0 + 10.0 * i as f64, "size_y": 40.0},
                   "score": 4.0, "class_id": "car"})
        })
        .collect();
    json!({"sequence": k, "timestamp_ns": k * 50_000_000, "detections": detections})
        .to_string()
        .into_bytes()
}

/// A track as the table shows it: id, class, existence, (x, y, w, h).
type Row = (u64, String, f64, [f64; 4]);

/// The tracks of `GET /tracks` as the table shows them, with the update's sequence number.
fn tracks_of(served: &Served, session: &str) -> (u64, Vec<Row>) {
    let (status, body) = served.curl(&[&format!("/v1/sessions/{session}/tracks")]);
    assert_eq!(status, 200, "{body}");
    let update: Value = serde_json::from_str(&body).unwrap();
    let mut tracks: Vec<_> = update["tracks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            let b = &t["bbox"];
            let (w, h) = (b["size_x"].as_f64().unwrap(), b["size_y"].as_f64().unwrap());
            (
                t["id"].as_u64().unwrap(),
                t["class_id"].as_str().unwrap().to_string(),
                t["existence_probability"].as_f64().unwrap(),
                [
                    b["center_x"].as_f64().unwrap() - w / 2.0,
                    b["center_y"].as_f64().unwrap() - h / 2.0,
                    w,
                    h,
                ],
            )
        })
        .collect();
    tracks.sort_by_key(|t| t.0);
    (update["sequence"].as_u64().unwrap(), tracks)
}

/// The page's table equals `GET /tracks` (waits until the page shows `sequence`).
async fn table_matches_api(client: &Client, served: &Served, session: &str, sequence: u64) {
    let shown = wait_for(
        client,
        TABLE,
        Duration::from_secs(20),
        &format!("{session}: the table at frame {sequence}"),
        |v| v["sequence"].as_u64() == Some(sequence),
    )
    .await;
    let (api_sequence, api) = tracks_of(served, session);
    assert_eq!(api_sequence, sequence);
    let mut rows: Vec<&Value> = shown["rows"].as_array().unwrap().iter().collect();
    rows.sort_by_key(|r| r["id"].as_u64());
    assert_eq!(
        rows.iter()
            .map(|r| r["id"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        api.iter().map(|t| t.0).collect::<Vec<_>>(),
        "{session}: one row per track, by id"
    );
    assert!(!api.is_empty(), "{session}: the scene has tracks");
    for (row, (id, class, existence, xywh)) in rows.iter().zip(&api) {
        assert_eq!(row["class_id"].as_str(), Some(class.as_str()), "track {id}");
        assert_eq!(row["existence"].as_f64(), Some(*existence), "track {id}");
        let cells: Vec<f64> = row["cells"].as_array().unwrap()[3..7]
            .iter()
            .map(|c| c.as_str().unwrap().parse().unwrap())
            .collect();
        for (shown, want) in cells.iter().zip(xywh) {
            assert!(
                (shown - want).abs() <= 0.051,
                "track {id}: {cells:?} vs {xywh:?}"
            );
        }
    }
    assert_eq!(
        shown["drawn"].as_u64(),
        Some(api.len() as u64),
        "a box per track"
    );
}

async fn screenshot(client: &Client, name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ground-station");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, client.screenshot().await.expect("a screenshot")).unwrap();
    eprintln!("ground-station screenshot: {}", path.display());
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_shows_what_the_api_says_live_and_carries_on_after_a_restart() {
    let test = "the_page_shows_what_the_api_says_live_and_carries_on_after_a_restart";
    let Some((chromium, driver_path)) = browser(test) else {
        return;
    };
    let state = tempfile::tempdir().unwrap();
    let state_dir = state.path().join("state");
    let state_arg = state_dir.to_str().unwrap();
    let served = Served::start(&["--state-dir", state_arg], &[], Log::File);
    let (http, zenoh) = (served.http, served.zenoh);
    for spec in [
        json!({"id": "gs-boxes", "mode": "particle", "seed": 7}),
        json!({"id": "gs-camera", "mode": "occupancy", "seed": 8}),
    ] {
        served.create(&spec);
    }

    let driver = Driver::start(&driver_path);
    let client = open_browser(&chromium, &driver, &state.path().join("profile")).await;

    // A boxes session, live: the table follows the frames, and at rest equals GET /tracks.
    let feeder = Feeder::start(
        served.url("/v1/sessions/gs-boxes/frames"),
        "application/json",
        1,
        400,
        boxes_frame,
    );
    client
        .goto(&served.url("/?session=gs-boxes"))
        .await
        .expect("the page opens");
    let live = wait_for(
        &client,
        TABLE,
        Duration::from_secs(30),
        "tracks while frames arrive",
        |v| v["sequence"].as_u64() >= Some(15) && v["rows"].as_array().unwrap().len() == 3,
    )
    .await;
    assert_eq!(live["status"], "live");
    assert_eq!(
        live["ellipses"].as_u64(),
        Some(3),
        "a covariance ellipse per track"
    );
    let last = feeder.finish();
    table_matches_api(&client, &served, "gs-boxes", last).await;
    let sessions = client
        .execute(
            "return [...document.querySelectorAll('#sessions li')].map((li) => li.dataset.sessionId + ' ' + li.textContent)",
            vec![],
        )
        .await
        .unwrap();
    let listed = sessions.to_string();
    assert!(
        listed.contains("gs-boxes") && listed.contains("particle") && listed.contains("gs-camera"),
        "{listed}"
    );
    screenshot(&client, "boxes.png").await;

    // A click selects the camera session: its frame, the uncertainty overlay and its tracks.
    let scene =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/scene_1.png"))
            .unwrap();
    let camera = move |k: u64| {
        let _ = k;
        scene.clone()
    };
    let feeder = Feeder::start(
        served.url("/v1/sessions/gs-camera/frames"),
        "image/png",
        1,
        400,
        camera.clone(),
    );
    client
        .find(Locator::Css("#sessions li[data-session-id='gs-camera']"))
        .await
        .expect("the camera session is listed")
        .click()
        .await
        .unwrap();
    let images = r#"
        const frame = document.getElementById("frame");
        const map = document.getElementById("uncertainty");
        return { url: location.search, frame: frame.hidden ? 0 : frame.naturalWidth,
                 map: map.hidden ? 0 : map.naturalWidth,
                 sequence: Number(document.getElementById("tracks").dataset.sequence || 0) };"#;
    let shown = wait_for(
        &client,
        images,
        Duration::from_secs(30),
        "the camera frame and its uncertainty map",
        |v| v["frame"] == 320 && v["map"] == 320 && v["sequence"].as_u64() >= Some(5),
    )
    .await;
    assert_eq!(
        shown["url"], "?session=gs-camera",
        "the URL names the selection"
    );
    let last = feeder.finish();
    table_matches_api(&client, &served, "gs-camera", last).await;
    screenshot(&client, "camera.png").await;

    // The service restarts on its state dir; the page, left open, picks up the new frames.
    let (status, _, log) = served.terminate(Duration::from_secs(20));
    assert!(status.success(), "{log}");
    let served = Served::start_at(http, zenoh, &["--state-dir", state_arg], &[], Log::File);
    let feeder = Feeder::start(
        served.url("/v1/sessions/gs-camera/frames"),
        "image/png",
        last + 1,
        400,
        camera,
    );
    let after = wait_for(
        &client,
        TABLE,
        Duration::from_secs(30),
        "frames after the restart",
        |v| v["sequence"].as_u64() >= Some(last + 5) && v["status"] == "live",
    )
    .await;
    assert!(!after["rows"].as_array().unwrap().is_empty());
    let last = feeder.finish();
    table_matches_api(&client, &served, "gs-camera", last).await;
    screenshot(&client, "after-restart.png").await;
    client.close().await.unwrap();
}

/// What the page reads besides the stream, over curl: the latest image exactly as sent (a
/// JPEG too), none for a boxes session, the page's files from the binary, and errors as the
/// API's error bodies.
#[test]
fn the_latest_image_comes_back_as_sent_and_the_page_is_served_from_the_binary() {
    let served = Served::start(&[], &[], Log::File);
    for spec in [
        json!({"id": "cam", "mode": "occupancy"}),
        json!({"id": "boxes", "mode": "particle"}),
    ] {
        served.create(&spec);
    }
    let (status, _) = served.curl(&["/v1/sessions/cam/image"]);
    assert_eq!(status, 204, "no image before the first frame");

    let dir = tempfile::tempdir().unwrap();
    let png =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/scene_2.png"))
            .unwrap();
    let jpeg = {
        let image = ::image::load_from_memory(&png).unwrap().to_rgb8();
        let mut bytes = Vec::new();
        ::image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode_image(&image)
            .unwrap();
        bytes
    };
    for (k, (kind, bytes)) in [("image/png", &png), ("image/jpeg", &jpeg)]
        .iter()
        .enumerate()
    {
        let (status, body) = served.post("/v1/sessions/cam/frames?wait=true", kind, bytes);
        assert_eq!(status, 200, "{body}");
        let out = dir.path().join(format!("got-{k}"));
        let headers = dir.path().join(format!("headers-{k}"));
        let fetched = Command::new("curl")
            .args(["-s", "--fail", "--max-time", "20", "-D"])
            .arg(&headers)
            .arg("-o")
            .arg(&out)
            .arg(served.url("/v1/sessions/cam/image"))
            .status()
            .unwrap();
        assert!(fetched.success());
        assert_eq!(
            &std::fs::read(&out).unwrap(),
            *bytes,
            "{kind}: the bytes as sent"
        );
        let headers = std::fs::read_to_string(&headers)
            .unwrap()
            .to_ascii_lowercase();
        assert!(
            headers.contains(&format!("content-type: {kind}")),
            "{headers}"
        );
        assert!(
            headers.contains(&format!("x-sequence: {}", k + 1)),
            "{headers}"
        );
    }
    let (status, body) = served.post(
        "/v1/sessions/boxes/frames?wait=true",
        "application/json",
        &boxes_frame(1),
    );
    assert_eq!(status, 200, "{body}");
    assert_eq!(
        served.curl(&["/v1/sessions/boxes/image"]).0,
        204,
        "boxes have no image"
    );
    let (status, body) = served.curl(&["/v1/sessions/nobody/image"]);
    assert_eq!(status, 404);
    assert!(body.contains("unknown_session"), "{body}");

    let (status, page) = served.curl(&["/"]);
    assert_eq!(status, 200);
    assert!(
        page.contains("<script type=\"module\" src=\"/ui/app.js\">"),
        "{page}"
    );
    for file in ["/ui/app.js", "/ui/style.css", "/ui/index.html"] {
        let (status, body) = served.curl(&[file]);
        assert_eq!(status, 200, "{file}");
        assert!(body.len() > 500, "{file}");
    }
    let (status, body) = served.curl(&["/ui/../Cargo.toml"]);
    assert_eq!(status, 404, "{body}");
    let (status, body) = served.curl(&["/ui/missing.js"]);
    assert_eq!(status, 404);
    assert!(body.contains("\"code\":\"not_found\""), "{body}");
}
