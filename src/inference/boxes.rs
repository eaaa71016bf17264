//! Box detectors (CenterNet-style): an image → per-class centre heatmap peaks → boxes from a
//! Monte-Carlo-dropout box head, with a covariance per box and K sample sets.
//!
//! A box detector is a folder with two graphs (the contract, checked at load; see
//! `docs/DETECTORS.md`):
//! - `backbone.onnx`: input `image` float32 `[1, 3, H, W]` (RGB 0..1, H and W multiples of
//!   `tracker.input_multiple`) → `heatmap` float32 `[1, C, H/s, W/s]` (per-class centre
//!   probabilities) and `features` float32 `[1, F, H/s, W/s]`;
//! - `box_head.onnx`: inputs `features` float32 `[N, F, h, w]` and `mc_dropout` bool scalar →
//!   `box` float32 `[N, 4, h, w]`, the distances left, top, right, bottom in pixels from the
//!   cell's reference point ((j + ½)·s, (i + ½)·s), and optionally `box_log_var` (same shape,
//!   the log of the predicted variance of each distance, pixels²). Fully convolutional, its
//!   centre output depending only on a P × P patch (`tracker.head_receptive_field`).
//! - metadata: `tracker.classes` (comma-separated, heatmap channel order), `tracker.stride`,
//!   `tracker.input_multiple`, `tracker.head_receptive_field`, optional
//!   `tracker.covariance_scale` (default 1) and `tracker.source`.
//!
//! The backbone runs once per frame; the head runs once on the P × P crops around every peak,
//! tiled K times, so K Monte-Carlo samples cost one small batch. Each [`BoxHead`] owns its
//! ONNX Runtime session, whose random generators are seeded in the graph: a fresh head draws
//! the same dropout masks for the same calls, so a stream's samples repeat run to run.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use ort::session::Session;
use ort::value::{Tensor, TensorElementType, TensorRef};

use super::assets;
use super::image::{self, ImageTensor};
use super::model::{check_contract, open, run_error as run, ModelError};

pub const BACKBONE_FILE: &str = "backbone.onnx";
pub const HEAD_FILE: &str = "box_head.onnx";

/// The detectors known by name: the shipped synthetic one and the COCO CenterNet that
/// `tracker setup` (or, in a checkout, `scripts/setup_centernet.sh`) converts.
pub const NAMED: [&str; 2] = ["synthetic", "centernet-coco"];

/// The folder of a named detector, found in [`assets`]' search order, or `name` itself as a
/// folder.
fn find(name: &str) -> Result<PathBuf, String> {
    let places = assets::Places::from_process();
    match name {
        "synthetic" => assets::shipped_models(&places)
            .map(|dir| dir.join("detector"))
            .map_err(|e| format!("detector synthetic: {e}")),
        "centernet-coco" => assets::centernet_dir(&places).map_err(|e| e.to_string()),
        other => Ok(PathBuf::from(other)),
    }
}

/// The folder of a named detector, or `name` itself as a folder. A named detector that is not
/// found anywhere resolves to its name; [`installed`] says where it was looked for.
pub fn resolve(name: &str) -> PathBuf {
    find(name).unwrap_or_else(|_| PathBuf::from(name))
}

/// Whether a detector's two graphs are where [`resolve`] looks (a cheap check before loading);
/// the error names the places looked in and `tracker setup`.
pub fn installed(name: &str) -> Result<PathBuf, String> {
    let dir = find(name)?;
    for file in [BACKBONE_FILE, HEAD_FILE] {
        if !dir.join(file).is_file() {
            return Err(format!(
                "detector {name}: {} not found",
                dir.join(file).display()
            ));
        }
    }
    Ok(dir)
}

/// What the graphs' metadata says about them.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectorMeta {
    pub classes: Vec<String>,
    /// Pixels per heatmap cell.
    pub stride: usize,
    /// Input sides must be multiples of this.
    pub input_multiple: usize,
    /// P: the head's centre output depends on a P × P patch of features (odd).
    pub receptive_field: usize,
    /// Multiplies (MC variance + predicted variance) into the calibrated covariance.
    pub covariance_scale: f64,
    /// The head predicts its own per-coordinate noise (`box_log_var`).
    pub aleatoric: bool,
    /// The head also samples the heatmap (`tracker.mc_membership = heatmap`, a `heatmap`
    /// output): Monte-Carlo sets differ in which detections they hold, not only in their boxes.
    pub membership: bool,
    pub source: String,
}

