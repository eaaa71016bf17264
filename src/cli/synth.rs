//! `tracker synth`: writes seeded synthetic scenes to disk; [`crate::synth`] generates them.
//!
//! `tracker synth occupancy --output DIR` writes, per sequence `i`:
//!
//! ```text
//! DIR/occ-<iiii>/000000.png, 000001.png, …   8-bit grayscale PNG of round(255 · p), one per frame
//! DIR/occ-<iiii>/gt/gt.txt                    MOT ground truth, frame = map index + 1
//! DIR/occ-<iiii>/seqinfo.ini                  MOTChallenge sequence info (seqLength, size)
//! ```
//!
//! which `tracker replay --format occupancy` reads and `tracker eval --format mot` scores.
//! `tracker synth crossing` writes `DIR/cross-<iiii>/` the same way, with 16-bit maps from the
//! second, independent generator ([`crate::synth::crossing`]).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use thiserror::Error;

use crate::formats::mot;
use crate::formats::occupancy::{self, OccupancyFileError, MAX_PIXELS};
use crate::synth::boxes::{self, BoxSceneConfig};
use crate::synth::crossing::{CrossingConfig, CrossingScene, Phenomena};
use crate::synth::occupancy::{SequenceGenerator, SynthConfig};

#[derive(Debug, Subcommand)]
pub enum SynthCommand {
    /// Occupancy-map sequences (8-bit PNG of P(occupied)) with MOT ground truth.
    Occupancy(OccupancyArgs),
    /// Occupancy-map sequences from a second, independent generator (16-bit PNG): crossing
    /// objects whose blobs merge and split, weak objects, one-frame uncertainty dropouts,
    /// clutter and pixel noise, each of which can be left out.
    Crossing(CrossingArgs),
    /// Detector-output sequences for particle mode (MOTChallenge `det/det.txt`, `gt/gt.txt`,
    /// `seqinfo.ini`; 1242 × 375, 10 Hz): moving boxes, noisy detections with runs of misses,
    /// Poisson false boxes, logit-like scores that overlap between true and false boxes.
    Boxes(BoxesArgs),
}

#[derive(Debug, Args)]
pub struct BoxesArgs {
    /// Where to write the `box-<NNNN>/` sequence folders (created if missing).
    #[arg(long)]
    pub output: PathBuf,
    #[arg(long, default_value_t = 3)]
    pub sequences: usize,
    /// Frames per sequence.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Objects in view at a time (a leaving object is replaced).
    #[arg(long, default_value_t = 8)]
    pub objects: usize,
    /// Expected false boxes per frame (Poisson).
    #[arg(long, default_value_t = 1.0)]
    pub clutter: f64,
    /// Chance per frame that a visible object's detection is missing.
    #[arg(long, default_value_t = 0.05)]
    pub miss: f64,
    /// Mean raw score (logit) of true boxes; false boxes have mean −0.5, both spread 1.5.
    #[arg(long, default_value_t = 3.0)]
    pub true_score: f64,
    /// Seed: the same flags and seed write the same files, byte for byte.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl BoxesArgs {
    pub fn validate(&self) -> Result<BoxSceneConfig> {
        if !(1..=MAX_FRAMES).contains(&self.frames) {
            bail!("--frames {} is outside 1..={MAX_FRAMES}", self.frames);
        }
        if !(1..=MAX_SEQUENCES).contains(&self.sequences) {
            bail!(
                "--sequences {} is outside 1..={MAX_SEQUENCES}",
                self.sequences
            );
        }
        if !(1..=MAX_BOX_OBJECTS).contains(&self.objects) {
            bail!(
                "--objects {} is outside 1..={MAX_BOX_OBJECTS}",
                self.objects
            );
        }
        if !(0.0..=50.0).contains(&self.clutter) {
            bail!("--clutter {} is outside [0, 50]", self.clutter);
        }
        if !(0.0..=1.0).contains(&self.miss) {
            bail!("--miss {} is outside [0, 1]", self.miss);
        }
        if !(self.true_score.is_finite() && self.true_score.abs() <= 50.0) {
            bail!("--true-score {} is outside [-50, 50]", self.true_score);
        }
        Ok(BoxSceneConfig {
            frames: self.frames as u32,
            objects: self.objects,
            clutter_per_frame: self.clutter,
            miss: self.miss,
            true_score: (self.true_score, BoxSceneConfig::default().true_score.1),
            ..BoxSceneConfig::default()
        })
    }
}

