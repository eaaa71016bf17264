//! Golden outputs: `tracker replay` of fixed scenes with fixed seeds, every tracker mode and
//! variant, compared byte for byte with the outputs committed under `tests/golden/`.
//!
//! A change of behaviour, however small, fails here. When a change is meant, re-bless:
//!
//! ```sh
//! UPDATE_GOLDENS=1 cargo test --test golden
//! ```
//!
//! which rewrites the files and prints what changed (then review the diff with `git diff
//! tests/golden` before committing it, and say why in the commit).
//!
//! Generated scenes are kept as exact text (so a diff shows which tracks moved); outputs of the
//! shared KITTI data and binary uncertainty maps as SHA-256 (`<case>.sha256`), since the data's
//! licence keeps derived files out of the repository. Camera-frame cases run the shipped ONNX
//! models through ONNX Runtime; their bits are this machine's CPU kernels' (ONNX Runtime picks
//! kernels by CPU), so a different CPU class may need a re-bless of those cases alone.

mod common;

use std::collections::BTreeMap;
use std::fmt::Write;
use std::fs;
use std::path::{Path, PathBuf};

use common::{run, shared_data, stderr, synth_occupancy, write_box_scene};
use sha2::{Digest, Sha256};
use tracker::synth::boxes::BoxSceneConfig;

const BLESS: &str = "UPDATE_GOLDENS=1 cargo test --test golden";

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn blessing() -> bool {
    std::env::var_os("UPDATE_GOLDENS").is_some_and(|v| v != "0")
}

