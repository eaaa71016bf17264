//! `tracker detect`: one image through a detector. Today: the occupancy network
//! (`--model occupancy`, or a folder holding `occupancy_vp.onnx` and `occupancy_mc.onnx`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;

use crate::formats::occupancy as map_files;
use crate::inference::image;
use crate::inference::occupancy::{self, OccupancyNet};

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// `occupancy` (the shipped network), or a folder with occupancy_vp.onnx and occupancy_mc.onnx.
    #[arg(long)]
    pub model: String,
    /// A PNG or JPEG camera image.
    #[arg(long)]
    pub image: PathBuf,
    /// Also run K Monte-Carlo dropout passes and report their agreement with propagation.
    #[arg(long)]
    pub samples: Option<usize>,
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

pub fn run(args: &DetectArgs) -> Result<DetectReport> {
    let dir = match args.model.as_str() {
        "occupancy" => occupancy::models_dir().join("occupancy"),
        "synthetic" | "centernet-coco" => {
            bail!(
                "--model {}: the box detectors are not built yet (issue #5)",
                args.model
            )
        }
        other => PathBuf::from(other),
    };
    if let Some(0) = args.samples {
        bail!("--samples must be at least 1");
    }
    let net = OccupancyNet::load(&dir, OccupancyNet::stream_threads())?;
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
