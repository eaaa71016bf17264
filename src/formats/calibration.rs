//! Calibration files: the TOML that `tracker calibrate` writes and tracker configs refer to.
//!
//! ```toml
//! method = "isotonic"            # the map trackers apply: isotonic | logistic | sigmoid | identity
//!
//! [logistic]                     # P = σ(a·score + b)
//! a = 0.61
//! b = -1.9
//!
//! [isotonic]                     # piecewise linear, scores ascending
//! scores = [-0.8, 0.4, 2.5]
//! probabilities = [0.01, 0.2, 0.6]
//!
//! [fit]                          # provenance, informational
//! format = "kitti"
//! class = "car"
//! sequences = ["0000", "0002"]
//! boxes = 5120
//! real = 2210
//! iou = 0.5
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::{read_toml, TomlFileError};
use crate::core::calibration::Calibration;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Isotonic,
    Logistic,
    Sigmoid,
    Identity,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Logistic {
    pub a: f64,
    pub b: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Isotonic {
    pub scores: Vec<f64>,
    pub probabilities: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitInfo {
    pub format: String,
    pub class: String,
    pub sequences: Vec<String>,
    pub boxes: usize,
    pub real: usize,
    pub iou: f64,
}

/// The file's contents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub method: Method,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub logistic: Option<Logistic>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub isotonic: Option<Isotonic>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitInfo>,
}

#[derive(Debug, Error)]
pub enum CalibrationFileError {
    #[error(transparent)]
    File(#[from] TomlFileError),
    #[error("{}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
}

impl CalibrationFile {
    /// The map the file selects, checked: finite parameters, an isotonic table with ascending
    /// scores and non-decreasing probabilities in [0, 1].
    pub fn calibration(&self) -> Result<Calibration, String> {
        match self.method {
            Method::Identity => Ok(Calibration::Identity),
            Method::Sigmoid => Ok(Calibration::Sigmoid),
            Method::Logistic => {
                let l = self
                    .logistic
                    .as_ref()
                    .ok_or("method is logistic but there is no [logistic] table")?;
                if !(l.a.is_finite() && l.b.is_finite()) {
                    return Err("[logistic] a and b must be finite".into());
                }
                Ok(Calibration::Logistic { a: l.a, b: l.b })
            }
            Method::Isotonic => {
                let t = self
                    .isotonic
                    .as_ref()
                    .ok_or("method is isotonic but there is no [isotonic] table")?;
                if t.scores.is_empty() || t.scores.len() != t.probabilities.len() {
                    return Err(format!(
                        "[isotonic] needs as many scores as probabilities, at least one (has {} and {})",
                        t.scores.len(),
                        t.probabilities.len()
                    ));
                }
                if t.scores.iter().any(|s| !s.is_finite())
                    || t.scores.windows(2).any(|w| w[0] > w[1])
                {
                    return Err("[isotonic] scores must be finite and ascending".into());
                }
                if t.probabilities.iter().any(|p| !(0.0..=1.0).contains(p))
                    || t.probabilities.windows(2).any(|w| w[0] > w[1])
                {
                    return Err(
                        "[isotonic] probabilities must be in [0, 1] and non-decreasing".into(),
                    );
                }
                Ok(Calibration::Isotonic {
                    scores: t.scores.clone(),
                    probabilities: t.probabilities.clone(),
                })
            }
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("calibration files serialise")
    }
}

/// Reads and validates a calibration file.
pub fn read(path: &Path) -> Result<(CalibrationFile, Calibration), CalibrationFileError> {
    let file: CalibrationFile = read_toml(path)?;
    let calibration = file
        .calibration()
        .map_err(|reason| CalibrationFileError::Invalid {
            path: path.to_path_buf(),
            reason,
        })?;
    Ok((file, calibration))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Calibration, String> {
        let file: CalibrationFile = toml::from_str(text).map_err(|e| e.to_string())?;
        file.calibration()
    }

    #[test]
    fn round_trips_through_toml() {
        let file = CalibrationFile {
            method: Method::Isotonic,
            logistic: Some(Logistic { a: 0.5, b: -1.25 }),
            isotonic: Some(Isotonic {
                scores: vec![-1.0, 0.0, 3.5],
                probabilities: vec![0.0, 0.25, 0.75],
            }),
            fit: Some(FitInfo {
                format: "kitti".into(),
                class: "car".into(),
                sequences: vec!["0000".into()],
                boxes: 10,
                real: 4,
                iou: 0.5,
            }),
        };
        let back: CalibrationFile = toml::from_str(&file.to_toml()).unwrap();
        assert_eq!(back, file);
        assert_eq!(back.calibration().unwrap().probability(1.75), 0.5);
    }

    #[test]
    fn invalid_files_say_why() {
        assert!(parse("method = \"logistic\"")
            .unwrap_err()
            .contains("no [logistic]"));
        assert!(parse(
            "method = \"isotonic\"\n[isotonic]\nscores = [1.0, 0.0]\nprobabilities = [0.1, 0.2]"
        )
        .unwrap_err()
        .contains("ascending"));
        assert!(parse(
            "method = \"isotonic\"\n[isotonic]\nscores = [0.0, 1.0]\nprobabilities = [0.3, 0.2]"
        )
        .unwrap_err()
        .contains("non-decreasing"));
        assert!(
            parse("method = \"isotonic\"\n[isotonic]\nscores = [0.0]\nprobabilities = []")
                .unwrap_err()
                .contains("as many")
        );
        assert!(parse("method = \"magic\"").is_err());
        assert!(parse("method = \"sigmoid\"\nextra = 1").is_err());
        assert_eq!(parse("method = \"sigmoid\"").unwrap(), Calibration::Sigmoid);
    }
}