/// How the Monte-Carlo samples decide which detections they hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Membership {
    /// Every sample holds every detection (dropout only in the box branch).
    Fixed,
    /// The head samples the heatmap too: sample k holds the candidate peaks that pass in it.
    Heatmap,
}

/// One detection: the mean over the samples (or the deterministic pass).
#[derive(Clone, Debug, PartialEq)]
pub struct BoxDetection {
    /// Index into [`DetectorMeta::classes`].
    pub class: usize,
    /// The detector's confidence: the deterministic heatmap peak, or, when the head samples
    /// the heatmap and K ≥ 1, the detection's frequency over the K samples.
    pub score: f32,
    /// The deterministic heatmap peak (dropout off).
    pub peak: f32,
    /// Share of the K samples in which the peak passes (`None` without heatmap sampling).
    pub frequency: Option<f32>,
    /// `[x1, y1, x2, y2]`, pixels of the input image.
    pub box_xyxy: [f64; 4],
    /// Covariance of `[x1, y1, x2, y2]`, pixels², row-major: `covariance_scale` × (the sample
    /// covariance over the K passes + the mean predicted variance on the diagonal).
    pub cov_xyxy: [f64; 16],
}

/// One box of one Monte-Carlo pass.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleBox {
    pub class: usize,
    /// The peak in this sample: the sampled heatmap with heatmap sampling, else the
    /// deterministic peak.
    pub score: f32,
    pub box_xyxy: [f64; 4],
    /// Index of its detection in [`BoxDetections::detections`].
    pub detection: usize,
}

/// A frame's detector output.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxDetections {
    pub width: usize,
    pub height: usize,
    pub detections: Vec<BoxDetection>,
    /// K sets (one per pass); empty when MC is off. Without heatmap sampling each holds every
    /// detection's k-th box; with it, the detections whose peak passes in sample k.
    pub samples: Vec<Vec<SampleBox>>,
}

/// How to read the heatmap and how many passes to draw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectOptions {
    /// Monte-Carlo passes of the box head; 0 = one deterministic pass (dropout off).
    pub samples: usize,
    /// Heatmap peaks below this are not detections (in a sample, with heatmap sampling).
    pub min_score: f32,
    /// With heatmap sampling and K ≥ 1: the deterministic peaks at or above this are the
    /// candidates whose peak each sample tests (`None`: a third of `min_score`).
    pub candidate_score: Option<f32>,
    /// Use the head's heatmap samples when it has them (`false`: every sample holds every
    /// detection, scored by its deterministic peak, as with a `fixed` head).
    pub sample_membership: bool,
    pub max_detections: usize,
    /// [`BoxHead::detect_rgb`] shrinks the image this many times before the network (box
    /// filter) and scales boxes and covariances back: about f² times less work.
    pub downscale: usize,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            samples: 20,
            min_score: 0.3,
            candidate_score: None,
            sample_membership: true,
            max_detections: 100,
            downscale: 1,
        }
    }
}

impl DetectOptions {
    /// Whether this run samples membership: a `heatmap` head, K ≥ 1 and `sample_membership`.
    pub fn membership(&self, meta: &DetectorMeta) -> bool {
        meta.membership && self.sample_membership && self.samples > 0
    }

    /// The candidates' threshold under heatmap sampling: `candidate_score`, else a third of
    /// `min_score`, never above `min_score`.
    pub fn candidates(&self) -> f32 {
        self.candidate_score
            .unwrap_or(self.min_score / 3.0)
            .min(self.min_score)
    }
}

impl From<&crate::formats::particle::CameraDetector> for DetectOptions {
    fn from(c: &crate::formats::particle::CameraDetector) -> Self {
        DetectOptions {
            samples: c.samples,
            min_score: c.min_score as f32,
            candidate_score: None,
            sample_membership: c.sample_scores != crate::formats::particle::SampleScores::Fixed,
            max_detections: c.max_detections,
            downscale: c.downscale,
        }
    }
}

/// The shared part: backbone and metadata. Heads are per stream ([`BoxDetector::head`]).
pub struct BoxDetector {
    dir: PathBuf,
    backbone: Mutex<Session>,
    intra_threads: usize,
    pub meta: DetectorMeta,
}

