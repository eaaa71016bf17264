//! Does a configuration fit the detector's scores? A calibration made for one detector (KITTI
//! PointRCNN's logits) maps another's scores (MOT15's probabilities in [0, 1]) far below the
//! level at which a box can start a track, and the tracker then writes nothing, silently. This
//! module says so: [`start_level`] finds the level a config sets, [`is_misfit`] is the rule,
//! [`ScoreFitCheck`] applies it frame by frame (replay and service sessions). Pure.
//!
//! The rule: at least [`MISFIT_MIN_BOXES`] boxes seen, and at least [`MISFIT_SHARE`] of them
//! with calibrated probability below the start level.

use std::fmt;

use super::calibration::{sigmoid, Calibration};
use super::particle::tracker::{ParticleConfig, SetMode};

/// Fewer boxes than this say nothing about a detector's scores.
pub const MISFIT_MIN_BOXES: usize = 20;
/// Share of boxes below the start level from which a sequence counts as one that no track can
/// start in: "almost every" box, so that a stray high score does not hide the misfit.
pub const MISFIT_SHARE: f64 = 0.99;

/// The setting that keeps a box from starting a track.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum StartGate {
    /// `threshold` of threshold detection sets (the baseline): a box below it is dropped before
    /// the filter sees it.
    Threshold,
    /// `report_min_score` (with `score_decay` and `score_miss`): a track whose boxes all lie
    /// below the level never reaches the score at which tracks are reported.
    ReportMinScore,
}

impl StartGate {
    /// The config key that sets the level.
    pub fn key(self) -> &'static str {
        match self {
            StartGate::Threshold => "threshold",
            StartGate::ReportMinScore => "report_min_score",
        }
    }
}

/// The lowest calibrated probability P(real) at which a box can start a reported track, and
/// the setting that puts it there.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StartLevel {
    pub probability: f64,
    pub gate: StartGate,
    /// The key's value as configured (the threshold, or `report_min_score` in log-odds).
    pub setting: f64,
}

/// The start level `config` sets, or `None` when no setting bars a box for certain (stochastic
/// sets without a report score: any box may enter some particles' sets).
///
/// - Threshold sets drop boxes below `threshold`.
/// - With `report_min_score = m`, a track's score follows `s ← d·s + c` from 0 (d =
///   `score_decay`), where c is at most the larger of its boxes' logit and `score_miss`. If c
///   stays below ℓ = min(m, (1 − d)·m), s stays below m (for m ≤ 0 each step's s is below c;
///   for m > 0 s is below ℓ / (1 − d) = m). So boxes with logit(p) < ℓ cannot make a track
///   reportable, provided `score_miss` < ℓ too (else misses alone may carry it; no level then).
///
/// When both apply, the higher level is the one at fault.
pub fn start_level(config: &ParticleConfig) -> Option<StartLevel> {
    let threshold = match config.detection_sets {
        SetMode::Threshold { probability } => Some(StartLevel {
            probability,
            gate: StartGate::Threshold,
            setting: probability,
        }),
        SetMode::Stochastic | SetMode::MonteCarlo => None,
    };
    let report = config.report_min_score.and_then(|m| {
        let level_logit = m.min((1.0 - config.score_decay) * m);
        (config.score_miss < level_logit).then(|| StartLevel {
            probability: sigmoid(level_logit),
            gate: StartGate::ReportMinScore,
            setting: m,
        })
    });
    match (threshold, report) {
        (Some(t), Some(r)) => Some(if r.probability > t.probability { r } else { t }),
        (t, r) => t.or(r),
    }
}

/// The rule itself: `boxes` seen, `below` of them under the start level.
pub fn is_misfit(boxes: usize, below: usize) -> bool {
    boxes >= MISFIT_MIN_BOXES && below as f64 >= MISFIT_SHARE * boxes as f64
}

/// What a check has seen: box counts and the ranges of raw scores and calibrated
/// probabilities (infinite bounds while empty).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScoreTally {
    /// Frames observed.
    pub frames: u64,
    pub boxes: usize,
    /// Boxes whose probability is below the start level.
    pub below: usize,
    pub score_min: f64,
    pub score_max: f64,
    pub probability_min: f64,
    pub probability_max: f64,
}

impl Default for ScoreTally {
    fn default() -> Self {
        ScoreTally {
            frames: 0,
            boxes: 0,
            below: 0,
            score_min: f64::INFINITY,
            score_max: f64::NEG_INFINITY,
            probability_min: f64::INFINITY,
            probability_max: f64::NEG_INFINITY,
        }
    }
}

/// A config that does not fit the scores: the level, and what was seen.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScoreMisfit {
    pub level: StartLevel,
    pub tally: ScoreTally,
}

