//! A session's settings from its JSON config. A session's frames run through a
//! [`crate::pipeline::Pipeline`], the one `tracker replay` runs, so a session named like a
//! sequence reproduces its replay.

use std::path::Path;

use thiserror::Error;

use crate::formats::config as occupancy_config;
use crate::formats::config::ConfigFileError;
use crate::formats::particle::{self, ParticleFileError, Variant};
use crate::pipeline::TrackerSettings;
use crate::wire::message::Mode;

#[derive(Debug, Error)]
pub enum SettingsError {
    #[error("config: {0}")]
    Json(String),
    #[error("config: calibration \"{0}\" must be \"sigmoid\", \"identity\" or a file name relative to the service's config folder, without \"..\"")]
    CalibrationPath(String),
    #[error("config: variant must be \"particle\" or \"baseline\", got {0}")]
    Variant(String),
    #[error("config: default_class must be a non-empty string of at most 64 bytes")]
    DefaultClass,
    #[error("config: {0}")]
    Detector(String),
    #[error("config: {0}")]
    Particle(#[from] ParticleFileError),
    #[error("config: {0}")]
    Occupancy(#[from] ConfigFileError),
}

/// Settings from a session's JSON config: the keys of the tracker config file's section for the
/// mode, plus `variant` and `default_class` for particle sessions. Calibration files are read
/// relative to `base_dir` (the service's config folder).
pub fn settings_from_json(
    mode: Mode,
    config: &serde_json::Map<String, serde_json::Value>,
    base_dir: &Path,
    fallback_class: &str,
) -> Result<TrackerSettings, SettingsError> {
    let mut section = config.clone();
    let label = base_dir.join("<session config>");
    match mode {
        Mode::Particle => {
            let variant = match section.remove("variant") {
                None => Variant::Particle,
                Some(serde_json::Value::String(v)) if v == "particle" => Variant::Particle,
                Some(serde_json::Value::String(v)) if v == "baseline" => Variant::Baseline,
                Some(other) => return Err(SettingsError::Variant(other.to_string())),
            };
            let default_class = match section.remove("default_class") {
                None => fallback_class.to_string(),
                Some(serde_json::Value::String(c)) if !c.is_empty() && c.len() <= 64 => c,
                Some(_) => return Err(SettingsError::DefaultClass),
            };
            if let Some(c) = section.get("calibration") {
                let text = c.as_str().unwrap_or_default();
                let path = Path::new(text);
                if path.is_absolute()
                    || path
                        .components()
                        .any(|c| matches!(c, std::path::Component::ParentDir))
                {
                    return Err(SettingsError::CalibrationPath(text.to_string()));
                }
            }
            // Over the network a detector is named, never a path; a named one must be there.
            if let Some(name) = section
                .get("detector")
                .and_then(|d| d.as_object())
                .and_then(|d| d.get("name"))
            {
                let name = name.as_str().unwrap_or_default();
                if !crate::inference::boxes::NAMED.contains(&name) {
                    return Err(SettingsError::Detector(format!(
                        "detector.name must be one of {:?}, got {name:?}",
                        crate::inference::boxes::NAMED
                    )));
                }
                crate::inference::boxes::installed(name).map_err(SettingsError::Detector)?;
            }
            let text = toml_section(variant.section(), section)?;
            Ok(TrackerSettings::Particle {
                settings: Box::new(particle::parse(&text, &label, variant)?),
                variant,
                default_class,
            })
        }
        Mode::Occupancy => {
            let text = toml_section("occupancy", section)?;
            Ok(TrackerSettings::Occupancy(
                occupancy_config::parse_occupancy(&text, &label)?,
            ))
        }
    }
}

fn toml_section(
    name: &str,
    section: serde_json::Map<String, serde_json::Value>,
) -> Result<String, SettingsError> {
    let value = toml::Value::try_from(serde_json::Value::Object(section))
        .map_err(|e| SettingsError::Json(e.to_string()))?;
    let mut file = toml::Table::new();
    file.insert(name.to_string(), value);
    toml::to_string(&file).map_err(|e| SettingsError::Json(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_config_reads_like_the_config_file_section() {
        let config: serde_json::Map<String, serde_json::Value> = serde_json::from_str(
            r#"{"variant": "baseline", "threshold": 0.5, "particles": 20, "default_class": "pedestrian"}"#,
        )
        .unwrap();
        let TrackerSettings::Particle {
            settings,
            variant,
            default_class,
        } = settings_from_json(Mode::Particle, &config, Path::new("."), "car").unwrap()
        else {
            panic!()
        };
        assert_eq!(variant, Variant::Baseline);
        assert_eq!(default_class, "pedestrian");
        assert_eq!(settings.tracker.particles, 20);
        let bad = |text: &str, mode| {
            let config = serde_json::from_str(text).unwrap();
            settings_from_json(mode, &config, Path::new("."), "car")
                .unwrap_err()
                .to_string()
        };
        assert!(bad(r#"{"survival": 2}"#, Mode::Particle).contains("survival"));
        assert!(bad(r#"{"no_such_key": 1}"#, Mode::Particle).contains("no_such_key"));
        assert!(bad(r#"{"calibration": "../../etc/x"}"#, Mode::Particle).contains("calibration"));
        assert!(bad(r#"{"variant": 3}"#, Mode::Particle).contains("variant"));
        assert!(bad(r#"{"gap_px": -1}"#, Mode::Occupancy).contains("gap_px"));
    }
}
