//! The particle tracker's behaviour, through its public interface (plus the measurement of a
//! box): tracking, IDs and label memory, border boxes, gates, bad input, and the state
//! round trip.

use super::input::measurement;
use super::motion::{Cut, UNCUT};
use super::state::ImageSize;
use super::tracker::*;
use crate::core::geometry::{BoxCxcywh, BoxXywh};
use crate::core::rng::Rng;
use crate::synth::boxes::{generate, BoxSceneConfig};

fn detection(x: f64, y: f64, w: f64, h: f64, score: f64) -> Detection {
    Detection {
        bbox: BoxCxcywh::from_xywh(BoxXywh { x, y, w, h }),
        score,
        variance_px2: None,
    }
}

fn run(config: &ParticleConfig, frames: &[Vec<Detection>], seed: u64) -> Vec<Vec<TrackReport>> {
    let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
    let mut rng = Rng::seed_from_u64(seed);
    let mut ids = IdSource::new();
    frames
        .iter()
        .map(|f| {
            t.step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
                .unwrap()
                .to_vec()
        })
        .collect()
}

/// [`modes`] with p_S and p_D under which four misses in a row kill an object in every
/// particle (the label memory's tests).
fn forgetting_modes() -> Vec<ParticleConfig> {
    modes()
        .into_iter()
        .map(|config| ParticleConfig {
            survival: 0.9,
            detection: 0.98,
            ..config
        })
        .collect()
}

fn modes() -> Vec<ParticleConfig> {
    let base = ParticleConfig::default();
    vec![
        ParticleConfig {
            detection_sets: SetMode::Threshold { probability: 0.7 },
            ..base.clone()
        },
        ParticleConfig {
            weighting: Weighting::Joint,
            ..base.clone()
        },
        base,
    ]
}

#[test]
fn same_inputs_and_seed_give_identical_tracks() {
    let scene = generate(
        &BoxSceneConfig {
            frames: 60,
            ..BoxSceneConfig::default()
        },
        5,
    );
    for config in modes() {
        let a = run(&config, &scene.frames, 9);
        assert_eq!(
            a,
            run(&config, &scene.frames, 9),
            "{:?}",
            config.detection_sets
        );
        assert!(
            a.iter().map(Vec::len).sum::<usize>() > 100,
            "the scene is tracked"
        );
    }
}

#[test]
fn weights_ids_and_existence_stay_sane_on_dense_noisy_scenes() {
    for seed in 0..4 {
        let scene = generate(
            &BoxSceneConfig {
                frames: 40,
                objects: 30,
                clutter_per_frame: 4.0,
                miss: 0.2,
                ..BoxSceneConfig::default()
            },
            seed,
        );
        for config in modes() {
            let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
            let mut rng = Rng::seed_from_u64(seed);
            let mut ids = IdSource::new();
            let mut first_seen: Vec<u64> = Vec::new();
            for f in &scene.frames {
                let out = t
                    .step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
                    .unwrap()
                    .to_vec();
                let mut frame_ids: Vec<u64> = out.iter().map(|r| r.id).collect();
                frame_ids.sort();
                frame_ids.dedup();
                assert_eq!(frame_ids.len(), out.len(), "IDs are unique within a frame");
                for r in &out {
                    assert!((0.0..=1.0).contains(&r.existence), "{r:?}");
                    assert!(r.existence >= config.report_existence);
                    let b = r.bbox;
                    let all = [b.cx, b.cy, b.w, b.h]
                        .into_iter()
                        .chain(r.variance_px2)
                        .chain(r.velocity_px_s);
                    assert!(all.into_iter().all(f64::is_finite), "{r:?}");
                    assert!(r.variance_px2.iter().all(|&v| v >= 0.0));
                    if !first_seen.contains(&r.id) {
                        // A new ID is larger than every ID handed out before it.
                        assert!(
                            first_seen.iter().all(|&old| old < r.id),
                            "ID {} reused or out of order",
                            r.id
                        );
                        first_seen.push(r.id);
                    }
                }
                let bins = t.bins();
                assert!(bins.len() <= config.max_bins);
                let total: f64 = bins.iter().map(|b| b.weight).sum();
                assert!(
                    (total - 1.0).abs() < 1e-9,
                    "bin weights are normalised: {total}"
                );
                assert!(bins.iter().all(|b| b.weight.is_finite() && b.weight >= 0.0));
            }
        }
    }
}

