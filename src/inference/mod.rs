//! Detectors run through ONNX Runtime: the Monte-Carlo-dropout box detector, the occupancy
//! network with variance propagation, and bring-your-own models.
//!
//! Boundary: this is the only module that talks to ONNX Runtime; it hands the trackers plain
//! detections, detection samples and probability maps. Empty until the detector issue (#5).
