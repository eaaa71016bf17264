//! An installed binary: a copy of `tracker` outside the checkout, run from another directory with
//! its own HOME and none of the tracker's variables, finds no ONNX Runtime before `tracker setup`
//! (and says to run it), runs the compiled-in models once it has one, and after `tracker setup`
//! runs `detect` from anywhere.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The variables that would let the copy find things without the data directory.
const LOOKUP_VARS: [&str; 6] = [
    "ORT_DYLIB_PATH",
    "TRACKER_MODELS",
    "TRACKER_CENTERNET_DIR",
    "TRACKER_DATA_DIR",
    "TRACKER_CENTERNET_TARBALL",
    "XDG_DATA_HOME",
];

/// A copy of the binary in one temporary folder, a working directory and a HOME in others.
struct Installed {
    _tmp: tempfile::TempDir,
    bin: PathBuf,
    work: PathBuf,
    home: PathBuf,
}

impl Installed {
    fn new() -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let (bin_dir, work, home) = (
            tmp.path().join("bin"),
            tmp.path().join("work"),
            tmp.path().join("home"),
        );
        for dir in [&bin_dir, &work, &home] {
            std::fs::create_dir_all(dir).unwrap();
        }
        let bin = bin_dir.join("tracker");
        std::fs::copy(env!("CARGO_BIN_EXE_tracker"), &bin).unwrap();
        std::fs::copy(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/scene_1.png"),
            work.join("scene.png"),
        )
        .unwrap();
        Installed {
            _tmp: tmp,
            bin,
            work,
            home,
        }
    }

    fn command(&self, args: &[&str]) -> Command {
        let mut command = Command::new(&self.bin);
        command
            .args(args)
            .current_dir(&self.work)
            .env("HOME", &self.home);
        for var in LOOKUP_VARS {
            command.env_remove(var);
        }
        command
    }

    fn run(&self, args: &[&str]) -> Output {
        self.command(args).output().expect("the copied binary runs")
    }

    fn data_dir(&self) -> PathBuf {
        self.home.join(".local/share/uncertainty-tracker")
    }
}

/// The ONNX Runtime library `scripts/test.sh` fetched (`$ORT_DYLIB_PATH`), or `None` with a
/// message.
fn local_ort(test: &str) -> Option<PathBuf> {
    let path = std::env::var_os("ORT_DYLIB_PATH")
        .map(PathBuf::from)
        .filter(|p| p.is_file());
    if path.is_none() {
        eprintln!("SKIPPED {test}: ORT_DYLIB_PATH names no library (scripts/test.sh sets it)");
    }
    path
}

fn assert_fails_with(out: &Output, needles: &[&str]) {
    assert!(!out.status.success(), "{}", common::stdout(out));
    let err = common::stderr(out);
    for needle in needles {
        assert!(err.contains(needle), "no {needle:?} in: {err}");
    }
}

fn detect_json(installed: &Installed, model: &str) -> serde_json::Value {
    let out = installed.run(&["detect", "--model", model, "--image", "scene.png", "--json"]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    serde_json::from_slice(&out.stdout).expect("detect --json prints JSON")
}

#[test]
fn before_setup_a_copied_binary_says_to_run_tracker_setup() {
    let installed = Installed::new();
    let out = installed.run(&["detect", "--model", "synthetic", "--image", "scene.png"]);
    assert_fails_with(
        &out,
        &[
            "ONNX Runtime library",
            "not found",
            "run `tracker setup`",
            &installed.data_dir().display().to_string(),
        ],
    );
    // The copy never reads the checkout it was built from.
    assert!(!common::stderr(&out).contains("(checkout)"));
    let out = installed.run(&[
        "detect",
        "--model",
        "centernet-coco",
        "--image",
        "scene.png",
    ]);
    assert_fails_with(&out, &["centernet-coco", "run `tracker setup`"]);
    // A bad set-up input names the step.
    let out = installed.run(&[
        "setup",
        "--skip-centernet",
        "--ort-library",
        "/nonexistent.so",
    ]);
    assert_fails_with(
        &out,
        &[
            "setup step `ONNX Runtime library` failed",
            "/nonexistent.so",
        ],
    );
}

#[test]
fn the_compiled_in_models_need_no_setup() {
    let Some(ort) = local_ort("the_compiled_in_models_need_no_setup") else {
        return;
    };
    let installed = Installed::new();
    let out = installed
        .command(&[
            "detect",
            "--model",
            "synthetic",
            "--image",
            "scene.png",
            "--json",
        ])
        .env("ORT_DYLIB_PATH", &ort)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", common::stderr(&out));
    let models = installed.data_dir().join("models");
    for file in ["detector/backbone.onnx", "occupancy/occupancy_vp.onnx"] {
        assert!(models.join(file).is_file(), "{file} was not written");
    }
}

#[test]
fn after_setup_with_a_local_library_detect_works_from_anywhere() {
    let Some(ort) = local_ort("after_setup_with_a_local_library_detect_works_from_anywhere") else {
        return;
    };
    let installed = Installed::new();
    let ort = ort.to_str().unwrap();
    let setup = ["setup", "--ort-library", ort, "--skip-centernet"];
    let out = installed.run(&setup);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let report = common::stdout(&out);
    assert!(report.contains("ONNX Runtime library: copied"), "{report}");
    assert!(
        report.contains("shipped models: wrote 10 files"),
        "{report}"
    );
    let data = installed.data_dir();
    assert!(data.join("onnxruntime/libonnxruntime.so.1.31.1").is_file());
    assert!(data.join("models/detector/box_head.onnx").is_file());

    let again = installed.run(&setup);
    assert!(again.status.success(), "{}", common::stderr(&again));
    let report = common::stdout(&again);
    assert!(
        report.contains("nothing to do") && !report.contains("copied"),
        "{report}"
    );

    let boxes = detect_json(&installed, "synthetic");
    assert!(boxes["detections"].is_array(), "{boxes}");
    let occupancy = detect_json(&installed, "occupancy");
    assert!(occupancy.is_object(), "{occupancy}");
    // CenterNet was left out: still a clear error.
    let out = installed.run(&[
        "detect",
        "--model",
        "centernet-coco",
        "--image",
        "scene.png",
    ]);
    assert_fails_with(&out, &["run `tracker setup`"]);
}

/// The download path: the PyPI wheel through the compiled-in script (about 17 MB; CI reaches
/// PyPI). The data directory comes from XDG_DATA_HOME here.
#[test]
fn setup_fetches_the_library_from_pypi() {
    let installed = Installed::new();
    let xdg = installed.home.join("xdg");
    let out = installed
        .command(&["setup", "--skip-centernet"])
        .env("XDG_DATA_HOME", &xdg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", common::stderr(&out));
    assert!(
        common::stdout(&out).contains("fetched onnxruntime==1.31.1 from PyPI"),
        "{}",
        common::stdout(&out)
    );
    assert!(xdg
        .join("uncertainty-tracker/onnxruntime/libonnxruntime.so.1.31.1")
        .is_file());
    let out = installed
        .command(&["detect", "--model", "synthetic", "--image", "scene.png"])
        .env("XDG_DATA_HOME", &xdg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", common::stderr(&out));
}