/// A box head with its own session (and so its own seeded random generators).
pub struct BoxHead {
    session: Session,
    detector: Arc<BoxDetector>,
    timings: Timings,
}

/// Where the last [`BoxHead::detect`] spent its time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timings {
    /// Backbone run, peak finding and crops.
    pub backbone: std::time::Duration,
    /// The box head's batch (all peaks × K samples) and the moments.
    pub head: std::time::Duration,
}

fn meta_value(session: &Session, path: &Path, key: &str) -> Result<Option<String>, ModelError> {
    let meta = session
        .metadata()
        .map_err(|e| ModelError::contract(path, e.to_string()))?;
    Ok(meta.custom(key))
}

fn meta_number<T: std::str::FromStr>(
    session: &Session,
    path: &Path,
    key: &str,
    default: Option<T>,
) -> Result<T, ModelError> {
    match meta_value(session, path, key)? {
        Some(text) => text.trim().parse().map_err(|_| {
            ModelError::contract(path, format!("metadata `{key}` = {text:?} is not a number"))
        }),
        None => default
            .ok_or_else(|| ModelError::contract(path, format!("metadata `{key}` is missing"))),
    }
}

fn read_meta(
    session: &Session,
    path: &Path,
    aleatoric: bool,
    heatmap_output: bool,
) -> Result<DetectorMeta, ModelError> {
    let classes: Vec<String> = meta_value(session, path, "tracker.classes")?
        .ok_or_else(|| ModelError::contract(path, "metadata `tracker.classes` is missing"))?
        .split(',')
        .map(|c| c.trim().to_string())
        .collect();
    if classes.iter().any(|c| c.is_empty() || c.len() > 64) {
        return Err(ModelError::contract(
            path,
            "metadata `tracker.classes`: every class name must have 1 to 64 bytes",
        ));
    }
    let stride: usize = meta_number(session, path, "tracker.stride", None)?;
    let input_multiple: usize = meta_number(session, path, "tracker.input_multiple", None)?;
    let receptive_field: usize = meta_number(session, path, "tracker.head_receptive_field", None)?;
    let covariance_scale: f64 = meta_number(session, path, "tracker.covariance_scale", Some(1.0))?;
    if !(1..=64).contains(&stride)
        || !(1..=256).contains(&input_multiple)
        || input_multiple % stride != 0
    {
        return Err(ModelError::contract(
            path,
            format!("stride {stride} and input multiple {input_multiple}: the multiple must be a multiple of the stride (1..=64, 1..=256)"),
        ));
    }
    if receptive_field % 2 == 0 || !(1..=63).contains(&receptive_field) {
        return Err(ModelError::contract(
            path,
            format!("head receptive field must be odd, 1..=63, got {receptive_field}"),
        ));
    }
    if !(covariance_scale.is_finite() && covariance_scale > 0.0) {
        return Err(ModelError::contract(
            path,
            format!("covariance scale must be positive, got {covariance_scale}"),
        ));
    }
    let declared = meta_value(session, path, "tracker.mc_membership")?;
    let heat_rf = match declared.as_deref() {
        Some("heatmap") => Some(meta_number(
            session,
            path,
            "tracker.heatmap_receptive_field",
            None,
        )?),
        _ => None,
    };
    let membership = membership_of(
        declared.as_deref(),
        heat_rf,
        receptive_field,
        heatmap_output,
    )
    .map_err(|message| ModelError::contract(path, message))?;
    Ok(DetectorMeta {
        classes,
        stride,
        input_multiple,
        receptive_field,
        covariance_scale,
        aleatoric,
        membership: membership == Membership::Heatmap,
        source: meta_value(session, path, "tracker.source")?.unwrap_or_default(),
    })
}

