//! The command line: raw flags (clap) → validated configurations → the commands.
//!
//! Nothing below this module sees an `Option` that validation could have settled, and nothing
//! here does the work itself.

pub mod calibrate;
pub mod detect;
pub mod eval;
pub mod load;
pub mod record;
pub mod replay;
pub mod replay_boxes;
pub mod replay_images;
pub mod replay_mcap;
pub mod router;
pub mod serve;
pub mod setup;
pub mod synth;

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::eval::rules::EvalClass;
use crate::formats::calibration::Method;
use crate::formats::kitti::KittiClass;
use crate::formats::layout::DataFormat;
use crate::formats::mot::GtLayout;
use crate::formats::particle::Variant;

#[derive(Debug, Parser)]
#[command(
    name = "tracker",
    version,
    about = "Uncertainty-aware multi-object tracking: a service over Zenoh and HTTP, replay and scoring"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Score tracker results against ground truth (CLEAR MOT, IDF1, HOTA; MOTChallenge or KITTI rules).
    Eval(EvalArgs),
    /// Fit a detector-score calibration (score → P(box is real)) on labelled sequences.
    Calibrate(CalibrateArgs),
    /// Run a tracker over recorded sequences and write its tracks as MOT text.
    Replay(ReplayArgs),
    /// Run one image through a detector (today: the occupancy network) and report or write its maps.
    Detect(detect::DetectArgs),
    /// Run the tracking service (Zenoh and HTTP) until SIGINT or SIGTERM.
    Serve(serve::ServeArgs),
    /// Run a Zenoh router (for services and detectors in client mode) until SIGINT or SIGTERM.
    Router(router::RouterArgs),
    /// Record a session's Zenoh traffic (any key expression) into an MCAP file, from outside
    /// the service.
    Record(record::RecordArgs),
    /// Drive N sessions at R frames/s over Zenoh or HTTP; report rate, latency and accounting.
    Load(load::LoadArgs),
    /// Exit 0 when the service at --url answers 200 (for container health checks: no curl needed).
    Healthcheck(serve::HealthcheckArgs),
    /// Install the ONNX Runtime library and the models into the per-user data directory, so the
    /// binary works from any directory.
    Setup(setup::SetupArgs),
    /// Generate test scenes with ground truth.
    Synth {
        #[command(subcommand)]
        command: synth::SynthCommand,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ReplayFormatArg {
    /// Folders of occupancy maps (8/16-bit grayscale PNG named by frame index).
    Occupancy,
    /// Folders of camera images (PNG named by frame index): through the occupancy network
    /// (`--tracker occupancy`) or a box detector (`--tracker particle|baseline`).
    Images,
    /// MOTChallenge detections (`det.txt`, or a folder of `<seq>/det/det.txt` or `<seq>.txt`).
    Mot,
    /// KITTI PointRCNN detection CSVs (a file or a folder of `<seq>.txt`).
    Kitti,
    /// A session's MCAP recording (`tracker serve --record`): settings from the file, tracks
    /// to `<output>/<session id>.txt`, as the session's export. No other flag applies.
    Mcap,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TrackerArg {
    /// The pixel-level occupancy tracker (the paper's Section V).
    Occupancy,
    /// The uncertainty-aware particle tracker (the paper's Section III).
    Particle,
    /// The same particle tracker with fixed-threshold detection sets (the paper's baseline).
    Baseline,
}

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// A sequence folder, or a folder of sequence folders.
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long, value_enum)]
    pub format: ReplayFormatArg,
    /// Which tracker (every format but mcap, whose recording names it).
    #[arg(long, value_enum)]
    pub tracker: Option<TrackerArg>,
    /// KITTI class to track (default car).
    #[arg(long, value_enum)]
    pub class: Option<ClassArg>,
    /// Tracker configuration (TOML); defaults apply to every key it leaves out.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the tracker's random draws (same inputs, config and seed: same tracks).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where to write `<seq>.txt` (MOT text).
    #[arg(long)]
    pub output: PathBuf,
    /// Also write each frame's uncertainty map as `<DIR>/<seq>/<frame>.png`.
    #[arg(long)]
    pub uncertainty: Option<PathBuf>,
    /// `--format images --tracker particle|baseline`: the box detector (`synthetic`,
    /// `centernet-coco` or a model folder), overriding the config's `detector.name`.
    #[arg(long)]
    pub detector: Option<String>,
    /// Print the speed figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Monotone piecewise-linear map (pool adjacent violators).
    Isotonic,
    /// σ(a·score + b) (Platt scaling).
    Logistic,
}

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Ground truth: a directory of sequences (or one file), as for `eval`.
    #[arg(long)]
    pub gt: PathBuf,
    /// Detector output: KITTI PointRCNN CSVs `<seq>.txt`; MOTChallenge `<seq>/det/det.txt` or `<seq>.txt`.
    #[arg(long)]
    pub detections: PathBuf,
    #[arg(long, value_enum)]
    pub format: FormatArg,
    /// Class to calibrate [default: car for KITTI; pedestrian for MOTChallenge].
    #[arg(long, value_enum)]
    pub class: Option<ClassArg>,
    /// Only these sequences (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub seqs: Option<Vec<String>>,
    /// Sequences to report on but not fit on (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub holdout: Vec<String>,
    /// Map the written file selects for trackers (both are fitted and written).
    #[arg(long, value_enum, default_value = "logistic")]
    pub method: MethodArg,
    /// IoU at which a detection matches a ground-truth box.
    #[arg(long, default_value_t = 0.5)]
    pub iou: f64,
    /// `--format mot`: the ground truth's benchmark (its columns after `consider`); auto
    /// decides per file from the rows.
    #[arg(long, value_enum, default_value = "auto")]
    pub benchmark: BenchmarkArg,
    /// Where to write the calibration (TOML).
    #[arg(long)]
    pub output: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn data_format(format: FormatArg) -> DataFormat {
    match format {
        FormatArg::Mot => DataFormat::Mot,
        FormatArg::Kitti => DataFormat::Kitti,
    }
}