/// One line without the config's file and section (which the caller knows): e.g. `120 of 120
/// boxes have P(real) below 0.465, the lowest at which a box can start a track
/// (report_min_score = -0.14); scores 0.6 to 1 map to P(real) 0.2 to 0.24`.
impl fmt::Display for ScoreMisfit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (t, l) = (&self.tally, &self.level);
        write!(
            f,
            "{} of {} boxes have P(real) below {:.3}, the lowest at which a box can start a \
             track ({} = {}); scores {:.4} to {:.4} map to P(real) {:.3} to {:.3}",
            t.below,
            t.boxes,
            l.probability,
            l.gate.key(),
            l.setting,
            t.score_min,
            t.score_max,
            t.probability_min,
            t.probability_max
        )
    }
}

/// The rule applied frame by frame to one stream of boxes (a replayed sequence or a session).
///
/// Per frame, call [`observe`](Self::observe) with each box's (raw score, calibrated
/// probability), or [`observe_scores`](Self::observe_scores) with the raw scores and the
/// calibration; it returns the misfit once, on the first frame after which the rule holds for
/// everything seen so far, and `None` on every other frame. [`verdict`](Self::verdict) applies
/// the rule to everything seen (a replay asks at the end of a sequence).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScoreFitCheck {
    /// `None`: the config bars no box for certain; the check never fires.
    level: Option<StartLevel>,
    tally: ScoreTally,
    /// The misfit has been returned by `observe`: not again.
    reported: bool,
}

impl ScoreFitCheck {
    /// A check against the start level of `config` ([`start_level`]).
    pub fn new(config: &ParticleConfig) -> Self {
        Self::with_level(start_level(config))
    }

    pub fn with_level(level: Option<StartLevel>) -> Self {
        ScoreFitCheck {
            level,
            tally: ScoreTally::default(),
            reported: false,
        }
    }

    pub fn level(&self) -> Option<StartLevel> {
        self.level
    }

    pub fn tally(&self) -> &ScoreTally {
        &self.tally
    }

    /// One frame's boxes as (raw score, calibrated probability); pairs with a non-finite value
    /// are not counted. Returns the misfit the first time the rule holds.
    pub fn observe(&mut self, boxes: impl IntoIterator<Item = (f64, f64)>) -> Option<ScoreMisfit> {
        let t = &mut self.tally;
        t.frames += 1;
        for (score, probability) in boxes {
            if !(score.is_finite() && probability.is_finite()) {
                continue;
            }
            t.boxes += 1;
            if self.level.is_some_and(|l| probability < l.probability) {
                t.below += 1;
            }
            t.score_min = t.score_min.min(score);
            t.score_max = t.score_max.max(score);
            t.probability_min = t.probability_min.min(probability);
            t.probability_max = t.probability_max.max(probability);
        }
        if self.reported {
            return None;
        }
        let misfit = self.verdict();
        self.reported = misfit.is_some();
        misfit
    }

    /// One frame's raw scores, mapped by `calibration` (as the tracker maps them).
    pub fn observe_scores(
        &mut self,
        calibration: &Calibration,
        scores: impl IntoIterator<Item = f64>,
    ) -> Option<ScoreMisfit> {
        self.observe(scores.into_iter().map(|s| (s, calibration.probability(s))))
    }

