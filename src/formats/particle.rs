//! Particle-mode configuration files (TOML): `[particle]` for the uncertainty-aware tracker and
//! `[baseline]` for the paper's fixed-threshold baseline, every key optional.
//!
//! ```toml
//! [particle]
//! particles = 50
//! detection_sets = "stochastic"   # or "mc"; "threshold" with `threshold = 0.7`
//! weighting = "per_set"           # or "joint"
//! output = "map_bin"              # or "marginal"
//! motion = "constant_velocity"    # or "perspective"
//! cut_boxes = "measured"          # or "censored": a box's edge on the image border is censored
//! calibration = "kitti_car_calibration.toml"   # a `tracker calibrate` file, or "sigmoid" / "identity"
//! frame_interval_s = 0.1
//! image_width_px = 1242
//! image_height_px = 375
//!
//! [particle.detector]             # camera frames only: the box detector that makes the boxes
//! name = "synthetic"              # or "centernet-coco" (or, for replay, a model folder)
//! samples = 20                    # Monte-Carlo passes of the box head; 0 = dropout off
//! min_score = 0.3                 # heatmap peaks below this are not boxes
//! max_detections = 100
//! classes = ["car", "person"]     # track only these detector classes (default: all)
//! downscale = 1                   # the detector sees the frame shrunk this many times (speed)
//! sample_scores = "sampled"       # a heatmap-sampling head's MC boxes carry: "sampled" (the
//!                                 # peak in that sample), "frequency", "kept", or "fixed" (no
//!                                 # heatmap sampling: every set holds every detection)
//!
//! [baseline]
//! threshold = 0.7                 # the baseline always uses threshold sets
//! ```
//!
//! A calibration path is relative to the config file. Unknown keys are errors; values are checked
//! by [`ParticleConfig::validate`]; every error names the file and the section.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use super::calibration::{self as calibration_file, CalibrationFileError};
use super::{parse_toml, TomlFileError};
use crate::core::calibration::Calibration;
use crate::core::particle::tracker::{
    ConfigError, CutBoxes, Motion, OutputFrame, ParticleConfig, SetMode, Weighting,
};

/// Which section a tracker reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    Particle,
    Baseline,
}

impl Variant {
    pub fn section(self) -> &'static str {
        match self {
            Variant::Particle => "particle",
            Variant::Baseline => "baseline",
        }
    }

    fn other(self) -> Variant {
        match self {
            Variant::Particle => Variant::Baseline,
            Variant::Baseline => Variant::Particle,
        }
    }
}

