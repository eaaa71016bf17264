//! The pure tracking core: geometry, matching, and (with the tracker issues) the particle and
//! occupancy trackers.
//!
//! Invariant: nothing under `core` does I/O, reads a clock, spawns a thread or a task, or draws
//! randomness it was not handed. Time steps and seeded random generators are arguments, so the
//! same inputs and seed give the same outputs bit for bit.

pub mod assignment;
pub mod association;
pub mod calibration;
pub mod geometry;
pub mod logexp;
pub mod occupancy;
pub mod particle;
pub mod rng;
pub mod score_fit;