    /// The rule on everything seen so far.
    pub fn verdict(&self) -> Option<ScoreMisfit> {
        let level = self.level?;
        is_misfit(self.tally.boxes, self.tally.below).then_some(ScoreMisfit {
            level,
            tally: self.tally,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rule_needs_enough_boxes_and_almost_all_below() {
        let cases: &[(usize, usize, bool)] = &[
            (0, 0, false),
            (19, 19, false),
            (20, 20, true),
            (20, 19, false),
            (100, 99, true),
            (100, 98, false),
            (1000, 990, true),
            (1000, 989, false),
        ];
        for &(boxes, below, expected) in cases {
            assert_eq!(is_misfit(boxes, below), expected, "{below} of {boxes}");
        }
    }

    fn config(sets: SetMode, report_min_score: Option<f64>) -> ParticleConfig {
        ParticleConfig {
            detection_sets: sets,
            report_min_score,
            score_decay: 0.75,
            score_miss: -1.0,
            ..ParticleConfig::default()
        }
    }

    #[test]
    fn start_level_comes_from_the_setting_that_bars_boxes() {
        // Stochastic sets, no report score: nothing bars a box.
        assert_eq!(start_level(&config(SetMode::Stochastic, None)), None);
        // Threshold sets: the threshold.
        let l = start_level(&config(SetMode::Threshold { probability: 0.8 }, None)).unwrap();
        assert_eq!(
            (l.gate, l.probability, l.setting),
            (StartGate::Threshold, 0.8, 0.8)
        );
        // A negative report score m: logit(p) < m.
        let l = start_level(&config(SetMode::Stochastic, Some(-0.5))).unwrap();
        assert_eq!(l.gate, StartGate::ReportMinScore);
        assert!((l.probability - sigmoid(-0.5)).abs() < 1e-15);
        // A positive one: (1 - decay) m, since the score sums a geometric series.
        let l = start_level(&config(SetMode::Stochastic, Some(2.0))).unwrap();
        assert!((l.probability - sigmoid(0.5)).abs() < 1e-15);
        // score_miss above the level: misses could carry a track; no level.
        let mut c = config(SetMode::Stochastic, Some(-2.0));
        c.score_miss = -1.5;
        assert_eq!(start_level(&c), None);
        // Both: the higher one.
        let l = start_level(&config(SetMode::Threshold { probability: 0.3 }, Some(0.0))).unwrap();
        assert_eq!((l.gate, l.probability), (StartGate::ReportMinScore, 0.5));
        let l = start_level(&config(SetMode::Threshold { probability: 0.7 }, Some(0.0))).unwrap();
        assert_eq!(l.gate, StartGate::Threshold);
    }

    /// The level's promise, checked on the score recursion itself: tracks whose every box is
    /// just below the level never reach `report_min_score`.
    #[test]
    fn boxes_below_the_level_never_reach_the_report_score() {
        for m in [-3.0, -0.14, 0.0, 0.01, 1.5] {
            for decay in [0.0, 0.5, 0.9] {
                let mut c = config(SetMode::Stochastic, Some(m));
                c.score_decay = decay;
                c.score_miss = -5.0;
                let level = start_level(&c).unwrap();
                let logit = (level.probability / (1.0 - level.probability)).ln() - 1e-9;
                let mut score: f64 = 0.0;
                for frame in 0..10_000 {
                    // Any share of detection: c ≤ max(logit, score_miss) = logit.
                    let share = if frame % 3 == 0 { 1.0 } else { 0.9 };
                    score = decay * score + share * logit + (1.0 - share) * c.score_miss;
                    assert!(score < m, "m {m}, decay {decay}: {score}");
                }
            }
        }
    }

    #[test]
    fn the_check_reports_once_when_the_rule_first_holds() {
        let level = StartLevel {
            probability: 0.5,
            gate: StartGate::Threshold,
            setting: 0.5,
        };
        let mut check = ScoreFitCheck::with_level(Some(level));
        // 15 boxes in frame 1: too few.
        assert_eq!(check.observe((0..15).map(|i| (i as f64, 0.1))), None);
        assert_eq!(check.verdict(), None);
        // 5 more, one of them non-finite (not counted): 19, still too few.
        let frame: Vec<(f64, f64)> = vec![
            (1.0, 0.2),
            (2.0, 0.2),
            (3.0, 0.2),
            (f64::NAN, 0.1),
            (0.5, 0.3),
        ];
        assert_eq!(check.observe(frame), None);
        // The 20th: reported, with what was seen.
        let misfit = check.observe([(-2.0, 0.05)]).unwrap();
        assert_eq!(misfit.level, level);
        let t = misfit.tally;
        assert_eq!((t.frames, t.boxes, t.below), (3, 20, 20));
        assert_eq!((t.score_min, t.score_max), (-2.0, 14.0));
        assert_eq!((t.probability_min, t.probability_max), (0.05, 0.3));
        // Never again, though it still holds.
        assert_eq!(check.observe([(0.0, 0.1)]), None);
        assert!(check.verdict().is_some());
        // Later boxes above the level can lift it.
        check.observe((0..10).map(|_| (9.0, 0.9)));
        assert_eq!(check.verdict(), None);
        assert_eq!(check.tally().boxes, 31);
    }

    #[test]
    fn fitting_scores_and_configs_without_a_level_never_report() {
        let config = config(SetMode::Threshold { probability: 0.5 }, None);
        let mut check = ScoreFitCheck::new(&config);
        let calibration = Calibration::Identity;
        for frame in 0..50 {
            let scores = (0..10).map(|i| if (i + frame) % 2 == 0 { 0.9 } else { 0.1 });
            assert_eq!(check.observe_scores(&calibration, scores), None);
        }
        assert_eq!(check.tally().below, 250);
        let mut check = ScoreFitCheck::with_level(None);
        for _ in 0..50 {
            assert_eq!(check.observe([(0.0, 0.0); 10]), None);
        }
        assert_eq!(check.verdict(), None);
    }

    #[test]
    fn kitti_calibration_on_probability_scores_is_a_misfit() {
        // The shipped KITTI car calibration σ(0.807 s − 1.958) under report_min_score -0.14:
        // MOT15-style scores in [0, 1] all land near 0.12–0.24.
        let mut c = config(SetMode::Stochastic, Some(-0.139642));
        c.score_decay = 0.756584;
        c.score_miss = -0.751598;
        c.calibration = Calibration::Logistic {
            a: 0.8070072232705386,
            b: -1.9583933272296683,
        };
        let mut check = ScoreFitCheck::new(&c);
        let scores: Vec<f64> = (0..=40).map(|i| f64::from(i) / 40.0).collect();
        let misfit = check.observe_scores(&c.calibration, scores).unwrap();
        assert_eq!(misfit.level.gate, StartGate::ReportMinScore);
        assert_eq!(misfit.tally.below, 41);
        assert!(misfit.tally.probability_max < 0.25);
        let text = misfit.to_string();
        assert!(
            text.starts_with("41 of 41 boxes have P(real) below 0.465")
                && text.contains("(report_min_score = -0.139642)")
                && text.contains("scores 0.0000 to 1.0000 map to P(real) 0.124 to 0.240"),
            "{text}"
        );
    }
}