/// What `tracker.mc_membership` (and, for `heatmap`, `tracker.heatmap_receptive_field`) say,
/// checked against the head's receptive field P and whether the head has a `heatmap` output.
fn membership_of(
    declared: Option<&str>,
    heat_rf: Option<usize>,
    receptive_field: usize,
    heatmap_output: bool,
) -> Result<Membership, String> {
    match (declared, heatmap_output) {
        (None | Some("fixed"), false) => Ok(Membership::Fixed),
        (None | Some("fixed"), true) => Err(
            "the box head has a `heatmap` output: metadata `tracker.mc_membership` must be \
             \"heatmap\" (with `tracker.heatmap_receptive_field`)"
                .into(),
        ),
        (Some("heatmap"), false) => Err(
            "metadata `tracker.mc_membership` = \"heatmap\" but the box head has no `heatmap` output"
                .into(),
        ),
        (Some("heatmap"), true) => match heat_rf {
            Some(rf) if rf % 2 == 1 && rf + 2 <= receptive_field => Ok(Membership::Heatmap),
            other => Err(format!(
                "metadata `tracker.heatmap_receptive_field` must be odd and at most the head's \
                 receptive field − 2 ({}), got {other:?}: the crops must hold every sample's \
                 3 × 3 peak window",
                receptive_field.saturating_sub(2)
            )),
        },
        (Some(other), _) => Err(format!(
            "metadata `tracker.mc_membership` = {other:?}: must be `fixed` or `heatmap`"
        )),
    }
}

/// The head session, whether it has `box_log_var` and whether it has `heatmap`.
fn open_head(path: &Path, intra_threads: usize) -> Result<(Session, bool, bool), ModelError> {
    use TensorElementType::{Bool, Float32};
    let head = open(path, intra_threads)?;
    check_contract(
        &head,
        path,
        &[("features", Float32, 4), ("mc_dropout", Bool, 0)],
        &[("box", Float32, 4)],
        &[("box_log_var", Float32, 4), ("heatmap", Float32, 4)],
    )?;
    let has = |name: &str| head.outputs().iter().any(|o| o.name() == name);
    let (aleatoric, heatmap) = (has("box_log_var"), has("heatmap"));
    Ok((head, aleatoric, heatmap))
}

impl BoxDetector {
    /// Loads `backbone.onnx` and `box_head.onnx` from `dir` and checks their contract.
    pub fn load(dir: &Path, intra_threads: usize) -> Result<Arc<Self>, ModelError> {
        use TensorElementType::Float32;
        let backbone_path = dir.join(BACKBONE_FILE);
        let head_path = dir.join(HEAD_FILE);
        let backbone = open(&backbone_path, intra_threads)?;
        check_contract(
            &backbone,
            &backbone_path,
            &[("image", Float32, 4)],
            &[("heatmap", Float32, 4), ("features", Float32, 4)],
            &[],
        )?;
        let (head, aleatoric, heatmap) = open_head(&head_path, intra_threads)?;
        let meta = read_meta(&backbone, &backbone_path, aleatoric, heatmap)?;
        let head_meta = read_meta(&head, &head_path, aleatoric, heatmap)?;
        if head_meta != meta {
            return Err(ModelError::contract(
                &head_path,
                "metadata differs from the backbone's",
            ));
        }
        Ok(Arc::new(BoxDetector {
            dir: dir.to_path_buf(),
            backbone: Mutex::new(backbone),
            intra_threads,
            meta,
        }))
    }

    /// A fresh head for one stream (a session or a replayed sequence).
    pub fn head(self: &Arc<Self>) -> Result<BoxHead, ModelError> {
        let (session, ..) = open_head(&self.dir.join(HEAD_FILE), self.intra_threads)?;
        Ok(BoxHead {
            session,
            detector: self.clone(),
            timings: Timings::default(),
        })
    }

    /// The image tensor this detector takes.
    pub fn tensor(&self, width: usize, height: usize, rgb: &[u8]) -> ImageTensor {
        image::from_rgb8_padded(width, height, rgb, self.meta.input_multiple)
    }

