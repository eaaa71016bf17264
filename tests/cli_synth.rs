//! `tracker synth occupancy` as a user runs it: the layout it writes, maps that the occupancy
//! reader accepts, ground truth that `tracker eval` scores, the same bytes for the same seed,
//! and clear errors for bad flags.

mod common;

use std::fs;
use std::path::Path;

use common::{eval_json, run, stderr, stdout};
use tracker::formats::mot::{self, MotTrackBox};
use tracker::formats::occupancy;

const FLAGS: [&str; 12] = [
    "--sequences",
    "2",
    "--frames",
    "15",
    "--width",
    "160",
    "--height",
    "96",
    "--seed",
    "7",
    "--noise",
    "0.2",
];

fn synth(output: &Path, extra: &[&str]) -> std::process::Output {
    let output = output.display().to_string();
    let mut args = vec!["synth", "occupancy", "--output", output.as_str()];
    args.extend_from_slice(extra);
    run(&args)
}

fn generate(output: &Path) {
    let out = synth(output, &FLAGS);
    assert!(out.status.success(), "synth failed: {}", stderr(&out));
    let text = stdout(&out);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "{text}");
    assert!(
        lines[0].contains("occ-0000") && lines[0].contains("15 frames"),
        "{text}"
    );
    assert!(lines[1].contains("occ-0001"), "{text}");
}

#[test]
fn writes_png_sequences_with_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("synth");
    generate(&out);
    for name in ["occ-0000", "occ-0001"] {
        let seq = out.join(name);
        let frames = occupancy::list_sequence_frames(&seq).unwrap();
        let indices: Vec<u32> = frames.iter().map(|(i, _)| *i).collect();
        assert_eq!(indices, (0..15).collect::<Vec<u32>>());
        assert_eq!(frames[0].1, seq.join("000000.png"));
        for (_, path) in &frames {
            let map = occupancy::read_png(path).unwrap();
            assert_eq!((map.width(), map.height()), (160, 96), "{}", path.display());
        }
        let gt = mot::read_ground_truth(&seq.join("gt/gt.txt")).unwrap();
        assert!(!gt.is_empty());
        assert!(gt
            .iter()
            .all(|g| (1..=15).contains(&g.frame) && matches!(g.class, Some(1 | 8))));
        let ini = fs::read_to_string(seq.join("seqinfo.ini")).unwrap();
        assert!(ini.contains("seqLength=15"), "{ini}");
    }
}

#[test]
fn same_seed_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    generate(&a);
    generate(&b);
    for rel in [
        "occ-0001/000007.png",
        "occ-0001/gt/gt.txt",
        "occ-0000/000014.png",
    ] {
        assert_eq!(
            fs::read(a.join(rel)).unwrap(),
            fs::read(b.join(rel)).unwrap(),
            "{rel}"
        );
    }
    assert_ne!(
        fs::read(a.join("occ-0000/gt/gt.txt")).unwrap(),
        fs::read(a.join("occ-0001/gt/gt.txt")).unwrap(),
        "sequences of one run differ"
    );
}

#[test]
fn a_tracker_that_outputs_the_ground_truth_scores_mota_1() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("synth");
    generate(&out);
    let results = dir.path().join("results");
    fs::create_dir_all(&results).unwrap();
    for name in ["occ-0000", "occ-0001"] {
        let gt = mot::read_ground_truth(&out.join(name).join("gt/gt.txt")).unwrap();
        // Boxes not to be scored (mostly hidden) are left out, as a tracker that cannot see
        // them would.
        let boxes: Vec<MotTrackBox> = gt
            .iter()
            .filter(|g| g.consider)
            .map(|g| MotTrackBox {
                frame: g.frame,
                id: g.id,
                bbox: g.bbox,
                score: 1.0,
            })
            .collect();
        let file = fs::File::create(results.join(format!("{name}.txt"))).unwrap();
        mot::write_results(file, &boxes).unwrap();
    }
    let v = eval_json(&[
        "--format",
        "mot",
        "--gt",
        &out.display().to_string(),
        "--results",
        &results.display().to_string(),
    ]);
    let sequences = v["sequences"].as_array().unwrap();
    assert_eq!(sequences.len(), 2);
    for (metrics, frames) in sequences
        .iter()
        .map(|s| (&s["metrics"], 15))
        .chain([(&v["combined"], 30)])
    {
        assert_eq!(metrics["mota"], 1.0, "{metrics}");
        assert_eq!(metrics["fp"], 0, "{metrics}");
        assert_eq!(metrics["fn"], 0, "{metrics}");
        assert_eq!(metrics["frames"], frames, "{metrics}");
    }
    assert!(v["combined"]["tp"].as_u64().unwrap() > 0);
}

