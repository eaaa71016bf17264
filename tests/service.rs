//! The service over real loopback sockets: HTTP with a real client, SSE and WebSocket clients,
//! a Zenoh session of the test's own exchanging frames and tracks with the service, a table of
//! bad inputs, and the replay-equality check. Every await has a timeout.

mod common;

use std::path::Path;
use std::time::Duration;

use common::net::{free_port, t, zenoh_peer};
use prost::Message;
use serde_json::{json, Value};
use tracker::service::config::{self, Overrides};
use tracker::service::{self, RunningService};
use tracker::wire::message::{Frame, TrackUpdate};
use tracker::wire::pb;

/// A service on loopback (HTTP on a free port, Zenoh peer listening on another), with `extra`
/// appended to its config file.
async fn start(extra: &str) -> (RunningService, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let text = format!(
        "platform = \"test\"\n[http]\nlisten = \"127.0.0.1:0\"\n[zenoh]\nlisten = [\"{endpoint}\"]\n{extra}"
    );
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/test-service.toml");
    let settings = config::parse(&text, &path, Overrides::default()).unwrap();
    (t(service::start(settings)).await.unwrap(), endpoint)
}

fn url(s: &RunningService, path: &str) -> String {
    format!("http://{}{path}", s.http_addr)
}

fn boxes_frame(sequence: u64, x: f64) -> Value {
    json!({
        "sequence": sequence,
        "timestamp_ns": sequence * 100_000_000,
        "detections": [
            {"bbox": {"center_x": x, "center_y": 200.0, "size_x": 80.0, "size_y": 50.0}, "score": 4.0},
            {"bbox": {"center_x": 900.0, "center_y": 180.0, "size_x": 60.0, "size_y": 40.0}, "score": 3.0, "class_id": "pedestrian"}
        ]
    })
}