/// One car crossing the image, detected with a high score except for frames 11–14; a
/// false box with a middling score appears once, far from it.
fn occlusion_scene() -> Vec<Vec<Detection>> {
    (0..30)
        .map(|k| {
            let mut f = Vec::new();
            if !(10..14).contains(&k) {
                f.push(detection(100.0 + 8.0 * k as f64, 180.0, 80.0, 50.0, 4.0));
            }
            if k == 20 {
                f.push(detection(900.0, 150.0, 60.0, 40.0, 0.5));
            }
            f
        })
        .collect()
}

#[test]
fn a_missed_object_keeps_its_id_and_a_one_frame_false_box_is_no_track() {
    let frames = occlusion_scene();
    for config in modes() {
        // p_S and p_D under which four misses in a row leave the object probably alive.
        let config = ParticleConfig {
            report_max_missed: 10,
            survival: 0.999,
            detection: 0.7,
            ..config
        };
        let out = run(&config, &frames, 1);
        let ids: Vec<u64> = out.iter().flatten().map(|r| r.id).collect();
        let mut distinct = ids.clone();
        distinct.sort();
        distinct.dedup();
        assert_eq!(
            distinct.len(),
            1,
            "{:?}: one track, one ID: {out:?}",
            config.detection_sets
        );
        assert!(
            out[9].len() == 1 && out[15].len() == 1,
            "tracked before and after the gap"
        );
        assert!(
            out.iter().flatten().all(|r| r.bbox.to_xywh().x < 800.0),
            "the false box is never reported"
        );
    }
}

fn distinct_ids(out: &[Vec<TrackReport>]) -> Vec<u64> {
    let mut ids: Vec<u64> = out.iter().flatten().map(|r| r.id).collect();
    ids.sort();
    ids.dedup();
    ids
}

#[test]
fn an_object_lost_by_every_particle_gets_its_id_back_within_label_memory() {
    let frames = occlusion_scene();
    for config in forgetting_modes() {
        let forgetful = ParticleConfig {
            label_memory_s: 0.0,
            ..config.clone()
        };
        let out = run(&forgetful, &frames, 1);
        assert!(
            out[12].is_empty(),
            "{:?}: lost in the gap",
            config.detection_sets
        );
        assert_eq!(
            distinct_ids(&out).len(),
            2,
            "without memory: a new ID after the gap"
        );
        let out = run(&config, &frames, 1);
        assert_eq!(out[15].len(), 1, "tracked again after the gap");
        assert_eq!(
            distinct_ids(&out).len(),
            1,
            "{:?}: one ID: {out:?}",
            config.detection_sets
        );
        assert!(
            out[15][0].age_frames > 10,
            "the age runs on from the first track"
        );
        // The memory has a limit: a longer gap gives a new ID.
        let short = ParticleConfig {
            label_memory_s: 0.25,
            ..config.clone()
        };
        assert_eq!(distinct_ids(&run(&short, &frames, 1)).len(), 2);
    }
}

#[test]
fn an_object_that_stops_while_unseen_gets_its_id_back_where_it_was_last_seen() {
    // 20 px a frame, unseen for frames 10–13, then standing where it was last seen: its
    // predicted box has moved on by 100 px (no overlap), its last box has not.
    let frames: Vec<Vec<Detection>> = (0..20)
        .map(|k| match k {
            0..10 => vec![detection(100.0 + 20.0 * k as f64, 180.0, 80.0, 50.0, 4.0)],
            10..14 => Vec::new(),
            _ => vec![detection(280.0, 180.0, 80.0, 50.0, 4.0)],
        })
        .collect();
    for config in forgetting_modes() {
        let out = run(&config, &frames, 2);
        assert!(out[12].is_empty(), "lost in the gap: {out:?}");
        assert_eq!(out[16].len(), 1, "tracked again: {out:?}");
        assert_eq!(
            distinct_ids(&out),
            vec![1],
            "{:?}: {out:?}",
            config.detection_sets
        );
    }
}