#[test]
fn bad_flags_and_existing_output_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("synth");
    for (flags, expected) in [
        (&["--noise", "1.5"][..], "--noise 1.5 is outside [0, 1]"),
        (
            &["--width", "8"][..],
            "--width 8 is below the minimum of 16 pixels",
        ),
        (&["--height", "15"][..], "--height 15"),
        (&["--frames", "0"][..], "--frames 0"),
    ] {
        let o = synth(&out, flags);
        assert!(!o.status.success(), "{flags:?} accepted");
        assert!(stderr(&o).contains(expected), "{flags:?}: {}", stderr(&o));
    }
    let small = [
        "--sequences",
        "1",
        "--frames",
        "2",
        "--width",
        "32",
        "--height",
        "32",
    ];
    let o = synth(&out, &small);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = synth(&out, &small);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("already exists"), "{}", stderr(&o));
}

/// `tracker synth crossing`, the second generator: the same layout with 16-bit maps, the same
/// bytes for a seed, phenomena that can be left out, and sequences that `tracker replay
/// --format occupancy` tracks and `tracker eval` scores.
#[test]
fn the_crossing_generator_writes_sequences_that_replay_and_eval_read() {
    let dir = tempfile::tempdir().unwrap();
    let crossing = |out: &Path, extra: &[&str]| {
        let out = out.display().to_string();
        let mut args = vec![
            "synth",
            "crossing",
            "--output",
            &out,
            "--sequences",
            "2",
            "--frames",
            "30",
            "--width",
            "320",
            "--height",
            "120",
            "--objects",
            "6",
            "--seed",
            "5",
        ];
        args.extend_from_slice(extra);
        let o = run(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        stdout(&o)
    };
    let (a, b, plain) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("plain"),
    );
    let text = crossing(&a, &[]);
    assert!(
        text.contains("cross-0000") && text.contains("30 frames"),
        "{text}"
    );
    crossing(&b, &[]);
    crossing(
        &plain,
        &["--without", "noise,clutter", "--without", "dropouts"],
    );
    let frame = |root: &Path, i: usize| fs::read(root.join(format!("cross-0000/{i:06}.png")));
    assert_eq!(
        frame(&a, 7).unwrap(),
        frame(&b, 7).unwrap(),
        "same seed, same bytes"
    );
    assert_ne!(frame(&a, 7).unwrap(), frame(&plain, 7).unwrap());
    let map = occupancy::decode_png(&frame(&a, 7).unwrap()).unwrap();
    assert_eq!((map.width(), map.height()), (320, 120));
    let ini = fs::read_to_string(a.join("cross-0001/seqinfo.ini")).unwrap();
    assert!(
        ini.contains("seqLength=30") && ini.contains("imWidth=320"),
        "{ini}"
    );

    let results = dir.path().join("results");
    let out = run(&[
        "replay",
        "--input",
        &a.display().to_string(),
        "--format",
        "occupancy",
        "--tracker",
        "occupancy",
        "--output",
        &results.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v = eval_json(&[
        "--format",
        "mot",
        "--gt",
        &a.display().to_string(),
        "--results",
        &results.display().to_string(),
    ]);
    let combined = &v["combined"];
    assert_eq!(combined["frames"], 60, "{combined}");
    assert!(combined["tp"].as_u64().unwrap() > 0, "{combined}");

    let bad = run(&[
        "synth",
        "crossing",
        "--output",
        &dir.path().join("c").display().to_string(),
        "--without",
        "rain",
    ]);
    assert!(!bad.status.success());
    assert!(
        stderr(&bad).contains("crossings, weak, dropouts"),
        "{}",
        stderr(&bad)
    );
}
