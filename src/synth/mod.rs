//! Seeded generators of test scenes: inputs whose ground truth is known, for the trackers' tests,
//! benches and the `tracker synth` command.
//!
//! Pure like the core: no I/O, no clock; a configuration and a seed give the same scene, bit for
//! bit, on every run.

pub mod boxes;
pub mod crossing;
pub mod occupancy;
