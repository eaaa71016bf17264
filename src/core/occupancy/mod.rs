//! The pixel-level occupancy tracker (the paper's Section V, "occupancy" mode). The step and
//! its settings are in [`tracker`], which names the file of each stage.

mod association;
pub mod cluster;
mod lifecycle;
pub mod likelihood;
pub mod map;
pub mod motion;
pub mod normal;
mod particles;
mod region;
pub mod state;
pub mod tracker;
