//! The README's shell examples, read from README.md at test time and run against the built
//! binary, so the README cannot drift from the product.
//!
//! A fenced block after `<!-- readme-test: serve -->` holds the command that starts the service;
//! blocks after `<!-- readme-test: client -->` run, in order, with bash (`-euo pipefail`) in an
//! empty directory, with `tracker` on the PATH. The only changes made to them: the service's
//! addresses become the free ports this test picked (`localhost:8080`, and `tracker load`
//! gets `--http`/`--zenoh` for them), `cargo run --release --` becomes `tracker`, and a curl
//! that stops at its own `--max-time` (an SSE stream) counts as a success.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::served::{Log, Served};

/// The fenced blocks after each `<!-- readme-test: KIND -->` marker: (kind, text).
fn marked_blocks(readme: &str) -> Vec<(String, String)> {
    let mut blocks = Vec::new();
    let mut lines = readme.lines();
    while let Some(line) = lines.next() {
        let Some(kind) = line
            .trim()
            .strip_prefix("<!-- readme-test:")
            .and_then(|rest| rest.strip_suffix("-->"))
        else {
            continue;
        };
        let fence = lines.next().unwrap_or_default();
        assert!(
            fence.starts_with("```"),
            "a readme-test marker must sit right above a fenced block, got {fence:?}"
        );
        let body: Vec<&str> = lines
            .by_ref()
            .take_while(|l| !l.starts_with("```"))
            .collect();
        blocks.push((kind.trim().to_string(), body.join("\n")));
    }
    blocks
}

#[test]
fn the_readme_examples_run_against_the_binary() {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let blocks = marked_blocks(&readme);
    let serve: Vec<&String> = blocks
        .iter()
        .filter(|(kind, _)| kind == "serve")
        .map(|(_, text)| text)
        .collect();
    assert_eq!(serve.len(), 1, "one serve block");
    let command = serve[0]
        .lines()
        .find(|l| !l.trim_start().starts_with('#') && !l.trim().is_empty())
        .expect("a command in the serve block");
    let args: Vec<&str> = command
        .strip_prefix("cargo run --release -- ")
        .expect("the serve block runs `cargo run --release -- …`")
        .split_whitespace()
        .collect();
    assert_eq!(args.first(), Some(&"serve"), "{command}");
    let s = Served::start(&args[1..], &[], Log::File);

    // `tracker` on the PATH, as after `cargo install`.
    let bin = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_tracker"), bin.path().join("tracker")).unwrap();
    let path = format!(
        "{}:{}",
        bin.path().display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let work = tempfile::tempdir().unwrap();
    let clients: Vec<&String> = blocks
        .iter()
        .filter(|(kind, _)| kind == "client")
        .map(|(_, text)| text)
        .collect();
    assert!(clients.len() >= 3, "the README's client examples");
    // A curl that ends at its own --max-time (exit 28) has done what it was asked.
    let preamble = "curl() { local rc=0; command curl \"$@\" || rc=$?; \
                    if [[ $rc == 28 && \" $* \" == *' --max-time '* ]]; then return 0; fi; return $rc; }\n";
    for block in clients {
        let script = block
            .replace("localhost:8080", &format!("127.0.0.1:{}", s.http))
            .replace("cargo run --release --", "tracker")
            .replace(
                "tracker load",
                &format!(
                    "tracker load --http 127.0.0.1:{} --zenoh tcp/127.0.0.1:{}",
                    s.http, s.zenoh
                ),
            );
        let out = Command::new("bash")
            .args(["-euo", "pipefail", "-c", &format!("{preamble}{script}")])
            .current_dir(work.path())
            .env("PATH", &path)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "README block failed ({}):\n{script}\nstdout: {stdout}\nstderr: {}\nservice log: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr),
            s.log()
        );
        assert!(
            !stdout.contains("{\"error\":"),
            "README block got an error answer:\n{script}\n{stdout}"
        );
    }
    // What the examples promise, checked on the service they ran against.
    let (_, cam) = s.curl(&["/v1/sessions/cam"]);
    let cam: serde_json::Value = serde_json::from_str(&cam).unwrap();
    assert_eq!(cam["last_sequence"], 7, "{cam}");
    assert_eq!(cam["frames_processed"], 2, "{cam}");
    let (_, map) = s.curl(&["/v1/sessions/map"]);
    let map: serde_json::Value = serde_json::from_str(&map).unwrap();
    assert_eq!(map["frames_processed"], 3, "{map}");
    assert!(work.path().join("uncertainty.png").is_file());
    let (status, took, log) = s.terminate(Duration::from_secs(15));
    assert!(
        status.success() && took < Duration::from_secs(5),
        "{status} after {took:?}: {log}"
    );
}