#[test]
fn a_near_car_that_leaves_through_the_border_keeps_its_id_after_a_gap() {
    // A car 2 m to the left, 10 m ahead, coming closer at 2.5 m/s, through a pinhole
    // (f = 700 px): it grows and drifts out of the left border. Unseen in frames 27–30,
    // while it starts to leave, it comes back as the last half, then 37 %, 25 % and 13 % of
    // its box: its predicted box has mostly left the image, but what is visible of it is
    // more than was last seen.
    let frames: Vec<Vec<Detection>> = (0..35)
        .map(|k| {
            let depth_m = 10.0 - 0.25 * k as f64;
            let (cx, w) = (621.0 - 700.0 * 2.0 / depth_m, 700.0 * 1.8 / depth_m);
            let h = 420.0 / depth_m;
            let (x1, x2) = ((cx - w / 2.0).max(0.0), (cx + w / 2.0).min(1242.0));
            let (y1, y2) = ((187.5 - h / 2.0).max(0.0), (187.5 + h / 2.0).min(375.0));
            match k {
                27..31 => Vec::new(),
                _ => vec![detection(x1, y1, x2 - x1, y2 - y1, 4.0)],
            }
        })
        .collect();
    for config in forgetting_modes() {
        let config = ParticleConfig {
            motion: Motion::Perspective,
            ..config
        };
        let out = run(&config, &frames, 2);
        assert!(out[30].is_empty(), "lost in the gap: {out:?}");
        assert!(
            out[32..].iter().any(|f| f.len() == 1),
            "tracked again: {out:?}"
        );
        assert_eq!(
            distinct_ids(&out),
            vec![1],
            "{:?}: {out:?}",
            config.detection_sets
        );
    }
}

#[test]
fn a_box_on_the_border_is_censored_on_that_side_only() {
    let config = ParticleConfig {
        cut_boxes: CutBoxes::Censored,
        ..ParticleConfig::default()
    };
    let image = ImageSize {
        width_px: 1242.0,
        height_px: 375.0,
    };
    let cut = |x: f64, y: f64, w: f64, h: f64| {
        measurement(&detection(x, y, w, h, 1.0), &config, image).cut
    };
    assert_eq!(cut(300.0, 100.0, 80.0, 50.0), UNCUT);
    assert_eq!(cut(0.0, 100.0, 80.0, 50.0), [Cut::Low, Cut::None]);
    assert_eq!(cut(1142.0, 200.0, 100.0, 175.0), [Cut::High, Cut::High]);
    assert_eq!(cut(300.0, 0.5, 80.0, 50.0), [Cut::None, Cut::Low]);
    // Wider than the image: both x edges on the border, taken as measured.
    assert_eq!(cut(0.0, 100.0, 1242.0, 50.0), UNCUT);
    let measured = ParticleConfig::default();
    assert_eq!(
        measurement(&detection(0.0, 100.0, 80.0, 50.0, 1.0), &measured, image).cut,
        UNCUT
    );
}

#[test]
fn a_car_that_passes_out_of_the_image_keeps_its_id_and_its_whole_box_when_censored() {
    // A car 2 m to the left, 10 m ahead, coming closer at 2.5 m/s, through a pinhole
    // (f = 700 px): from frame 27 on its box reaches past the left border, and the detector
    // sees a shrinking part of a growing box (the last frame: 108 of 840 px).
    let visible_width = |k: usize| {
        let depth_m = 10.0 - 0.25 * k as f64;
        let (cx, w) = (621.0 - 700.0 * 2.0 / depth_m, 700.0 * 1.8 / depth_m);
        let h = 420.0 / depth_m;
        let (x1, x2) = ((cx - w / 2.0).max(0.0), (cx + w / 2.0).min(1242.0));
        let (y1, y2) = ((187.5 - h / 2.0).max(0.0), (187.5 + h / 2.0).min(375.0));
        (detection(x1, y1, x2 - x1, y2 - y1, 4.0), w)
    };
    let frames: Vec<Vec<Detection>> = (0..35).map(|k| vec![visible_width(k).0]).collect();
    for config in modes() {
        let censored = ParticleConfig {
            motion: Motion::Perspective,
            cut_boxes: CutBoxes::Censored,
            ..config.clone()
        };
        let out = run(&censored, &frames, 3);
        assert_eq!(
            distinct_ids(&out),
            vec![1],
            "{:?}: {out:?}",
            config.detection_sets
        );
        // The unseen edge is not measured, so the width no longer follows the car's growth
        // (the constant-velocity prediction of a cut pair), but it stays that of the whole
        // car when it reached the border, however little of it is seen.
        let reached = visible_width(27).1;
        for (k, reports) in out.iter().enumerate().skip(30) {
            let seen = visible_width(k).0.bbox.w;
            let track = reports.first().expect("reported");
            assert!(
                track.bbox.w > reached && track.bbox.w > 1.4 * seen,
                "frame {k}: width {}, {reached} px when it reached the border, {seen} seen",
                track.bbox.w,
            );
        }
        // Measured as they are, the boxes make a car that shrinks.
        let out = run(
            &ParticleConfig {
                motion: Motion::Perspective,
                ..config
            },
            &frames,
            3,
        );
        let last = out[34].first().map_or(0.0, |t| t.bbox.w);
        assert!(last < 1.5 * visible_width(34).0.bbox.w, "{last}");
    }
}