async fn post_json(client: &reqwest::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = t(client.post(url).json(body).send()).await.unwrap();
    let status = r.status().as_u16();
    let text = t(r.text()).await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn post_raw(client: &reqwest::Client, url: &str, kind: &str, body: Vec<u8>) -> (u16, Value) {
    let r = t(client
        .post(url)
        .header("content-type", kind)
        .body(body)
        .send())
    .await
    .unwrap();
    let status = r.status().as_u16();
    let text = t(r.text()).await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn metric(client: &reqwest::Client, s: &RunningService, line_start: &str) -> u64 {
    let text = t(t(client.get(url(s, "/metrics")).send())
        .await
        .unwrap()
        .text())
    .await
    .unwrap();
    text.lines()
        .filter(|l| l.starts_with(line_start))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<u64>().ok())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_sessions_frames_and_a_table_of_bad_inputs() {
    let (s, _) = start("[limits]\nmax_frame_bytes = 65536\nmax_detections = 50").await;
    let c = reqwest::Client::new();
    let (status, info) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"id": "cam", "seed": 7}),
    )
    .await;
    assert_eq!(status, 201, "{info}");
    assert_eq!(info["mode"], "particle");
    // Sessions draw from seed ^ fnv1a(id) (as replay does per sequence): this twin draws as "cam".
    // API seeds are int64 (below 2^63), so the twin's name is one whose hash shares cam's top bit.
    let fnv = tracker::core::rng::fnv1a;
    let twin = (0..)
        .map(|k| format!("twin{k}"))
        .find(|t| (fnv("cam") ^ fnv(t)) >> 63 == 0)
        .unwrap();
    let twin_seed = 7 ^ fnv("cam") ^ fnv(&twin);
    let (status, _) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"id": twin, "seed": twin_seed}),
    )
    .await;
    assert_eq!(status, 201);
    let (status, body) = post_json(&c, &url(&s, "/v1/sessions"), &json!({"id": "cam"})).await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (409, Some("session_exists"))
    );
    let frames = url(&s, "/v1/sessions/cam/frames?wait=true");
    let twin_frames = url(&s, &format!("/v1/sessions/{twin}/frames?wait=true"));
    for k in 1..=3 {
        for u in [&frames, &twin_frames] {
            let (status, body) = post_json(&c, u, &boxes_frame(k, 100.0 + 4.0 * k as f64)).await;
            assert_eq!(status, 200, "{body}");
        }
    }

    // Each bad input gets its status and code; none changes the session.
    let mut nan_box = boxes_frame(4, 120.0);
    nan_box["detections"][0]["bbox"]["size_x"] = json!(-3.0);
    let mut bad_cov = boxes_frame(4, 120.0);
    bad_cov["detections"][0]["covariance"] = json!([1.0, 2.0, 3.0]);
    let too_many = json!({"sequence": 4, "timestamp_ns": 400_000_000u64,
        "detections": vec![boxes_frame(4, 1.0)["detections"][0].clone(); 51]});
    let map_for_particle = json!({"sequence": 4, "timestamp_ns": 400_000_000u64,
        "occupancy": {"width": 2, "height": 1, "probability": [0.1, 0.2]}});
    let mut nan_pb =
        pb::Frame::from(&serde_json::from_value::<Frame>(boxes_frame(4, 120.0)).unwrap());
    if let Some(pb::frame::Payload::Detections(d)) = &mut nan_pb.payload {
        d.detections[0].bbox.as_mut().unwrap().center_x = f64::NAN;
    }
    let cases: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        ("malformed JSON", "application/json", b"{\"sequence\": 4,".to_vec(), 400, "malformed_frame"),
        ("malformed protobuf", "application/protobuf", vec![0xff, 0xff, 0xff], 400, "malformed_frame"),
        ("no payload", "application/json", br#"{"sequence": 4, "timestamp_ns": 1}"#.to_vec(), 400, "malformed_frame"),
        ("protobuf without payload", "application/protobuf",
            pb::Frame { sequence: Some(4), timestamp_ns: Some(400_000_000), ..Default::default() }.encode_to_vec(), 400, "missing_payload"),
        ("wrong content type", "text/csv", b"1,2,3".to_vec(), 415, "unsupported_media_type"),
        ("oversized body", "application/json", vec![b' '; 70_000], 413, "payload_too_large"),
        ("negative box", "application/json", nan_box.to_string().into_bytes(), 422, "invalid_detection"),
        ("NaN box (protobuf)", "application/protobuf", nan_pb.encode_to_vec(), 422, "invalid_detection"),
        ("bad covariance", "application/json", bad_cov.to_string().into_bytes(), 422, "invalid_detection"),
        ("too many detections", "application/json", too_many.to_string().into_bytes(), 422, "too_many_detections"),
        ("map for a particle session", "application/json", map_for_particle.to_string().into_bytes(), 422, "wrong_payload"),
        ("bare image without numbers that is no PNG", "image/png", vec![137, 80, 78, 71], 422, "invalid_image"),
        ("replayed sequence", "application/json", boxes_frame(3, 120.0).to_string().into_bytes(), 409, "sequence_conflict"),
        ("late sequence", "application/json", boxes_frame(1, 120.0).to_string().into_bytes(), 409, "sequence_conflict"),
        ("timestamp going back", "application/json",
            json!({"sequence": 9, "timestamp_ns": 5, "detections": []}).to_string().into_bytes(), 422, "timestamp_not_increasing"),
        ("session named otherwise in the body", "application/json",
            json!({"session": "other", "sequence": 9, "timestamp_ns": 900_000_000u64, "detections": []}).to_string().into_bytes(), 422, "session_mismatch"),
    ];
    let dropped_before = metric(&c, &s, "tracker_frames_dropped_total").await;
    for (what, kind, body, status, code) in &cases {
        let (got, answer) = post_raw(&c, &frames, kind, body.clone()).await;
        assert_eq!(got, *status, "{what}: {answer}");
        assert_eq!(answer["error"]["code"], *code, "{what}: {answer}");
        assert!(
            answer["error"]["message"]
                .as_str()
                .is_some_and(|m| !m.is_empty()),
            "{what}"
        );
    }
    let (status, body) = post_raw(
        &c,
        &format!("{frames}&sequence=9&timestamp_ns=900000000"),
        "image/png",
        vec![137, 80],
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (422, Some("invalid_image")),
        "{body}"
    );
    let (status, body) = post_json(&c, &url(&s, "/v1/sessions/nobody/tracks"), &json!({})).await;
    assert_eq!(status, 405, "{body}");
    let r = t(c.get(url(&s, "/v1/sessions/nobody/tracks")).send())
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let body: Value = t(r.json()).await.unwrap();
    assert_eq!(body["error"]["code"], "unknown_session");
    assert_eq!(
        metric(&c, &s, "tracker_frames_dropped_total").await - dropped_before,
        cases.len() as u64 + 1
    );

    // The session goes on exactly as its twin, which never saw the bad inputs.
    let (_, a) = post_json(&c, &frames, &boxes_frame(10, 140.0)).await;
    let (_, b) = post_json(&c, &twin_frames, &boxes_frame(10, 140.0)).await;
    let strip = |v: &Value| {
        let mut tracks = v["tracks"].clone();
        for t in tracks.as_array_mut().unwrap() {
            t.as_object_mut().unwrap().remove("object_id");
        }
        tracks
    };
    assert_eq!(strip(&a), strip(&b));
    let classes: Vec<&str> = a["tracks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["class_id"].as_str().unwrap())
        .collect();
    assert!(
        classes.contains(&"car") && classes.contains(&"pedestrian"),
        "{a}"
    );

    // Protobuf in, protobuf out.
    let frame: Frame = serde_json::from_value(boxes_frame(11, 144.0)).unwrap();
    let (status, _) = post_raw(
        &c,
        &url(&s, "/v1/sessions/cam/frames"),
        "application/protobuf",
        pb::Frame::from(&frame).encode_to_vec(),
    )
    .await;
    assert_eq!(status, 202);
    let bytes = loop {
        let r = t(c
            .get(url(&s, "/v1/sessions/cam/tracks"))
            .header("accept", "application/protobuf")
            .send())
        .await
        .unwrap();
        let bytes = t(r.bytes()).await.unwrap();
        let u = pb::TrackUpdate::decode(bytes.as_ref()).unwrap();
        if u.sequence == 11 {
            break u;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert_eq!(bytes.tracks.len(), 2);
    assert_eq!(bytes.tracks[0].object_id.len(), 16);

    // A JSON frame without a Content-Type is read as JSON (HTTP's unset type; Zenoh's is
    // protobuf); `zenoh/bytes`, Zenoh's name for unset, means nothing over HTTP.
    let unset = t(c
        .post(url(&s, "/v1/sessions/cam/frames?wait=true"))
        .body(boxes_frame(12, 148.0).to_string())
        .send())
    .await
    .unwrap();
    assert_eq!(unset.status().as_u16(), 200);
    let (status, body) = post_raw(
        &c,
        &url(&s, "/v1/sessions/cam/frames"),
        "zenoh/bytes",
        pb::Frame::from(&frame).encode_to_vec(),
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (415, Some("unsupported_media_type"))
    );

    // Sessions list, info, delete.
    let list: Value = t(t(c.get(url(&s, "/v1/sessions")).send())
        .await
        .unwrap()
        .json())
    .await
    .unwrap();
    assert_eq!(list.as_array().unwrap().len(), 2);
    let info: Value = t(t(c.get(url(&s, "/v1/sessions/cam")).send())
        .await
        .unwrap()
        .json())
    .await
    .unwrap();
    assert_eq!(info["frames_processed"], 6);
    assert_eq!(info["last_sequence"], 12);
    let r = t(c.delete(url(&s, "/v1/sessions/cam")).send())
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    let r = t(c.get(url(&s, "/v1/sessions/cam")).send()).await.unwrap();
    assert_eq!(r.status().as_u16(), 404);

    // Accounting: received = processed + dropped + queued.
    let received = metric(&c, &s, "tracker_frames_received_total").await;
    let processed = metric(&c, &s, "tracker_frames_processed_total").await;
    let dropped = metric(&c, &s, "tracker_frames_dropped_total").await;
    let queued = metric(&c, &s, "tracker_queued_frames").await;
    assert_eq!(received, processed + dropped + queued);
    assert_eq!(processed, 10);
    // OpenMetrics text, as its content type says.
    let r = t(c.get(url(&s, "/metrics")).send()).await.unwrap();
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("application/openmetrics-text; version=1.0.0"),
        "{:?}",
        r.headers()
    );
    let text = t(r.text()).await.unwrap();
    assert!(text.ends_with("# EOF\n"), "{text}");
    assert!(
        text.contains("# TYPE tracker_frames_dropped counter\n"),
        "{text}"
    );

    // Health, readiness, the OpenAPI document.
    assert_eq!(
        t(c.get(url(&s, "/healthz")).send())
            .await
            .unwrap()
            .status()
            .as_u16(),
        200
    );
    assert_eq!(
        t(c.get(url(&s, "/readyz")).send())
            .await
            .unwrap()
            .status()
            .as_u16(),
        200
    );
    let doc: Value = t(t(c.get(url(&s, "/openapi.json")).send())
        .await
        .unwrap()
        .json())
    .await
    .unwrap();
    assert!(doc["paths"]["/v1/sessions/{id}/frames"]["post"].is_object());
    assert!(t(s.shutdown()).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_can_be_refused_and_full_queues_reject() {
    let (s, _) = start("[sessions]\nauto_create = false\nmax_sessions = 1\nqueue_policy = \"reject\"\nqueue_frames = 1").await;
    let c = reqwest::Client::new();
    let (status, body) = post_json(
        &c,
        &url(&s, "/v1/sessions/ghost/frames"),
        &boxes_frame(1, 10.0),
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (404, Some("unknown_session"))
    );
    let (status, _) = post_json(&c, &url(&s, "/v1/sessions"), &json!({"id": "one"})).await;
    assert_eq!(status, 201);
    let (status, body) = post_json(&c, &url(&s, "/v1/sessions"), &json!({"id": "two"})).await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (429, Some("session_limit"))
    );
    let (status, body) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"mode": "particle", "config": {"survival": 3}}),
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (422, Some("invalid_config")),
        "{body}"
    );
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("survival"));
    let config = pb::SessionConfig {
        id: "pb".into(),
        mode: pb::Mode::Occupancy as i32,
        config_json: r#"{"gap_px": -1}"#.into(),
        seed: 1,
    };
    let (status, body) = post_raw(
        &c,
        &url(&s, "/v1/sessions"),
        "application/protobuf",
        config.encode_to_vec(),
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (422, Some("invalid_config")),
        "{body}"
    );
    let (status, body) = post_json(&c, &url(&s, "/v1/sessions"), &json!({"id": "a/b"})).await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (400, Some("invalid_session_id"))
    );
    // A burst larger than the queue: every frame is either accepted or refused with 429.
    let mut accepted = 0;
    let mut refused = 0;
    for k in 1..=200u64 {
        let (status, body) = post_json(
            &c,
            &url(&s, "/v1/sessions/one/frames"),
            &boxes_frame(k, 10.0 + k as f64),
        )
        .await;
        match status {
            202 => accepted += 1,
            429 => {
                assert_eq!(body["error"]["code"], "queue_full");
                refused += 1
            }
            other => panic!("{other}: {body}"),
        }
    }
    assert_eq!(accepted + refused, 200);
    assert!(t(s.shutdown()).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_frames_in_tracks_out_queries_and_drops() {
    // A queue long enough for the burst below (the overflow policy has its own test).
    let (s, endpoint) = start("[sessions]\nqueue_frames = 64").await;
    let z = zenoh_peer(&endpoint).await;
    let tracks = t(z.declare_subscriber("tracker/@v1/test/sessions/*/out/tracks"))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let frames_key = "tracker/@v1/test/sessions/taxi_front/in/frames";
    let publisher = t(z
        .declare_publisher(frames_key)
        .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF.with_schema("tracker.v1.Frame")))
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    for k in 1..=20u64 {
        let frame: Frame = serde_json::from_value(boxes_frame(k, 100.0 + 3.0 * k as f64)).unwrap();
        t(publisher.put(pb::Frame::from(&frame).encode_to_vec()))
            .await
            .unwrap();
    }
    let mut received = Vec::new();
    while received
        .last()
        .is_none_or(|u: &TrackUpdate| u.sequence < 20)
    {
        let sample = t(tracks.recv_async()).await.unwrap();
        assert!(
            sample
                .encoding()
                .to_string()
                .starts_with("application/protobuf"),
            "{}",
            sample.encoding()
        );
        assert!(sample
            .key_expr()
            .as_str()
            .ends_with("taxi_front/out/tracks"));
        let u = pb::TrackUpdate::decode(sample.payload().to_bytes().as_ref()).unwrap();
        received.push(TrackUpdate::try_from(u).unwrap());
    }
    assert_eq!(
        received.iter().map(|u| u.sequence).collect::<Vec<_>>(),
        (1..=20).collect::<Vec<_>>()
    );
    assert_eq!(
        received.last().unwrap().tracks.len(),
        2,
        "{:?}",
        received.last()
    );

    // The queryable answers with the latest update.
    let replies = t(z.get("tracker/@v1/test/sessions/taxi_front/out/tracks"))
        .await
        .unwrap();
    let reply = t(replies.recv_async()).await.unwrap();
    let u = pb::TrackUpdate::decode(reply.result().unwrap().payload().to_bytes().as_ref()).unwrap();
    assert_eq!(u.sequence, 20);

    // The liveliness token of the service.
    let tokens = t(z.liveliness().get("tracker/@v1/test/replicas/*"))
        .await
        .unwrap();
    let token = t(tokens.recv_async()).await.unwrap();
    assert!(token
        .result()
        .unwrap()
        .key_expr()
        .as_str()
        .starts_with("tracker/@v1/test/replicas/"));

    // Frames that came in over HTTP are published on Zenoh too.
    let c = reqwest::Client::new();
    let (status, _) = post_json(
        &c,
        &url(&s, "/v1/sessions/ground/frames"),
        &boxes_frame(1, 50.0),
    )
    .await;
    assert_eq!(status, 202);
    let sample = t(tracks.recv_async()).await.unwrap();
    assert!(sample.key_expr().as_str().ends_with("/ground/out/tracks"));

    // JSON samples work; bad samples are dropped and counted by reason; the session goes on.
    let json_frame = boxes_frame(21, 170.0).to_string();
    t(z.put(frames_key, json_frame)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON))
    .await
    .unwrap();
    t(z.put(frames_key, vec![0xffu8, 0x01])
        .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF))
    .await
    .unwrap();
    t(z.put(frames_key, "hello")
        .encoding(zenoh::bytes::Encoding::TEXT_PLAIN))
    .await
    .unwrap();
    t(z.put(frames_key, boxes_frame(5, 1.0).to_string())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON))
    .await
    .unwrap();
    let good = boxes_frame(22, 173.0).to_string();
    t(z.put(frames_key, good)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON))
    .await
    .unwrap();
    let mut last = 0;
    while last < 22 {
        let sample = t(tracks.recv_async()).await.unwrap();
        last = pb::TrackUpdate::decode(sample.payload().to_bytes().as_ref())
            .unwrap()
            .sequence;
    }
    let zenoh_drops = |reason: &str| {
        format!("tracker_frames_dropped_total{{transport=\"zenoh\",reason=\"{reason}\"}}")
    };
    assert_eq!(metric(&c, &s, &zenoh_drops("malformed_frame")).await, 1);
    assert_eq!(
        metric(&c, &s, &zenoh_drops("unsupported_media_type")).await,
        1
    );
    assert_eq!(metric(&c, &s, &zenoh_drops("sequence_conflict")).await, 1);
    let received = metric(&c, &s, "tracker_frames_received_total{transport=\"zenoh\"}").await;
    assert_eq!(received, 25);
    assert!(t(s.shutdown()).await);
    t(z.close()).await.unwrap();
}

