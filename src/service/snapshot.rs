//! A session's whole state as one file: the bytes `--state-dir` keeps, `GET …/snapshot`
//! answers and `PUT …/snapshot` takes.
//!
//! Layout (all integers little-endian):
//!
//! | bytes | what |
//! | --- | --- |
//! | 8 | magic `TRKSNAP\0` |
//! | 4 | format version ([`VERSION`]) |
//! | 8 | body length |
//! | 32 | SHA-256 of the body |
//! | n | body: CBOR ([`crate::formats::state`]) of [`SessionSnapshot`]'s fields, with the two
//! |   | large ones packed: the SSE buffer as `tracker.v1.TrackUpdate` protobuf bytes, the export
//! |   | history as fixed 48-byte rows (below) |
//!
//! Export history bytes: per frame its sequence (u64) and track count (u32), then per track
//! its id (u64) and x, y, w, h, existence (f64), little-endian. Packed because the history is
//! most of a snapshot (up to `history_frames` frames) and a snapshot is written every few
//! frames: field names per row would double it.
//!
//! The checksum tells a damaged or truncated file from a state that does not fit (a CBOR
//! decoder alone would accept a flipped bit inside a float). Reading checks magic, version,
//! length and checksum before decoding anything.

use std::sync::Arc;

use prost::Message;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::core::geometry::BoxXywh;
use crate::formats::state;
use crate::pipeline::PipelineState;
use crate::wire::message::{Mode, TrackUpdate};
use crate::wire::pb;

/// The first bytes of every snapshot.
pub const MAGIC: &[u8; 8] = b"TRKSNAP\0";
/// The body layout this build writes and reads.
pub const VERSION: u32 = 1;
const HEADER_BYTES: usize = 8 + 4 + 8 + 32;

/// One track of one frame, as the MOT export writes it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotRow {
    pub id: u64,
    pub bbox: BoxXywh,
    pub existence: f64,
}

/// A session's counters (`GET /v1/sessions/{id}`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionCounters {
    pub accepted: u64,
    pub processed: u64,
    pub dropped: u64,
    /// Frames whose sequence numbers were skipped: never reached the service.
    pub missing: u64,
}

/// The body as written: [`SessionSnapshot`] with `recent` and `rows` packed.
#[derive(Serialize, Deserialize)]
struct Body {
    id: String,
    mode: Mode,
    seed: u64,
    config_json: String,
    pipeline: PipelineState,
    last_sequence: Option<u64>,
    last_timestamp_ns: Option<u64>,
    recent: Vec<serde_bytes::ByteBuf>,
    rows: serde_bytes::ByteBuf,
    counters: SessionCounters,
    score_misfit: Option<String>,
}

const ROW_BYTES: usize = 48;

/// The export history: (sequence, that frame's tracks), oldest first.
pub type History = Vec<(u64, Arc<[MotRow]>)>;

fn pack_rows(rows: &[(u64, Arc<[MotRow]>)]) -> Vec<u8> {
    let n: usize = rows.iter().map(|(_, r)| r.len()).sum();
    let mut out = Vec::with_capacity(rows.len() * 12 + n * ROW_BYTES);
    for (sequence, frame) in rows {
        out.extend_from_slice(&sequence.to_le_bytes());
        out.extend_from_slice(&(frame.len() as u32).to_le_bytes());
        for r in frame.iter() {
            out.extend_from_slice(&r.id.to_le_bytes());
            for v in [r.bbox.x, r.bbox.y, r.bbox.w, r.bbox.h, r.existence] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    out
}

fn unpack_rows(bytes: &[u8]) -> Result<History, SnapshotError> {
    let short = || SnapshotError::Body("export history: cut short".into());
    let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    let f64_at = |i: usize| f64::from_bits(u64_at(i));
    let mut rows = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        if bytes.len() - at < 12 {
            return Err(short());
        }
        let sequence = u64_at(at);
        let count = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().expect("4 bytes"));
        at += 12;
        let len = (count as usize).checked_mul(ROW_BYTES).ok_or_else(short)?;
        if bytes.len() - at < len {
            return Err(short());
        }
        let frame: Arc<[MotRow]> = (at..at + len)
            .step_by(ROW_BYTES)
            .map(|r| MotRow {
                id: u64_at(r),
                bbox: BoxXywh {
                    x: f64_at(r + 8),
                    y: f64_at(r + 16),
                    w: f64_at(r + 24),
                    h: f64_at(r + 32),
                },
                existence: f64_at(r + 40),
            })
            .collect();
        at += len;
        rows.push((sequence, frame));
    }
    Ok(rows)
}

