//! Detectors run through ONNX Runtime: the occupancy network with variance propagation (and
//! its Monte-Carlo twin), later the Monte-Carlo-dropout box detector and bring-your-own models.
//!
//! Boundary: this is the only module that talks to ONNX Runtime; it hands the trackers plain
//! probability maps (and, with the box detector, detections and samples).
//! - [`runtime`]: finds and loads the ONNX Runtime library (`load-dynamic`), once per process,
//!   with a clear error instead of ort's panic when it is missing.
//! - [`image`]: camera images (PNG/JPEG) → the networks' input tensor.
//! - [`occupancy`]: the occupancy network: image → logit mean and variance → probability map.

pub mod image;
pub mod occupancy;
pub mod runtime;