    /// One backbone pass: the heatmap peaks (cells whose reference point lies in the image)
    /// and their feature crops.
    fn backbone(
        &self,
        image: &ImageTensor,
        options: &DetectOptions,
    ) -> Result<(Vec<Peak>, Vec<f32>), ModelError> {
        let shape = vec![
            1i64,
            3,
            image.padded_height as i64,
            image.padded_width as i64,
        ];
        let input = TensorRef::from_array_view((shape, image.data.as_slice())).map_err(run)?;
        let mut session = self.backbone.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session.run(ort::inputs!["image" => input]).map_err(run)?;
        let (heat_shape, heat) = outputs["heatmap"]
            .try_extract_tensor::<f32>()
            .map_err(run)?;
        let (feat_shape, features) = outputs["features"]
            .try_extract_tensor::<f32>()
            .map_err(run)?;
        let s = self.meta.stride;
        let (gh, gw) = (image.padded_height / s, image.padded_width / s);
        let classes = self.meta.classes.len();
        let expect = |found: &[i64], channels: Option<usize>| {
            found.len() == 4
                && found[0] == 1
                && channels.is_none_or(|c| found[1] as usize == c)
                && found[2] as usize == gh
                && found[3] as usize == gw
        };
        if !expect(heat_shape, Some(classes)) || !expect(feat_shape, None) {
            return Err(ModelError::Run(format!(
                "backbone gave heatmap {heat_shape:?} and features {feat_shape:?}; expected [1, {classes}, {gh}, {gw}] and [1, F, {gh}, {gw}] (stride {s})"
            )));
        }
        let channels = feat_shape[1] as usize;
        let rows = image.height.div_ceil(s).min(gh);
        let cols = image.width.div_ceil(s).min(gw);
        let threshold = if options.membership(&self.meta) {
            options.candidates()
        } else {
            options.min_score
        };
        let peaks = find_peaks(heat, classes, gh, gw, rows, cols, threshold, options);
        let crops = crop_features(
            features,
            channels,
            gh,
            gw,
            self.meta.receptive_field,
            &peaks,
        );
        Ok((peaks, crops))
    }
}

/// A local maximum of one class's heatmap.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Peak {
    class: usize,
    score: f32,
    row: usize,
    col: usize,
}

/// 3 × 3 non-maximum suppression per class (a cell is kept when no neighbour is larger), score
/// at least `threshold`, strongest first (ties by class, row, column), one class per cell, at
/// most `max_detections`.
#[allow(clippy::too_many_arguments)]
fn find_peaks(
    heat: &[f32],
    classes: usize,
    gh: usize,
    gw: usize,
    rows: usize,
    cols: usize,
    threshold: f32,
    options: &DetectOptions,
) -> Vec<Peak> {
    let mut peaks = Vec::new();
    for class in 0..classes {
        let plane = &heat[class * gh * gw..(class + 1) * gh * gw];
        for row in 0..rows {
            for col in 0..cols {
                let v = plane[row * gw + col];
                if v.is_nan() || v < threshold {
                    continue;
                }
                let mut top = true;
                'n: for r in row.saturating_sub(1)..(row + 2).min(gh) {
                    for c in col.saturating_sub(1)..(col + 2).min(gw) {
                        if plane[r * gw + c] > v {
                            top = false;
                            break 'n;
                        }
                    }
                }
                if top {
                    peaks.push(Peak {
                        class,
                        score: v,
                        row,
                        col,
                    });
                }
            }
        }
    }
    peaks.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then((a.class, a.row, a.col).cmp(&(b.class, b.row, b.col)))
    });
    // One object per cell: where several classes peak at the same cell (COCO's car and truck
    // on one vehicle), the strongest class keeps it; otherwise each class would start a track.
    let mut seen = std::collections::HashSet::new();
    peaks.retain(|p| seen.insert((p.row, p.col)));
    peaks.truncate(options.max_detections);
    peaks
}

/// `[peaks, F, P, P]` crops of `[F, gh, gw]` features centred on each peak, zero outside the
/// map (as the head's own zero padding sees it on the full map).
fn crop_features(
    features: &[f32],
    channels: usize,
    gh: usize,
    gw: usize,
    p: usize,
    peaks: &[Peak],
) -> Vec<f32> {
    let r = (p / 2) as isize;
    let mut out = vec![0.0f32; peaks.len() * channels * p * p];
    for (n, peak) in peaks.iter().enumerate() {
        for c in 0..channels {
            let plane = &features[c * gh * gw..(c + 1) * gh * gw];
            let dst = &mut out[(n * channels + c) * p * p..(n * channels + c + 1) * p * p];
            for dy in 0..p {
                let y = peak.row as isize + dy as isize - r;
                if y < 0 || y >= gh as isize {
                    continue;
                }
                for dx in 0..p {
                    let x = peak.col as isize + dx as isize - r;
                    if x >= 0 && x < gw as isize {
                        dst[dy * p + dx] = plane[y as usize * gw + x as usize];
                    }
                }
            }
        }
    }
    out
}

impl BoxHead {
    pub fn meta(&self) -> &DetectorMeta {
        &self.detector.meta
    }

    pub fn last_timings(&self) -> Timings {
        self.timings
    }