#[test]
fn a_key_that_comes_back_takes_the_id_reported_in_its_place() {
    // A near car cut by the image border: the detector's box top jumps by 50 px from frame
    // to frame, far beyond the measurement noise, so each shape gets a key of its own and
    // the heaviest bin switches between the two.
    // For two frames the detector gives both boxes, and both are reported.
    let frames: Vec<Vec<Detection>> = (0..30)
        .map(|k| {
            let x = 1000.0 + 2.0 * k as f64;
            let w = 242.0 - 2.0 * k as f64;
            let tall = detection(x, 126.0, w, 249.0, 6.0);
            let short = detection(x, 180.0, w, 195.0, 6.0);
            match k {
                0..6 => vec![short],
                6..10 => vec![short, tall],
                _ if (k / 2) % 2 == 1 => vec![tall],
                _ => vec![short],
            }
        })
        .collect();
    for config in modes() {
        let config = ParticleConfig {
            measurement_std_position: 0.01,
            measurement_std_size: 0.02,
            acceleration_std_position: 0.5,
            acceleration_std_size: 0.5,
            // Two boxes of one car: the online calibration would learn that the second one
            // is clutter, which is not what this test is about.
            score_memory_frames: 0.0,
            ..config
        };
        let out = run(&config, &frames, 4);
        // Both shapes are followed, a key each, one at a time after the double frames.
        assert!(out[10..].iter().all(|f| f.len() == 1), "{out:?}");
        let top = |k: usize| out[k][0].bbox.to_xywh().y;
        assert!(top(11) < 130.0 && top(12) > 175.0, "{out:?}");
        // When the short key comes back (frame 12), the track keeps the ID it was
        // reported under in frame 11, the tall key's, not the short key's own from before.
        assert_eq!(
            out[12][0].id, out[11][0].id,
            "{:?}: {out:?}",
            config.detection_sets
        );
    }
}

#[test]
fn an_object_that_left_the_image_does_not_pass_its_id_to_the_next_one_there() {
    // A car leaves through the left border; half a second later another enters there.
    let frames: Vec<Vec<Detection>> = (0..16)
        .map(|k| match k {
            0..6 => vec![detection(150.0 - 30.0 * k as f64, 180.0, 80.0, 50.0, 4.0)],
            6..10 => Vec::new(),
            _ => vec![detection(0.0, 182.0, 75.0, 50.0, 4.0)],
        })
        .collect();
    for config in forgetting_modes() {
        let config = ParticleConfig {
            label_memory_s: 2.0,
            ..config
        };
        let out = run(&config, &frames, 2);
        assert_eq!(out[12].len(), 1, "the second car is tracked: {out:?}");
        assert_eq!(
            distinct_ids(&out).len(),
            2,
            "{:?}: two cars, two IDs: {out:?}",
            config.detection_sets
        );
    }
}

#[test]
fn report_min_score_holds_back_tracks_of_improbable_boxes() {
    // Two steady objects: boxes of logit 4 (p = 0.98) and of logit -1 (p = 0.27).
    let frames: Vec<Vec<Detection>> = (0..30)
        .map(|k| {
            let x = 100.0 + 5.0 * k as f64;
            vec![
                detection(x, 180.0, 80.0, 50.0, 4.0),
                detection(x + 500.0, 150.0, 60.0, 40.0, -1.0),
            ]
        })
        .collect();
    let config = ParticleConfig {
        weighting: Weighting::Joint,
        report_min_score: None,
        score_memory_frames: 0.0,
        ..ParticleConfig::default()
    };
    let out = run(&config, &frames, 3);
    assert_eq!(
        out[29].len(),
        2,
        "without the gate both are tracked: {:?}",
        out[29]
    );
    let gated = ParticleConfig {
        report_min_score: Some(0.0),
        ..config
    };
    let out = run(&gated, &frames, 3);
    assert!(
        out[5..]
            .iter()
            .all(|f| f.len() == 1 && f[0].bbox.cx < 700.0),
        "{out:?}"
    );
}

