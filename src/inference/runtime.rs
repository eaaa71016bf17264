//! The ONNX Runtime library, loaded at run time (ort's `load-dynamic`).
//!
//! The library comes from the PyPI wheel `onnxruntime==1.31.1`: `scripts/setup_onnxruntime.sh`
//! unpacks `libonnxruntime.so.1.31.1` into `.ort/`. It is found through `ORT_DYLIB_PATH`, else at
//! `.ort/libonnxruntime.so.1.31.1` under the working directory. ort panics at its first call when
//! the library is missing, so every entry point goes through [`environment`] first, which turns
//! a missing or unloadable library into an [`RuntimeError`].

use std::path::PathBuf;
use std::sync::OnceLock;

use thiserror::Error;

/// The ONNX Runtime version this build's API level (`api-31`) needs.
pub const ORT_VERSION: &str = "1.31.1";

#[derive(Clone, Debug, Error)]
pub enum RuntimeError {
    #[error(
        "ONNX Runtime library not found at {}: run scripts/setup_onnxruntime.sh (it unpacks the \
         PyPI onnxruntime=={ORT_VERSION} wheel into .ort/), or set ORT_DYLIB_PATH to libonnxruntime.so.{ORT_VERSION}",
        .0.display()
    )]
    Missing(PathBuf),
    #[error("cannot load ONNX Runtime from {}: {message} (this build needs version {ORT_VERSION})", path.display())]
    Load { path: PathBuf, message: String },
}

/// Where the library is looked for.
pub fn library_path() -> PathBuf {
    std::env::var_os("ORT_DYLIB_PATH")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(format!(".ort/libonnxruntime.so.{ORT_VERSION}")))
}

static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, RuntimeError>> = OnceLock::new();

/// The process's ONNX Runtime environment, loading the library on first use.
pub fn environment() -> Result<ort::environment::Environment, RuntimeError> {
    ENVIRONMENT
        .get_or_init(|| {
            let path = library_path();
            if !path.is_file() {
                return Err(RuntimeError::Missing(path));
            }
            let load = |message: String| RuntimeError::Load {
                path: path.clone(),
                message,
            };
            ort::init_from(&path)
                .map_err(|e| load(e.to_string()))?
                .with_name("tracker")
                .build()
                .map_err(|e| load(e.to_string()))
        })
        .clone()
}
