//! Where the tracker finds what it needs at run time beyond its own code: the ONNX Runtime
//! library, the shipped models and the converted COCO CenterNet.
//!
//! Each asset is looked for in this order (`docs/DETECTORS.md`, "Where the tracker looks"):
//!
//! 1. a command-line flag or a config key naming a path, where a command has one (these never
//!    reach this module: a detector given as a folder is that folder);
//! 2. its environment variable (`ORT_DYLIB_PATH`, `TRACKER_MODELS`, `TRACKER_CENTERNET_DIR`);
//! 3. the per-user data directory that `tracker setup` fills: `$TRACKER_DATA_DIR`, else
//!    `$XDG_DATA_HOME/uncertainty-tracker`, else `~/.local/share/uncertainty-tracker`;
//! 4. the checkout the binary was built from (`.ort/`, `models/`, `.models/`), only for a binary
//!    run from cargo's own target directory (`cargo run`, `cargo test`, `target/release/tracker`):
//!    an installed or copied binary never reads the source tree.
//!
//! An environment variable that is set is final: if it names nothing, that is the error (a typo
//! must not silently fall through to another copy). The data directory and the checkout are
//! skipped when they lack the asset.
//!
//! The shipped models are also compiled into the binary ([`SHIPPED`]): when no copy is found,
//! they are written into the data directory on first use, so a copied binary runs the shipped
//! models without `tracker setup` (ONNX Runtime it still needs). A data-directory copy that
//! differs from the running binary's models (an older set-up) is rewritten before use.
//!
//! [`locate`] is the pure search over [`Candidate`]s; [`Places::from_process`] reads the
//! environment; [`ort_library`], [`shipped_models`] and [`centernet_dir`] combine the two.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use sha2::{Digest, Sha256};
use thiserror::Error;

use super::boxes::{BACKBONE_FILE, HEAD_FILE};
use super::runtime::ORT_VERSION;

/// The data directory's name under `$XDG_DATA_HOME`.
pub const APP_DIR: &str = "uncertainty-tracker";

/// The ONNX Runtime library's file name (the PyPI wheel's, versioned; there is no symlink).
pub fn ort_file_name() -> String {
    format!("libonnxruntime.so.{ORT_VERSION}")
}

/// Where, inside the data directory, each asset goes.
pub fn ort_in_data_dir(data_dir: &Path) -> PathBuf {
    data_dir.join("onnxruntime").join(ort_file_name())
}
pub fn models_in_data_dir(data_dir: &Path) -> PathBuf {
    data_dir.join("models")
}
pub fn centernet_in_data_dir(data_dir: &Path) -> PathBuf {
    data_dir.join("centernet-coco")
}

/// Where a candidate path came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// An environment variable, by name.
    Env(&'static str),
    /// The per-user data directory.
    DataDir,
    /// The checkout the binary was built from.
    Checkout,
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Source::Env(name) => write!(f, "${name}"),
            Source::DataDir => f.write_str("data directory"),
            Source::Checkout => f.write_str("checkout"),
        }
    }
}

/// One place an asset may be; `path` is `None` when that source is not set (a variable unset, no
/// data directory, not run from the checkout).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Candidate {
    pub source: Source,
    pub path: Option<PathBuf>,
}

/// An asset that is not where it was looked for.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum LookupError {
    #[error("{what} not found at {} (from {from}): point {from} at it, or unset it to use the copy `tracker setup` installs", path.display())]
    Missing {
        what: String,
        from: Source,
        path: PathBuf,
    },
    #[error(
        "{what} not found (looked in: {}); run `tracker setup`",
        tried_list(tried)
    )]
    NotFound { what: String, tried: Vec<Candidate> },
}

