//! The occupancy network: an image → per-pixel occupancy logit mean and variance (one
//! sample-free variance-propagation pass), → the probit probability map the occupancy tracker
//! reads; and its Monte-Carlo twin, which draws dropout masks for real.
//!
//! Model contract (checked at load, see `models/occupancy/MODEL_CARD.md`):
//! - `occupancy_vp.onnx`: input `image` float32 `[1, 3, H, W]` (RGB 0..1, H and W multiples
//!   of 16) → outputs `logit_mean` and `logit_var`, float32 `[1, 1, H, W]`.
//! - `occupancy_mc.onnx`: inputs `image` float32 `[1, 3, H, W]`, `mc_dropout` bool scalar and
//!   `samples` int64 `[K]` (only its length counts) → output `logit` float32 `[K, 1, H, W]`:
//!   the backbone once, K dropout masks; deterministic when `mc_dropout` is false.

use std::path::Path;
use std::sync::Mutex;

use ort::session::Session;
use ort::value::{Tensor, TensorElementType, TensorRef};

use super::image::ImageTensor;
use super::model::{check_contract, open, run_error as run};
pub use super::model::{models_dir, ModelError};
use crate::core::occupancy::map::{MapError, OccupancyMap};

/// One pass of variance propagation, cropped to the image.
#[derive(Clone, Debug, PartialEq)]
pub struct Propagated {
    pub width: usize,
    pub height: usize,
    pub logit_mean: Vec<f32>,
    pub logit_var: Vec<f32>,
}

/// The probit approximation of E[σ(x)] for x ~ N(μ, s²): σ(μ / sqrt(1 + π s²/8)). In `f32`
/// with the one-branch logistic, not `core::calibration::sigmoid` (f64, two branches): this is
/// the per-pixel hot path of camera maps, and its bits are pinned by the camera goldens.
pub fn probit_probability(mean: f32, var: f32) -> f32 {
    let k = 1.0 / (1.0 + std::f32::consts::PI * var.max(0.0) / 8.0).sqrt();
    1.0 / (1.0 + (-mean * k).exp())
}

impl Propagated {
    /// The probability map (probit), ready for the occupancy tracker.
    pub fn probability_map(&self) -> Result<OccupancyMap, MapError> {
        let p = self
            .logit_mean
            .iter()
            .zip(&self.logit_var)
            .map(|(&m, &v)| probit_probability(m, v))
            .collect();
        OccupancyMap::new(self.width, self.height, p)
    }

    /// Probability-space variance, Var[σ(x)] for x ~ N(μ, s²), by the probit approximation that
    /// gives the probability: r(1 − r)(1 − κ) with κ = 1/sqrt(1 + π s²/8), r = σ(κμ)
    /// (Daunizeau 2017). On the test scenes it tracks 2000 Monte-Carlo samples better (r = 0.93)
    /// than the delta method (p(1 − p))² s² (r = 0.86).
    pub fn probability_variance(&self) -> Vec<f32> {
        self.logit_mean
            .iter()
            .zip(&self.logit_var)
            .map(|(&m, &v)| {
                let k = 1.0 / (1.0 + std::f32::consts::PI * v.max(0.0) / 8.0).sqrt();
                let r = 1.0 / (1.0 + (-k * m).exp());
                r * (1.0 - r) * (1.0 - k)
            })
            .collect()
    }
}

/// The loaded network (both graphs).
pub struct OccupancyNet {
    vp: Mutex<Session>,
    mc: Mutex<Session>,
}