/// Every file under `dir`, by path relative to it, sorted.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        let Ok(entries) = fs::read_dir(dir) else {
            return;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                let name = path.strip_prefix(root).unwrap().to_string_lossy();
                out.insert(name.replace('\\', "/"), fs::read(&path).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// The lines that differ, position by position (enough to see which frames and tracks moved).
fn line_diff(old: &str, new: &str, limit: usize) -> String {
    let (old, new): (Vec<&str>, Vec<&str>) = (old.lines().collect(), new.lines().collect());
    let mut text = String::new();
    let mut shown = 0;
    for i in 0..old.len().max(new.len()) {
        let (a, b) = (old.get(i), new.get(i));
        if a == b {
            continue;
        }
        if shown == limit {
            let _ = writeln!(text, "    …");
            break;
        }
        if let Some(a) = a {
            let _ = writeln!(text, "    {:>5} - {a}", i + 1);
        }
        if let Some(b) = b {
            let _ = writeln!(text, "    {:>5} + {b}", i + 1);
        }
        shown += 1;
    }
    text
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// How a case's outputs are kept.
#[derive(Clone, Copy)]
enum Kept {
    /// Exact copies under `tests/golden/<case>/`.
    Text,
    /// `tests/golden/<case>.sha256`: `<sha256>  <file>` lines.
    Hashes,
}

/// Compares the files under `produced` with the case's golden, or re-blesses it.
fn check(case: &str, produced: &Path, kept: Kept) {
    let new = files(produced);
    assert!(!new.is_empty(), "{case}: the replay wrote nothing");
    let mut report = String::new();
    match kept {
        Kept::Text => {
            let dir = golden_dir().join(case);
            let old = files(&dir);
            for name in old
                .keys()
                .chain(new.keys())
                .collect::<std::collections::BTreeSet<_>>()
            {
                match (old.get(name), new.get(name)) {
                    (Some(a), Some(b)) if a == b => {}
                    (Some(a), Some(b)) => {
                        let _ = writeln!(report, "  {name} changed:");
                        report.push_str(&line_diff(
                            &String::from_utf8_lossy(a),
                            &String::from_utf8_lossy(b),
                            20,
                        ));
                    }
                    (Some(_), None) => {
                        let _ = writeln!(report, "  {name}: no longer written");
                    }
                    (None, _) => {
                        let _ = writeln!(report, "  {name}: new output");
                    }
                }
            }
            if blessing() && !report.is_empty() {
                let _ = fs::remove_dir_all(&dir);
                for (name, bytes) in &new {
                    let path = dir.join(name);
                    fs::create_dir_all(path.parent().unwrap()).unwrap();
                    fs::write(path, bytes).unwrap();
                }
            }
        }
        Kept::Hashes => {
            let path = golden_dir().join(format!("{case}.sha256"));
            let text: String = new
                .iter()
                .map(|(name, bytes)| format!("{}  {name}\n", sha256_hex(bytes)))
                .collect();
            let old = fs::read_to_string(&path).unwrap_or_default();
            if old != text {
                let _ = writeln!(report, "  {} changed:", path.display());
                report.push_str(&line_diff(&old, &text, 20));
            }
            if blessing() && !report.is_empty() {
                fs::create_dir_all(golden_dir()).unwrap();
                fs::write(&path, text).unwrap();
            }
        }
    }
    if report.is_empty() {
        return;
    }
    if blessing() {
        eprintln!("golden {case} re-blessed:\n{report}");
    } else {
        panic!("golden {case} differs (re-bless with `{BLESS}` if the change is meant):\n{report}");
    }
}

/// Runs `tracker replay` with `args` and `--output <dir>/out`; the output folder.
fn replay(dir: &Path, args: &[&str]) -> PathBuf {
    let out = dir.join("out");
    let mut full = vec!["replay", "--output", out.to_str().unwrap()];
    full.extend_from_slice(args);
    let o = run(&full);
    assert!(o.status.success(), "replay {args:?}: {}", stderr(&o));
    out
}

/// A generated MOTChallenge scene (60 frames, 5 objects, 1242 × 375, seed 4) as the one
/// sequence of `dir/input`, without its ground truth.
fn box_scene(dir: &Path) -> PathBuf {
    let dir = dir.join("input");
    let config = BoxSceneConfig {
        frames: 60,
        objects: 5,
        ..BoxSceneConfig::default()
    };
    write_box_scene(&dir, &config, 4);
    fs::remove_dir_all(dir.join("scene/gt")).unwrap();
    dir
}

/// Particle mode on detection files, one case per setting that changes the filter.
fn particle_case(case: &str, tracker: &str, config: &str) {
    let dir = tempfile::tempdir().unwrap();
    let scene = box_scene(dir.path());
    let toml = dir.path().join("config.toml");
    fs::write(&toml, config).unwrap();
    let out = replay(
        dir.path(),
        &[
            "--input",
            scene.to_str().unwrap(),
            "--format",
            "mot",
            "--tracker",
            tracker,
            "--config",
            toml.to_str().unwrap(),
            "--seed",
            "3",
        ],
    );
    check(case, &out, Kept::Text);
}

#[test]
fn particle_stochastic_sets() {
    particle_case("particle-stochastic", "particle", "");
}

#[test]
fn particle_joint_weighting_marginal_output() {
    particle_case(
        "particle-joint-marginal",
        "particle",
        "[particle]\nweighting = \"joint\"\noutput = \"marginal\"\nparticles = 30\n",
    );
}

#[test]
fn particle_perspective_motion_censored_cuts() {
    particle_case(
        "particle-perspective-censored",
        "particle",
        "[particle]\nmotion = \"perspective\"\ncut_boxes = \"censored\"\n",
    );
}

#[test]
fn particle_threshold_sets() {
    particle_case(
        "particle-threshold",
        "particle",
        "[particle]\ndetection_sets = \"threshold\"\nthreshold = 0.6\n",
    );
}

#[test]
fn baseline() {
    particle_case("baseline", "baseline", "");
}

/// The shipped box-detector test frames (320 × 240) as one camera sequence `dir/cams/road`:
/// eight scenes, each held for three frames, so tracks start, hold and end.
fn camera_sequence(dir: &Path) -> PathBuf {
    let seq = dir.join("cams/road");
    fs::create_dir_all(&seq).unwrap();
    let frames = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/testdata/boxes");
    for k in 0..24 {
        fs::copy(
            frames.join(format!("scene_{:02}.png", k / 3)),
            seq.join(format!("{k:06}.png")),
        )
        .unwrap();
    }
    dir.join("cams")
}

fn camera_case(case: &str, tracker: &str) {
    let dir = tempfile::tempdir().unwrap();
    let cams = camera_sequence(dir.path());
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/camera_synthetic.toml");
    let mut args = vec![
        "--input",
        cams.to_str().unwrap(),
        "--format",
        "images",
        "--tracker",
        tracker,
        "--seed",
        "5",
    ];
    if tracker != "occupancy" {
        args.extend_from_slice(&["--config", config]);
    }
    let out = replay(dir.path(), &args);
    check(case, &out, Kept::Text);
}

/// Monte-Carlo detection sets from the synthetic detector's dropout passes.
#[test]
fn camera_particle_monte_carlo_sets() {
    camera_case("camera-particle-mc", "particle");
}

#[test]
fn camera_baseline() {
    camera_case("camera-baseline", "baseline");
}

#[test]
fn camera_occupancy_network() {
    camera_case("camera-occupancy", "occupancy");
}

/// Generated occupancy maps: the tracks as text, the uncertainty maps by hash.
#[test]
fn occupancy_maps() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("scenes");
    synth_occupancy(&scenes, "0.05");
    let maps = dir.path().join("u");
    let out = replay(
        dir.path(),
        &[
            "--input",
            scenes.to_str().unwrap(),
            "--format",
            "occupancy",
            "--tracker",
            "occupancy",
            "--seed",
            "1",
            "--uncertainty",
            maps.to_str().unwrap(),
        ],
    );
    check("occupancy", &out, Kept::Text);
    check("occupancy-uncertainty", &maps, Kept::Hashes);
}

/// One shared KITTI sequence (0006, PointRCNN cars) with the shipped config, when the data is
/// there: hashes only, the data's licence keeps derived files out of the repository.
#[test]
fn shared_kitti_sequence() {
    let Some(data) = shared_data("golden shared_kitti_sequence") else {
        return;
    };
    let input = data.join("kitti/detections/pointrcnn_Car/0006.txt");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/kitti_pointrcnn.toml");
    for tracker in ["particle", "baseline"] {
        let dir = tempfile::tempdir().unwrap();
        let out = replay(
            dir.path(),
            &[
                "--input",
                input.to_str().unwrap(),
                "--format",
                "kitti",
                "--tracker",
                tracker,
                "--config",
                config,
                "--class",
                "car",
            ],
        );
        check(&format!("kitti-0006-{tracker}"), &out, Kept::Hashes);
    }
}
