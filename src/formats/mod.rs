//! Readers and writers for the file formats users bring: MOTChallenge text and KITTI tracking.
//!
//! Every reader is strict: a malformed line is an error naming the file, the 1-based line and the
//! field, never a silently skipped row. Parsing is split from reading, so the parsers work on
//! `&str` (fuzzable, testable without files) and the `read_*` functions only add the path.

pub mod calibration;
pub mod config;
pub mod kitti;
pub mod layout;
pub mod mcap;
pub mod mot;
pub mod occupancy;
pub mod particle;
pub mod state;

use std::fmt;
use std::path::{Path, PathBuf};

use thiserror::Error;

/// A malformed line: where it is and what is wrong with it.
#[derive(Debug, Error, PartialEq)]
pub struct ParseError {
    pub path: PathBuf,
    /// 1-based line number.
    pub line: usize,
    /// Name of the offending field (column), e.g. `frame` or `x`.
    pub field: &'static str,
    pub reason: String,
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}: field `{}`: {}",
            self.path.display(),
            self.line,
            self.field,
            self.reason
        )
    }
}

/// Failure to read a sequence file.
#[derive(Debug, Error)]
pub enum FormatError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Parse(#[from] ParseError),
}

/// Failure to read or parse a TOML file (configurations, calibrations).
#[derive(Debug, Error)]
pub enum TomlFileError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Toml {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
}

/// Parses TOML text; `path` names it in errors.
pub(crate) fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    path: &Path,
) -> Result<T, TomlFileError> {
    toml::from_str(text).map_err(|source| TomlFileError::Toml {
        path: path.to_path_buf(),
        source,
    })
}

pub(crate) fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, TomlFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| TomlFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_toml(&text, path)
}

pub(crate) fn read_text(path: &Path) -> Result<String, FormatError> {
    std::fs::read_to_string(path).map_err(|source| FormatError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The fields of one line, with the context needed to report a bad one.
pub(crate) struct Fields<'a> {
    path: &'a Path,
    line: usize,
    fields: Vec<&'a str>,
}

impl<'a> Fields<'a> {
    /// Splits on commas when the line has any, else on runs of whitespace (both layouts occur in
    /// the wild); surrounding spaces and one trailing empty field are dropped.
    pub(crate) fn split(path: &'a Path, line: usize, text: &'a str) -> Self {
        let mut fields: Vec<&str> = if text.contains(',') {
            text.split(',').map(str::trim).collect()
        } else {
            text.split_whitespace().collect()
        };
        if fields.last() == Some(&"") {
            fields.pop();
        }
        Fields { path, line, fields }
    }

    pub(crate) fn error(&self, field: &'static str, reason: impl Into<String>) -> ParseError {
        ParseError {
            path: self.path.to_path_buf(),
            line: self.line,
            field,
            reason: reason.into(),
        }
    }

    /// Errors unless the line has between `min` and `max` fields.
    pub(crate) fn expect_count(
        &self,
        min: usize,
        max: usize,
        layout: &str,
    ) -> Result<(), ParseError> {
        let n = self.fields.len();
        if n < min || n > max {
            let expected = if min == max {
                format!("{min}")
            } else if max == usize::MAX {
                format!("at least {min}")
            } else {
                format!("{min} to {max}")
            };
            return Err(self.error(
                "line",
                format!("has {n} fields, expected {expected} ({layout})"),
            ));
        }
        Ok(())
    }

    pub(crate) fn str(&self, index: usize) -> Option<&'a str> {
        self.fields.get(index).copied()
    }

    /// A finite number.
    pub(crate) fn f64(&self, index: usize, name: &'static str) -> Result<f64, ParseError> {
        let text = self.str(index).ok_or_else(|| self.error(name, "missing"))?;
        let value: f64 = text
            .parse()
            .map_err(|_| self.error(name, format!("`{text}` is not a number")))?;
        if !value.is_finite() {
            return Err(self.error(name, format!("`{text}` is not finite")));
        }
        Ok(value)
    }

    /// A finite number, or `None` when the field is absent.
    pub(crate) fn opt_f64(
        &self,
        index: usize,
        name: &'static str,
    ) -> Result<Option<f64>, ParseError> {
        match self.str(index) {
            None => Ok(None),
            Some(_) => self.f64(index, name).map(Some),
        }
    }

    /// A whole number written as an integer or as an integer-valued decimal (`3`, `3.0`); the
    /// reference tools read these columns as `int(float(text))`, and so do exported files.
    pub(crate) fn int(&self, index: usize, name: &'static str) -> Result<i64, ParseError> {
        let text = self.str(index).ok_or_else(|| self.error(name, "missing"))?;
        if let Ok(value) = text.parse::<i64>() {
            return Ok(value);
        }
        match text.parse::<f64>() {
            Ok(value) if value.is_finite() && value.fract() == 0.0 && value.abs() < 9.0e15 => {
                Ok(value as i64)
            }
            _ => Err(self.error(name, format!("`{text}` is not a whole number"))),
        }
    }

    /// A whole number in `min..=max`.
    pub(crate) fn int_in(
        &self,
        index: usize,
        name: &'static str,
        min: i64,
        max: i64,
    ) -> Result<i64, ParseError> {
        let value = self.int(index, name)?;
        if value < min || value > max {
            return Err(self.error(name, format!("{value} is outside {min}..={max}")));
        }
        Ok(value)
    }
}

/// Lines worth parsing: 1-based number and text, skipping blank lines (which carry no data).
pub(crate) fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, line)| (i + 1, line.trim()))
        .filter(|(_, line)| !line.is_empty())
}

#[cfg(test)]
mod fuzz {
    //! Readers take outside input: whatever the bytes, they return rows or an error, never
    //! panic.
    use std::path::Path;

    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]
        #[test]
        fn readers_never_panic(text in "[-0-9.,eE+infNaCrDotpsPedx_ \t\n]{0,300}") {
            let path = Path::new("fuzz.txt");
            let _ = super::mot::parse_detections(&text, path);
            let _ = super::mot::parse_ground_truth(&text, path);
            let _ = super::mot::parse_results(&text, path);
            let _ = super::kitti::parse_labels(&text, path);
            let _ = super::kitti::parse_detections(&text, path);
        }

        #[test]
        fn numeric_lines_never_panic(fields in proptest::collection::vec(
            prop_oneof![Just("-1".to_string()), Just("1e308".to_string()), Just("4294967296".to_string()),
                        Just("9e18".to_string()), Just("-0".to_string()), Just("0.5".to_string()),
                        Just("Car".to_string()), Just("".to_string()), "[0-9]{1,4}"], 0..20)) {
            let text = fields.join(",") + "\n" + &fields.join(" ");
            let path = Path::new("fuzz.txt");
            let _ = super::mot::parse_ground_truth(&text, path);
            let _ = super::mot::parse_results(&text, path);
            let _ = super::kitti::parse_labels(&text, path);
            let _ = super::kitti::parse_detections(&text, path);
        }
    }
}