impl OccupancyNet {
    /// Loads `occupancy_vp.onnx` and `occupancy_mc.onnx` from `dir` and checks their contract.
    /// `intra_threads`: ONNX Runtime threads per run. One stream (replay, detect) runs faster on
    /// every core (at 320 × 240 here: 60 frames/s with 2 threads, 43 with 1); a service with
    /// many sessions gets more from one thread per session's worker.
    pub fn load(dir: &Path, intra_threads: usize) -> Result<Self, ModelError> {
        use TensorElementType::{Bool, Float32, Int64};
        let vp_path = dir.join("occupancy_vp.onnx");
        let mc_path = dir.join("occupancy_mc.onnx");
        let vp = open(&vp_path, intra_threads)?;
        check_contract(
            &vp,
            &vp_path,
            &[("image", Float32, 4)],
            &[("logit_mean", Float32, 4), ("logit_var", Float32, 4)],
            &[],
        )?;
        let mc = open(&mc_path, intra_threads)?;
        check_contract(
            &mc,
            &mc_path,
            &[
                ("image", Float32, 4),
                ("mc_dropout", Bool, 0),
                ("samples", Int64, 1),
            ],
            &[("logit", Float32, 4)],
            &[],
        )?;
        Ok(OccupancyNet {
            vp: Mutex::new(vp),
            mc: Mutex::new(mc),
        })
    }

    /// The shipped network.
    pub fn shipped(intra_threads: usize) -> Result<Self, ModelError> {
        Self::load(&models_dir()?.join("occupancy"), intra_threads)
    }

    /// Threads for a single stream: every core, up to 4.
    pub fn stream_threads() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get().min(4))
    }

    /// One variance-propagation pass.
    pub fn propagate(&self, image: &ImageTensor) -> Result<Propagated, ModelError> {
        let shape = vec![
            1i64,
            3,
            image.padded_height as i64,
            image.padded_width as i64,
        ];
        let input = TensorRef::from_array_view((shape, image.data.as_slice())).map_err(run)?;
        let mut session = self.vp.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session.run(ort::inputs!["image" => input]).map_err(run)?;
        let (_, mean) = outputs["logit_mean"]
            .try_extract_tensor::<f32>()
            .map_err(run)?;
        let (_, var) = outputs["logit_var"]
            .try_extract_tensor::<f32>()
            .map_err(run)?;
        Ok(Propagated {
            width: image.width,
            height: image.height,
            logit_mean: image.crop(mean),
            logit_var: image.crop(var),
        })
    }

    /// `samples` dropout draws of the Monte-Carlo graph in one run (dropout on when
    /// `mc_dropout`), each cropped to the image.
    pub fn monte_carlo(
        &self,
        image: &ImageTensor,
        samples: usize,
        mc_dropout: bool,
    ) -> Result<Vec<Vec<f32>>, ModelError> {
        let n = samples.max(1);
        let plane = image.padded_width * image.padded_height;
        let shape = vec![
            1i64,
            3,
            image.padded_height as i64,
            image.padded_width as i64,
        ];
        let input = TensorRef::from_array_view((shape, image.data.as_slice())).map_err(run)?;
        let flag = Tensor::from_array((Vec::<i64>::new(), vec![mc_dropout])).map_err(run)?;
        let count = Tensor::from_array((vec![n as i64], vec![0i64; n])).map_err(run)?;
        let mut session = self.mc.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session
            .run(ort::inputs!["image" => input, "mc_dropout" => flag, "samples" => count])
            .map_err(run)?;
        let (_, logits) = outputs["logit"].try_extract_tensor::<f32>().map_err(run)?;
        Ok((0..n)
            .map(|k| image.crop(&logits[k * plane..(k + 1) * plane]))
            .collect())
    }
}

/// Pearson correlation of two equally long series.
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

/// Per-pixel moments of many Monte-Carlo draws, accumulated in chunks (memory stays at one
/// chunk of logits).
#[derive(Clone, Debug, PartialEq)]
pub struct McMoments {
    pub samples: usize,
    pub logit_mean: Vec<f64>,
    pub logit_var: Vec<f64>,
    pub probability_mean: Vec<f64>,
    pub probability_var: Vec<f64>,
}

