//! `tracker detect`: one image through a detector: a box detector (`--model synthetic`,
//! `centernet-coco`, or a folder holding `backbone.onnx` and `box_head.onnx`) or the occupancy
//! network (`--model occupancy`, or a folder holding `occupancy_vp.onnx` and `occupancy_mc.onnx`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;

use crate::formats::occupancy as map_files;
use crate::formats::particle;
use crate::inference::boxes::{self, BoxDetections, BoxDetector, DetectOptions};
use crate::inference::image;
use crate::inference::occupancy::{self, OccupancyNet};

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// `synthetic` or `centernet-coco` (box detectors), `occupancy` (the occupancy network), or
    /// a folder with either model's files.
    #[arg(long)]
    pub model: String,
    /// A PNG or JPEG camera image.
    #[arg(long)]
    pub image: PathBuf,
    /// Box detectors: K Monte-Carlo passes of the box head (default 0: dropout off).
    /// Occupancy: also run K Monte-Carlo dropout passes and report their agreement with
    /// propagation.
    #[arg(long)]
    pub samples: Option<usize>,
    /// Box detectors: heatmap peaks below this are not detections.
    #[arg(long, default_value_t = 0.3)]
    pub min_score: f32,
    /// Box detectors: the network sees the image shrunk this many times (boxes come back in
    /// the image's pixels).
    #[arg(long, default_value_t = 1)]
    pub downscale: usize,
    /// Box detectors: draw the boxes (and the sample boxes, thin) over the image.
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Write the uncertainty map u (8-bit PNG, 0 = certain, 255 = u of 1).
    #[arg(long)]
    pub uncertainty: Option<PathBuf>,
    /// Write the probability map (8-bit PNG of P(occupied)).
    #[arg(long)]
    pub probability: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
pub struct McReport {
    pub samples: usize,
    /// One run of min(samples, 100) draws, ms.
    pub ms: f64,
    /// Correlation of log probability-space variance, MC vs propagation, over pixels.
    pub agreement: f64,
}

#[derive(Debug, Serialize)]
pub struct DetectReport {
    pub model: String,
    pub width: usize,
    pub height: usize,
    /// Share of pixels with p ≥ 0.5.
    pub occupied_fraction: f64,
    /// Mean of u over the image.
    pub mean_uncertainty: f64,
    /// Variance propagation, one pass, ms (model loaded).
    pub propagation_ms: f64,
    pub monte_carlo: Option<McReport>,
    pub uncertainty: Option<PathBuf>,
    pub probability: Option<PathBuf>,
}

impl DetectReport {
    pub fn table(&self) -> String {
        let mut out = format!(
            "{} on {} × {}: {:.1} % occupied, mean u {:.3}, propagation {:.1} ms\n",
            self.model,
            self.width,
            self.height,
            100.0 * self.occupied_fraction,
            self.mean_uncertainty,
            self.propagation_ms
        );
        if let Some(mc) = &self.monte_carlo {
            out.push_str(&format!(
                "Monte-Carlo: {} draws ({:.1} ms per run of up to 100); agreement with propagation r = {:.3}\n",
                mc.samples, mc.ms, mc.agreement
            ));
        }
        for (what, path) in [
            ("uncertainty", &self.uncertainty),
            ("probability", &self.probability),
        ] {
            if let Some(p) = path {
                out.push_str(&format!("{what} map: {}\n", p.display()));
            }
        }
        out
    }
}

/// What `detect` found, by kind of model.
#[derive(Debug, Serialize)]
#[serde(untagged)]
pub enum DetectOutcome {
    Boxes(BoxReport),
    Occupancy(DetectReport),
}

impl DetectOutcome {
    pub fn table(&self) -> String {
        match self {
            DetectOutcome::Boxes(r) => r.table(),
            DetectOutcome::Occupancy(r) => r.table(),
        }
    }
}

pub fn run(args: &DetectArgs) -> Result<DetectOutcome> {
    let dir = match args.model.as_str() {
        "occupancy" => occupancy::models_dir()?.join("occupancy"),
        name => boxes::resolve(name),
    };
    if dir.join(boxes::BACKBONE_FILE).is_file() || boxes::NAMED.contains(&args.model.as_str()) {
        return Ok(DetectOutcome::Boxes(run_boxes(args, &dir)?));
    }
    if args.overlay.is_some() {
        bail!("--overlay draws boxes: it needs a box detector");
    }
    Ok(DetectOutcome::Occupancy(run_occupancy(args, &dir)?))
}

