//! The ONNX Runtime library, loaded at run time (ort's `load-dynamic`).
//!
//! The library comes from the PyPI wheel `onnxruntime==1.31.1`: `tracker setup` unpacks
//! `libonnxruntime.so.1.31.1` into the data directory (`scripts/setup_onnxruntime.sh` into a
//! checkout's `.ort/`). It is found through `ORT_DYLIB_PATH`, else in the data directory, else in
//! the checkout ([`super::assets`]). ort panics at its first call when the library is missing,
//! so every entry point goes through [`environment`] first, which turns a missing or unloadable
//! library into an [`RuntimeError`].

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use thiserror::Error;

use super::assets::{self, LookupError};

/// The ONNX Runtime version this build's API level (`api-31`) needs.
pub const ORT_VERSION: &str = "1.31.1";

#[derive(Clone, Debug, Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Missing(#[from] LookupError),
    #[error("cannot load ONNX Runtime from {}: {message} (this build needs version {ORT_VERSION})", path.display())]
    Load { path: PathBuf, message: String },
}

/// Where the library is: the first place of [`super::assets`]'s search order that has it.
pub fn library_path() -> Result<PathBuf, RuntimeError> {
    Ok(assets::ort_library(&assets::Places::from_process())?)
}

/// Loads the library at `path` and builds an environment from it (once per process: ort keeps
/// the first library it loads).
pub fn load(path: &Path) -> Result<ort::environment::Environment, RuntimeError> {
    let load = |message: String| RuntimeError::Load {
        path: path.to_path_buf(),
        message,
    };
    ort::init_from(path)
        .map_err(|e| load(e.to_string()))?
        .with_name("tracker")
        .build()
        .map_err(|e| load(e.to_string()))
}

static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, RuntimeError>> = OnceLock::new();

/// The process's ONNX Runtime environment, loading the library on first use.
pub fn environment() -> Result<ort::environment::Environment, RuntimeError> {
    ENVIRONMENT.get_or_init(|| load(&library_path()?)).clone()
}