impl OccupancyNet {
    /// `samples` dropout draws, `chunk` at a time, reduced to per-pixel moments (two-pass
    /// within each chunk, merged exactly across chunks).
    pub fn monte_carlo_moments(
        &self,
        image: &ImageTensor,
        samples: usize,
        chunk: usize,
    ) -> Result<McMoments, ModelError> {
        let pixels = image.width * image.height;
        // Sums of x and x² in f64 about a per-pixel shift (the first draw), which keeps the
        // variance free of cancellation.
        let (mut n, mut shift_l, mut shift_p) = (0usize, Vec::new(), Vec::new());
        let (mut sl, mut sll, mut sp, mut spp) = (
            vec![0.0; pixels],
            vec![0.0; pixels],
            vec![0.0; pixels],
            vec![0.0; pixels],
        );
        let sigmoid = crate::core::calibration::sigmoid;
        while n < samples {
            let k = chunk.max(1).min(samples - n);
            for draw in self.monte_carlo(image, k, true)? {
                if shift_l.is_empty() {
                    shift_l = draw.iter().map(|&x| f64::from(x)).collect();
                    shift_p = shift_l.iter().map(|&x| sigmoid(x)).collect();
                }
                for i in 0..pixels {
                    let l = f64::from(draw[i]);
                    let (dl, dp) = (l - shift_l[i], sigmoid(l) - shift_p[i]);
                    sl[i] += dl;
                    sll[i] += dl * dl;
                    sp[i] += dp;
                    spp[i] += dp * dp;
                }
            }
            n += k;
        }
        let m = n as f64;
        let moments = |s: &[f64], ss: &[f64], shift: &[f64]| -> (Vec<f64>, Vec<f64>) {
            (0..pixels)
                .map(|i| {
                    let mean = s[i] / m;
                    (shift[i] + mean, (ss[i] / m - mean * mean).max(0.0))
                })
                .unzip()
        };
        let (logit_mean, logit_var) = moments(&sl, &sll, &shift_l);
        let (probability_mean, probability_var) = moments(&sp, &spp, &shift_p);
        Ok(McMoments {
            samples: n,
            logit_mean,
            logit_var,
            probability_mean,
            probability_var,
        })
    }
}

/// Agreement of variance propagation with Monte-Carlo sampling: the correlation, over pixels,
/// of log probability-space variance (MC: the variance of σ(logit) over the draws; VP:
/// [`Propagated::probability_variance`]), with a floor of 1e-12 under both.
pub fn agreement(propagated: &Propagated, mc: &McMoments) -> f64 {
    let log = |v: f64| (v + 1e-12).ln();
    let a: Vec<f64> = mc.probability_var.iter().map(|&v| log(v)).collect();
    let b: Vec<f64> = propagated
        .probability_variance()
        .iter()
        .map(|&v| log(f64::from(v)))
        .collect();
    correlation(&a, &b)
}

impl OccupancyNet {
    /// A camera frame (`width × height` interleaved RGB) → the probit probability map at full
    /// size. With `downscale` f > 1 the network sees the image shrunk f times (each pixel the
    /// mean of its f × f block, partial blocks at the edges averaged over what they hold), about
    /// f² times faster, and each map pixel takes the value of its block (nearest).
    pub fn camera_map(
        &self,
        width: usize,
        height: usize,
        rgb: &[u8],
        downscale: usize,
    ) -> Result<OccupancyMap, ModelError> {
        let f = downscale.max(1);
        if f == 1 {
            return Ok(self
                .propagate(&super::image::from_rgb8(width, height, rgb))?
                .probability_map()?);
        }
        let (sw, sh, small) = super::image::shrink_rgb8(width, height, rgb, f);
        let low = self
            .propagate(&super::image::from_rgb8(sw, sh, &small))?
            .probability_map()?;
        let p = low.probabilities();
        let mut full = Vec::with_capacity(width * height);
        for y in 0..height {
            let row = &p[(y / f) * sw..(y / f + 1) * sw];
            full.extend((0..width).map(|x| row[x / f]));
        }
        Ok(OccupancyMap::new(width, height, full)?)
    }
}
