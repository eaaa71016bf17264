//! What every network of the project shares: the load errors, opening a session, and checking a
//! graph's input/output contract at load time (bring-your-own models fail here, clearly).

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::{TensorElementType, ValueType};
use thiserror::Error;

use super::assets::{self, AssetError};
use super::runtime::{self, RuntimeError};
use crate::core::occupancy::map::MapError;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("model {}: {message}", path.display())]
    Load { path: PathBuf, message: String },
    #[error("model {}: {message}", path.display())]
    Contract { path: PathBuf, message: String },
    #[error("running the network: {0}")]
    Run(String),
    #[error(transparent)]
    Map(#[from] MapError),
    #[error(transparent)]
    Asset(#[from] AssetError),
}

impl ModelError {
    pub(crate) fn contract(path: &Path, message: impl Into<String>) -> Self {
        ModelError::Contract {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

pub(crate) fn run_error(e: ort::Error) -> ModelError {
    ModelError::Run(e.to_string())
}

/// One input or output of a contract: name, element type, rank.
pub(crate) type Port<'a> = (&'a str, TensorElementType, usize);

/// Checks that `session` has exactly the `inputs`, and the `outputs` plus any of `optional`
/// outputs, each with its element type and rank.
pub(crate) fn check_contract(
    session: &Session,
    path: &Path,
    inputs: &[Port],
    outputs: &[Port],
    optional: &[Port],
) -> Result<(), ModelError> {
    // (side, expected ports with whether each is required, what the graph has).
    type Side<'a> = (&'a str, Vec<(Port<'a>, bool)>, Vec<(&'a str, ValueType)>);
    let sides: [Side; 2] = [
        (
            "input",
            inputs.iter().map(|p| (*p, true)).collect(),
            session
                .inputs()
                .iter()
                .map(|o| (o.name(), o.dtype().clone()))
                .collect(),
        ),
        (
            "output",
            outputs
                .iter()
                .map(|p| (*p, true))
                .chain(optional.iter().map(|p| (*p, false)))
                .collect(),
            session
                .outputs()
                .iter()
                .map(|o| (o.name(), o.dtype().clone()))
                .collect(),
        ),
    ];
    for (side, expected, actual) in sides {
        let names: Vec<&str> = actual.iter().map(|a| a.0).collect();
        if let Some(extra) = names
            .iter()
            .find(|n| !expected.iter().any(|((e, _, _), _)| e == *n))
        {
            return Err(ModelError::contract(
                path,
                format!(
                    "unexpected {side} `{extra}`: the {side}s are {:?} (found {names:?})",
                    expected.iter().map(|e| e.0 .0).collect::<Vec<_>>()
                ),
            ));
        }
        for ((name, ty, rank), required) in expected {
            let Some((_, found)) = actual.iter().find(|a| a.0 == name) else {
                if required {
                    return Err(ModelError::contract(
                        path,
                        format!("no {side} named `{name}` (found {names:?})"),
                    ));
                }
                continue;
            };
            match found {
                ValueType::Tensor {
                    ty: found, shape, ..
                } if *found == ty && shape.len() == rank => {}
                other => {
                    return Err(ModelError::contract(
                        path,
                        format!(
                        "{side} `{name}` must be a {ty:?} tensor of rank {rank}, found {other:?}"
                    ),
                    ))
                }
            }
        }
    }
    Ok(())
}

/// Opens `path` with `intra_threads` ONNX Runtime threads per run.
pub(crate) fn open(path: &Path, intra_threads: usize) -> Result<Session, ModelError> {
    let env = runtime::environment()?;
    let fail = |message: String| ModelError::Load {
        path: path.to_path_buf(),
        message,
    };
    if !path.is_file() {
        return Err(fail(
            "not found (the shipped models are written by `tracker setup` or on first use; \
             TRACKER_MODELS overrides their folder)"
                .into(),
        ));
    }
    Session::builder(&env)
        .map_err(|e| fail(e.to_string()))?
        .with_intra_threads(intra_threads.max(1))
        .map_err(|e| fail(e.to_string()))?
        .commit_from_file(path)
        .map_err(|e| fail(e.to_string()))
}

/// The folder the shipped models live in: `$TRACKER_MODELS`, else the data directory's copy,
/// else the checkout's `models/`, else the binary's own copy written into the data directory
/// ([`assets::shipped_models`]).
pub fn models_dir() -> Result<PathBuf, AssetError> {
    assets::shipped_models(&assets::Places::from_process())
}