fn tried_list(tried: &[Candidate]) -> String {
    tried
        .iter()
        .map(|c| match (&c.source, &c.path) {
            (Source::Env(name), None) => format!("${name} (unset)"),
            (Source::DataDir, None) => "data directory (neither HOME nor XDG_DATA_HOME set)".into(),
            (Source::Checkout, None) => String::new(),
            (source, Some(path)) => format!("{} ({source})", path.display()),
        })
        .filter(|s| !s.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}

/// The first candidate that is set and `present`, in order. A set environment variable is final:
/// if its path is not `present`, the answer is [`LookupError::Missing`].
pub fn locate(
    what: &str,
    candidates: &[Candidate],
    present: impl Fn(&Path) -> bool,
) -> Result<(Source, PathBuf), LookupError> {
    for candidate in candidates {
        let Some(path) = &candidate.path else {
            continue;
        };
        if present(path) {
            return Ok((candidate.source, path.clone()));
        }
        if matches!(candidate.source, Source::Env(_)) {
            return Err(LookupError::Missing {
                what: what.to_string(),
                from: candidate.source,
                path: path.clone(),
            });
        }
    }
    Err(LookupError::NotFound {
        what: what.to_string(),
        tried: candidates.to_vec(),
    })
}

/// The per-user data directory from the values of `TRACKER_DATA_DIR`, `XDG_DATA_HOME` and
/// `HOME` (empty counts as unset; a relative `XDG_DATA_HOME` is ignored, as the XDG spec says).
pub fn data_dir_from(
    tracker_data_dir: Option<PathBuf>,
    xdg_data_home: Option<PathBuf>,
    home: Option<PathBuf>,
) -> Option<PathBuf> {
    let set = |p: Option<PathBuf>| p.filter(|p| !p.as_os_str().is_empty());
    if let Some(dir) = set(tracker_data_dir) {
        return Some(dir);
    }
    if let Some(xdg) = set(xdg_data_home).filter(|p| p.is_absolute()) {
        return Some(xdg.join(APP_DIR));
    }
    set(home).map(|h| h.join(".local/share").join(APP_DIR))
}

/// The places one process looks in: the environment's values, the data directory and the
/// checkout (each `None` when not set).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Places {
    pub ort_dylib_path: Option<PathBuf>,
    pub models: Option<PathBuf>,
    pub centernet_dir: Option<PathBuf>,
    pub data_dir: Option<PathBuf>,
    pub checkout: Option<PathBuf>,
}

impl Places {
    /// This process's environment, data directory and (for a binary in cargo's target
    /// directory) checkout.
    pub fn from_process() -> Self {
        let var = |name: &str| {
            std::env::var_os(name)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        };
        Places {
            ort_dylib_path: var("ORT_DYLIB_PATH"),
            models: var("TRACKER_MODELS"),
            centernet_dir: var("TRACKER_CENTERNET_DIR"),
            data_dir: data_dir_from(var("TRACKER_DATA_DIR"), var("XDG_DATA_HOME"), var("HOME")),
            checkout: checkout(),
        }
    }

    pub fn ort_candidates(&self) -> Vec<Candidate> {
        vec![
            Candidate {
                source: Source::Env("ORT_DYLIB_PATH"),
                path: self.ort_dylib_path.clone(),
            },
            Candidate {
                source: Source::DataDir,
                path: self.data_dir.as_deref().map(ort_in_data_dir),
            },
            Candidate {
                source: Source::Checkout,
                path: self
                    .checkout
                    .as_ref()
                    .map(|c| c.join(".ort").join(ort_file_name())),
            },
        ]
    }

    pub fn models_candidates(&self) -> Vec<Candidate> {
        vec![
            Candidate {
                source: Source::Env("TRACKER_MODELS"),
                path: self.models.clone(),
            },
            Candidate {
                source: Source::DataDir,
                path: self.data_dir.as_deref().map(models_in_data_dir),
            },
            Candidate {
                source: Source::Checkout,
                path: self.checkout.as_ref().map(|c| c.join("models")),
            },
        ]
    }

    pub fn centernet_candidates(&self) -> Vec<Candidate> {
        vec![
            Candidate {
                source: Source::Env("TRACKER_CENTERNET_DIR"),
                path: self.centernet_dir.clone(),
            },
            Candidate {
                source: Source::DataDir,
                path: self.data_dir.as_deref().map(centernet_in_data_dir),
            },
            Candidate {
                source: Source::Checkout,
                path: self
                    .checkout
                    .as_ref()
                    .map(|c| c.join(".models/centernet-coco")),
            },
        ]
    }
}

