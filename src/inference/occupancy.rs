//! The occupancy network: an image → per-pixel occupancy logit mean and variance (one
//! sample-free variance-propagation pass), → the probit probability map the occupancy tracker
//! reads; and its Monte-Carlo twin, which draws dropout masks for real.
//!
//! Model contract (checked at load, see `models/occupancy/MODEL_CARD.md`):
//! - `occupancy_vp.onnx`: input `image` float32 `[1, 3, H, W]` (RGB 0..1, H and W multiples
//!   of 8) → outputs `logit_mean` and `logit_var`, float32 `[1, 1, H, W]`.
//! - `occupancy_mc.onnx`: inputs `image` float32 `[N, 3, H, W]` and `mc_dropout` bool scalar →
//!   output `logit` float32 `[N, 1, H, W]`; deterministic when `mc_dropout` is false.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::session::Session;
use ort::value::{Tensor, TensorElementType, ValueType};
use thiserror::Error;

use super::image::ImageTensor;
use super::runtime::{self, RuntimeError};
use crate::core::occupancy::map::{MapError, OccupancyMap};

#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("model {}: {message}", path.display())]
    Load { path: PathBuf, message: String },
    #[error("model {}: {message}", path.display())]
    Contract { path: PathBuf, message: String },
    #[error("running the occupancy network: {0}")]
    Run(String),
    #[error(transparent)]
    Map(#[from] MapError),
}

/// One pass of variance propagation, cropped to the image.
#[derive(Clone, Debug, PartialEq)]
pub struct Propagated {
    pub width: usize,
    pub height: usize,
    pub logit_mean: Vec<f32>,
    pub logit_var: Vec<f32>,
}

/// The probit approximation of E[σ(x)] for x ~ N(μ, s²): σ(μ / sqrt(1 + π s²/8)).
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

    /// Probability-space variance by the delta method: (p(1 − p))² s² per pixel.
    pub fn probability_variance(&self) -> Vec<f32> {
        self.logit_mean
            .iter()
            .zip(&self.logit_var)
            .map(|(&m, &v)| {
                let p = 1.0 / (1.0 + (-m).exp());
                (p * (1.0 - p)).powi(2) * v
            })
            .collect()
    }
}

/// The loaded network (both graphs).
pub struct OccupancyNet {
    vp: Mutex<Session>,
    mc: Mutex<Session>,
}

fn load_error(path: &Path) -> impl Fn(String) -> ModelError + '_ {
    move |message| ModelError::Load {
        path: path.to_path_buf(),
        message,
    }
}

/// Checks that `session` has exactly these float32 (or bool) inputs and outputs of these ranks.
fn check_contract(
    session: &Session,
    path: &Path,
    inputs: &[(&str, TensorElementType, usize)],
    outputs: &[(&str, TensorElementType, usize)],
) -> Result<(), ModelError> {
    let fail = |message: String| ModelError::Contract {
        path: path.to_path_buf(),
        message,
    };
    for (side, expected, actual) in [
        ("input", inputs, session.inputs()),
        ("output", outputs, session.outputs()),
    ] {
        let names: Vec<&str> = actual.iter().map(|o| o.name()).collect();
        if names.len() != expected.len() {
            return Err(fail(format!(
                "expected {side}s {:?}, found {names:?}",
                expected.iter().map(|e| e.0).collect::<Vec<_>>()
            )));
        }
        for (name, ty, rank) in expected {
            let Some(outlet) = actual.iter().find(|o| o.name() == *name) else {
                return Err(fail(format!("no {side} named `{name}` (found {names:?})")));
            };
            match outlet.dtype() {
                ValueType::Tensor {
                    ty: found, shape, ..
                } if found == ty && shape.len() == *rank => {}
                other => {
                    return Err(fail(format!(
                        "{side} `{name}` must be a {ty:?} tensor of rank {rank}, found {other:?}"
                    )))
                }
            }
        }
    }
    Ok(())
}