/// Everything a session carries, as data. Not in it: the session's subscribers, its queue
/// (frames after `last_sequence` are resent by the client) and the latest uncertainty map
/// (the next occupancy frame makes one).
#[derive(Clone, Debug, PartialEq)]
pub struct SessionSnapshot {
    pub id: String,
    pub mode: Mode,
    pub seed: u64,
    /// The session's tracker config as it was given (JSON text; `{}`: the service defaults).
    pub config_json: String,
    pub pipeline: PipelineState,
    /// The last frame through the pipeline: the state includes it and nothing after it.
    pub last_sequence: Option<u64>,
    pub last_timestamp_ns: Option<u64>,
    /// The SSE resumption buffer, oldest first.
    pub recent: Vec<Arc<TrackUpdate>>,
    /// The export history.
    pub rows: History,
    pub counters: SessionCounters,
    pub score_misfit: Option<String>,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum SnapshotError {
    #[error("not a session snapshot (it does not start with the snapshot magic)")]
    NotASnapshot,
    #[error("snapshot format version {got}; this build reads version {VERSION}")]
    Version { got: u32 },
    #[error("snapshot truncated: the header says {expected} body bytes, the file has {got}")]
    Truncated { expected: u64, got: u64 },
    #[error("snapshot damaged: its checksum does not match its bytes")]
    Checksum,
    #[error("snapshot body: {0}")]
    Body(String),
}

/// The file's bytes.
pub fn encode(snapshot: SessionSnapshot) -> Result<Vec<u8>, SnapshotError> {
    let s = snapshot;
    let body = Body {
        id: s.id,
        mode: s.mode,
        seed: s.seed,
        config_json: s.config_json,
        pipeline: s.pipeline,
        last_sequence: s.last_sequence,
        last_timestamp_ns: s.last_timestamp_ns,
        recent: s
            .recent
            .iter()
            .map(|u| serde_bytes::ByteBuf::from(pb::TrackUpdate::from(u.as_ref()).encode_to_vec()))
            .collect(),
        rows: serde_bytes::ByteBuf::from(pack_rows(&s.rows)),
        counters: s.counters,
        score_misfit: s.score_misfit,
    };
    let body = state::encode(&body).map_err(|e| SnapshotError::Body(e.to_string()))?;
    let mut out = Vec::with_capacity(HEADER_BYTES + body.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(&Sha256::digest(&body));
    out.extend_from_slice(&body);
    Ok(out)
}

/// The snapshot in `bytes`, checked whole before it is decoded.
pub fn decode(bytes: &[u8]) -> Result<SessionSnapshot, SnapshotError> {
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(SnapshotError::NotASnapshot);
    }
    if bytes.len() < HEADER_BYTES {
        return Err(SnapshotError::Truncated {
            expected: 0,
            got: 0,
        });
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != VERSION {
        return Err(SnapshotError::Version { got: version });
    }
    let expected = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
    let body = &bytes[HEADER_BYTES..];
    if body.len() as u64 != expected {
        return Err(SnapshotError::Truncated {
            expected,
            got: body.len() as u64,
        });
    }
    if Sha256::digest(body).as_slice() != &bytes[20..HEADER_BYTES] {
        return Err(SnapshotError::Checksum);
    }
    let body: Body = state::decode(body).map_err(|e| SnapshotError::Body(e.to_string()))?;
    let recent = body
        .recent
        .into_iter()
        .map(|bytes| {
            let update = pb::TrackUpdate::decode(bytes.as_slice())
                .map_err(|e| SnapshotError::Body(format!("SSE buffer: {e}")))?;
            TrackUpdate::try_from(update)
                .map(Arc::new)
                .map_err(|e| SnapshotError::Body(format!("SSE buffer: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(SessionSnapshot {
        id: body.id,
        mode: body.mode,
        seed: body.seed,
        config_json: body.config_json,
        pipeline: body.pipeline,
        last_sequence: body.last_sequence,
        last_timestamp_ns: body.last_timestamp_ns,
        recent,
        rows: unpack_rows(&body.rows)?,
        counters: body.counters,
        score_misfit: body.score_misfit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{Pipeline, TrackerSettings};
    use crate::service::session::settings_from_json;

    fn snapshot() -> SessionSnapshot {
        let settings: TrackerSettings = settings_from_json(
            Mode::Occupancy,
            &serde_json::Map::new(),
            std::path::Path::new("."),
            "",
        )
        .unwrap();
        let pipeline = Pipeline::new("s", 3, &settings, 4).unwrap();
        SessionSnapshot {
            id: "s".into(),
            mode: Mode::Occupancy,
            seed: 3,
            config_json: "{}".into(),
            pipeline: pipeline.state(),
            last_sequence: Some(7),
            last_timestamp_ns: Some(70),
            recent: vec![Arc::new(TrackUpdate {
                session: "s".into(),
                sequence: 7,
                timestamp_ns: 70,
                mode: Mode::Occupancy,
                tracks: Vec::new(),
            })],
            rows: vec![(
                7,
                Arc::from(vec![MotRow {
                    id: 1,
                    bbox: BoxXywh {
                        x: 0.1,
                        y: -2.0,
                        w: 3.0,
                        h: 1e-300,
                    },
                    existence: 0.3,
                }]),
            )],
            counters: SessionCounters {
                accepted: 9,
                processed: 7,
                dropped: 1,
                missing: 1,
            },
            score_misfit: None,
        }
    }

    #[test]
    fn a_snapshot_reads_back_equal() {
        let s = snapshot();
        let bytes = encode(s.clone()).unwrap();
        assert_eq!(decode(&bytes).unwrap(), s);
        assert_eq!(encode(decode(&bytes).unwrap()).unwrap(), bytes);
    }

    #[test]
    fn damaged_truncated_and_foreign_files_are_refused() {
        let bytes = encode(snapshot()).unwrap();
        assert_eq!(decode(b"{}"), Err(SnapshotError::NotASnapshot));
        assert!(matches!(
            decode(&bytes[..bytes.len() - 1]),
            Err(SnapshotError::Truncated { .. })
        ));
        assert!(matches!(
            decode(&bytes[..20]),
            Err(SnapshotError::Truncated { .. })
        ));
        for at in [HEADER_BYTES, bytes.len() / 2, bytes.len() - 1] {
            let mut flipped = bytes.clone();
            flipped[at] ^= 0x10;
            assert_eq!(decode(&flipped), Err(SnapshotError::Checksum), "byte {at}");
        }
        let mut future = bytes.clone();
        future[8..12].copy_from_slice(&2u32.to_le_bytes());
        assert_eq!(decode(&future), Err(SnapshotError::Version { got: 2 }));
    }
}
