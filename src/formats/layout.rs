//! Where sequences live on disk, and which ground-truth file goes with which results file.
//!
//! Ground truth is a file or a directory of sequences:
//! - MOTChallenge: `<dir>/<seq>/gt/gt.txt` (with `<dir>/<seq>/seqinfo.ini` giving `seqLength`
//!   when present) or `<dir>/<seq>.txt`;
//! - KITTI: `<dir>/<seq>.txt` in `label_02` form.
//!
//! Results are a file (one sequence) or a directory of `<seq>.txt` in MOTChallenge text. A
//! sequence is paired when both sides have it; the rest is reported, not dropped silently.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use thiserror::Error;

/// What is paired with the ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// Tracker results: `<dir>/<seq>.txt`.
    Results,
    /// Detector output: `<dir>/<seq>.txt`, or MOTChallenge's `<dir>/<seq>/det/det.txt`.
    Detections,
}

impl Side {
    fn name(self) -> &'static str {
        match self {
            Side::Results => "results",
            Side::Detections => "detections",
        }
    }
}

/// On-disk conventions of a benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataFormat {
    Mot,
    Kitti,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SequenceFiles {
    pub name: String,
    pub gt: PathBuf,
    pub results: PathBuf,
    /// Number of frames declared by `seqinfo.ini` (MOTChallenge), if any.
    pub seq_length: Option<u32>,
}

#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Pairing {
    /// Sorted by name.
    pub sequences: Vec<SequenceFiles>,
    /// Ground-truth sequences with no results file (not evaluated).
    pub gt_without_results: Vec<String>,
    /// Results files with no ground truth (not evaluated).
    pub results_without_gt: Vec<String>,
}

