//! Recordings as MCAP files (`tracker serve --record`, `tracker record`): the names a
//! recording uses, and a reader that tolerates a file cut short.
//!
//! A file written by a service that was killed ends in the middle of a chunk (or of any
//! record). [`read`] takes every record up to the first one that is cut or damaged — a chunk
//! counts whole or not at all (its CRC is checked) — and says where and why it stopped
//! ([`Recording::damage`]); it never panics on any bytes. Only a file that does not start as an
//! MCAP file is an error.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use ::mcap::read::{LinearReader, Options};
use ::mcap::records::{ChunkHeader, Record};
use thiserror::Error;

/// Name of the metadata record that describes the recorded session: `id`, `mode`, `seed`,
/// `config_json`, `start_unix_ns`, `resumed`, `platform`, the defaults behind an empty
/// config (`default_variant`, `default_class`, `tracker_config`, `base_dir`), the service's
/// `history_frames` and limits, `tracker_version`.
pub const SESSION_METADATA: &str = "tracker.session";
/// Name of the metadata record written when a recording is finished (`frames_recorded`,
/// `frames_dropped`).
pub const END_METADATA: &str = "tracker.recording_end";
/// Name of the attachment holding the session's snapshot (`service::snapshot` bytes) when the
/// recording started after the session's first frame.
pub const SNAPSHOT_ATTACHMENT: &str = "tracker.snapshot";
pub const SNAPSHOT_MEDIA_TYPE: &str = "application/octet-stream";
/// Message and schema encoding of the protobuf channels (MCAP's well-known name).
pub const PROTOBUF: &str = "protobuf";
/// Channel topics are Zenoh keys: `<prefix>/sessions/<id>/` and one of these.
pub const FRAMES_SUFFIX: &str = "in/frames";
pub const TRACKS_SUFFIX: &str = "out/tracks";
pub const UNCERTAINTY_SUFFIX: &str = "out/uncertainty";

/// The largest chunk read (uncompressed): recordings' chunks are about 1 MiB, or one frame
/// of at most `limits.max_frame_bytes` (16 MiB by default) with its outputs.
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;

#[derive(Debug, Error)]
pub enum McapFileError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("not an MCAP file: it does not start with the MCAP magic bytes")]
    NotMcap,
}

/// One message as recorded.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedMessage {
    pub topic: String,
    /// The channel's schema name (`tracker.v1.Frame`, …; empty for a channel without one).
    pub schema: String,
    pub message_encoding: String,
    pub sequence: u32,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// What a recording holds, up to its first damaged record.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Recording {
    /// Metadata records by name (the last one of a name wins).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Attachments: name, media type, bytes.
    pub attachments: Vec<(String, String, Vec<u8>)>,
    /// Every message, in file order.
    pub messages: Vec<RecordedMessage>,
    /// Whole chunks read.
    pub chunks: usize,
    /// Why reading stopped before the end of the data section (a file cut short, or a damaged
    /// record), with the byte offset; `None` when the file was read to its data end.
    pub damage: Option<String>,
}

impl Recording {
    pub fn attachment(&self, name: &str) -> Option<&[u8]> {
        self.attachments
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, _, data)| data.as_slice())
    }
}

/// Reads the recording at `path` ([`read`]).
pub fn read_file(path: &Path) -> Result<Recording, McapFileError> {
    let bytes = std::fs::read(path).map_err(|source| McapFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read(&bytes)
}

#[derive(Default)]
struct Names {
    schemas: HashMap<u16, String>,
    /// Channel id → (topic, schema id, message encoding).
    channels: HashMap<u16, (String, u16, String)>,
}

/// Reads every whole record of an MCAP file, stopping at the first cut or damaged one.
pub fn read(bytes: &[u8]) -> Result<Recording, McapFileError> {
    if !bytes.starts_with(::mcap::MAGIC) {
        return Err(McapFileError::NotMcap);
    }
    let mut out = Recording::default();
    let mut names = Names::default();
    let reader = match LinearReader::new_with_options(bytes, Options::IgnoreEndMagic.into()) {
        Ok(r) => r,
        Err(e) => {
            out.damage = Some(format!("at byte 0: {e}"));
            return Ok(out);
        }
    };
    let mut ended = false;
    for record in reader {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                out.damage = Some(format!("after {} whole chunks: {e}", out.chunks));
                break;
            }
        };
        match record {
            Record::Chunk { header, data } => {
                // The reader allocates what the header claims: a damaged size must not reach it.
                if header.uncompressed_size > MAX_CHUNK_BYTES {
                    out.damage = Some(format!(
                        "chunk {} is damaged: it claims {} bytes uncompressed (at most {MAX_CHUNK_BYTES})",
                        out.chunks + 1,
                        header.uncompressed_size
                    ));
                    break;
                }
                match unpack(&header, &data) {
                    Ok(records) => {
                        out.chunks += 1;
                        for r in records {
                            if let Err(e) = take(r, &mut names, &mut out) {
                                out.damage = Some(e);
                                return Ok(out);
                            }
                        }
                    }
                    Err(e) => {
                        out.damage = Some(format!("chunk {} is damaged: {e}", out.chunks + 1));
                        break;
                    }
                }
            }
            Record::DataEnd(_) => {
                ended = true;
                break;
            }
            other => {
                if let Err(e) = take(other, &mut names, &mut out) {
                    out.damage = Some(e);
                    break;
                }
            }
        }
    }
    if !ended && out.damage.is_none() {
        out.damage = Some(format!(
            "the file ends after {} whole chunks, without its data end record (cut short)",
            out.chunks
        ));
    }
    Ok(out)
}

