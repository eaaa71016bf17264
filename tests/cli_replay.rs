//! `tracker replay --format occupancy`: generated scenes in, MOT text and uncertainty maps out,
//! scored by `tracker eval`; deterministic; clear errors for bad input.

mod common;

use std::fs;
use std::path::Path;

use common::{run, stderr, stdout, synth_occupancy};

fn replay(input: &Path, output: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "replay",
        "--input",
        input.to_str().unwrap(),
        "--format",
        "occupancy",
        "--tracker",
        "occupancy",
        "--output",
        output.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn mota(gt: &Path, results: &Path) -> f64 {
    let v = common::eval_json(&[
        "--gt",
        gt.to_str().unwrap(),
        "--results",
        results.to_str().unwrap(),
    ]);
    v["combined"]["mota"].as_f64().unwrap()
}

#[test]
fn tracks_generated_scenes_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let (scenes, a, b, c) = (
        dir.path().join("scenes"),
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    synth_occupancy(&scenes, "0.05");
    let maps = dir.path().join("u");
    let o = replay(
        &scenes,
        &a,
        &[
            "--seed",
            "1",
            "--uncertainty",
            maps.to_str().unwrap(),
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["total"]["frames"], 80);
    assert!(
        report["sequences"][0]["frames_per_second"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    // One uncertainty PNG per map, the map's size.
    let u = tracker::formats::occupancy::read_png(&maps.join("occ-0000/000039.png")).unwrap();
    assert_eq!((u.width(), u.height()), (400, 200));

    let score = mota(&scenes, &a);
    assert!(score > 0.5, "MOTA {score} on generated low-noise scenes");

    assert!(replay(&scenes, &b, &["--seed", "1"]).status.success());
    assert!(replay(&scenes, &c, &["--seed", "2"]).status.success());
    for seq in ["occ-0000.txt", "occ-0001.txt"] {
        assert_eq!(
            fs::read(a.join(seq)).unwrap(),
            fs::read(b.join(seq)).unwrap(),
            "same seed, same tracks"
        );
    }
    let differs = ["occ-0000.txt", "occ-0001.txt"]
        .iter()
        .any(|s| fs::read(a.join(s)).unwrap() != fs::read(c.join(s)).unwrap());
    assert!(differs, "another seed draws other particles");
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let empty = dir.path().join("empty");
    fs::create_dir_all(&empty).unwrap();
    let e = stderr(&replay(&empty, &out, &[]));
    assert!(e.contains("no sequence"), "{e}");

    let seq = dir.path().join("seq");
    fs::create_dir_all(&seq).unwrap();
    let map = tracker::core::occupancy::map::OccupancyMap::new(4, 4, vec![0.1; 16]).unwrap();
    fs::write(
        seq.join("000000.png"),
        tracker::formats::occupancy::encode_probability_png(&map),
    )
    .unwrap();
    fs::write(seq.join("000001.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let e = stderr(&replay(&seq, &out, &[]));
    assert!(e.contains("000001.png"), "the broken file is named: {e}");

    fs::remove_file(seq.join("000001.png")).unwrap();
    let config = dir.path().join("c.toml");
    fs::write(&config, "[occupancy]\nparticels = 10\n").unwrap();
    let e = stderr(&replay(&seq, &out, &["--config", config.to_str().unwrap()]));
    assert!(e.contains("c.toml") && e.contains("particels"), "{e}");

    let o = replay(&seq, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("seq"));
}