#[derive(Debug, Error)]
pub enum ParticleFileError {
    #[error(transparent)]
    File(#[from] TomlFileError),
    #[error("{}: [{section}]: {source}", path.display())]
    Invalid {
        path: PathBuf,
        section: &'static str,
        #[source]
        source: ConfigError,
    },
    #[error("{}: [{section}] {message}", path.display())]
    Value {
        path: PathBuf,
        section: &'static str,
        message: String,
    },
    /// A key of the section that does not read (a typo, a wrong type, a value not among the
    /// allowed ones: the message lists them).
    #[error("{}: [{section}] {source}", path.display())]
    Section {
        path: PathBuf,
        section: &'static str,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("{}: [{section}] calibration: {source}", path.display())]
    Calibration {
        path: PathBuf,
        section: &'static str,
        #[source]
        source: Box<CalibrationFileError>,
    },
}

/// The file's shape: TOML syntax and section names (each section's keys are read by
/// [`section`], so that its errors name it).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)] // read for the check only
struct File {
    particle: Option<toml::Table>,
    baseline: Option<toml::Table>,
    /// Other trackers' sections are theirs to check.
    occupancy: Option<toml::Value>,
}

/// The `[particle]` section of a file (other keys are [`File`]'s to check).
#[derive(Debug, Deserialize)]
struct ParticleSection {
    particle: Option<Section>,
}

/// The `[baseline]` section of a file.
#[derive(Debug, Deserialize)]
struct BaselineSection {
    baseline: Option<Section>,
}

/// The values of `detection_sets`; `threshold` takes its level from the `threshold` key.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum SetKind {
    Threshold,
    Stochastic,
    #[serde(rename = "mc")]
    MonteCarlo,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Section {
    particles: Option<usize>,
    detection_sets: Option<SetKind>,
    threshold: Option<f64>,
    weighting: Option<Weighting>,
    output: Option<OutputFrame>,
    motion: Option<Motion>,
    cut_boxes: Option<CutBoxes>,
    calibration: Option<String>,
    survival: Option<f64>,
    detection: Option<f64>,
    clutter_per_frame: Option<f64>,
    rate_memory_frames: Option<f64>,
    rate_prior_weight: Option<f64>,
    score_memory_frames: Option<f64>,
    score_prior_weight: Option<f64>,
    birth_per_frame: Option<f64>,
    gate_mahalanobis2: Option<f64>,
    measurement_std_position: Option<f64>,
    measurement_std_size: Option<f64>,
    measurement_outlier_share: Option<f64>,
    measurement_outlier_scale: Option<f64>,
    measurement_std_floor_px: Option<f64>,
    acceleration_std_position: Option<f64>,
    acceleration_std_size: Option<f64>,
    birth_rate_std: Option<f64>,
    report_existence: Option<f64>,
    report_max_missed: Option<u32>,
    report_detected_share: Option<f64>,
    report_min_hits: Option<u32>,
    label_iou: Option<f64>,
    label_memory_s: Option<f64>,
    label_memory_iou: Option<f64>,
    report_min_score: Option<f64>,
    score_decay: Option<f64>,
    score_miss: Option<f64>,
    max_bins: Option<usize>,
    min_bin_weight: Option<f64>,
    frame_interval_s: Option<f64>,
    image_width_px: Option<f64>,
    image_height_px: Option<f64>,
    detector: Option<DetectorSection>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct DetectorSection {
    name: Option<String>,
    samples: Option<usize>,
    min_score: Option<f64>,
    max_detections: Option<usize>,
    classes: Option<Vec<String>>,
    downscale: Option<usize>,
    sample_scores: Option<SampleScores>,
}

/// How camera frames become boxes: which box detector, how many Monte-Carlo passes, which
/// peaks count. Boxes reach the tracker with score logit(peak), so the default `sigmoid`
/// calibration reads the detector's heatmap probability back unchanged.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraDetector {
    /// `synthetic`, `centernet-coco`, or (replay and detect only) a model folder.
    pub name: String,
    /// Monte-Carlo passes of the box head; 0 = one pass with dropout off.
    pub samples: usize,
    pub min_score: f64,
    pub max_detections: usize,
    /// Only these detector classes are tracked; `None` = all.
    pub classes: Option<Vec<String>>,
    /// The detector sees the frame shrunk this many times (1–8; speed on large frames).
    pub downscale: usize,
    /// The score a box of a Monte-Carlo set carries, for a head that samples the heatmap.
    pub sample_scores: SampleScores,
}

/// The score a box of a membership-sampled Monte-Carlo set carries (the filter reads its
/// calibrated probability, and its `mc` mode keeps the box with that probability).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleScores {
    /// The peak as sample k saw it (the sampled heatmap value): the issue's reading, and the
    /// best of the three on the generated camera sequences
    /// (`docs/RESULTS.md`, issue #19).
    #[default]
    Sampled,
    /// The detection's frequency over the K samples: the filter's probability of the box is its
    /// frequency (under the default `sigmoid` calibration), and the box is in the sets where it
    /// passed. The filter's own draw then thins it once more: a particle holds it at a rate of
    /// frequency², which a filter reading the sample's membership as given would not do.
    Frequency,
    /// Probability 1 − 10⁻⁶: membership comes from the samples alone (a particle of pass k
    /// holds exactly sample k's boxes), so a box's share of the particles is its frequency. The
    /// tracks' reported scores lose the detector's confidence.
    Kept,
    /// The head's heatmap samples are not used: every set holds every detection (the
    /// deterministic peaks at or above `min_score`) with its peak, as from a `fixed` head.
    Fixed,
}

/// At most this many Monte-Carlo passes per frame.
pub const MAX_DETECTOR_SAMPLES: usize = 200;

impl Default for CameraDetector {
    fn default() -> Self {
        CameraDetector {
            name: "synthetic".into(),
            samples: 20,
            min_score: 0.3,
            max_detections: 100,
            classes: None,
            downscale: 1,
            sample_scores: SampleScores::default(),
        }
    }
}

/// A tracker's parameters plus what the replay needs to feed it.
#[derive(Clone, Debug, PartialEq)]
pub struct ParticleSettings {
    pub tracker: ParticleConfig,
    /// For camera frames.
    pub camera: CameraDetector,
    /// Seconds between consecutive frames.
    pub frame_interval_s: f64,
    /// Image size, the unit of the normalised measurement space.
    pub image_width_px: f64,
    pub image_height_px: f64,
    /// The `tracker calibrate` file `calibration` names (resolved against the config's folder);
    /// `None` for the built-in maps (`sigmoid`, `identity`). For messages.
    pub calibration_file: Option<PathBuf>,
}

impl ParticleSettings {
    /// The calibration as a message names it: its `tracker calibrate` file, or the built-in
    /// map (`identity`, `sigmoid`, `logistic`, `isotonic`).
    pub fn calibration_name(&self) -> String {
        match (&self.calibration_file, &self.tracker.calibration) {
            (Some(file), _) => file.display().to_string(),
            (None, Calibration::Identity) => "identity".into(),
            (None, Calibration::Sigmoid) => "sigmoid".into(),
            (None, Calibration::Logistic { .. }) => "logistic".into(),
            (None, Calibration::Isotonic { .. }) => "isotonic".into(),
        }
    }
}

/// KITTI's camera: 10 Hz, 1242 × 375.
pub const DEFAULT_FRAME_INTERVAL_S: f64 = 0.1;
pub const DEFAULT_IMAGE_WIDTH_PX: f64 = 1242.0;
pub const DEFAULT_IMAGE_HEIGHT_PX: f64 = 375.0;
/// The paper's best static threshold for its baseline.
pub const BASELINE_THRESHOLD: f64 = 0.7;

/// Built-in settings of a variant (what an empty file gives).
pub fn defaults(variant: Variant) -> ParticleSettings {
    let mut tracker = ParticleConfig::default();
    if variant == Variant::Baseline {
        tracker.detection_sets = SetMode::Threshold {
            probability: BASELINE_THRESHOLD,
        };
    }
    ParticleSettings {
        tracker,
        camera: CameraDetector::default(),
        frame_interval_s: DEFAULT_FRAME_INTERVAL_S,
        image_width_px: DEFAULT_IMAGE_WIDTH_PX,
        image_height_px: DEFAULT_IMAGE_HEIGHT_PX,
        calibration_file: None,
    }
}

fn apply(variant: Variant, s: Section, path: &Path) -> Result<ParticleSettings, ParticleFileError> {
    let section = variant.section();
    let value_error = |message: String| ParticleFileError::Value {
        path: path.to_path_buf(),
        section,
        message,
    };
    let mut out = defaults(variant);
    let t = &mut out.tracker;
    t.particles = s.particles.unwrap_or(t.particles);
    let threshold = s.threshold.unwrap_or(BASELINE_THRESHOLD);
    let threshold_sets = SetMode::Threshold {
        probability: threshold,
    };
    t.detection_sets = match (variant, s.detection_sets) {
        (_, Some(SetKind::Threshold)) | (Variant::Baseline, None) => threshold_sets,
        (Variant::Particle, None) => t.detection_sets.clone(),
        (Variant::Particle, Some(SetKind::Stochastic)) => SetMode::Stochastic,
        (Variant::Particle, Some(SetKind::MonteCarlo)) => SetMode::MonteCarlo,
        (Variant::Baseline, Some(other)) => {
            let other = match other {
                SetKind::Stochastic => SetMode::Stochastic,
                _ => SetMode::MonteCarlo,
            };
            return Err(value_error(format!(
                "detection_sets: the baseline uses \"threshold\" sets, got \"{other}\""
            )));
        }
    };
    if s.threshold.is_some() && !matches!(t.detection_sets, SetMode::Threshold { .. }) {
        return Err(value_error(
            "threshold applies only to detection_sets = \"threshold\"".into(),
        ));
    }
    if let Some(c) = s.calibration.as_deref() {
        t.calibration = match c {
            "sigmoid" => Calibration::Sigmoid,
            "identity" => Calibration::Identity,
            file => {
                let full = path.parent().unwrap_or(Path::new(".")).join(file);
                let calibration = calibration_file::read(&full)
                    .map_err(|source| ParticleFileError::Calibration {
                        path: path.to_path_buf(),
                        section,
                        source: Box::new(source),
                    })?
                    .1;
                out.calibration_file = Some(full);
                // A map fitted on labelled sequences is not refined online unless asked.
                if s.score_memory_frames.is_none() {
                    t.score_memory_frames = 0.0;
                }
                calibration
            }
        };
    }
    macro_rules! set {
        ($($field:ident),*) => { $( if let Some(v) = s.$field { t.$field = v; } )* };
    }
    if s.report_min_score.is_some() {
        t.report_min_score = s.report_min_score;
    }
    set!(
        weighting,
        output,
        motion,
        cut_boxes,
        survival,
        detection,
        clutter_per_frame,
        rate_memory_frames,
        rate_prior_weight,
        score_memory_frames,
        score_prior_weight,
        birth_per_frame,
        gate_mahalanobis2,
        measurement_std_position,
        measurement_std_size,
        measurement_outlier_share,
        measurement_outlier_scale,
        measurement_std_floor_px,
        acceleration_std_position,
        acceleration_std_size,
        birth_rate_std,
        report_existence,
        report_max_missed,
        report_detected_share,
        report_min_hits,
        label_iou,
        label_memory_s,
        label_memory_iou,
        score_decay,
        score_miss,
        max_bins,
        min_bin_weight
    );
    t.validate().map_err(|source| ParticleFileError::Invalid {
        path: path.to_path_buf(),
        section,
        source,
    })?;
    for (name, value, slot) in [
        (
            "frame_interval_s",
            s.frame_interval_s,
            &mut out.frame_interval_s,
        ),
        ("image_width_px", s.image_width_px, &mut out.image_width_px),
        (
            "image_height_px",
            s.image_height_px,
            &mut out.image_height_px,
        ),
    ] {
        if let Some(v) = value {
            if !(v > 0.0 && v.is_finite()) {
                return Err(value_error(format!(
                    "{name} must be positive and finite, got {v}"
                )));
            }
            *slot = v;
        }
    }
    if let Some(d) = s.detector {
        let c = &mut out.camera;
        if let Some(name) = d.name {
            if name.is_empty() || name.len() > 4096 {
                return Err(value_error("detector.name must not be empty".into()));
            }
            c.name = name;
        }
        c.samples = d.samples.unwrap_or(c.samples);
        if c.samples > MAX_DETECTOR_SAMPLES {
            return Err(value_error(format!(
                "detector.samples must be at most {MAX_DETECTOR_SAMPLES}, got {}",
                c.samples
            )));
        }
        c.min_score = d.min_score.unwrap_or(c.min_score);
        if !(c.min_score > 0.0 && c.min_score <= 1.0) {
            return Err(value_error(format!(
                "detector.min_score must be in (0, 1], got {}",
                c.min_score
            )));
        }
        c.sample_scores = d.sample_scores.unwrap_or(c.sample_scores);
        c.max_detections = d.max_detections.unwrap_or(c.max_detections);
        if !(1..=1000).contains(&c.max_detections) {
            return Err(value_error(format!(
                "detector.max_detections must be 1 to 1000, got {}",
                c.max_detections
            )));
        }
        c.downscale = d.downscale.unwrap_or(c.downscale);
        if !(1..=8).contains(&c.downscale) {
            return Err(value_error(format!(
                "detector.downscale must be 1 to 8, got {}",
                c.downscale
            )));
        }
        if let Some(classes) = d.classes {
            if classes.is_empty() || classes.iter().any(|c| c.is_empty() || c.len() > 64) {
                return Err(value_error(
                    "detector.classes must list 1 or more names of 1 to 64 bytes".into(),
                ));
            }
            c.classes = Some(classes);
        }
    }
    Ok(out)
}

/// Parses a config file's text for one variant; `path` names it in errors and anchors relative
/// calibration paths.
pub fn parse(
    text: &str,
    path: &Path,
    variant: Variant,
) -> Result<ParticleSettings, ParticleFileError> {
    let _shape: File = parse_toml(text, path)?;
    let own = section(text, path, variant)?;
    // The other variant's section is checked too: a bad value anywhere in the file is an error.
    section(text, path, variant.other())?;
    apply(variant, own, path)
}

/// A variant's section, read from the file's text so that an error has its line.
fn section(text: &str, path: &Path, variant: Variant) -> Result<Section, ParticleFileError> {
    let read = match variant {
        Variant::Particle => toml::from_str::<ParticleSection>(text).map(|f| f.particle),
        Variant::Baseline => toml::from_str::<BaselineSection>(text).map(|f| f.baseline),
    };
    read.map(Option::unwrap_or_default)
        .map_err(|source| ParticleFileError::Section {
            path: path.to_path_buf(),
            section: variant.section(),
            source: Box::new(source),
        })
}

pub fn read(path: &Path, variant: Variant) -> Result<ParticleSettings, ParticleFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| TomlFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse(&text, path, variant)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_camera_configs_name_their_detectors() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        for (file, name, classes) in [
            ("camera_synthetic.toml", "synthetic", None),
            (
                "camera_coco.toml",
                "centernet-coco",
                Some(vec!["car".to_string(), "person".into()]),
            ),
        ] {
            let p = read(&dir.join(file), Variant::Particle).unwrap();
            assert_eq!(p.tracker.detection_sets, SetMode::MonteCarlo);
            assert_eq!((p.camera.name.as_str(), p.camera.samples), (name, 20));
            assert_eq!(p.camera.classes, classes);
            let b = read(&dir.join(file), Variant::Baseline).unwrap();
            assert_eq!((b.camera.name.as_str(), b.camera.samples), (name, 0));
        }
        let bad = |text: &str| {
            parse(text, Path::new("c.toml"), Variant::Particle)
                .unwrap_err()
                .to_string()
        };
        assert!(bad("[particle.detector]\nsamples = 201\n").contains("at most 200"));
        assert!(bad("[particle.detector]\nmin_score = 0\n").contains("min_score"));
        assert!(bad("[particle.detector]\nclasses = []\n").contains("classes"));
        assert!(bad("[particle.detector]\nshape = 1\n").contains("shape"));
        assert!(bad("[particle.detector]\nsample_scores = \"most\"\n").contains("sample_scores"));
        let p = |text: &str| parse(text, Path::new("c.toml"), Variant::Particle).unwrap();
        assert_eq!(p("").camera.sample_scores, SampleScores::Sampled);
        let fixed = p("[particle.detector]\nsample_scores = \"fixed\"\n").camera;
        assert_eq!(fixed.sample_scores, SampleScores::Fixed);
        let options = crate::inference::boxes::DetectOptions::from(&fixed);
        assert!(
            !options.sample_membership,
            "fixed: the head's heatmap samples are not used"
        );
    }

    #[test]
    fn empty_file_gives_each_variants_defaults() {
        let p = parse("", Path::new("c.toml"), Variant::Particle).unwrap();
        assert_eq!(p, defaults(Variant::Particle));
        let b = parse("", Path::new("c.toml"), Variant::Baseline).unwrap();
        assert_eq!(
            b.tracker.detection_sets,
            SetMode::Threshold { probability: 0.7 }
        );
    }

    #[test]
    fn keys_override_and_sections_are_separate() {
        let text = "[particle]\nparticles = 20\nweighting = \"joint\"\ncut_boxes = \"censored\"\n[baseline]\nthreshold = 0.5\nsurvival = 0.9\n";
        let p = parse(text, Path::new("c.toml"), Variant::Particle).unwrap();
        assert_eq!(p.tracker.particles, 20);
        assert_eq!(p.tracker.weighting, Weighting::Joint);
        assert_eq!(p.tracker.cut_boxes, CutBoxes::Censored);
        assert_eq!(p.tracker.survival, ParticleConfig::default().survival);
        let b = parse(text, Path::new("c.toml"), Variant::Baseline).unwrap();
        assert_eq!(
            b.tracker.detection_sets,
            SetMode::Threshold { probability: 0.5 }
        );
        assert_eq!(b.tracker.survival, 0.9);
        assert_eq!(b.tracker.cut_boxes, CutBoxes::Measured);
    }

    #[test]
    fn the_online_estimates_read_and_are_checked() {
        let text = "[particle]\nrate_memory_frames = 300\nrate_prior_weight = 4\nscore_memory_frames = 50\nscore_prior_weight = 7\n";
        let p = parse(text, Path::new("c.toml"), Variant::Particle).unwrap();
        let t = &p.tracker;
        assert_eq!(
            (
                t.rate_memory_frames,
                t.rate_prior_weight,
                t.score_memory_frames,
                t.score_prior_weight
            ),
            (300.0, 4.0, 50.0, 7.0)
        );
        let d = ParticleConfig::default();
        assert_eq!((d.rate_memory_frames, d.score_memory_frames), (0.0, 2000.0));
        let bad = |text: &str| {
            parse(text, Path::new("c.toml"), Variant::Particle)
                .unwrap_err()
                .to_string()
        };
        for (text, name) in [
            (
                "[particle]\nrate_memory_frames = 0.5\n",
                "rate_memory_frames",
            ),
            ("[particle]\nrate_prior_weight = -1\n", "rate_prior_weight"),
            (
                "[particle]\nscore_memory_frames = -3\n",
                "score_memory_frames",
            ),
            (
                "[particle]\nscore_prior_weight = inf\n",
                "score_prior_weight",
            ),
        ] {
            let e = bad(text);
            assert!(e.contains(name) && e.contains("[particle]"), "{e}");
        }
        // A fitted map is not refined unless asked; the built-in maps are.
        let dir = tempfile::tempdir().unwrap();
        let cal = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs/calibration/kitti_pointrcnn_car.toml"
        );
        for (extra, memory) in [("", 0.0), ("score_memory_frames = 10\n", 10.0)] {
            let c = dir.path().join("c.toml");
            std::fs::write(&c, format!("[particle]\ncalibration = \"{cal}\"\n{extra}")).unwrap();
            assert_eq!(
                read(&c, Variant::Particle)
                    .unwrap()
                    .tracker
                    .score_memory_frames,
                memory
            );
        }
        let sig = parse(
            "[particle]\ncalibration = \"sigmoid\"\n",
            Path::new("c.toml"),
            Variant::Particle,
        );
        assert_eq!(sig.unwrap().tracker.score_memory_frames, 2000.0);
    }

    #[test]
    fn bad_values_and_typos_are_errors_naming_file_and_section() {
        let cases: [(&str, &[&str]); 13] = [
            (
                "[particle]\nparticle = 5\n",
                &["[particle]", "line 2", "unknown field"],
            ),
            ("[particles]\n", &["line 1", "unknown field `particles`"]),
            (
                "[particle]\ndetection = 1.5\n",
                &["[particle]: detection must be in (0, 1)"],
            ),
            (
                "[baseline]\ndetection_sets = \"stochastic\"\n",
                &["[baseline] detection_sets"],
            ),
            (
                "[particle]\ndetection_sets = \"random\"\n",
                &[
                    "[particle]",
                    "expected one of `threshold`, `stochastic`, `mc`",
                ],
            ),
            ("[particle]\nthreshold = 0.5\n", &["threshold applies only"]),
            (
                "[particle]\nweighting = \"best\"\n",
                &[
                    "[particle]",
                    "line 2",
                    "unknown variant `best`, expected `joint` or `per_set`",
                ],
            ),
            (
                "[particle]\noutput = \"all\"\n",
                &["[particle]", "expected `map_bin` or `marginal`"],
            ),
            (
                "[baseline]\nmotion = \"fast\"\n",
                &[
                    "[baseline]",
                    "expected `constant_velocity` or `perspective`",
                ],
            ),
            (
                "[particle]\ncut_boxes = \"clipped\"\n",
                &["[particle]", "expected `measured` or `censored`"],
            ),
            ("[particle]\nlabel_memory_iou = 0\n", &["label_memory_iou"]),
            ("[particle]\nscore_decay = 1\n", &["score_decay"]),
            (
                "[particle]\nimage_width_px = 0\n",
                &["image_width_px must be positive"],
            ),
        ];
        let calibration = "[particle]\ncalibration = \"missing.toml\"\n";
        for (text, needles) in cases
            .into_iter()
            .chain([(calibration, &["[particle] calibration"][..])])
        {
            let err = parse(text, Path::new("c.toml"), Variant::Particle)
                .and_then(|_| parse(text, Path::new("c.toml"), Variant::Baseline))
                .expect_err(text)
                .to_string();
            assert!(
                needles.iter().all(|n| err.contains(n)) && err.contains("c.toml"),
                "{text:?} gave {err}"
            );
        }
    }

    #[test]
    fn every_choice_reads_by_its_name() {
        let text = "[particle]\ndetection_sets = \"mc\"\nweighting = \"per_set\"\n\
                    output = \"marginal\"\nmotion = \"perspective\"\ncut_boxes = \"measured\"\n\
                    [baseline]\ndetection_sets = \"threshold\"\nweighting = \"joint\"\n\
                    output = \"map_bin\"\nmotion = \"constant_velocity\"\n";
        let p = parse(text, Path::new("c.toml"), Variant::Particle)
            .unwrap()
            .tracker;
        assert_eq!(
            (
                p.detection_sets,
                p.weighting,
                p.output,
                p.motion,
                p.cut_boxes
            ),
            (
                SetMode::MonteCarlo,
                Weighting::PerSet,
                OutputFrame::Marginal,
                Motion::Perspective,
                CutBoxes::Measured
            )
        );
        let b = parse(text, Path::new("c.toml"), Variant::Baseline)
            .unwrap()
            .tracker;
        assert_eq!(
            (b.detection_sets, b.weighting, b.output, b.motion),
            (
                SetMode::Threshold { probability: 0.7 },
                Weighting::Joint,
                OutputFrame::MapBin,
                Motion::ConstantVelocity
            )
        );
    }
}