#[test]
fn the_marginal_output_reports_objects_the_heaviest_bin_leaves_out() {
    // Four steady objects whose boxes are real with probability 0.5 and, if real, found
    // with p_D = 0.98: each exists in about half the weight, so the heaviest cardinality bin
    // holds only two or three of them.
    let frames: Vec<Vec<Detection>> = (0..20)
        .map(|_| {
            (0..4)
                .map(|i| detection(100.0 + 250.0 * i as f64, 150.0, 80.0, 50.0, 0.0))
                .collect()
        })
        .collect();
    let map_bin = ParticleConfig {
        particles: 200,
        detection: 0.98,
        report_existence: 0.4,
        report_detected_share: 0.3,
        label_memory_s: 0.0,
        report_min_score: None,
        score_memory_frames: 0.0,
        ..ParticleConfig::default()
    };
    let marginal = ParticleConfig {
        output: OutputFrame::Marginal,
        ..map_bin.clone()
    };
    let mean =
        |out: &[Vec<TrackReport>]| out[5..].iter().map(|f| f.len()).sum::<usize>() as f64 / 15.0;
    for seed in 1..4 {
        let (a, b) = (run(&map_bin, &frames, seed), run(&marginal, &frames, seed));
        assert!(mean(&a) < 3.5, "heaviest bin: {}", mean(&a));
        assert!(
            mean(&b) > mean(&a) + 0.5,
            "marginal {} vs bin {}",
            mean(&b),
            mean(&a)
        );
    }
}

#[test]
fn coasting_tracks_are_reported_only_within_report_max_missed() {
    let frames = occlusion_scene();
    let config = ParticleConfig {
        report_max_missed: 1,
        survival: 0.999,
        detection: 0.7,
        ..ParticleConfig::default()
    };
    let out = run(&config, &frames, 1);
    assert_eq!(out[10].len(), 1, "first missed frame: still reported");
    assert!(!out[10][0].detected);
    assert!(
        out[11].is_empty() && out[13].is_empty(),
        "later missed frames: not reported"
    );
    assert_eq!(out[14].len(), 1);
    assert!(out[14][0].detected && out[14][0].age_frames > 10);
}

#[test]
fn bad_boxes_are_rejected_and_leave_the_tracker_as_it_was() {
    let frames = occlusion_scene();
    let config = ParticleConfig::default();
    let bad_frames = [
        vec![detection(10.0, 10.0, -5.0, 10.0, 1.0)],
        vec![detection(10.0, 10.0, 5.0, 10.0, f64::NAN)],
        vec![detection(f64::INFINITY, 10.0, 5.0, 10.0, 1.0)],
        vec![Detection {
            variance_px2: Some([1.0, -1.0, 1.0, 1.0]),
            ..detection(10.0, 10.0, 5.0, 10.0, 1.0)
        }],
    ];
    for bad in &bad_frames {
        let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
        let mut rng = Rng::seed_from_u64(1);
        let mut ids = IdSource::new();
        let mut out = Vec::new();
        for (k, f) in frames.iter().enumerate() {
            if k == 5 {
                let err = t
                    .step(0.1, Frame::Boxes(bad), &mut rng, &mut ids)
                    .unwrap_err();
                assert!(matches!(err, InputError::Box { index: 0, .. }), "{err}");
            }
            out.push(
                t.step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
                    .unwrap()
                    .to_vec(),
            );
        }
        assert_eq!(
            out,
            run(&config, &frames, 1),
            "a rejected frame changes nothing"
        );
    }
    let mut t = ParticleTracker::new(config, 1242.0, 375.0).unwrap();
    let err = t.step(
        0.0,
        Frame::Boxes(&[]),
        &mut Rng::seed_from_u64(1),
        &mut IdSource::new(),
    );
    assert_eq!(err.unwrap_err(), InputError::TimeStep(0.0));
}