/// More objects than the particle tracker's 128 boxes a pass would be cut.
pub const MAX_BOX_OBJECTS: usize = 100;

/// The folder name of `tracker synth boxes`'s sequence `index`.
pub fn boxes_name(index: usize) -> String {
    format!("box-{index:04}")
}

/// The name of a sequence folder about to be written (its last component); refuses one that
/// exists already.
fn sequence_dir_name(dir: &Path) -> Result<String, SynthError> {
    if dir.exists() {
        return Err(SynthError::Exists(dir.to_path_buf()));
    }
    Ok(dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default())
}

/// Writes one `tracker synth boxes` sequence folder.
fn write_box_sequence(
    dir: &Path,
    config: &BoxSceneConfig,
    seed: u64,
) -> Result<SequenceSummary, SynthError> {
    let name = sequence_dir_name(dir)?;
    let scene = boxes::generate(config, seed);
    let mut det = Vec::new();
    for sub in ["det", "gt"] {
        let d = dir.join(sub);
        fs::create_dir_all(&d).map_err(io_error(&d))?;
    }
    let det_path = dir.join("det/det.txt");
    mot::write_detections(&mut det, &scene.mot_detections()).map_err(io_error(&det_path))?;
    fs::write(&det_path, det).map_err(io_error(&det_path))?;
    let gt_path = dir.join("gt/gt.txt");
    let mut gt = Vec::new();
    mot::write_ground_truth(&mut gt, &scene.ground_truth).map_err(io_error(&gt_path))?;
    fs::write(&gt_path, gt).map_err(io_error(&gt_path))?;
    let ini = format!(
        "[Sequence]\nname={name}\nframeRate=10\nseqLength={}\nimWidth={}\nimHeight={}\n",
        config.frames, config.width_px, config.height_px
    );
    let ini_path = dir.join("seqinfo.ini");
    fs::write(&ini_path, ini).map_err(io_error(&ini_path))?;
    Ok(SequenceSummary {
        name,
        dir: dir.to_path_buf(),
        frames: config.frames as usize,
        boxes: scene.ground_truth.len(),
    })
}

#[derive(Debug, Args)]
pub struct CrossingArgs {
    /// Where to write the `cross-<NNNN>/` sequence folders (created if missing).
    #[arg(long)]
    pub output: PathBuf,
    #[arg(long, default_value_t = 3)]
    pub sequences: usize,
    /// Maps per sequence.
    #[arg(long, default_value_t = 120)]
    pub frames: usize,
    #[arg(long, default_value_t = 1242)]
    pub width: usize,
    #[arg(long, default_value_t = 375)]
    pub height: usize,
    /// Objects per sequence, each crossing the map once (pairs of them on paths that meet).
    #[arg(long, default_value_t = 9)]
    pub objects: usize,
    /// Seed: the same flags and seed write the same files, byte for byte.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Phenomena to leave out (repeatable or comma-separated): crossings, weak, dropouts,
    /// clutter, noise; `all` leaves only the objects.
    #[arg(long, value_delimiter = ',')]
    pub without: Vec<String>,
}

impl CrossingArgs {
    pub fn validate(&self) -> Result<(PathBuf, usize, CrossingConfig)> {
        check_scene_size(self.width, self.height, self.frames, self.sequences)?;
        if !(1..=MAX_OBJECTS).contains(&self.objects) {
            bail!("--objects {} is outside 1..={MAX_OBJECTS}", self.objects);
        }
        let mut phenomena = Phenomena::ALL;
        for name in &self.without {
            match name.trim() {
                "crossings" => phenomena.crossings = false,
                "weak" => phenomena.weak = false,
                "dropouts" => phenomena.dropouts = false,
                "clutter" => phenomena.clutter = false,
                "noise" => phenomena.noise = false,
                "all" => phenomena = Phenomena::NONE,
                other => bail!(
                    "--without {other}: the phenomena are crossings, weak, dropouts, clutter, noise (or all)"
                ),
            }
        }
        Ok((
            self.output.clone(),
            self.sequences,
            CrossingConfig {
                width: self.width,
                height: self.height,
                frames: self.frames,
                objects: self.objects,
                phenomena,
            },
        ))
    }
}

