//! Ten times the design rate against the built binary: `tracker load --spawn` (its own test
//! binary, so the CPU it takes does not slow the other black-box tests' services).

mod common;

fn json_of(body: &str) -> serde_json::Value {
    serde_json::from_str(body).unwrap_or_else(|e| panic!("not JSON ({e}): {body}"))
}

#[test]
fn under_overload_the_service_sheds_at_the_door_and_its_books_balance() {
    // Ten times the design rate per session (300 frames/s instead of 30), against the binary
    // `tracker load --spawn` starts. Latency is a benchmark's business (docs/RESULTS.md); here:
    // every frame is accounted for, the excess is shed by the queue policy, memory stays flat.
    let (http, zenoh) = (common::net::free_port(), common::net::free_port());
    let out = common::run(&[
        "load",
        "--spawn",
        "--sessions",
        "16",
        "--rate",
        "300",
        "--duration-s",
        "4",
        "--http",
        &format!("127.0.0.1:{http}"),
        "--zenoh",
        &format!("tcp/127.0.0.1:{zenoh}"),
        "--json",
    ]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let report = json_of(&common::stdout(&out));
    assert_eq!(report["accounting_exact"], true, "{report}");
    assert_eq!(report["received"], report["frames_sent"], "{report}");
    let reasons: Vec<&str> = report["dropped_by_reason"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r[0].as_str().unwrap())
        .collect();
    assert!(reasons.iter().all(|r| *r == "queue_overflow"), "{report}");
    let rss = report["rss_mib"].as_array().unwrap();
    let (quarter, end) = (rss[1].as_f64().unwrap(), rss[2].as_f64().unwrap());
    assert!(
        end - quarter < 16.0,
        "memory grew from {quarter} to {end} MiB: {report}"
    );
}
