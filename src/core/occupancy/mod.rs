//! The pixel-level occupancy tracker (the paper's Section V, "occupancy" mode).

pub mod map;
