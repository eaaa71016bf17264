//! The pixel-level occupancy tracker (the paper's Section V, "occupancy" mode).

pub mod cluster;
pub mod likelihood;
pub mod map;
pub mod normal;
pub mod tracker;
