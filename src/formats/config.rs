//! Tracker configuration files (TOML): one table per tracker, every key optional.
//!
//! ```toml
//! [occupancy]
//! particles = 500
//! frame_interval_s = 0.1      # time between maps, for the motion model
//! [occupancy.pixel]
//! p_false_positive = 0.2
//! p_true_positive = 0.75
//! sigma_px = 1.0
//! ```
//!
//! Unknown keys are errors (a typo must not silently fall back to a default); values are checked
//! by the tracker's own validation, and every error names the file.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use super::{parse_toml, TomlFileError};
use crate::core::occupancy::likelihood::PixelModel;
use crate::core::occupancy::tracker::{ConfigError, OccupancyConfig};

#[derive(Debug, Error)]
pub enum ConfigFileError {
    #[error(transparent)]
    File(#[from] TomlFileError),
    #[error("{}: [occupancy]: {source}", path.display())]
    Occupancy {
        path: PathBuf,
        #[source]
        source: ConfigError,
    },
    #[error("{}: [occupancy] frame_interval_s must be positive and finite, got {value}", path.display())]
    FrameInterval { path: PathBuf, value: f64 },
    #[error("{}: [occupancy] network_downscale must be 1 to 8, got {value}", path.display())]
    NetworkDownscale { path: PathBuf, value: usize },
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    occupancy: Option<OccupancySection>,
    /// Particle-mode sections are checked by `formats::particle`.
    #[allow(dead_code)]
    particle: Option<toml::Value>,
    #[allow(dead_code)]
    baseline: Option<toml::Value>,
}

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct PixelSection {
    p_false_positive: Option<f64>,
    p_true_positive: Option<f64>,
    sigma_px: Option<f64>,
    correlation_px: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct OccupancySection {
    frame_interval_s: Option<f64>,
    network_downscale: Option<usize>,
    pixel: Option<PixelSection>,
    gap_px: Option<u32>,
    margin_px: Option<u32>,
    particles: Option<usize>,
    min_birth_pixels: Option<usize>,
    association_min_iou: Option<f64>,
    birth_existence: Option<f64>,
    survival: Option<f64>,
    kill_existence: Option<f64>,
    report_existence: Option<f64>,
    max_log_odds: Option<f64>,
    evidence_pixels: Option<f64>,
    acceleration_std_fraction: Option<f64>,
    birth_rate_std_px_s: Option<f64>,
    position_floor_px: Option<f64>,
    rate_floor_px_s: Option<f64>,
    duplicate_iou: Option<f64>,
    absence_margin_px: Option<u32>,
    min_visible_fraction: Option<f64>,
    min_size_px: Option<f64>,
    min_residual_side_px: Option<f64>,
}

/// Occupancy-mode settings: the tracker's parameters and the replay's time step.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancySettings {
    pub tracker: OccupancyConfig,
    /// Seconds between consecutive maps (frame indices are converted with it).
    pub frame_interval_s: f64,
    /// Camera frames only: the occupancy network sees the image shrunk by this integer factor
    /// (box filter) and its map is brought back to full size (nearest), for speed on large
    /// frames; 1 = full resolution.
    pub network_downscale: usize,
}

/// Time between maps when a config does not say: 10 Hz, KITTI's camera rate.
pub const DEFAULT_FRAME_INTERVAL_S: f64 = 0.1;

impl Default for OccupancySettings {
    fn default() -> Self {
        OccupancySettings {
            tracker: OccupancyConfig::default(),
            frame_interval_s: DEFAULT_FRAME_INTERVAL_S,
            network_downscale: 1,
        }
    }
}

fn apply(section: &OccupancySection) -> (OccupancyConfig, Option<f64>) {
    let d = OccupancyConfig::default();
    let p = section.pixel.clone().unwrap_or_default();
    let pixel = PixelModel {
        p_false_positive: p.p_false_positive.unwrap_or(d.pixel.p_false_positive),
        p_true_positive: p.p_true_positive.unwrap_or(d.pixel.p_true_positive),
        sigma_px: p.sigma_px.unwrap_or(d.pixel.sigma_px),
        correlation_px: p.correlation_px.unwrap_or(d.pixel.correlation_px),
    };
    let config = OccupancyConfig {
        pixel,
        gap_px: section.gap_px.unwrap_or(d.gap_px),
        margin_px: section.margin_px.unwrap_or(d.margin_px),
        particles: section.particles.unwrap_or(d.particles),
        min_birth_pixels: section.min_birth_pixels.unwrap_or(d.min_birth_pixels),
        association_min_iou: section.association_min_iou.unwrap_or(d.association_min_iou),
        birth_existence: section.birth_existence.unwrap_or(d.birth_existence),
        survival: section.survival.unwrap_or(d.survival),
        kill_existence: section.kill_existence.unwrap_or(d.kill_existence),
        report_existence: section.report_existence.unwrap_or(d.report_existence),
        max_log_odds: section.max_log_odds.unwrap_or(d.max_log_odds),
        evidence_pixels: section.evidence_pixels.unwrap_or(d.evidence_pixels),
        acceleration_std_fraction: section
            .acceleration_std_fraction
            .unwrap_or(d.acceleration_std_fraction),
        birth_rate_std_px_s: section.birth_rate_std_px_s.unwrap_or(d.birth_rate_std_px_s),
        position_floor_px: section.position_floor_px.unwrap_or(d.position_floor_px),
        rate_floor_px_s: section.rate_floor_px_s.unwrap_or(d.rate_floor_px_s),
        duplicate_iou: section.duplicate_iou.unwrap_or(d.duplicate_iou),
        absence_margin_px: section.absence_margin_px.unwrap_or(d.absence_margin_px),
        min_visible_fraction: section
            .min_visible_fraction
            .unwrap_or(d.min_visible_fraction),
        min_size_px: section.min_size_px.unwrap_or(d.min_size_px),
        min_residual_side_px: section
            .min_residual_side_px
            .unwrap_or(d.min_residual_side_px),
    };
    (config, section.frame_interval_s)
}

/// Parses a config file's text; `path` is for messages.
pub fn parse_occupancy(text: &str, path: &Path) -> Result<OccupancySettings, ConfigFileError> {
    let file: File = parse_toml(text, path)?;
    let section = file.occupancy.unwrap_or_default();
    let (tracker, interval) = apply(&section);
    tracker
        .validate()
        .map_err(|source| ConfigFileError::Occupancy {
            path: path.to_path_buf(),
            source,
        })?;
    let frame_interval_s = interval.unwrap_or(DEFAULT_FRAME_INTERVAL_S);
    if !(frame_interval_s > 0.0 && frame_interval_s.is_finite()) {
        return Err(ConfigFileError::FrameInterval {
            path: path.to_path_buf(),
            value: frame_interval_s,
        });
    }
    let network_downscale = section.network_downscale.unwrap_or(1);
    if !(1..=8).contains(&network_downscale) {
        return Err(ConfigFileError::NetworkDownscale {
            path: path.to_path_buf(),
            value: network_downscale,
        });
    }
    Ok(OccupancySettings {
        tracker,
        frame_interval_s,
        network_downscale,
    })
}

pub fn read_occupancy(path: &Path) -> Result<OccupancySettings, ConfigFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| TomlFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_occupancy(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<OccupancySettings, ConfigFileError> {
        parse_occupancy(text, Path::new("c.toml"))
    }

    #[test]
    fn empty_file_gives_defaults_and_keys_override() {
        assert_eq!(parse("").unwrap(), OccupancySettings::default());
        let s = parse("[occupancy]\nparticles = 64\nframe_interval_s = 0.05\n[occupancy.pixel]\nsigma_px = 2.0\n").unwrap();
        assert_eq!(
            (
                s.tracker.particles,
                s.frame_interval_s,
                s.tracker.pixel.sigma_px
            ),
            (64, 0.05, 2.0)
        );
        assert_eq!(s.tracker.pixel.p_true_positive, 0.75);
    }

    #[test]
    fn shipped_config_spells_out_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/occupancy.toml");
        assert_eq!(read_occupancy(&path).unwrap(), OccupancySettings::default());
    }

    #[test]
    fn typos_and_bad_values_are_errors_naming_the_file() {
        let e = parse("[occupancy]\nparticle = 64\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("c.toml") && e.contains("particle"), "{e}");
        let e = parse("[occupancy]\nsurvival = 2.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("survival"), "{e}");
        let e = parse("[occupancy]\nframe_interval_s = 0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame_interval_s"), "{e}");
        assert!(parse("[occupancy.pixel]\np_true_positive = 0.1\n").is_err());
        assert!(parse("[other]\n").is_err());
    }
}