fn occupancy_frame(sequence: u64, x0: usize) -> Value {
    let (w, h) = (160usize, 90usize);
    let mut p = vec![0.02f32; w * h];
    for y in 30..60 {
        for x in x0..x0 + 30 {
            p[y * w + x] = 0.97;
        }
        // A region the network is unsure about.
        for x in 120..150 {
            p[y * w + x] = 0.5;
        }
    }
    json!({"sequence": sequence, "timestamp_ns": sequence * 100_000_000,
           "occupancy": {"width": w, "height": h, "probability": p}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_and_sse_clients_receive_updates_and_maps() {
    use futures_util::StreamExt;
    let (s, _) = start("").await;
    let c = reqwest::Client::new();
    let (status, body) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"id": "occ", "mode": "occupancy"}),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    let ws_url = format!("ws://{}/v1/sessions/occ/stream", s.http_addr);
    let (mut ws, _) = t(tokio_tungstenite::connect_async(ws_url)).await.unwrap();
    let sse = t(c.get(url(&s, "/v1/sessions/occ/events")).send())
        .await
        .unwrap();
    assert_eq!(sse.headers()["content-type"], "text/event-stream");
    for k in 1..=3u64 {
        let (status, body) = post_json(
            &c,
            &url(&s, "/v1/sessions/occ/frames?wait=true"),
            &occupancy_frame(k, 20 + 2 * k as usize),
        )
        .await;
        assert_eq!(status, 200, "{body}");
        assert_eq!(body["mode"], "occupancy");
    }
    // WebSocket: per frame, a track update then its uncertainty map.
    let mut kinds = Vec::new();
    while kinds.len() < 6 {
        let m = t(ws.next()).await.unwrap().unwrap();
        let tokio_tungstenite::tungstenite::Message::Binary(bytes) = m else {
            continue;
        };
        let m = pb::StreamMessage::decode(bytes.as_ref()).unwrap();
        match m.message.unwrap() {
            pb::stream_message::Message::TrackUpdate(u) => kinds.push(("tracks", u.sequence)),
            pb::stream_message::Message::Uncertainty(map) => {
                assert_eq!((map.width, map.height, map.u8.len()), (160, 90, 160 * 90));
                assert_eq!(map.u8[45 * 160 + 130], 255, "p = 0.5 is u = 1");
                assert_eq!(
                    map.u8[5],
                    tracker::core::occupancy::map::uncertainty_u8(0.02)
                );
                kinds.push(("uncertainty", map.sequence));
            }
        }
    }
    assert_eq!(
        kinds,
        [
            ("tracks", 1),
            ("uncertainty", 1),
            ("tracks", 2),
            ("uncertainty", 2),
            ("tracks", 3),
            ("uncertainty", 3)
        ]
    );
    // SSE: events with id = sequence number.
    let ids = read_sse_ids(sse, 3).await;
    assert_eq!(ids, [1, 2, 3]);
    // Resuming after event 1 gives 2 and 3 first.
    let resumed = t(c
        .get(url(&s, "/v1/sessions/occ/events"))
        .header("last-event-id", "1")
        .send())
    .await
    .unwrap();
    assert_eq!(read_sse_ids(resumed, 2).await, [2, 3]);
    // The uncertainty map as PNG.
    let r = t(c.get(url(&s, "/v1/sessions/occ/uncertainty.png")).send())
        .await
        .unwrap();
    assert_eq!(r.headers()["content-type"], "image/png");
    let png = t(r.bytes()).await.unwrap();
    let image = image::load_from_memory(&png).unwrap();
    assert_eq!((image.width(), image.height()), (160, 90));
    // Export as MOT text.
    let r = t(c.get(url(&s, "/v1/sessions/occ/export?format=mot")).send())
        .await
        .unwrap();
    let text = t(r.text()).await.unwrap();
    assert!(text.lines().all(|l| l.split(',').count() == 10), "{text}");
    assert!(t(s.shutdown()).await, "streams end at shutdown");
}

async fn read_sse_ids(mut r: reqwest::Response, n: usize) -> Vec<u64> {
    let mut text = String::new();
    let mut ids = Vec::new();
    while ids.len() < n {
        let chunk = t(r.chunk()).await.unwrap().expect("the stream stays open");
        text.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = text.find("\n\n") {
            let event: String = text.drain(..end + 2).collect();
            if event.contains("event: track_update") {
                let id = event.lines().find_map(|l| l.strip_prefix("id: ")).unwrap();
                let data = event
                    .lines()
                    .find_map(|l| l.strip_prefix("data: "))
                    .unwrap();
                let u: TrackUpdate = serde_json::from_str(data).unwrap();
                assert_eq!(u.sequence.to_string(), id);
                ids.push(u.sequence);
            }
        }
    }
    ids
}

/// Sends `frames` (output frame number → boxes, every frame from 1) to session `id` and
/// returns its MOT export.
async fn feed_and_export(
    s: &RunningService,
    id: &str,
    seed: u64,
    frames: &[(u32, Vec<tracker::core::particle::tracker::Detection>)],
) -> String {
    let c = reqwest::Client::new();
    let (status, body) = post_json(
        &c,
        &url(s, "/v1/sessions"),
        &json!({"id": id, "seed": seed}),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    let frames_url = url(s, &format!("/v1/sessions/{id}/frames?wait=true"));
    for (frame, boxes) in frames {
        let detections: Vec<pb::Detection> = boxes
            .iter()
            .map(|d| pb::Detection {
                bbox: Some(pb::BoundingBox2D {
                    center_x: d.bbox.cx,
                    center_y: d.bbox.cy,
                    size_x: d.bbox.w,
                    size_y: d.bbox.h,
                }),
                class_id: String::new(),
                score: d.score,
                covariance: Vec::new(),
            })
            .collect();
        let message = pb::Frame {
            session: id.into(),
            sequence: Some(u64::from(*frame)),
            timestamp_ns: Some(u64::from(*frame) * 100_000_000),
            payload: Some(pb::frame::Payload::Detections(pb::DetectionSet {
                detections,
            })),
        };
        let (status, body) = post_raw(
            &c,
            &frames_url,
            "application/protobuf",
            message.encode_to_vec(),
        )
        .await;
        assert_eq!(status, 200, "frame {frame}: {body}");
    }
    let r = t(c
        .get(url(s, &format!("/v1/sessions/{id}/export?format=mot")))
        .send())
    .await
    .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    t(r.text()).await.unwrap()
}

/// Frames 1..=last of a detection list, by output frame, as `replay` builds them (zero-area
/// boxes included: the service skips them as replay does).
fn by_frame(
    boxes: impl Iterator<Item = (u32, tracker::core::geometry::BoxXywh, f64)>,
) -> Vec<(u32, Vec<tracker::core::particle::tracker::Detection>)> {
    use tracker::core::geometry::BoxCxcywh;
    let mut map: std::collections::BTreeMap<u32, Vec<_>> = Default::default();
    for (frame, b, score) in boxes {
        map.entry(frame)
            .or_default()
            .push(tracker::core::particle::tracker::Detection {
                bbox: BoxCxcywh::from_xywh(b),
                score,
                variance_px2: None,
            });
    }
    let last = map.keys().next_back().copied().unwrap_or(0);
    (1..=last)
        .map(|f| (f, map.remove(&f).unwrap_or_default()))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_publishes_what_replay_writes() {
    use tracker::cli::replay_boxes::{self, BoxReplayConfig};
    use tracker::formats::kitti::KittiClass;
    use tracker::formats::layout::DataFormat;
    use tracker::formats::particle::Variant;
    use tracker::synth::boxes::{generate, BoxSceneConfig};

    // A generated MOTChallenge sequence, built-in particle settings.
    let dir = tempfile::tempdir().unwrap();
    let scene = generate(
        &BoxSceneConfig {
            frames: 120,
            objects: 5,
            ..BoxSceneConfig::default()
        },
        11,
    );
    let det = dir.path().join("scene/det/det.txt");
    std::fs::create_dir_all(det.parent().unwrap()).unwrap();
    std::fs::write(&det, common::mot_detections(&scene)).unwrap();
    let out = dir.path().join("replay");
    replay_boxes::run(&BoxReplayConfig {
        input: det.clone(),
        format: DataFormat::Mot,
        class: KittiClass::Pedestrian,
        variant: Variant::Particle,
        config: None,
        seed: 3,
        output: out.clone(),
        progress: false,
    })
    .unwrap();
    let replayed = std::fs::read_to_string(out.join("scene.txt")).unwrap();
    assert!(replayed.lines().count() > 200);
    let frames = by_frame(
        tracker::formats::mot::read_detections(&det)
            .unwrap()
            .into_iter()
            .map(|d| (d.frame, d.bbox, d.score)),
    );
    let (s, _) = start("").await;
    assert_eq!(feed_and_export(&s, "scene", 3, &frames).await, replayed);
    assert!(t(s.shutdown()).await);

    // KITTI 0006 with the shipped tuned config (stochastic sets: the seeded draws must agree).
    let Some(data) = common::shared_data("a_session_publishes_what_replay_writes (KITTI)") else {
        return;
    };
    let csv = data.join("kitti/detections/pointrcnn_Car/0006.txt");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/kitti_pointrcnn.toml");
    replay_boxes::run(&BoxReplayConfig {
        input: csv.clone(),
        format: DataFormat::Kitti,
        class: KittiClass::Car,
        variant: Variant::Particle,
        config: Some(config),
        seed: 0,
        output: out.clone(),
        progress: false,
    })
    .unwrap();
    let replayed = std::fs::read_to_string(out.join("0006.txt")).unwrap();
    let frames = by_frame(
        tracker::formats::kitti::read_detections(&csv)
            .unwrap()
            .into_iter()
            .filter(|d| d.class == KittiClass::Car)
            .map(|d| (d.frame + 1, d.bbox.to_xywh(), d.score)),
    );
    let (s, _) = start("[sessions]\ntracker_config = \"kitti_pointrcnn.toml\"").await;
    assert_eq!(feed_and_export(&s, "0006", 0, &frames).await, replayed);
    assert!(t(s.shutdown()).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_frames_run_through_the_occupancy_network() {
    let (s, _) = start("").await;
    let c = reqwest::Client::new();
    let (status, body) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"id": "cam", "mode": "occupancy"}),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    let png =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/scene_1.png"))
            .unwrap();
    for k in 1..=3u64 {
        let u = url(
            &s,
            &format!(
                "/v1/sessions/cam/frames?wait=true&sequence={k}&timestamp_ns={}",
                k * 100_000_000
            ),
        );
        let (status, body) = post_raw(&c, &u, "image/png", png.clone()).await;
        assert_eq!(status, 200, "{body}");
        assert_eq!(body["mode"], "occupancy");
    }
    let r = t(c.get(url(&s, "/v1/sessions/cam/uncertainty.png")).send())
        .await
        .unwrap();
    let map = image::load_from_memory(&t(r.bytes()).await.unwrap()).unwrap();
    assert_eq!((map.width(), map.height()), (320, 240));
    // The scene's vehicles become tracks.
    let tracks: Value = t(t(c.get(url(&s, "/v1/sessions/cam/tracks")).send())
        .await
        .unwrap()
        .json())
    .await
    .unwrap();
    assert!(!tracks["tracks"].as_array().unwrap().is_empty(), "{tracks}");
    // A broken JPEG is refused on arrival.
    let u = url(
        &s,
        "/v1/sessions/cam/frames?sequence=9&timestamp_ns=900000000",
    );
    let (status, body) = post_raw(&c, &u, "image/jpeg", vec![0xff, 0xd8, 0xff, 0x00]).await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (422, Some("invalid_image")),
        "{body}"
    );
    assert!(t(s.shutdown()).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_frames_for_a_particle_session_match_the_image_replay() {
    // A sequence of the shipped box-detector test scenes, replayed through the synthetic
    // detector with Monte-Carlo sets, and then sent frame by frame to a session of that name.
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("input/camseq");
    std::fs::create_dir_all(&seq).unwrap();
    let scenes = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/boxes");
    let frames: Vec<Vec<u8>> = [0, 0, 0, 1, 1]
        .iter()
        .map(|n| std::fs::read(scenes.join(format!("scene_{n:02}.png"))).unwrap())
        .collect();
    for (i, png) in frames.iter().enumerate() {
        std::fs::write(seq.join(format!("{i:06}.png")), png).unwrap();
    }
    let config = dir.path().join("camera.toml");
    std::fs::write(
        &config,
        "[particle]\ndetection_sets = \"mc\"\n[particle.detector]\nsamples = 10\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    tracker::cli::replay_images::run(&tracker::cli::replay_images::ImageReplayConfig {
        input: dir.path().join("input"),
        variant: tracker::formats::particle::Variant::Particle,
        config: Some(config),
        detector: None,
        seed: 3,
        output: out.clone(),
        progress: false,
    })
    .unwrap();
    let replayed = std::fs::read_to_string(out.join("camseq.txt")).unwrap();
    assert!(!replayed.is_empty(), "the scenes' objects become tracks");

    let (s, _) = start("").await;
    let c = reqwest::Client::new();
    let (status, body) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"id": "camseq", "mode": "particle", "seed": 3,
                "config": {"detection_sets": "mc", "detector": {"samples": 10}}}),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    for (i, png) in frames.iter().enumerate() {
        let u = url(
            &s,
            &format!(
                "/v1/sessions/camseq/frames?wait=true&sequence={}&timestamp_ns={}",
                i + 1,
                i as u64 * 100_000_000
            ),
        );
        let (status, body) = post_raw(&c, &u, "image/png", png.clone()).await;
        assert_eq!(status, 200, "{body}");
        assert_eq!(body["mode"], "particle");
    }
    let r = t(c
        .get(url(&s, "/v1/sessions/camseq/export?format=mot"))
        .send())
    .await
    .unwrap();
    assert_eq!(t(r.text()).await.unwrap(), replayed);

    // A detector that is not installed, or named by path, is refused at session creation.
    let (status, body) = post_json(
        &c,
        &url(&s, "/v1/sessions"),
        &json!({"id": "bypath", "mode": "particle", "config": {"detector": {"name": "/etc"}}}),
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (422, Some("invalid_config")),
        "{body}"
    );
    assert!(t(s.shutdown()).await);
}
