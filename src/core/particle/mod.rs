//! Particle mode: the paper's Section III random-finite-set particle filter over detection sets.
//!
//! [`tracker`] is the filter a caller steps (and where its public names live); the rest are its
//! parts, one job each:
//!
//! - [`config`]: the parameters and their checks;
//! - [`state`]: what the filter carries between frames, as serde data, and the checks a state
//!   read from outside passes;
//! - the stages of a frame, in order: `input` (the frame's boxes: checks, normalised
//!   measurements, birth groups), `predict` (P_k predicted, pair tables), `particles`
//!   (survivals, detection sets, associations, births, weights), `posterior` (resampling into
//!   P_{k+1}, existence), `output` (the output frame's candidates, reports) and [`labels`] (IDs
//!   and label memory);
//! - [`motion`] (the per-object Kalman model) and [`clusters`] (association sums);
//! - [`rates`]: p_D and κ estimated online from the filter's own posterior.

pub mod clusters;
pub mod config;
mod input;
pub mod labels;
pub mod motion;
mod output;
mod particles;
mod posterior;
mod predict;
pub mod rates;
pub mod state;
pub mod tracker;

#[cfg(test)]
mod tests;
