//! The service as its own process: `tracker serve` started like a user starts it, a Zenoh
//! peer in this test process exchanging frames and tracks with it, `tracker healthcheck`, and
//! a graceful stop on SIGTERM that takes its liveliness token away. Every wait has a timeout.

mod common;

use std::process::Stdio;
use std::time::{Duration, Instant};

use common::net::{free_port, t, zenoh_peer, T};
use prost::Message;
use tracker::wire::pb;

fn frame(sequence: u64) -> pb::Frame {
    pb::Frame {
        session: String::new(),
        sequence: Some(sequence),
        timestamp_ns: Some(sequence * 100_000_000),
        payload: Some(pb::frame::Payload::Detections(pb::DetectionSet {
            detections: vec![pb::Detection {
                bbox: Some(pb::BoundingBox2D {
                    center_x: 300.0 + 5.0 * sequence as f64,
                    center_y: 200.0,
                    size_x: 90.0,
                    size_y: 60.0,
                }),
                class_id: "aircraft".into(),
                score: 4.0,
                covariance: vec![4.0, 4.0, 9.0, 9.0],
            }],
        })),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_service_process_serves_zenoh_and_stops_on_sigterm() {
    let (http, zport) = (free_port(), free_port());
    let endpoint = format!("tcp/127.0.0.1:{zport}");
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_tracker"))
        .args([
            "serve",
            "--http",
            &format!("127.0.0.1:{http}"),
            "--zenoh-listen",
            &endpoint,
            "--platform",
            "taxi_1",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    // Ready when `tracker healthcheck` says so.
    let ready = format!("http://127.0.0.1:{http}/readyz");
    let started = Instant::now();
    loop {
        let out = common::run(&["healthcheck", "--url", &ready, "--timeout-s", "1"]);
        if out.status.success() {
            break;
        }
        assert!(started.elapsed() < T, "not ready: {}", common::stderr(&out));
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let z = zenoh_peer(&endpoint).await;
    let tracks = t(z.declare_subscriber("tracker/@v1/taxi_1/sessions/lead/out/tracks"))
        .await
        .unwrap();
    let token = t(z.liveliness().get("tracker/@v1/taxi_1/replicas/*"))
        .await
        .unwrap();
    assert!(
        t(token.recv_async()).await.is_ok(),
        "the service's liveliness token"
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    for k in 1..=10 {
        t(z.put(
            "tracker/@v1/taxi_1/sessions/lead/in/frames",
            frame(k).encode_to_vec(),
        )
        .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF))
        .await
        .unwrap();
    }
    let mut last = pb::TrackUpdate::default();
    while last.sequence < 10 {
        let sample = t(tracks.recv_async()).await.unwrap();
        last = pb::TrackUpdate::decode(sample.payload().to_bytes().as_ref()).unwrap();
    }
    assert_eq!(last.tracks.len(), 1, "{last:?}");
    assert_eq!(last.tracks[0].class_id, "aircraft");
    assert_eq!(last.mode, pb::Mode::Particle as i32);

    // SIGTERM: a clean exit, and the token goes.
    let pid = child.id().unwrap().to_string();
    let kill = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(kill.success());
    let status = t(child.wait()).await.unwrap();
    assert!(status.success(), "exit status {status}");
    let mut log = String::new();
    if let Some(mut e) = child.stderr.take() {
        use tokio::io::AsyncReadExt;
        t(e.read_to_string(&mut log)).await.unwrap();
    }
    assert!(
        log.contains("shutting down") && log.contains("stopped"),
        "{log}"
    );
    let gone = t(async {
        loop {
            let replies = t(z.liveliness().get("tracker/@v1/taxi_1/replicas/*"))
                .await
                .unwrap();
            if t(replies.recv_async()).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    gone.await;
    let out = common::run(&["healthcheck", "--url", &ready, "--timeout-s", "1"]);
    assert!(!out.status.success());
    t(z.close()).await.unwrap();
}

/// `tracker router` as the Zenoh router, `tracker serve` as its client, and `tracker load`
/// through it: the topology of deploy/compose.yaml, on loopback.
#[test]
fn a_service_in_client_mode_works_through_tracker_router() {
    let (http, zport) = (free_port(), free_port());
    let endpoint = format!("tcp/127.0.0.1:{zport}");
    let mut router = std::process::Command::new(env!("CARGO_BIN_EXE_tracker"))
        .args(["router", "--listen", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // A Zenoh client gives up at once on a router that does not answer yet (the deploy configs
    // retry for 30 s): start the service once the router listens.
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", zport)).is_err() {
        assert!(started.elapsed() < T, "the router never listened");
        std::thread::sleep(Duration::from_millis(50));
    }
    let log = tempfile::NamedTempFile::new().unwrap();
    let mut serve = std::process::Command::new(env!("CARGO_BIN_EXE_tracker"))
        .args(["serve", "--http", &format!("127.0.0.1:{http}")])
        .args(["--zenoh-mode", "client", "--zenoh-connect", &endpoint])
        .stdout(Stdio::null())
        .stderr(log.reopen().unwrap())
        .spawn()
        .unwrap();
    let ready = format!("http://127.0.0.1:{http}/readyz");
    while !common::run(&["healthcheck", "--url", &ready, "--timeout-s", "1"])
        .status
        .success()
    {
        if started.elapsed() > T {
            let _ = (serve.kill(), router.kill());
            panic!(
                "the service never got ready: {}",
                std::fs::read_to_string(log.path()).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = common::run(&[
        "load",
        "--sessions",
        "2",
        "--rate",
        "10",
        "--duration-s",
        "2",
        "--zenoh",
        &endpoint,
        "--http",
        &format!("127.0.0.1:{http}"),
        "--json",
    ]);
    let report: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("load report ({e}): {}", common::stderr(&out)));
    assert_eq!(report["frames_sent"], 40, "{report}");
    assert_eq!(report["updates_received"], 40, "{report}");
    assert_eq!(report["processed"], 40, "{report}");
    for child in [&mut serve, &mut router] {
        let pid = child.id().to_string();
        assert!(std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success());
        let status = child.wait().unwrap();
        assert!(status.success(), "exit status {status}");
    }
}