#[test]
fn invalid_configs_say_which_value() {
    let bad = ParticleConfig {
        detection: 1.0,
        ..ParticleConfig::default()
    };
    let err = ParticleTracker::new(bad, 100.0, 100.0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("detection"), "{err}");
    assert!(ParticleTracker::new(ParticleConfig::default(), 0.0, 100.0).is_err());
}

#[test]
fn monte_carlo_passes_of_one_object_give_one_track() {
    // Five passes, each a jittered copy of the same box: the births of all passes share an
    // origin, so one track results.
    let frames: Vec<Vec<Vec<Detection>>> = (0..15)
        .map(|k| {
            (0..5)
                .map(|p| {
                    vec![detection(
                        200.0 + 5.0 * k as f64 + p as f64,
                        150.0 - p as f64,
                        90.0,
                        60.0,
                        3.0,
                    )]
                })
                .collect()
        })
        .collect();
    let config = ParticleConfig {
        detection_sets: SetMode::MonteCarlo,
        ..ParticleConfig::default()
    };
    let mut t = ParticleTracker::new(config, 1242.0, 375.0).unwrap();
    let mut rng = Rng::seed_from_u64(2);
    let mut ids = IdSource::new();
    let mut seen = Vec::new();
    for f in &frames {
        for r in t.step(0.1, Frame::Samples(f), &mut rng, &mut ids).unwrap() {
            seen.push(r.id);
        }
    }
    seen.dedup();
    assert_eq!(seen.len(), 1, "{seen:?}");
    let err = t
        .step(0.1, Frame::Samples(&[]), &mut rng, &mut ids)
        .unwrap_err();
    assert_eq!(err, InputError::NoPasses);
}

/// Every detection-set mode, the baseline, and a variant with the other output, motion and
/// measurement choices: the configs of the state round trip.
fn round_trip_configs() -> Vec<(&'static str, ParticleConfig)> {
    let base = ParticleConfig::default();
    vec![
        ("stochastic", base.clone()),
        (
            "mc",
            ParticleConfig {
                detection_sets: SetMode::MonteCarlo,
                ..base.clone()
            },
        ),
        (
            "threshold",
            ParticleConfig {
                detection_sets: SetMode::Threshold { probability: 0.5 },
                weighting: Weighting::Joint,
                ..base.clone()
            },
        ),
        (
            "baseline",
            crate::formats::particle::defaults(crate::formats::particle::Variant::Baseline).tracker,
        ),
        (
            "marginal, perspective, censored, heavy tails, score gate",
            ParticleConfig {
                output: OutputFrame::Marginal,
                motion: Motion::Perspective,
                cut_boxes: CutBoxes::Censored,
                measurement_outlier_share: 0.1,
                report_min_score: Some(-1.0),
                report_min_hits: 2,
                ..base.clone()
            },
        ),
        (
            "adaptive p_D, clutter and calibration",
            ParticleConfig {
                rate_memory_frames: 30.0,
                score_memory_frames: 20.0,
                ..base
            },
        ),
    ]
}