/// The checkout this binary was built from, when the running executable lies in the cargo
/// target directory of that build (OUT_DIR is `<target>/<profile>/build/<pkg>-<hash>/out`).
fn checkout() -> Option<PathBuf> {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let profile = Path::new(env!("OUT_DIR")).ancestors().nth(3)?;
    let profile = profile.canonicalize().ok()?;
    let exe = std::env::current_exe().ok()?.canonicalize().ok()?;
    (exe.starts_with(&profile) && manifest.is_dir()).then(|| manifest.to_path_buf())
}

/// Whether `dir` holds a box detector's two graphs.
pub fn has_box_detector(dir: &Path) -> bool {
    dir.join(BACKBONE_FILE).is_file() && dir.join(HEAD_FILE).is_file()
}

/// The ONNX Runtime library for this process.
pub fn ort_library(places: &Places) -> Result<PathBuf, LookupError> {
    let what = format!("ONNX Runtime library ({})", ort_file_name());
    locate(&what, &places.ort_candidates(), Path::is_file).map(|(_, p)| p)
}

/// The converted COCO CenterNet's folder.
pub fn centernet_dir(places: &Places) -> Result<PathBuf, LookupError> {
    locate(
        "detector centernet-coco (backbone.onnx and box_head.onnx)",
        &places.centernet_candidates(),
        has_box_detector,
    )
    .map(|(_, p)| p)
}

#[derive(Debug, Error)]
pub enum AssetError {
    #[error(transparent)]
    Lookup(#[from] LookupError),
    #[error("writing the shipped models to {}: {source} (TRACKER_DATA_DIR moves the data directory; TRACKER_MODELS names a copy of models/)", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the shipped {file} in this binary does not match its SHA256SUMS (expected {expected}, got {actual}): the binary was built from inconsistent models")]
    Checksum {
        file: String,
        expected: String,
        actual: String,
    },
    #[error("no place for the shipped models: neither HOME nor XDG_DATA_HOME (nor TRACKER_DATA_DIR) is set; set one, or TRACKER_MODELS to a copy of models/")]
    NoDataDir,
}

/// The models compiled into the binary: (path under `models/`, bytes).
pub const SHIPPED: [(&str, &[u8]); 10] = [
    (
        "detector/backbone.onnx",
        include_bytes!("../../models/detector/backbone.onnx"),
    ),
    (
        "detector/box_head.onnx",
        include_bytes!("../../models/detector/box_head.onnx"),
    ),
    (
        "detector/training.json",
        include_bytes!("../../models/detector/training.json"),
    ),
    (
        "detector/MODEL_CARD.md",
        include_bytes!("../../models/detector/MODEL_CARD.md"),
    ),
    (
        "detector/SHA256SUMS",
        include_bytes!("../../models/detector/SHA256SUMS"),
    ),
    (
        "occupancy/occupancy_vp.onnx",
        include_bytes!("../../models/occupancy/occupancy_vp.onnx"),
    ),
    (
        "occupancy/occupancy_mc.onnx",
        include_bytes!("../../models/occupancy/occupancy_mc.onnx"),
    ),
    (
        "occupancy/training.json",
        include_bytes!("../../models/occupancy/training.json"),
    ),
    (
        "occupancy/MODEL_CARD.md",
        include_bytes!("../../models/occupancy/MODEL_CARD.md"),
    ),
    (
        "occupancy/SHA256SUMS",
        include_bytes!("../../models/occupancy/SHA256SUMS"),
    ),
];

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Checks every shipped file that a shipped `SHA256SUMS` (`<hex>  <name>` lines) lists.
pub fn check_shipped_sums() -> Result<(), AssetError> {
    for (sums_path, sums) in SHIPPED.iter().filter(|(p, _)| p.ends_with("/SHA256SUMS")) {
        let folder = sums_path.trim_end_matches("SHA256SUMS");
        for line in String::from_utf8_lossy(sums).lines() {
            let Some((expected, name)) = line.split_once(char::is_whitespace) else {
                continue;
            };
            let file = format!("{folder}{}", name.trim().trim_start_matches('*'));
            let actual = SHIPPED
                .iter()
                .find(|(p, _)| *p == file)
                .map(|(_, bytes)| sha256_hex(bytes))
                .unwrap_or_else(|| "nothing: the file is not in the binary".into());
            if actual != expected {
                return Err(AssetError::Checksum {
                    file,
                    expected: expected.to_string(),
                    actual,
                });
            }
        }
    }
    Ok(())
}

/// Writes the shipped models into `dir` (`dir/detector/…`, `dir/occupancy/…`) where a file is
/// missing or differs; returns the files written (none when `dir` already matches). Each file
/// is written beside its target and renamed, so a concurrent reader sees the old or the new one.
pub fn write_shipped(dir: &Path) -> Result<Vec<PathBuf>, AssetError> {
    check_shipped_sums()?;
    let mut written = Vec::new();
    for (name, bytes) in SHIPPED {
        let path = dir.join(name);
        if std::fs::read(&path).is_ok_and(|old| old == bytes) {
            continue;
        }
        let fail = |source| AssetError::Write {
            path: path.clone(),
            source,
        };
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(fail)?;
        }
        let part = path.with_extension(format!("part-{}", std::process::id()));
        std::fs::write(&part, bytes)
            .and_then(|()| std::fs::rename(&part, &path))
            .map_err(|e| {
                let _ = std::fs::remove_file(&part);
                fail(e)
            })?;
        written.push(path);
    }
    Ok(written)
}