fn open(path: &Path) -> Result<Session, ModelError> {
    let env = runtime::environment()?;
    if !path.is_file() {
        return Err(load_error(path)(
            "not found (the models ship in models/; set TRACKER_MODELS to their folder)".into(),
        ));
    }
    // Tiny networks: one intra-op thread beats two here (FINDINGS.md), and the service runs
    // several sessions side by side.
    Session::builder(&env)
        .map_err(|e| load_error(path)(e.to_string()))?
        .with_intra_threads(1)
        .map_err(|e| load_error(path)(e.to_string()))?
        .commit_from_file(path)
        .map_err(|e| load_error(path)(e.to_string()))
}

/// The folder the shipped models live in: `$TRACKER_MODELS`, else `models/` of this checkout.
pub fn models_dir() -> PathBuf {
    std::env::var_os("TRACKER_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("models"))
}

impl OccupancyNet {
    /// Loads `occupancy_vp.onnx` and `occupancy_mc.onnx` from `dir` and checks their contract.
    pub fn load(dir: &Path) -> Result<Self, ModelError> {
        use TensorElementType::{Bool, Float32};
        let vp_path = dir.join("occupancy_vp.onnx");
        let mc_path = dir.join("occupancy_mc.onnx");
        let vp = open(&vp_path)?;
        check_contract(
            &vp,
            &vp_path,
            &[("image", Float32, 4)],
            &[("logit_mean", Float32, 4), ("logit_var", Float32, 4)],
        )?;
        let mc = open(&mc_path)?;
        check_contract(
            &mc,
            &mc_path,
            &[("image", Float32, 4), ("mc_dropout", Bool, 0)],
            &[("logit", Float32, 4)],
        )?;
        Ok(OccupancyNet {
            vp: Mutex::new(vp),
            mc: Mutex::new(mc),
        })
    }

    /// The shipped network.
    pub fn shipped() -> Result<Self, ModelError> {
        Self::load(&models_dir().join("occupancy"))
    }

    /// One variance-propagation pass.
    pub fn propagate(&self, image: &ImageTensor) -> Result<Propagated, ModelError> {
        let run = |e: ort::Error| ModelError::Run(e.to_string());
        let shape = vec![
            1i64,
            3,
            image.padded_height as i64,
            image.padded_width as i64,
        ];
        let input = Tensor::from_array((shape, image.data.clone())).map_err(run)?;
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

    /// `samples` passes of the Monte-Carlo graph in one batch (dropout on when `mc_dropout`),
    /// each cropped to the image.
    pub fn monte_carlo(
        &self,
        image: &ImageTensor,
        samples: usize,
        mc_dropout: bool,
    ) -> Result<Vec<Vec<f32>>, ModelError> {
        let run = |e: ort::Error| ModelError::Run(e.to_string());
        let n = samples.max(1);
        let plane = image.padded_width * image.padded_height;
        let mut data = Vec::with_capacity(n * image.data.len());
        for _ in 0..n {
            data.extend_from_slice(&image.data);
        }
        let shape = vec![
            n as i64,
            3,
            image.padded_height as i64,
            image.padded_width as i64,
        ];
        let input = Tensor::from_array((shape, data)).map_err(run)?;
        let flag = Tensor::from_array((Vec::<i64>::new(), vec![mc_dropout])).map_err(run)?;
        let mut session = self.mc.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session
            .run(ort::inputs!["image" => input, "mc_dropout" => flag])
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

/// Agreement of variance propagation with Monte-Carlo sampling: the correlation, over pixels,
/// of log probability-space variance (MC: the variance of σ(logit) over the samples; VP: the
/// delta method), with a floor of 1e-8 under both.
pub fn agreement(propagated: &Propagated, samples: &[Vec<f32>]) -> f64 {
    let k = samples.len() as f64;
    let pixels = propagated.logit_mean.len();
    let mut mc = Vec::with_capacity(pixels);
    for i in 0..pixels {
        let (mut s, mut ss) = (0.0, 0.0);
        for sample in samples {
            let p = 1.0 / (1.0 + (-f64::from(sample[i])).exp());
            s += p;
            ss += p * p;
        }
        let var = (ss / k - (s / k).powi(2)).max(0.0);
        mc.push((var + 1e-8).ln());
    }
    let vp: Vec<f64> = propagated
        .probability_variance()
        .iter()
        .map(|&v| (f64::from(v) + 1e-8).ln())
        .collect();
    correlation(&mc, &vp)
}
