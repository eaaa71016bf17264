//! Detectors run through ONNX Runtime: the occupancy network with variance propagation (and
//! its Monte-Carlo twin), and box detectors with a Monte-Carlo-dropout box head (the shipped
//! synthetic one, the converted COCO CenterNet, or a user's own with the same contract).
//!
//! Boundary: this is the only module that talks to ONNX Runtime; it hands the trackers plain
//! probability maps (and, with the box detector, detections and samples).
//! - [`assets`]: where the ONNX Runtime library and the models are found (flag, environment,
//!   data directory, checkout), and the shipped models compiled into the binary.
//! - [`runtime`]: finds and loads the ONNX Runtime library (`load-dynamic`), once per process,
//!   with a clear error instead of ort's panic when it is missing.
//! - [`image`]: camera images (PNG/JPEG) → the networks' input tensor.
//! - [`model`]: load errors, sessions and the contract check every graph passes at load.
//! - [`occupancy`]: the occupancy network: image → logit mean and variance → probability map.
//! - [`boxes`]: box detectors: image → heatmap peaks → K box samples, mean and covariance.

pub mod assets;
pub mod boxes;
pub mod image;
pub mod model;
pub mod occupancy;
pub mod runtime;