    /// Detects boxes in `width × height` interleaved RGB.
    pub fn detect_rgb(
        &mut self,
        width: usize,
        height: usize,
        rgb: &[u8],
        options: &DetectOptions,
    ) -> Result<BoxDetections, ModelError> {
        let f = options.downscale.max(1);
        if f == 1 {
            let tensor = self.detector.tensor(width, height, rgb);
            return self.detect(&tensor, options);
        }
        let (sw, sh, small) = image::shrink_rgb8(width, height, rgb, f);
        let tensor = self.detector.tensor(sw, sh, &small);
        let mut found = self.detect(&tensor, options)?;
        let (k, k2) = (f as f64, (f * f) as f64);
        found.width = width;
        found.height = height;
        for d in &mut found.detections {
            d.box_xyxy = d.box_xyxy.map(|v| v * k);
            d.cov_xyxy = d.cov_xyxy.map(|v| v * k2);
        }
        for b in found.samples.iter_mut().flatten() {
            b.box_xyxy = b.box_xyxy.map(|v| v * k);
        }
        Ok(found)
    }

    /// Detects boxes in a tensor padded to the detector's input multiple.
    pub fn detect(
        &mut self,
        image: &ImageTensor,
        options: &DetectOptions,
    ) -> Result<BoxDetections, ModelError> {
        let meta = &self.detector.meta;
        if image.padded_width % meta.input_multiple != 0
            || image.padded_height % meta.input_multiple != 0
        {
            return Err(ModelError::Run(format!(
                "image padded to {} × {}, not multiples of {}",
                image.padded_width, image.padded_height, meta.input_multiple
            )));
        }
        let started = std::time::Instant::now();
        let (peaks, crops) = self.detector.backbone(image, options)?;
        self.timings.backbone = started.elapsed();
        let started = std::time::Instant::now();
        let result = self.run_head(image, options, &peaks, &crops);
        self.timings.head = started.elapsed();
        result
    }