/// The data-directory models folder this process has already brought up to date.
static SYNCED: Mutex<Option<PathBuf>> = Mutex::new(None);

/// The folder of the shipped models (with `detector/` and `occupancy/`). A data-directory copy
/// is brought up to date with this binary's models; when none is found anywhere, they are
/// written into the data directory.
pub fn shipped_models(places: &Places) -> Result<PathBuf, AssetError> {
    let (source, path) = match locate("shipped models", &places.models_candidates(), Path::is_dir) {
        Ok(found) => found,
        Err(LookupError::NotFound { .. }) => {
            let data_dir = places.data_dir.as_deref().ok_or(AssetError::NoDataDir)?;
            (Source::DataDir, models_in_data_dir(data_dir))
        }
        Err(e) => return Err(e.into()),
    };
    if source == Source::DataDir {
        let mut synced = SYNCED.lock().unwrap_or_else(|e| e.into_inner());
        if synced.as_deref() != Some(path.as_path()) {
            let written = write_shipped(&path)?;
            if !written.is_empty() {
                tracing::info!(dir = %path.display(), files = written.len(), "wrote the shipped models");
            }
            *synced = Some(path.clone());
        }
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn places() -> Places {
        Places {
            ort_dylib_path: None,
            models: None,
            centernet_dir: None,
            data_dir: Some("/data".into()),
            checkout: Some("/src".into()),
        }
    }

    /// `locate` over `places`' ORT candidates, with `existing` the paths that exist.
    fn check(places: &Places, existing: &[&str], expected: Result<(Source, &str), &str>) {
        let got = locate("lib", &places.ort_candidates(), |p| {
            existing.iter().any(|e| Path::new(e) == p)
        });
        match (got, expected) {
            (Ok((source, path)), Ok((want_source, want_path))) => {
                assert_eq!(
                    (source, path.as_path()),
                    (want_source, Path::new(want_path))
                )
            }
            (Err(e), Err(needle)) => assert!(e.to_string().contains(needle), "{e}"),
            (got, want) => panic!("got {got:?}, expected {want:?}"),
        }
    }

    const DATA_LIB: &str = "/data/onnxruntime/libonnxruntime.so.1.31.1";
    const CHECKOUT_LIB: &str = "/src/.ort/libonnxruntime.so.1.31.1";

    #[test]
    fn the_search_order_is_env_then_data_dir_then_checkout() {
        let mut env = places();
        env.ort_dylib_path = Some("/env/lib.so".into());
        let all = ["/env/lib.so", DATA_LIB, CHECKOUT_LIB];
        check(
            &env,
            &all,
            Ok((Source::Env("ORT_DYLIB_PATH"), "/env/lib.so")),
        );
        check(&places(), &all, Ok((Source::DataDir, DATA_LIB)));
        check(
            &places(),
            &[CHECKOUT_LIB],
            Ok((Source::Checkout, CHECKOUT_LIB)),
        );
        let mut no_checkout = places();
        no_checkout.checkout = None;
        check(&no_checkout, &[CHECKOUT_LIB], Err("run `tracker setup`"));
    }

    #[test]
    fn a_set_variable_that_names_nothing_is_final() {
        let mut env = places();
        env.ort_dylib_path = Some("/typo/lib.so".into());
        check(
            &env,
            &[DATA_LIB, CHECKOUT_LIB],
            Err("not found at /typo/lib.so (from $ORT_DYLIB_PATH)"),
        );
    }

    #[test]
    fn not_found_names_every_place_and_tracker_setup() {
        let e = locate("lib", &places().ort_candidates(), |_| false).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "lib not found (looked in: $ORT_DYLIB_PATH (unset); {DATA_LIB} (data directory); \
                 {CHECKOUT_LIB} (checkout)); run `tracker setup`"
            )
        );
        let e = locate("lib", &Places::default().ort_candidates(), |_| true).unwrap_err();
        assert!(
            e.to_string()
                .contains("data directory (neither HOME nor XDG_DATA_HOME set)"),
            "{e}"
        );
    }

    #[test]
    fn every_asset_has_its_variable_data_dir_and_checkout_places() {
        let p = places();
        let paths = |c: Vec<Candidate>| -> Vec<(Source, Option<PathBuf>)> {
            c.into_iter().map(|c| (c.source, c.path)).collect()
        };
        assert_eq!(
            paths(p.models_candidates()),
            vec![
                (Source::Env("TRACKER_MODELS"), None),
                (Source::DataDir, Some("/data/models".into())),
                (Source::Checkout, Some("/src/models".into())),
            ]
        );
        assert_eq!(
            paths(p.centernet_candidates()),
            vec![
                (Source::Env("TRACKER_CENTERNET_DIR"), None),
                (Source::DataDir, Some("/data/centernet-coco".into())),
                (Source::Checkout, Some("/src/.models/centernet-coco".into())),
            ]
        );
    }

    #[test]
    fn the_data_dir_follows_xdg() {
        let p = |s: &str| Some(PathBuf::from(s));
        let cases = [
            (None, None, None, None),
            (
                None,
                None,
                p("/home/u"),
                p("/home/u/.local/share/uncertainty-tracker"),
            ),
            (None, p("/xdg"), p("/home/u"), p("/xdg/uncertainty-tracker")),
            // Relative or empty XDG_DATA_HOME: ignored.
            (
                None,
                p("rel"),
                p("/home/u"),
                p("/home/u/.local/share/uncertainty-tracker"),
            ),
            (
                None,
                p(""),
                p("/home/u"),
                p("/home/u/.local/share/uncertainty-tracker"),
            ),
            (p("/mine"), p("/xdg"), p("/home/u"), p("/mine")),
            (p(""), None, None, None),
        ];
        for (tracker, xdg, home, expected) in cases {
            assert_eq!(
                data_dir_from(tracker.clone(), xdg.clone(), home.clone()),
                expected,
                "{tracker:?} {xdg:?} {home:?}"
            );
        }
    }

    #[test]
    fn the_embedded_models_match_their_sums_and_the_checkout() {
        check_shipped_sums().unwrap();
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for (name, bytes) in SHIPPED {
            assert_eq!(std::fs::read(models.join(name)).unwrap(), bytes, "{name}");
        }
    }

    #[test]
    fn writing_the_shipped_models_is_idempotent_and_repairs_a_changed_file() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("models");
        assert_eq!(write_shipped(&dir).unwrap().len(), SHIPPED.len());
        assert!(write_shipped(&dir).unwrap().is_empty());
        assert!(has_box_detector(&dir.join("detector")));
        let head = dir.join("detector/box_head.onnx");
        std::fs::write(&head, b"stale").unwrap();
        assert_eq!(write_shipped(&dir).unwrap(), vec![head]);
    }
}