#[derive(Debug, Error)]
pub enum LayoutError {
    #[error("{} does not exist", .0.display())]
    NotFound(PathBuf),
    #[error("cannot list {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} holds no ground-truth sequences ({expected})", dir.display())]
    NoGroundTruth {
        dir: PathBuf,
        expected: &'static str,
    },
    #[error("{side} {} name sequence `{name}`, which the ground truth does not have", path.display())]
    ResultsWithoutGroundTruth {
        side: &'static str,
        path: PathBuf,
        name: String,
    },
    #[error("--seqs names `{0}`, which has no ground truth")]
    UnknownSequence(String),
    #[error("--seqs names `{name}`, which has ground truth but no {side} file")]
    MissingResults { side: &'static str, name: String },
    #[error("sequence `{name}` is in {} twice: as {} and as {}", dir.display(), first.display(), second.display())]
    AmbiguousSequence {
        dir: PathBuf,
        name: String,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("no sequence has both ground truth and {0}")]
    NothingToEvaluate(&'static str),
    #[error("{}: {reason}", path.display())]
    BadSeqinfo { path: PathBuf, reason: String },
}

fn exists(path: &Path) -> Result<(), LayoutError> {
    if path.exists() {
        Ok(())
    } else {
        Err(LayoutError::NotFound(path.to_path_buf()))
    }
}

fn list_dir(dir: &Path) -> Result<Vec<PathBuf>, LayoutError> {
    let io = |source| LayoutError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut entries = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        entries.push(entry.map_err(io)?.path());
    }
    entries.sort();
    Ok(entries)
}

fn txt_stem(path: &Path) -> Option<String> {
    if path.is_file() && path.extension().is_some_and(|e| e == "txt") {
        path.file_stem().map(|s| s.to_string_lossy().into_owned())
    } else {
        None
    }
}

/// The sequence a single ground-truth file belongs to: `<seq>` for `<seq>/gt/gt.txt`, else the
/// file's stem.
fn gt_file_name(path: &Path) -> String {
    let parent = path.parent();
    if path.file_name().is_some_and(|n| n == "gt.txt")
        && parent.and_then(Path::file_name).is_some_and(|n| n == "gt")
    {
        if let Some(seq) = parent.and_then(Path::parent).and_then(Path::file_name) {
            return seq.to_string_lossy().into_owned();
        }
    }
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// `seqinfo.ini` of a `<seq>/gt/gt.txt` layout, if present.
fn seqinfo_for(gt_file: &Path) -> Option<PathBuf> {
    let seq_dir = gt_file.parent()?.parent()?;
    let ini = seq_dir.join("seqinfo.ini");
    (gt_file.parent()?.file_name()? == "gt" && ini.is_file()).then_some(ini)
}

/// Reads `seqLength` from a MOTChallenge `seqinfo.ini`.
pub fn read_seq_length(ini: &Path) -> Result<Option<u32>, LayoutError> {
    let text = std::fs::read_to_string(ini).map_err(|source| LayoutError::Io {
        path: ini.to_path_buf(),
        source,
    })?;
    for line in text.lines() {
        if let Some((key, value)) = line.split_once('=') {
            if key.trim().eq_ignore_ascii_case("seqLength") {
                let value = value.trim();
                return value
                    .parse()
                    .map(Some)
                    .map_err(|_| LayoutError::BadSeqinfo {
                        path: ini.to_path_buf(),
                        reason: format!("seqLength `{value}` is not a frame count"),
                    });
            }
        }
    }
    Ok(None)
}

/// Ground-truth sequences of a directory, by name.
fn gt_sequences(dir: &Path, format: DataFormat) -> Result<BTreeMap<String, PathBuf>, LayoutError> {
    let mut found: BTreeMap<String, PathBuf> = BTreeMap::new();
    for entry in list_dir(dir)? {
        let sequence = if let Some(name) = txt_stem(&entry) {
            Some((name, entry))
        } else if format == DataFormat::Mot && entry.is_dir() {
            let gt = entry.join("gt").join("gt.txt");
            match entry.file_name() {
                Some(name) if gt.is_file() => Some((name.to_string_lossy().into_owned(), gt)),
                _ => None,
            }
        } else {
            None
        };
        if let Some((name, path)) = sequence {
            if let Some(first) = found.get(&name) {
                return Err(LayoutError::AmbiguousSequence {
                    dir: dir.to_path_buf(),
                    name,
                    first: first.clone(),
                    second: path,
                });
            }
            found.insert(name, path);
        }
    }
    if found.is_empty() {
        let expected = match format {
            DataFormat::Mot => "expected <seq>/gt/gt.txt or <seq>.txt",
            DataFormat::Kitti => "expected label_02-style <seq>.txt",
        };
        return Err(LayoutError::NoGroundTruth {
            dir: dir.to_path_buf(),
            expected,
        });
    }
    Ok(found)
}

/// Pairs ground truth with results; `only` (from `--seqs`) narrows the set and must name
/// sequences that exist on both sides.
pub fn pair_sequences(
    gt: &Path,
    results: &Path,
    format: DataFormat,
    only: Option<&[String]>,
) -> Result<Pairing, LayoutError> {
    pair_with(gt, results, format, Side::Results, only)
}

/// Files of the other side in a directory, by sequence name.
pub fn side_sequences(
    dir: &Path,
    format: DataFormat,
    side: Side,
) -> Result<BTreeMap<String, PathBuf>, LayoutError> {
    let mut found = BTreeMap::new();
    for entry in list_dir(dir)? {
        if let Some(name) = txt_stem(&entry) {
            found.insert(name, entry);
        } else if side == Side::Detections && format == DataFormat::Mot && entry.is_dir() {
            let det = entry.join("det").join("det.txt");
            if let (true, Some(name)) = (det.is_file(), entry.file_name()) {
                found.insert(name.to_string_lossy().into_owned(), det);
            }
        }
    }
    Ok(found)
}

/// Pairs ground truth with tracker results or detector output (see [`pair_sequences`]).
pub fn pair_with(
    gt: &Path,
    results: &Path,
    format: DataFormat,
    side: Side,
    only: Option<&[String]>,
) -> Result<Pairing, LayoutError> {
    exists(gt)?;
    exists(results)?;
    let gt_seqs = if gt.is_dir() {
        gt_sequences(gt, format)?
    } else {
        BTreeMap::from([(gt_file_name(gt), gt.to_path_buf())])
    };
    let results_seqs: BTreeMap<String, PathBuf> = if results.is_dir() {
        side_sequences(results, format, side)?
    } else if gt.is_dir() {
        let name = gt_file_name(results);
        if !gt_seqs.contains_key(&name) {
            return Err(LayoutError::ResultsWithoutGroundTruth {
                side: side.name(),
                path: results.to_path_buf(),
                name,
            });
        }
        BTreeMap::from([(name, results.to_path_buf())])
    } else {
        // Two files: they are the same sequence, whatever their names.
        gt_seqs
            .keys()
            .map(|name| (name.clone(), results.to_path_buf()))
            .collect()
    };

    if let Some(only) = only {
        for name in only {
            if !gt_seqs.contains_key(name) {
                return Err(LayoutError::UnknownSequence(name.clone()));
            }
            if !results_seqs.contains_key(name) {
                return Err(LayoutError::MissingResults {
                    side: side.name(),
                    name: name.clone(),
                });
            }
        }
    }
    let wanted = |name: &String| only.is_none_or(|o| o.contains(name));

    let mut pairing = Pairing::default();
    for (name, gt_path) in &gt_seqs {
        if !wanted(name) {
            continue;
        }
        match results_seqs.get(name) {
            Some(results_path) => {
                let seq_length = match (format, seqinfo_for(gt_path)) {
                    (DataFormat::Mot, Some(ini)) => read_seq_length(&ini)?,
                    _ => None,
                };
                pairing.sequences.push(SequenceFiles {
                    name: name.clone(),
                    gt: gt_path.clone(),
                    results: results_path.clone(),
                    seq_length,
                });
            }
            None => pairing.gt_without_results.push(name.clone()),
        }
    }
    pairing.results_without_gt = results_seqs
        .keys()
        .filter(|name| wanted(name) && !gt_seqs.contains_key(*name))
        .cloned()
        .collect();
    if pairing.sequences.is_empty() {
        return Err(LayoutError::NothingToEvaluate(side.name()));
    }
    Ok(pairing)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn touch(path: &Path) {
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(path, "").unwrap();
    }

    #[test]
    fn pairs_mot_directories_and_reports_leftovers() {
        let dir = tempfile::tempdir().unwrap();
        let gt = dir.path().join("gt");
        let res = dir.path().join("res");
        touch(&gt.join("A/gt/gt.txt"));
        fs::write(
            gt.join("A/seqinfo.ini"),
            "[Sequence]\nname=A\nseqLength = 71\n",
        )
        .unwrap();
        touch(&gt.join("B.txt"));
        touch(&gt.join("C/gt/gt.txt"));
        touch(&res.join("A.txt"));
        touch(&res.join("B.txt"));
        touch(&res.join("Z.txt"));
        let p = pair_sequences(&gt, &res, DataFormat::Mot, None).unwrap();
        let names: Vec<_> = p.sequences.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["A", "B"]);
        assert_eq!(p.sequences[0].seq_length, Some(71));
        assert_eq!(p.sequences[1].seq_length, None);
        assert_eq!(p.gt_without_results, ["C"]);
        assert_eq!(p.results_without_gt, ["Z"]);

        let only = vec!["B".to_string()];
        let p = pair_sequences(&gt, &res, DataFormat::Mot, Some(&only)).unwrap();
        assert_eq!(p.sequences.len(), 1);
        assert!(p.gt_without_results.is_empty() && p.results_without_gt.is_empty());

        let only = vec!["C".to_string()];
        assert!(matches!(
            pair_sequences(&gt, &res, DataFormat::Mot, Some(&only)),
            Err(LayoutError::MissingResults { .. })
        ));
        let only = vec!["Q".to_string()];
        assert!(matches!(
            pair_sequences(&gt, &res, DataFormat::Mot, Some(&only)),
            Err(LayoutError::UnknownSequence(_))
        ));
        touch(&gt.join("C.txt"));
        assert!(matches!(
            pair_sequences(&gt, &res, DataFormat::Mot, None),
            Err(LayoutError::AmbiguousSequence { .. })
        ));
    }

    #[test]
    fn single_files_pair_with_each_other() {
        let dir = tempfile::tempdir().unwrap();
        let gt = dir.path().join("TUD/gt/gt.txt");
        let res = dir.path().join("CEM.txt");
        touch(&gt);
        touch(&res);
        let p = pair_sequences(&gt, &res, DataFormat::Mot, None).unwrap();
        assert_eq!(p.sequences[0].name, "TUD");
        assert_eq!(p.sequences[0].results, res);
    }

    #[test]
    fn kitti_directories_hold_only_txt_files() {
        let dir = tempfile::tempdir().unwrap();
        let gt = dir.path().join("label_02");
        touch(&gt.join("x/gt/gt.txt"));
        assert!(matches!(
            pair_sequences(&gt, dir.path(), DataFormat::Kitti, None),
            Err(LayoutError::NoGroundTruth { .. })
        ));
        touch(&gt.join("0006.txt"));
        let res = dir.path().join("res");
        touch(&res.join("0007.txt"));
        assert!(matches!(
            pair_sequences(&gt, &res, DataFormat::Kitti, None),
            Err(LayoutError::NothingToEvaluate(_))
        ));
        assert!(matches!(
            pair_sequences(&gt, &res.join("0007.txt"), DataFormat::Kitti, None),
            Err(LayoutError::ResultsWithoutGroundTruth { .. })
        ));
        assert!(matches!(
            pair_sequences(&dir.path().join("nope"), &res, DataFormat::Kitti, None),
            Err(LayoutError::NotFound(_))
        ));
    }
}