    fn run_head(
        &mut self,
        image: &ImageTensor,
        options: &DetectOptions,
        peaks: &[Peak],
        crops: &[f32],
    ) -> Result<BoxDetections, ModelError> {
        let meta = &self.detector.meta;
        let mut out = BoxDetections {
            width: image.width,
            height: image.height,
            detections: Vec::with_capacity(peaks.len()),
            samples: vec![Vec::with_capacity(peaks.len()); options.samples],
        };
        if peaks.is_empty() {
            return Ok(out);
        }
        let p = meta.receptive_field;
        let per_crop = crops.len() / peaks.len();
        let channels = per_crop / (p * p);
        let k = options.samples.max(1);
        // Sample-major within each peak: crop n's k-th copy at n·K + k.
        let mut batch = Vec::with_capacity(crops.len() * k);
        for crop in crops.chunks_exact(per_crop) {
            for _ in 0..k {
                batch.extend_from_slice(crop);
            }
        }
        let n = peaks.len() * k;
        let input = TensorRef::from_array_view((
            vec![n as i64, channels as i64, p as i64, p as i64],
            batch.as_slice(),
        ))
        .map_err(run)?;
        let flag =
            Tensor::from_array((Vec::<i64>::new(), vec![options.samples > 0])).map_err(run)?;
        let outputs = self
            .session
            .run(ort::inputs!["features" => input, "mc_dropout" => flag])
            .map_err(run)?;
        let (box_shape, boxes) = outputs["box"].try_extract_tensor::<f32>().map_err(run)?;
        let want = [n as i64, 4, p as i64, p as i64];
        if box_shape[..] != want {
            return Err(ModelError::Run(format!(
                "box head gave {box_shape:?}, expected {want:?}"
            )));
        }
        let log_var = match outputs.get("box_log_var") {
            Some(v) => Some(v.try_extract_tensor::<f32>().map_err(run)?.1),
            None => None,
        };
        // Heatmap sampling: the sampled heatmap of every crop, when the head has one and
        // dropout is on.
        let sampled_heat = match (options.membership(meta), outputs.get("heatmap")) {
            (true, Some(v)) => {
                let (shape, heat) = v.try_extract_tensor::<f32>().map_err(run)?;
                let want = [n as i64, meta.classes.len() as i64, p as i64, p as i64];
                if shape[..] != want {
                    return Err(ModelError::Run(format!(
                        "box head gave heatmap {shape:?}, expected {want:?}"
                    )));
                }
                Some(heat)
            }
            _ => None,
        };
        let centre = (p / 2) * p + p / 2;
        let at = |t: &[f32], sample: usize, coord: usize| t[(sample * 4 + coord) * p * p + centre];
        // The largest sampled heat of the peak's class in the crop's centre 3 × 3 window: the
        // peak as this sample sees it (it may move by one cell).
        let classes = meta.classes.len();
        let window_peak = |heat: &[f32], sample: usize, class: usize| {
            let plane = &heat[(sample * classes + class) * p * p..][..p * p];
            let c = p / 2;
            let mut top = f32::NEG_INFINITY;
            for r in c - 1..=c + 1 {
                for col in c - 1..=c + 1 {
                    top = top.max(plane[r * p + col]);
                }
            }
            top
        };
        let s = meta.stride as f64;
        for (d, peak) in peaks.iter().enumerate() {
            let (rx, ry) = ((peak.col as f64 + 0.5) * s, (peak.row as f64 + 0.5) * s);
            let mut corners = Vec::with_capacity(k);
            let mut predicted = [0.0f64; 4];
            for j in 0..k {
                let sample = d * k + j;
                let dist = |c: usize| f64::from(at(boxes, sample, c));
                corners.push([rx - dist(0), ry - dist(1), rx + dist(2), ry + dist(3)]);
                if let Some(lv) = log_var {
                    for (c, v) in predicted.iter_mut().enumerate() {
                        *v += f64::from(at(lv, sample, c)).min(30.0).exp() / k as f64;
                    }
                }
            }
            let (mean, cov) = moments(&corners, &predicted, meta.covariance_scale);
            if !(mean.iter().all(|v| v.is_finite()) && cov.iter().all(|v| v.is_finite())) {
                return Err(ModelError::Run(format!(
                    "box head gave a non-finite box or variance for the peak at cell ({}, {})",
                    peak.row, peak.col
                )));
            }
            // Per sample: the peak's score there, or `None` when it does not pass.
            let scores: Vec<Option<f32>> = match sampled_heat {
                Some(heat) => (0..k)
                    .map(|j| {
                        let q = window_peak(heat, d * k + j, peak.class);
                        (q >= options.min_score).then_some(q)
                    })
                    .collect(),
                None => vec![Some(peak.score); k],
            };
            let frequency = sampled_heat
                .map(|_| scores.iter().filter(|q| q.is_some()).count() as f32 / k as f32);
            if frequency == Some(0.0) {
                continue; // a candidate that passes in no sample
            }
            let detection = out.detections.len();
            out.detections.push(BoxDetection {
                class: peak.class,
                score: frequency.unwrap_or(peak.score),
                peak: peak.score,
                frequency,
                box_xyxy: mean,
                cov_xyxy: cov,
            });
            for ((set, corner), q) in out.samples.iter_mut().zip(&corners).zip(&scores) {
                if let Some(q) = q {
                    set.push(SampleBox {
                        class: peak.class,
                        score: *q,
                        box_xyxy: *corner,
                        detection,
                    });
                }
            }
        }
        Ok(out)
    }
}

/// Mean and calibrated covariance of K corner samples plus the predicted variances.
fn moments(corners: &[[f64; 4]], predicted: &[f64; 4], scale: f64) -> ([f64; 4], [f64; 16]) {
    let k = corners.len() as f64;
    let mut mean = [0.0; 4];
    for c in corners {
        for a in 0..4 {
            mean[a] += c[a] / k;
        }
    }
    let mut cov = [0.0; 16];
    if corners.len() > 1 {
        for c in corners {
            for a in 0..4 {
                for b in 0..4 {
                    cov[a * 4 + b] += (c[a] - mean[a]) * (c[b] - mean[b]) / (k - 1.0);
                }
            }
        }
    }
    for a in 0..4 {
        cov[a * 4 + a] += predicted[a];
    }
    for v in &mut cov {
        *v *= scale;
    }
    (mean, cov)
}