/// One detection as `detect --json` prints it.
#[derive(Debug, Serialize)]
pub struct BoxOut {
    pub class: String,
    /// The confidence: the heatmap peak, or its frequency over the samples when the detector
    /// samples the heatmap; in a sample set, the peak as that sample saw it.
    pub score: f32,
    /// Detections of a heatmap-sampling detector with `--samples K`: the deterministic peak
    /// and the share of the K samples the peak passed in.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frequency: Option<f32>,
    /// `[x1, y1, x2, y2]`, pixels.
    #[serde(rename = "box")]
    pub box_xyxy: [f64; 4],
    /// Covariance of the box, 4 × 4 row-major, pixels² (omitted for sample boxes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cov: Option<Vec<f64>>,
}

#[derive(Debug, Serialize)]
pub struct BoxReport {
    pub model: String,
    pub width: usize,
    pub height: usize,
    pub detections: Vec<BoxOut>,
    /// K sample sets (with `--samples K`).
    pub samples: Vec<Vec<BoxOut>>,
    /// Second run (model warm): backbone and peaks, ms.
    pub backbone_ms: f64,
    /// Second run: the box head over every peak × K samples, ms.
    pub head_ms: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overlay: Option<PathBuf>,
}

impl BoxReport {
    pub fn table(&self) -> String {
        let mut out = format!(
            "{} on {} × {}: {} detections ({} sample sets); backbone {:.1} ms, box head {:.1} ms\n",
            self.model,
            self.width,
            self.height,
            self.detections.len(),
            self.samples.len(),
            self.backbone_ms,
            self.head_ms
        );
        for d in &self.detections {
            let sd = d.cov.as_ref().map_or([0.0; 4], |c| {
                [c[0].sqrt(), c[5].sqrt(), c[10].sqrt(), c[15].sqrt()]
            });
            out.push_str(&format!(
                "  {:<12} {:.3}  [{:7.1} {:7.1} {:7.1} {:7.1}]  σ [{:.1} {:.1} {:.1} {:.1}] px\n",
                d.class,
                d.score,
                d.box_xyxy[0],
                d.box_xyxy[1],
                d.box_xyxy[2],
                d.box_xyxy[3],
                sd[0],
                sd[1],
                sd[2],
                sd[3]
            ));
        }
        if let Some(p) = &self.overlay {
            out.push_str(&format!("overlay: {}\n", p.display()));
        }
        out
    }
}

