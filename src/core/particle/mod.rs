//! Particle mode: the paper's Section III random-finite-set particle filter over detection sets.

pub mod clusters;
pub mod motion;
pub mod tracker;