/// A chunk's records, once its data decompresses to the size its header gives and matches
/// its CRC. Decompressed here, not by the `mcap` reader, which sizes its buffers by what the
/// damaged bytes say (a flipped bit can ask for exabytes).
fn unpack(header: &ChunkHeader, data: &[u8]) -> Result<Vec<Record<'static>>, String> {
    let size = usize::try_from(header.uncompressed_size).map_err(|e| e.to_string())?;
    let plain = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, size).map_err(|e| format!("zstd: {e}"))?,
        other => return Err(format!("compression {other:?} is not read here")),
    };
    if plain.len() != size {
        return Err(format!(
            "{} bytes uncompressed, its header says {size}",
            plain.len()
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&plain) != header.uncompressed_crc {
        return Err("its CRC does not match".into());
    }
    LinearReader::sans_magic(&plain)
        .map(|r| r.map(Record::into_owned).map_err(|e| e.to_string()))
        .collect()
}

/// Takes one record (top level or from a chunk).
fn take(record: Record<'_>, names: &mut Names, out: &mut Recording) -> Result<(), String> {
    match record {
        Record::Schema { header, .. } => {
            names.schemas.insert(header.id, header.name);
        }
        Record::Channel(c) => {
            names
                .channels
                .insert(c.id, (c.topic, c.schema_id, c.message_encoding));
        }
        Record::Message { header, data } => {
            let Some((topic, schema_id, encoding)) = names.channels.get(&header.channel_id) else {
                return Err(format!(
                    "a message on channel {} before that channel's record",
                    header.channel_id
                ));
            };
            out.messages.push(RecordedMessage {
                topic: topic.clone(),
                schema: names.schemas.get(schema_id).cloned().unwrap_or_default(),
                message_encoding: encoding.clone(),
                sequence: header.sequence,
                log_time: header.log_time,
                data: data.into_owned(),
            });
        }
        Record::Metadata(m) => {
            out.metadata.insert(m.name, m.metadata);
        }
        Record::Attachment { header, data, .. } => {
            out.attachments
                .push((header.name, header.media_type, data.into_owned()));
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    /// A small recording: metadata, one channel, `n` messages, a chunk finished every `per`.
    fn recording(n: u32, per: u32) -> Vec<u8> {
        let mut w = ::mcap::WriteOptions::new()
            .compression(Some(::mcap::Compression::Zstd))
            .compression_threads(0)
            .create(Cursor::new(Vec::new()))
            .unwrap();
        w.write_metadata(&::mcap::records::Metadata {
            name: SESSION_METADATA.into(),
            metadata: [("id".to_string(), "s".to_string())].into(),
        })
        .unwrap();
        let s = w.add_schema("x", PROTOBUF, b"schema").unwrap();
        let c = w
            .add_channel(s, "a/in/frames", PROTOBUF, &BTreeMap::new())
            .unwrap();
        for i in 0..n {
            let header = ::mcap::records::MessageHeader {
                channel_id: c,
                sequence: i,
                log_time: u64::from(i),
                publish_time: u64::from(i),
            };
            w.write_to_known_channel(&header, &i.to_le_bytes().repeat(50))
                .unwrap();
            if (i + 1) % per == 0 {
                w.flush().unwrap();
            }
        }
        w.finish().unwrap();
        w.into_inner().into_inner()
    }

    #[test]
    fn a_whole_file_reads_whole() {
        let r = read(&recording(20, 5)).unwrap();
        assert_eq!(r.damage, None);
        assert_eq!(r.messages.len(), 20);
        assert_eq!(r.chunks, 4);
        assert_eq!(r.metadata[SESSION_METADATA]["id"], "s");
        assert_eq!(r.messages[7].sequence, 7);
        assert_eq!(r.messages[7].schema, "x");
    }

    #[test]
    fn a_file_cut_anywhere_reads_its_whole_chunks() {
        let bytes = recording(20, 5);
        assert!(matches!(read(&bytes[..4]), Err(McapFileError::NotMcap)));
        let mut last = 0;
        for cut in 8..bytes.len() {
            let r = read(&bytes[..cut]).unwrap();
            let n = r.messages.len();
            assert_eq!(n % 5, 0, "cut at {cut}: only whole chunks ({n} messages)");
            assert!(n >= last, "cut at {cut}: a longer prefix reads less");
            last = n;
            if n < 20 {
                assert!(r.damage.is_some(), "cut at {cut}: the cut is reported");
            }
        }
        assert_eq!(last, 20);
    }

    #[test]
    fn a_damaged_byte_anywhere_never_panics_and_reads_only_written_messages() {
        let bytes = recording(20, 5);
        let whole = read(&bytes).unwrap();
        assert_eq!(whole.messages.len(), 20);
        // Flip every byte in turn: never a panic (nor an allocation a damaged size asks for),
        // and every message read is one that was written (chunks carry a CRC).
        for at in 8..bytes.len() {
            let mut damaged = bytes.clone();
            damaged[at] ^= 0x5a;
            if let Ok(r) = read(&damaged) {
                let n = r.messages.len();
                // Record lengths carry no CRC: a damaged one can hide a whole chunk, but what is
                // read was written, in order.
                assert!(n <= 20, "byte {at}: {n} messages");
                let mut written = whole.messages.iter();
                for got in &r.messages {
                    assert!(written.any(|m| m == got), "byte {at}: {got:?}");
                }
            }
        }
    }
}