/// Variance of `[cx, cy, w, h]` from the covariance of `[x1, y1, x2, y2]` (pixels²): what the
/// particle tracker's measurement model takes.
pub fn centre_variance(cov: &[f64; 16]) -> [f64; 4] {
    let c = |a: usize, b: usize| cov[a * 4 + b];
    [
        (c(0, 0) + c(2, 2) + 2.0 * c(0, 2)) / 4.0,
        (c(1, 1) + c(3, 3) + 2.0 * c(1, 3)) / 4.0,
        c(0, 0) + c(2, 2) - 2.0 * c(0, 2),
        c(1, 1) + c(3, 3) - 2.0 * c(1, 3),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peaks_are_local_maxima_above_the_threshold() {
        // One class, 3 × 4 map: a plateau of two equal cells is kept twice, a lower neighbour
        // is suppressed, and cells outside the image's rows/cols are ignored.
        let heat = [
            0.1, 0.9, 0.9, 0.2, //
            0.1, 0.5, 0.1, 0.1, //
            0.7, 0.1, 0.1, 0.95,
        ];
        let options = DetectOptions {
            samples: 0,
            min_score: 0.3,
            candidate_score: None,
            sample_membership: true,
            max_detections: 10,
            downscale: 1,
        };
        let peaks = find_peaks(&heat, 1, 3, 4, 3, 3, 0.3, &options);
        let cells: Vec<(usize, usize)> = peaks.iter().map(|p| (p.row, p.col)).collect();
        assert_eq!(cells, vec![(0, 1), (0, 2), (2, 0)]);
        let top = find_peaks(
            &heat,
            1,
            3,
            4,
            3,
            4,
            0.3,
            &DetectOptions {
                max_detections: 1,
                ..options
            },
        );
        assert_eq!((top[0].row, top[0].col), (2, 3));
        // Two classes peaking at one cell: the stronger one keeps it.
        let two = [0.8, 0.1, 0.6, 0.1];
        let peaks = find_peaks(&two, 2, 1, 2, 1, 2, 0.3, &options);
        assert_eq!(
            peaks.iter().map(|p| (p.class, p.col)).collect::<Vec<_>>(),
            vec![(0, 0)]
        );
    }

    #[test]
    fn membership_metadata_must_match_the_head() {
        use Membership::{Fixed, Heatmap};
        assert_eq!(membership_of(None, None, 5, false), Ok(Fixed));
        assert_eq!(membership_of(Some("fixed"), None, 5, false), Ok(Fixed));
        assert_eq!(
            membership_of(Some("heatmap"), Some(3), 5, true),
            Ok(Heatmap)
        );
        // A heatmap output that the metadata does not declare, and the other way round.
        assert!(membership_of(None, None, 5, true)
            .unwrap_err()
            .contains("tracker.mc_membership"));
        assert!(membership_of(Some("heatmap"), Some(3), 5, false)
            .unwrap_err()
            .contains("no `heatmap` output"));
        // The crop must hold the 3 × 3 window of every sample: RF + 2 <= P, odd.
        for rf in [Some(5), Some(2), None] {
            assert!(membership_of(Some("heatmap"), rf, 5, true).is_err());
        }
        assert!(membership_of(Some("sometimes"), None, 5, false).is_err());
    }

    #[test]
    fn crops_are_zero_outside_the_map() {
        // Two channels of a 2 × 2 map; a 3 × 3 crop at the corner (0, 0).
        let features = [1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0, 40.0];
        let peak = Peak {
            class: 0,
            score: 1.0,
            row: 0,
            col: 0,
        };
        let crop = crop_features(&features, 2, 2, 2, 3, &[peak]);
        assert_eq!(
            crop,
            vec![
                0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 0.0, 3.0, 4.0, //
                0.0, 0.0, 0.0, 0.0, 10.0, 20.0, 0.0, 30.0, 40.0
            ]
        );
    }

    #[test]
    fn centre_variance_follows_the_corner_covariance() {
        // x1 and x2 perfectly correlated (a shift): the width is certain, the centre is not.
        let mut cov = [0.0; 16];
        for (a, b) in [(0, 0), (2, 2), (0, 2), (2, 0)] {
            cov[a * 4 + b] = 4.0;
        }
        cov[5] = 1.0;
        cov[15] = 1.0;
        let v = centre_variance(&cov);
        assert_eq!(v, [4.0, 0.5, 0.0, 2.0]);
        let (mean, cov) = moments(
            &[[0.0, 0.0, 2.0, 2.0], [2.0, 0.0, 4.0, 2.0]],
            &[1.0; 4],
            2.0,
        );
        assert_eq!(mean, [1.0, 0.0, 3.0, 2.0]);
        // Sample variance of x1 is 2, plus 1 predicted, times 2.
        assert_eq!(cov[0], 6.0);
        assert_eq!(cov[2], 4.0);
        assert_eq!(cov[5], 2.0);
    }
}