/// The size checks both generators share.
fn check_scene_size(width: usize, height: usize, frames: usize, sequences: usize) -> Result<()> {
    for (flag, value) in [("--width", width), ("--height", height)] {
        if value < MIN_SIDE {
            bail!("{flag} {value} is below the minimum of {MIN_SIDE} pixels");
        }
    }
    if (width as u64).saturating_mul(height as u64) > MAX_PIXELS {
        bail!(
            "--width {width} × --height {height} is over {} megapixels, the largest map `read_png` accepts",
            MAX_PIXELS / 1_000_000
        );
    }
    if !(1..=MAX_FRAMES).contains(&frames) {
        bail!("--frames {frames} is outside 1..={MAX_FRAMES}");
    }
    if !(1..=MAX_SEQUENCES).contains(&sequences) {
        bail!("--sequences {sequences} is outside 1..={MAX_SEQUENCES}");
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct OccupancyArgs {
    /// Where to write the `occ-<NNNN>/` sequence folders (created if missing).
    #[arg(long)]
    pub output: PathBuf,
    /// Number of sequences.
    #[arg(long, default_value_t = 3)]
    pub sequences: usize,
    /// Maps per sequence.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Map width, pixels.
    #[arg(long, default_value_t = 1242)]
    pub width: usize,
    /// Map height, pixels.
    #[arg(long, default_value_t = 375)]
    pub height: usize,
    /// Seed: the same flags and seed write the same files, byte for byte.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Noise level in [0, 1]: 0 writes clean maps; false blobs, missed regions, uncertain
    /// patches and pixel noise grow with it.
    #[arg(long, default_value_t = 0.1)]
    pub noise: f64,
    /// Objects in view at a time, roughly.
    #[arg(long, default_value_t = 4)]
    pub objects: usize,
}

/// Smallest map side accepted: objects are 4–20 % of a side and at least 3 pixels.
pub const MIN_SIDE: usize = 16;
/// Sequence folders are numbered with 4 digits.
pub const MAX_SEQUENCES: usize = 10_000;
/// Frame files are numbered with 6 digits.
pub const MAX_FRAMES: usize = 1_000_000;
/// More objects than this would fill any map of a sensible size.
pub const MAX_OBJECTS: usize = 1_000;

/// A validated `tracker synth occupancy`.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancySynthConfig {
    pub output: PathBuf,
    pub sequences: usize,
    pub scene: SynthConfig,
}

impl OccupancyArgs {
    pub fn validate(&self) -> Result<OccupancySynthConfig> {
        check_scene_size(self.width, self.height, self.frames, self.sequences)?;
        if !(0.0..=1.0).contains(&self.noise) {
            bail!("--noise {} is outside [0, 1]", self.noise);
        }
        if self.objects > MAX_OBJECTS {
            bail!("--objects {} is over {MAX_OBJECTS}", self.objects);
        }
        Ok(OccupancySynthConfig {
            output: self.output.clone(),
            sequences: self.sequences,
            scene: SynthConfig {
                frames: self.frames,
                width: self.width,
                height: self.height,
                noise: self.noise,
                seed: self.seed,
                objects: self.objects,
            },
        })
    }
}

#[derive(Debug, Error)]
pub enum SynthError {
    #[error("{} already exists: remove it or choose another --output (stale frames would mix with new ones)", .0.display())]
    Exists(PathBuf),
    #[error("cannot write {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    File(#[from] OccupancyFileError),
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What was written for one sequence.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SequenceSummary {
    pub name: String,
    pub dir: PathBuf,
    pub frames: usize,
    /// Ground-truth rows, `consider = 0` ones included.
    pub boxes: usize,
}

/// The folder name of sequence `index`.
pub fn sequence_name(index: usize) -> String {
    format!("occ-{index:04}")
}

/// Writes one sequence folder `dir`: each map through `write_map` (as `<index>.png`), then the
/// ground truth and `seqinfo.ini`. Frames are written as they come (a sequence never sits in
/// memory).
fn write_sequence<M>(
    dir: &Path,
    size: (usize, usize),
    frames: impl Iterator<Item = (M, Vec<mot::MotGroundTruth>)>,
    mut write_map: impl FnMut(&Path, &M) -> Result<(), OccupancyFileError>,
) -> Result<SequenceSummary, SynthError> {
    let name = sequence_dir_name(dir)?;
    let gt_dir = dir.join("gt");
    fs::create_dir_all(&gt_dir).map_err(io_error(&gt_dir))?;
    let mut ground_truth = Vec::new();
    let mut count = 0;
    for (i, (map, truth)) in frames.enumerate() {
        write_map(&dir.join(format!("{i:06}.png")), &map)?;
        ground_truth.extend(truth);
        count += 1;
    }
    let gt_path = gt_dir.join("gt.txt");
    let file = fs::File::create(&gt_path).map_err(io_error(&gt_path))?;
    let mut out = BufWriter::new(file);
    mot::write_ground_truth(&mut out, &ground_truth).map_err(io_error(&gt_path))?;
    out.flush().map_err(io_error(&gt_path))?;
    let ini = format!(
        "[Sequence]\nname={name}\nimDir=.\nframeRate=10\nseqLength={count}\nimWidth={}\nimHeight={}\nimExt=.png\n",
        size.0, size.1
    );
    let ini_path = dir.join("seqinfo.ini");
    fs::write(&ini_path, ini).map_err(io_error(&ini_path))?;
    Ok(SequenceSummary {
        name,
        dir: dir.to_path_buf(),
        frames: count,
        boxes: ground_truth.len(),
    })
}

/// Generates and writes sequence `index` of `tracker synth occupancy`.
pub fn write_occupancy_sequence(
    config: &OccupancySynthConfig,
    index: usize,
) -> Result<SequenceSummary, SynthError> {
    let scene = &config.scene;
    write_sequence(
        &config.output.join(sequence_name(index)),
        (scene.width, scene.height),
        SequenceGenerator::new(scene, index).map(|f| (f.map, f.ground_truth)),
        occupancy::write_probability_png,
    )
}

/// The folder name of `tracker synth crossing`'s sequence `index`.
pub fn crossing_name(index: usize) -> String {
    format!("cross-{index:04}")
}

/// Writes every sequence, refusing before writing anything if one exists already; prints a
/// line per sequence.
fn write_all(
    output: &Path,
    names: impl Fn(usize) -> String,
    sequences: usize,
    mut write: impl FnMut(usize) -> Result<SequenceSummary, SynthError>,
    stdout: &mut impl Write,
) -> Result<()> {
    fs::create_dir_all(output).map_err(io_error(output))?;
    for index in 0..sequences {
        let dir = output.join(names(index));
        if dir.exists() {
            return Err(SynthError::Exists(dir).into());
        }
    }
    for index in 0..sequences {
        let s = write(index)?;
        writeln!(
            stdout,
            "{}: {} frames, {} ground-truth boxes",
            s.dir.display(),
            s.frames,
            s.boxes
        )?;
    }
    Ok(())
}

/// Runs a `tracker synth` command, printing one line per sequence written.
pub fn run(cmd: &SynthCommand, stdout: &mut impl Write) -> Result<()> {
    match cmd {
        SynthCommand::Occupancy(args) => {
            let config = args.validate()?;
            write_all(
                &config.output,
                sequence_name,
                config.sequences,
                |index| write_occupancy_sequence(&config, index),
                stdout,
            )
        }
        SynthCommand::Crossing(args) => {
            let (output, sequences, config) = args.validate()?;
            let (w, h) = (config.width, config.height);
            write_all(
                &output,
                crossing_name,
                sequences,
                |index| {
                    // Each sequence its own stream of the seed, as `synth occupancy` does.
                    let seed = crate::core::rng::sequence_seed(args.seed, &crossing_name(index));
                    write_sequence(
                        &output.join(crossing_name(index)),
                        (w, h),
                        CrossingScene::new(config.clone(), seed)
                            .map(|f| (f.probability, f.ground_truth)),
                        |path, values| occupancy::write_probability_png16(path, w, h, values),
                    )
                },
                stdout,
            )
        }
        SynthCommand::Boxes(args) => {
            let config = args.validate()?;
            write_all(
                &args.output,
                boxes_name,
                args.sequences,
                |index| {
                    let seed = crate::core::rng::sequence_seed(args.seed, &boxes_name(index));
                    write_box_sequence(&args.output.join(boxes_name(index)), &config, seed)
                },
                stdout,
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(output: &Path) -> OccupancyArgs {
        OccupancyArgs {
            output: output.to_path_buf(),
            sequences: 2,
            frames: 3,
            width: 40,
            height: 24,
            seed: 1,
            noise: 0.2,
            objects: 2,
        }
    }

    #[test]
    fn bad_flags_are_named() {
        let base = || args(Path::new("out"));
        let cases: Vec<(OccupancyArgs, &str)> = vec![
            (
                OccupancyArgs {
                    width: 15,
                    ..base()
                },
                "--width 15",
            ),
            (
                OccupancyArgs {
                    height: 2,
                    ..base()
                },
                "--height 2",
            ),
            (
                OccupancyArgs {
                    frames: 0,
                    ..base()
                },
                "--frames 0",
            ),
            (
                OccupancyArgs {
                    sequences: 0,
                    ..base()
                },
                "--sequences 0",
            ),
            (
                OccupancyArgs {
                    noise: 1.5,
                    ..base()
                },
                "--noise 1.5",
            ),
            (
                OccupancyArgs {
                    noise: -0.1,
                    ..base()
                },
                "--noise -0.1",
            ),
            (
                OccupancyArgs {
                    noise: f64::NAN,
                    ..base()
                },
                "--noise NaN",
            ),
            (
                OccupancyArgs {
                    width: 20_000,
                    height: 20_000,
                    ..base()
                },
                "megapixels",
            ),
            (
                OccupancyArgs {
                    objects: 5000,
                    ..base()
                },
                "--objects 5000",
            ),
        ];
        for (args, expected) in cases {
            let e = args.validate().unwrap_err().to_string();
            assert!(e.contains(expected), "{e}");
        }
        assert_eq!(base().validate().unwrap().scene.width, 40);
    }

    #[test]
    fn writes_the_layout_and_refuses_to_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let cmd = SynthCommand::Occupancy(args(dir.path()));
        let mut out = Vec::new();
        run(&cmd, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(text.lines().count(), 2, "{text}");
        assert!(text.contains("occ-0001: 3 frames"), "{text}");
        let seq = dir.path().join("occ-0000");
        let frames = occupancy::list_sequence_frames(&seq).unwrap();
        assert_eq!(frames.len(), 3);
        let map = occupancy::read_png(&frames[2].1).unwrap();
        assert_eq!((map.width(), map.height()), (40, 24));
        let gt = mot::read_ground_truth(&seq.join("gt/gt.txt")).unwrap();
        assert!(gt.iter().all(|g| (1..=3).contains(&g.frame)));
        let ini = fs::read_to_string(seq.join("seqinfo.ini")).unwrap();
        assert!(ini.contains("seqLength=3"), "{ini}");

        let e = run(&cmd, &mut Vec::new()).unwrap_err().to_string();
        assert!(e.contains("occ-0000 already exists"), "{e}");
    }

    #[test]
    fn box_scenes_are_written_as_mot_folders_and_flags_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let args = |frames, clutter| BoxesArgs {
            output: dir.path().to_path_buf(),
            sequences: 2,
            frames,
            objects: 4,
            clutter,
            miss: 0.1,
            true_score: 3.0,
            seed: 5,
        };
        assert!(args(0, 1.0)
            .validate()
            .unwrap_err()
            .to_string()
            .contains("--frames 0"));
        assert!(args(5, -1.0)
            .validate()
            .unwrap_err()
            .to_string()
            .contains("--clutter"));
        let cmd = SynthCommand::Boxes(args(6, 1.0));
        let mut out = Vec::new();
        run(&cmd, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains("box-0001: 6 frames, 24 ground-truth boxes"),
            "{text}"
        );
        let seq = dir.path().join("box-0000");
        let gt = mot::read_ground_truth(&seq.join("gt/gt.txt")).unwrap();
        assert_eq!(gt.len(), 24);
        let det = fs::read_to_string(seq.join("det/det.txt")).unwrap();
        assert!(det.lines().all(|l| l.split(',').count() == 10), "{det}");
        let ini = fs::read_to_string(seq.join("seqinfo.ini")).unwrap();
        assert!(
            ini.contains("imWidth=1242") && ini.contains("seqLength=6"),
            "{ini}"
        );
        let e = run(&cmd, &mut Vec::new()).unwrap_err().to_string();
        assert!(e.contains("box-0000 already exists"), "{e}");
    }
}