/// A generated scene's frames, each as five Monte-Carlo passes: jittered copies of the
/// detections, each pass missing a different quarter of them.
fn sample_sets(frames: &[Vec<Detection>]) -> Vec<Vec<Vec<Detection>>> {
    frames
        .iter()
        .map(|f| {
            (0..5)
                .map(|p| {
                    f.iter()
                        .enumerate()
                        .filter(|(j, _)| (j + p) % 4 != 0)
                        .map(|(_, d)| Detection {
                            bbox: BoxCxcywh {
                                cx: d.bbox.cx + p as f64 - 2.0,
                                cy: d.bbox.cy + 1.0 - 0.5 * p as f64,
                                ..d.bbox
                            },
                            ..*d
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// A report's numbers as bits, so that the comparison is exact (-0 ≠ 0, NaN = NaN).
fn report_bits(reports: &[TrackReport]) -> Vec<Vec<u64>> {
    reports
        .iter()
        .map(|r| {
            let b = r.bbox;
            [b.cx, b.cy, b.w, b.h, r.existence]
                .into_iter()
                .chain(r.variance_px2)
                .chain(r.velocity_px_s)
                .map(f64::to_bits)
                .chain([r.id, r.age_frames as u64, r.hits as u64, r.detected as u64])
                .collect()
        })
        .collect()
}

#[test]
fn a_tracker_read_back_from_its_state_steps_exactly_as_the_one_that_wrote_it() {
    use crate::formats::state::{decode, encode};
    let scene = generate(
        &BoxSceneConfig {
            frames: 50,
            objects: 12,
            clutter_per_frame: 2.0,
            miss: 0.15,
            ..BoxSceneConfig::default()
        },
        3,
    );
    let samples = sample_sets(&scene.frames);
    let (width, height) = (1242.0, 375.0);
    for (name, config) in round_trip_configs() {
        let mc = config.detection_sets == SetMode::MonteCarlo;
        let frame = |k: usize| {
            if mc {
                Frame::Samples(&samples[k])
            } else {
                Frame::Boxes(&scene.frames[k])
            }
        };
        for split in [1, 20] {
            let mut tracker = ParticleTracker::new(config.clone(), width, height).unwrap();
            let mut rng = Rng::seed_from_u64(8);
            let mut ids = IdSource::new();
            for k in 0..split {
                tracker.step(0.1, frame(k), &mut rng, &mut ids).unwrap();
            }
            // The tracker's state and what its caller owns: the generator and the ID source.
            let bytes = encode(&(tracker.state(), &rng, &ids)).unwrap();
            let (state, mut rng_read, mut ids_read): (ParticleState, Rng, IdSource) =
                decode(&bytes).unwrap();
            assert_eq!(
                encode(&(&state, &rng_read, &ids_read)).unwrap(),
                bytes,
                "{name}: re-encoded state bytes"
            );
            let mut read = ParticleTracker::from_state(config.clone(), width, height, state)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let mut reported = 0;
            for k in split..scene.frames.len() {
                let a = tracker.step(0.1, frame(k), &mut rng, &mut ids).unwrap();
                let a = report_bits(a);
                let b = read
                    .step(0.1, frame(k), &mut rng_read, &mut ids_read)
                    .unwrap();
                assert_eq!(a, report_bits(b), "{name}, split {split}, frame {k}");
                assert_eq!(tracker.last_stats(), read.last_stats(), "{name}, frame {k}");
                reported += a.len();
            }
            assert!(
                reported > 50,
                "{name}: the scene is tracked ({reported} reports)"
            );
            assert_eq!(
                encode(&(tracker.state(), &rng, &ids)).unwrap(),
                encode(&(read.state(), &rng_read, &ids_read)).unwrap(),
                "{name}: states at the end"
            );
        }
    }
}

#[test]
fn a_state_that_does_not_fit_is_an_error() {
    let config = ParticleConfig::default();
    let frames = occlusion_scene();
    let mut tracker = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
    let (mut rng, mut ids) = (Rng::seed_from_u64(1), IdSource::new());
    for f in &frames[..12] {
        tracker
            .step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
            .unwrap();
    }
    let state = tracker.state().clone();
    assert!(state.bins.len() > 1, "several bins: {:?}", tracker.bins());
    let from = |config: &ParticleConfig, state: &ParticleState| {
        ParticleTracker::from_state(config.clone(), 1242.0, 375.0, state.clone()).map(|_| ())
    };
    assert_eq!(from(&config, &state), Ok(()));
    let err = from(
        &ParticleConfig {
            max_bins: 1,
            ..config.clone()
        },
        &state,
    )
    .unwrap_err();
    assert!(
        matches!(err, StateFitError::BinCount { max_bins: 1, .. }),
        "{err}"
    );
    let err =
        ParticleTracker::from_state(config.clone(), 1280.0, 375.0, state.clone()).unwrap_err();
    assert!(err.to_string().contains("1242×375"), "{err}");
    let bad_config = ParticleConfig {
        survival: 2.0,
        ..config.clone()
    };
    assert!(matches!(
        from(&bad_config, &state),
        Err(StateFitError::Config(_))
    ));
    let broken = |change: &dyn Fn(&mut ParticleState)| {
        let mut s = state.clone();
        change(&mut s);
        from(&config, &s).unwrap_err().to_string()
    };
    assert!(broken(&|s| s.bins.clear()).contains("0 cardinality bins"));
    assert!(broken(&|s| s.bins[0].weight = f64::NAN).contains("weights"));
    assert!(broken(&|s| s.bins.iter_mut().for_each(|b| b.weight = 0.0)).contains("weights"));
    assert!(broken(&|s| s.next_key = 0).contains("never handed out"));
    let held = state
        .bins
        .iter()
        .find(|b| !b.components.is_empty())
        .expect("a bin with an object")
        .components[0];
    let twice = broken(&|s| {
        let b = s
            .bins
            .iter_mut()
            .find(|b| !b.components.is_empty())
            .unwrap();
        b.components.push(held);
    });
    assert!(twice.contains("held twice"), "{twice}");
    assert!(broken(&|s| {
        let t = s.labels.tracks[0];
        s.labels.tracks.push(t);
    })
    .contains("track of key"));
    assert!(broken(&|s| s.rates.clutter = f64::NAN).contains("clutter counts"));
    assert!(broken(&|s| s.rates.missed = -1.0).contains("clutter counts"));
}

/// Runs `config` over a generated scene and returns the rates the filter ends with.
fn learnt_rates(config: &ParticleConfig, scene: &BoxSceneConfig, seed: u64) -> Rates {
    let scene = generate(scene, seed);
    let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
    let mut rng = Rng::seed_from_u64(seed);
    let mut ids = IdSource::new();
    for f in &scene.frames {
        t.step(0.1, Frame::Boxes(f), &mut rng, &mut ids).unwrap();
    }
    t.rates()
}

#[test]
fn the_online_rates_find_the_scene_s_clutter_rate_and_detection_probability() {
    // Every box enters the sets (threshold 0), so the clutter in the sets is the scene's; no
    // occlusions, so an object in view is detected with 1 − miss.
    for (clutter, miss) in [(3.0, 0.25), (0.3, 0.05), (6.0, 0.4)] {
        let scene = BoxSceneConfig {
            frames: 400,
            objects: 6,
            clutter_per_frame: clutter,
            miss,
            occlusion_start: 0.0,
            ..BoxSceneConfig::default()
        };
        let config = ParticleConfig {
            detection_sets: SetMode::Threshold { probability: 0.0 },
            rate_memory_frames: 1000.0,
            report_min_hits: 2,
            ..ParticleConfig::default()
        };
        for seed in [1, 2] {
            let r = learnt_rates(&config, &scene, seed);
            eprintln!("clutter {clutter}, miss {miss}, seed {seed}: {r:?}");
            assert!(
                (r.clutter_per_frame - clutter).abs() < 0.25 * clutter + 0.1,
                "clutter {clutter}, miss {miss}, seed {seed}: {r:?}"
            );
            assert!(
                (r.detection - (1.0 - miss)).abs() < 0.1,
                "clutter {clutter}, miss {miss}, seed {seed}: {r:?}"
            );
        }
        // Fixed rates stay where they were configured.
        let fixed = ParticleConfig {
            rate_memory_frames: 0.0,
            ..config
        };
        let r = learnt_rates(&fixed, &scene, 1);
        assert_eq!((r.detection, r.clutter_per_frame), (0.9, 1.0));
    }
}

#[test]
fn the_rate_prior_holds_the_configured_values_until_data_outweighs_it() {
    use super::rates::{FrameCounts, RateEstimate};
    let config = ParticleConfig {
        rate_memory_frames: 100.0,
        rate_prior_weight: 10.0,
        ..ParticleConfig::default()
    };
    let mut e = RateEstimate::default();
    assert_eq!(
        e.rates(&config),
        Rates {
            detection: 0.9,
            clutter_per_frame: 1.0
        }
    );
    // Ten frames of 4 clutter boxes and half the objects detected: Beta(9 + 10, 1 + 10) and
    // Gamma(10 + 40, 10 + 10), with the first frames discounted by 0.99 a frame.
    for _ in 0..10 {
        e.observe(
            &config,
            FrameCounts {
                detected: 1.0,
                missed: 1.0,
                clutter: 4.0,
            },
        );
    }
    let r = e.rates(&config);
    let n = (1.0 - 0.99f64.powi(10)) / 0.01;
    assert!(
        (r.detection - (9.0 + n) / (10.0 + 2.0 * n)).abs() < 1e-12,
        "{r:?}"
    );
    assert!(
        (r.clutter_per_frame - (10.0 + 4.0 * n) / (10.0 + n)).abs() < 1e-12,
        "{r:?}"
    );
}
