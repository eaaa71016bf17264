//! The running service: per-session tracker state and queues, Zenoh publishers and
//! subscribers, the HTTP API.
//!
//! Boundary: async code lives here and only here; tracking work runs off the async runtime.

pub mod session;
pub mod config;
pub mod metrics;
pub mod registry;
pub mod zenoh;
