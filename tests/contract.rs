//! The OpenAPI document tells the truth: schemathesis (PyPI, pinned in
//! `tools/requirements-clients.txt`) against the live binary's `/openapi.json`, every check and
//! every phase, a fixed seed and a bounded number of cases. Zero failures. The one setting
//! (`tests/schemathesis.toml`) says which 422s answer what a JSON Schema cannot express.

mod common;

use std::process::Command;
use std::time::Duration;

use common::served::{clients_bin, Log, Served};

#[test]
fn schemathesis_finds_no_contract_failure() {
    let Some(bin) = clients_bin("schemathesis_finds_no_contract_failure") else {
        return;
    };
    let s = Served::start(&[], &[], Log::File);
    let report = s.dir.path().join("schemathesis");
    let settings = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/schemathesis.toml");
    let out = Command::new(bin.join("schemathesis"))
        .arg("--config-file")
        .arg(&settings)
        .args(["run", &s.url("/openapi.json")])
        .args(["--checks", "all"])
        .args(["--phases", "examples,coverage,fuzzing,stateful"])
        .args([
            "--seed",
            "20261219",
            "--max-examples",
            "25",
            "--workers",
            "1",
        ])
        .args(["--generation-database", "none", "--request-timeout", "2"])
        .args(["--no-color", "--report-dir"])
        .arg(&report)
        .env("SCHEMATHESIS_HOOKS", "")
        .current_dir(s.dir.path())
        .output()
        .expect("schemathesis runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "schemathesis found contract failures ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    // Printed with --nocapture: the run's summary, for the record.
    if let Some(summary) = stdout.find("SUMMARY") {
        eprintln!("{}", &stdout[summary..]);
    }
    // The service is still whole after all that.
    assert_eq!(s.curl(&["/healthz"]).0, 200);
    let (status, took, log) = s.terminate(Duration::from_secs(15));
    assert!(
        status.success() && took < Duration::from_secs(5),
        "{status} after {took:?}: {log}"
    );
}