/// The class a format scores: KITTI's three, MOTChallenge's pedestrians.
fn eval_class(format: DataFormat, class: Option<ClassArg>) -> Result<EvalClass> {
    Ok(match (format, class) {
        (DataFormat::Mot, None | Some(ClassArg::Pedestrian)) => EvalClass::Pedestrian,
        (DataFormat::Mot, Some(other)) => {
            bail!("--class {other:?} is not available for --format mot: MOTChallenge scores pedestrians only")
        }
        (DataFormat::Kitti, None | Some(ClassArg::Car)) => EvalClass::Car,
        (DataFormat::Kitti, Some(ClassArg::Pedestrian)) => EvalClass::Pedestrian,
        (DataFormat::Kitti, Some(ClassArg::Cyclist)) => EvalClass::Cyclist,
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BenchmarkArg {
    /// Decide once per file: the first row that fits only one layout decides (-1 or a fraction
    /// in column 8: MOT15); with no such row, MOT16/17 if the file has an 8th column.
    Auto,
    /// `frame,id,x,y,w,h,consider,world_x,world_y,world_z` (no classes).
    Mot15,
    /// `frame,id,x,y,w,h,consider,class,visibility`.
    Mot16,
    /// The same layout and rules as mot16.
    Mot17,
}

/// The ground-truth layout `--benchmark` states (`None`: decided per file).
fn gt_layout(format: DataFormat, benchmark: BenchmarkArg) -> Result<Option<GtLayout>> {
    Ok(match (format, benchmark) {
        (_, BenchmarkArg::Auto) => None,
        (DataFormat::Kitti, _) => bail!("--benchmark applies to --format mot"),
        (DataFormat::Mot, BenchmarkArg::Mot15) => Some(GtLayout::Mot15),
        (DataFormat::Mot, BenchmarkArg::Mot16 | BenchmarkArg::Mot17) => Some(GtLayout::Mot16),
    })
}

fn check_iou(iou: f64) -> Result<()> {
    if !(iou > 0.0 && iou <= 1.0) {
        bail!("--iou {iou} is outside (0, 1]");
    }
    Ok(())
}

fn check_names(flag: &str, names: &[String]) -> Result<()> {
    if names.iter().any(String::is_empty) {
        bail!("{flag} has an empty name");
    }
    Ok(())
}

impl CalibrateArgs {
    pub fn validate(&self) -> Result<calibrate::CalibrateConfig> {
        let format = data_format(self.format);
        check_iou(self.iou)?;
        check_names("--holdout", &self.holdout)?;
        if let Some(seqs) = &self.seqs {
            check_names("--seqs", seqs)?;
        }
        Ok(calibrate::CalibrateConfig {
            gt: self.gt.clone(),
            detections: self.detections.clone(),
            format,
            class: eval_class(format, self.class)?,
            seqs: self.seqs.clone(),
            holdout: self.holdout.clone(),
            method: match self.method {
                MethodArg::Isotonic => Method::Isotonic,
                MethodArg::Logistic => Method::Logistic,
            },
            iou_threshold: self.iou,
            output: self.output.clone(),
            gt_layout: gt_layout(format, self.benchmark)?,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// MOTChallenge: gt `<seq>/gt/gt.txt` or `<seq>.txt`, 1-based frames.
    Mot,
    /// KITTI tracking: gt `label_02/<seq>.txt`, 0-based frames; results frame = KITTI frame + 1.
    Kitti,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ClassArg {
    Car,
    Pedestrian,
    Cyclist,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Ground truth: one file, or a directory of sequences.
    #[arg(long)]
    pub gt: PathBuf,
    /// Tracker results in MOTChallenge text: one file, or a directory of `<seq>.txt`.
    #[arg(long)]
    pub results: PathBuf,
    #[arg(long, value_enum, default_value = "mot")]
    pub format: FormatArg,
    /// Class to score [default: car for KITTI; MOTChallenge scores pedestrians only].
    #[arg(long, value_enum)]
    pub class: Option<ClassArg>,
    /// Only these sequences (comma-separated names).
    #[arg(long, value_delimiter = ',')]
    pub seqs: Option<Vec<String>>,
    /// IoU at which a tracker box matches a ground-truth box (CLEAR and IDF1; HOTA uses all of 0.05..0.95).
    #[arg(long, default_value_t = 0.5)]
    pub iou: f64,
    /// `--format mot`: the ground truth's benchmark (its columns after `consider`: MOT15 world
    /// coordinates, MOT16/17 class and visibility); auto decides per file from the rows.
    #[arg(long, value_enum, default_value = "auto")]
    pub benchmark: BenchmarkArg,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

impl EvalArgs {
    pub fn validate(&self) -> Result<eval::EvalConfig> {
        let format = data_format(self.format);
        check_iou(self.iou)?;
        if let Some(seqs) = &self.seqs {
            check_names("--seqs", seqs)?;
        }
        Ok(eval::EvalConfig {
            gt: self.gt.clone(),
            results: self.results.clone(),
            format,
            class: eval_class(format, self.class)?,
            seqs: self.seqs.clone(),
            iou_threshold: self.iou,
            gt_layout: gt_layout(format, self.benchmark)?,
        })
    }
}

/// Writes a command's report: one JSON object, or its table.
fn emit(
    stdout: &mut impl Write,
    json: bool,
    report: &impl serde::Serialize,
    table: String,
) -> Result<()> {
    if json {
        serde_json::to_writer(&mut *stdout, report)?;
        writeln!(stdout)?;
    } else {
        write!(stdout, "{table}")?;
    }
    Ok(())
}

/// Runs a parsed command line, writing results to `stdout` and notes to `stderr`.
pub fn run(cli: Cli, stdout: &mut impl Write, stderr: &mut impl Write) -> Result<()> {
    match cli.command {
        Command::Eval(args) => {
            let config = args.validate()?;
            let outcome = eval::run(&config)?;
            let pairing = &outcome.pairing;
            if !pairing.gt_without_results.is_empty() {
                writeln!(
                    stderr,
                    "note: no results for {} (not evaluated)",
                    pairing.gt_without_results.join(", ")
                )?;
            }
            if !pairing.results_without_gt.is_empty() {
                writeln!(
                    stderr,
                    "note: no ground truth for results {} (not evaluated)",
                    pairing.results_without_gt.join(", ")
                )?;
            }
            emit(stdout, args.json, &outcome.report, outcome.report.table())
        }
        Command::Replay(args) => {
            use std::io::IsTerminal;
            let progress = std::io::stderr().is_terminal();
            if args.detector.is_some()
                && !(args.format == ReplayFormatArg::Images
                    && args.tracker != Some(TrackerArg::Occupancy))
            {
                bail!("--detector applies to --format images with --tracker particle or baseline");
            }
            if args.format == ReplayFormatArg::Mcap {
                if args.tracker.is_some()
                    || args.config.is_some()
                    || args.class.is_some()
                    || args.uncertainty.is_some()
                    || args.detector.is_some()
                    || args.seed != 0
                {
                    bail!("--format mcap takes the session's settings from the recording: only --input, --output and --json apply");
                }
                let report = replay_mcap::run(&replay_mcap::McapReplayConfig {
                    input: args.input.clone(),
                    output: args.output.clone(),
                })?;
                if let Some(damage) = &report.damage {
                    writeln!(
                        stderr,
                        "warning: {}: replayed up to the damage: {damage}",
                        args.input.display()
                    )?;
                }
                return emit(stdout, args.json, &report, report.table());
            }
            let Some(tracker) = args.tracker else {
                bail!("--tracker is required for this --format");
            };
            let report = match (args.format, tracker) {
                (ReplayFormatArg::Images, TrackerArg::Particle | TrackerArg::Baseline) => {
                    if args.class.is_some() || args.uncertainty.is_some() {
                        bail!("--class and --uncertainty do not apply to camera images in particle mode: the config's detector.classes picks the classes");
                    }
                    let report = replay_images::run(&replay_images::ImageReplayConfig {
                        input: args.input.clone(),
                        variant: if tracker == TrackerArg::Particle { Variant::Particle } else { Variant::Baseline },
                        config: args.config.clone(),
                        detector: args.detector.clone(),
                        seed: args.seed,
                        output: args.output.clone(),
                        progress,
                    })?;
                    return emit(stdout, args.json, &report, report.table());
                }
                (ReplayFormatArg::Occupancy | ReplayFormatArg::Images, TrackerArg::Occupancy) => {
                    if args.class.is_some() {
                        bail!("--class applies to --format kitti");
                    }
                    replay::run(&replay::ReplayConfig {
                        input: args.input.clone(),
                        images: args.format == ReplayFormatArg::Images,
                        output: args.output.clone(),
                        uncertainty: args.uncertainty.clone(),
                        config: args.config.clone(),
                        seed: args.seed,
                        progress,
                    })?
                }
                (ReplayFormatArg::Mot | ReplayFormatArg::Kitti, TrackerArg::Particle | TrackerArg::Baseline) => {
                    if args.uncertainty.is_some() {
                        bail!("--uncertainty applies to --tracker occupancy");
                    }
                    let format = match args.format {
                        ReplayFormatArg::Kitti => DataFormat::Kitti,
                        _ => DataFormat::Mot,
                    };
                    let class = match (format, args.class) {
                        (DataFormat::Mot, None | Some(ClassArg::Pedestrian)) => KittiClass::Pedestrian,
                        (DataFormat::Mot, Some(other)) => {
                            bail!("--class {other:?} is not available for --format mot: MOTChallenge detections are pedestrians")
                        }
                        (DataFormat::Kitti, None | Some(ClassArg::Car)) => KittiClass::Car,
                        (DataFormat::Kitti, Some(ClassArg::Pedestrian)) => KittiClass::Pedestrian,
                        (DataFormat::Kitti, Some(ClassArg::Cyclist)) => KittiClass::Cyclist,
                    };
                    replay_boxes::run(&replay_boxes::BoxReplayConfig {
                        input: args.input.clone(),
                        format,
                        class,
                        variant: if tracker == TrackerArg::Particle { Variant::Particle } else { Variant::Baseline },
                        config: args.config.clone(),
                        seed: args.seed,
                        output: args.output.clone(),
                        progress,
                    })?
                }
                (format, tracker) => bail!(
                    "--tracker {} does not read --format {}: occupancy maps go to the occupancy tracker, detections to particle or baseline, camera images to any",
                    tracker.to_possible_value().map(|v| v.get_name().to_owned()).unwrap_or_default(),
                    format.to_possible_value().map(|v| v.get_name().to_owned()).unwrap_or_default()
                ),
            };
            emit(stdout, args.json, &report, report.table())
        }
        Command::Synth { command } => synth::run(&command, stdout),
        Command::Setup(args) => setup::run(&args, stdout, stderr),
        Command::Serve(args) => serve::run(&args),
        Command::Router(args) => router::run(&args),
        Command::Healthcheck(args) => serve::healthcheck(&args, stdout),
        Command::Detect(args) => {
            let report = detect::run(&args)?;
            emit(stdout, args.json, &report, report.table())
        }
        Command::Record(args) => {
            let report = record::run(&args)?;
            emit(stdout, false, &report, report.table())
        }
        Command::Load(args) => {
            let report = load::run(&args)?;
            emit(stdout, args.json, &report, report.table())
        }
        Command::Calibrate(args) => {
            let config = args.validate()?;
            let report = calibrate::run(&config)?;
            emit(stdout, args.json, &report, report.table())
        }
    }
}