fn run_boxes(args: &DetectArgs, dir: &Path) -> Result<BoxReport> {
    if args.uncertainty.is_some() || args.probability.is_some() {
        bail!("--uncertainty and --probability write occupancy maps: use --model occupancy");
    }
    boxes::installed(&args.model).map_err(anyhow::Error::msg)?;
    let detector = BoxDetector::load(dir, OccupancyNet::stream_threads())?;
    let mut head = detector.head()?;
    let bytes =
        std::fs::read(&args.image).with_context(|| format!("reading {}", args.image.display()))?;
    let rgb = image::decode_image(&bytes, 1 << 26)
        .with_context(|| format!("{}", args.image.display()))?
        .to_rgb8();
    let samples = args.samples.unwrap_or(0);
    if samples > particle::MAX_DETECTOR_SAMPLES {
        bail!(
            "--samples must be at most {}",
            particle::MAX_DETECTOR_SAMPLES
        );
    }
    if !(1..=8).contains(&args.downscale) {
        bail!("--downscale must be 1 to 8");
    }
    let options = DetectOptions {
        samples,
        min_score: args.min_score,
        candidate_score: None,
        sample_membership: true,
        max_detections: 100,
        downscale: args.downscale,
    };
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    // The first run pays for allocation and planning: time the second. The boxes printed come
    // from a fresh head's first call, so they are what a new stream would get.
    head.detect_rgb(w, h, rgb.as_raw(), &options)?;
    head.detect_rgb(w, h, rgb.as_raw(), &options)?;
    let timings = head.last_timings();
    let mut head = detector.head()?;
    let found = head.detect_rgb(w, h, rgb.as_raw(), &options)?;
    let classes = &head.meta().classes;
    let out = |class: usize, score: f32, b: [f64; 4], cov: Option<Vec<f64>>| BoxOut {
        class: classes[class].clone(),
        score,
        peak: None,
        frequency: None,
        box_xyxy: b,
        cov,
    };
    if let Some(path) = &args.overlay {
        let png = overlay(&rgb, &found);
        std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(BoxReport {
        model: args.model.clone(),
        width: w,
        height: h,
        detections: found
            .detections
            .iter()
            .map(|d| BoxOut {
                peak: d.frequency.map(|_| d.peak),
                frequency: d.frequency,
                ..out(d.class, d.score, d.box_xyxy, Some(d.cov_xyxy.to_vec()))
            })
            .collect(),
        samples: found
            .samples
            .iter()
            .map(|set| {
                set.iter()
                    .map(|b| out(b.class, b.score, b.box_xyxy, None))
                    .collect()
            })
            .collect(),
        backbone_ms: timings.backbone.as_secs_f64() * 1e3,
        head_ms: timings.head.as_secs_f64() * 1e3,
        overlay: args.overlay.clone(),
    })
}

/// The image with each detection's box (2 px, colour by class) and its sample boxes (1 px,
/// darker) drawn over it, as PNG.
fn overlay(rgb: &::image::RgbImage, found: &BoxDetections) -> Vec<u8> {
    const COLOURS: [[u8; 3]; 6] = [
        [255, 64, 64],
        [64, 200, 255],
        [255, 220, 0],
        [120, 255, 120],
        [255, 120, 255],
        [255, 160, 60],
    ];
    let mut img = rgb.clone();
    let (w, h) = (img.width() as i64, img.height() as i64);
    let mut rect = |b: &[f64; 4], colour: [u8; 3], thick: i64| {
        let [x1, y1, x2, y2] = b.map(|v| v.round() as i64);
        let mut put = |x: i64, y: i64| {
            if (0..w).contains(&x) && (0..h).contains(&y) {
                img.put_pixel(x as u32, y as u32, ::image::Rgb(colour));
            }
        };
        for t in 0..thick {
            for x in x1..=x2 {
                put(x, y1 + t);
                put(x, y2 - t);
            }
            for y in y1..=y2 {
                put(x1 + t, y);
                put(x2 - t, y);
            }
        }
    };
    for set in &found.samples {
        for b in set {
            let c = COLOURS[b.class % COLOURS.len()].map(|v| v / 2);
            rect(&b.box_xyxy, c, 1);
        }
    }
    for d in &found.detections {
        rect(&d.box_xyxy, COLOURS[d.class % COLOURS.len()], 2);
    }
    let mut png = Vec::new();
    ::image::DynamicImage::ImageRgb8(img)
        .write_to(
            &mut std::io::Cursor::new(&mut png),
            ::image::ImageFormat::Png,
        )
        .expect("encoding PNG into memory");
    png
}

fn run_occupancy(args: &DetectArgs, dir: &Path) -> Result<DetectReport> {
    if let Some(0) = args.samples {
        bail!("--samples must be at least 1");
    }
    let net = OccupancyNet::load(dir, OccupancyNet::stream_threads())?;
    let bytes =
        std::fs::read(&args.image).with_context(|| format!("reading {}", args.image.display()))?;
    let tensor =
        image::decode(&bytes, 1 << 26).with_context(|| format!("{}", args.image.display()))?;
    // The first run pays for allocation and planning; time the second.
    net.propagate(&tensor)?;
    let started = Instant::now();
    let propagated = net.propagate(&tensor)?;
    let propagation_ms = started.elapsed().as_secs_f64() * 1e3;
    let map = propagated.probability_map()?;
    let u = map.uncertainty_u8();
    let occupied = map.probabilities().iter().filter(|&&p| p >= 0.5).count();
    let monte_carlo = match args.samples {
        Some(k) => {
            let started = Instant::now();
            net.monte_carlo(&tensor, k.min(100), true)?;
            let ms = started.elapsed().as_secs_f64() * 1e3;
            let moments = net.monte_carlo_moments(&tensor, k, 100)?;
            Some(McReport {
                samples: k,
                ms,
                agreement: occupancy::agreement(&propagated, &moments),
            })
        }
        None => None,
    };
    let write = |path: &Path, png: Vec<u8>| {
        std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))
    };
    if let Some(p) = &args.uncertainty {
        write(
            p,
            map_files::encode_uncertainty_png(map.width(), map.height(), &u),
        )?;
    }
    if let Some(p) = &args.probability {
        write(p, map_files::encode_probability_png(&map))?;
    }
    Ok(DetectReport {
        model: args.model.clone(),
        width: map.width(),
        height: map.height(),
        occupied_fraction: occupied as f64 / (map.width() * map.height()) as f64,
        mean_uncertainty: u.iter().map(|&v| f64::from(v) / 255.0).sum::<f64>() / u.len() as f64,
        propagation_ms,
        monte_carlo,
        uncertainty: args.uncertainty.clone(),
        probability: args.probability.clone(),
    })
}
