//! MOTChallenge text: `frame,id,x,y,w,h,conf,...`, frames 1-based, boxes as top-left corner and
//! size in pixels.
//!
//! Three roles share the layout:
//! - detections `frame,-1,x,y,w,h,score,...` (the id column is ignored);
//! - ground truth `frame,id,x,y,w,h,consider,class,visibility` (MOT16/17/20), or
//!   `frame,id,x,y,w,h,consider,world_x,world_y,world_z` (MOT15, no classes; the world
//!   coordinates `-1` where a sequence has none); `consider = 0` marks boxes not to score. Which
//!   of the two a file is, is stated ([`GtLayout`]) or decided once per file from its rows
//!   ([`parse_ground_truth_as`]);
//! - tracker results `frame,id,x,y,w,h,conf,-1,-1,-1`, what `tracker replay` writes and what
//!   `tracker eval`, py-motmetrics and TrackEval read.

use std::io::{self, Write};
use std::path::Path;

use super::{data_lines, read_text, Fields, FormatError, ParseError};
use crate::core::geometry::BoxXywh;

/// One detector output box.
#[derive(Clone, Debug, PartialEq)]
pub struct MotDetection {
    pub frame: u32,
    pub bbox: BoxXywh,
    pub score: f64,
}

/// One ground-truth box.
#[derive(Clone, Debug, PartialEq)]
pub struct MotGroundTruth {
    pub frame: u32,
    pub id: u64,
    pub bbox: BoxXywh,
    /// False when the `consider` column is 0: the box is not scored.
    pub consider: bool,
    /// MOT16/17/20 class id (1 = pedestrian, 2 = person on vehicle, …); `None` for MOT15 files,
    /// whose 8th column is a world coordinate (or -1).
    pub class: Option<u32>,
    /// MOT16/17/20 visibility in [0, 1]; `None` for MOT15 files.
    pub visibility: Option<f64>,
}

/// One tracker output box.
#[derive(Clone, Debug, PartialEq)]
pub struct MotTrackBox {
    pub frame: u32,
    pub id: u64,
    pub bbox: BoxXywh,
    pub score: f64,
}

const LAYOUT_DET: &str = "frame,id,x,y,w,h,score,...";
const LAYOUT_GT: &str = "frame,id,x,y,w,h,consider,class,visibility";
const LAYOUT_RESULTS: &str = "frame,id,x,y,w,h,conf,...";

fn frame(fields: &Fields) -> Result<u32, ParseError> {
    Ok(fields.int_in(0, "frame", 1, i64::from(u32::MAX))? as u32)
}

fn bbox(fields: &Fields) -> Result<BoxXywh, ParseError> {
    let bbox = BoxXywh {
        x: fields.f64(2, "x")?,
        y: fields.f64(3, "y")?,
        w: fields.f64(4, "w")?,
        h: fields.f64(5, "h")?,
    };
    if bbox.w < 0.0 {
        return Err(fields.error("w", format!("width {} is negative", bbox.w)));
    }
    if bbox.h < 0.0 {
        return Err(fields.error("h", format!("height {} is negative", bbox.h)));
    }
    Ok(bbox)
}

fn id(fields: &Fields) -> Result<u64, ParseError> {
    Ok(fields.int_in(1, "id", 0, i64::MAX)? as u64)
}

pub fn parse_detections(text: &str, path: &Path) -> Result<Vec<MotDetection>, ParseError> {
    data_lines(text)
        .map(|(line, text)| {
            let fields = Fields::split(path, line, text);
            fields.expect_count(7, usize::MAX, LAYOUT_DET)?;
            Ok(MotDetection {
                frame: frame(&fields)?,
                bbox: bbox(&fields)?,
                score: fields.f64(6, "score")?,
            })
        })
        .collect()
}

/// The two MOTChallenge ground-truth layouts, which differ after the `consider` column.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GtLayout {
    /// MOT15: `frame,id,x,y,w,h,consider,world_x,world_y,world_z`, the world coordinates `-1`
    /// when the sequence has none (or the columns left out); no classes.
    Mot15,
    /// MOT16/17 (and MOT20): `frame,id,x,y,w,h,consider,class,visibility`, class a whole number
    /// ≥ 1, visibility in [0, 1] (further columns are not read).
    Mot16,
}

impl GtLayout {
    pub fn name(self) -> &'static str {
        match self {
            GtLayout::Mot15 => "MOT15",
            GtLayout::Mot16 => "MOT16/17",
        }
    }

    fn other(self) -> GtLayout {
        match self {
            GtLayout::Mot15 => GtLayout::Mot16,
            GtLayout::Mot16 => GtLayout::Mot15,
        }
    }
}

/// What a row holds after `consider`, read under one layout.
struct Tail {
    class: Option<u32>,
    visibility: Option<f64>,
}

const WORLD_FIELDS: [&str; 3] = ["world_x", "world_y", "world_z"];

/// Columns 8–10 as MOT15 world coordinates: absent, all `-1` (as far as present), or three
/// finite numbers.
fn mot15_tail(fields: &Fields) -> Result<Tail, ParseError> {
    let present: Vec<usize> = (7..10).filter(|&i| fields.str(i).is_some()).collect();
    let mut all_unset = true;
    for &i in &present {
        let name = WORLD_FIELDS[i - 7];
        if fields.f64(i, name)? != -1.0 {
            all_unset = false;
        }
    }
    if !all_unset && present.len() < 3 {
        let name = WORLD_FIELDS[present.len()];
        return Err(fields.error(
            name,
            "missing: MOT15 ground truth has world coordinates x, y, z in columns 8-10 (or -1)",
        ));
    }
    Ok(Tail {
        class: None,
        visibility: None,
    })
}

/// Columns 8–9 as MOT16/17 class (a whole number ≥ 1) and visibility (in [0, 1]).
fn mot16_tail(fields: &Fields) -> Result<Tail, ParseError> {
    if fields.str(7).is_none() {
        return Err(fields.error(
            "class",
            "missing: MOT16/17 ground truth has the class in column 8",
        ));
    }
    let class = match fields.int(7, "class") {
        Ok(c) if c >= 1 && c <= i64::from(u32::MAX) => c as u32,
        Ok(c) => {
            return Err(fields.error(
                "class",
                format!(
                    "{c} is not a class id ≥ 1 (MOT16/17 ground truth has the class in column 8)"
                ),
            ))
        }
        Err(e) => {
            return Err(fields.error(
                "class",
                format!(
                    "{} (MOT16/17 ground truth has the class in column 8)",
                    e.reason
                ),
            ))
        }
    };
    // -1 is how files (and [`write_ground_truth`]) say "no visibility".
    let visibility = fields.opt_f64(8, "visibility")?.filter(|&v| v != -1.0);
    if let Some(v) = visibility {
        if !(0.0..=1.0).contains(&v) {
            return Err(fields.error(
                "visibility",
                format!(
                    "{v} is outside [0, 1] (MOT16/17 ground truth has the visibility in column 9)"
                ),
            ));
        }
    }
    Ok(Tail {
        class: Some(class),
        visibility,
    })
}

fn tail(fields: &Fields, layout: GtLayout) -> Result<Tail, ParseError> {
    match layout {
        GtLayout::Mot15 => mot15_tail(fields),
        GtLayout::Mot16 => mot16_tail(fields),
    }
}

/// The layout of a whole file from its rows (columns 8 on), and the line that decided it.
///
/// A row *fits* MOT15 when [`GtLayout::Mot15`]'s columns read (absent, `-1`, or three world
/// coordinates), and MOT16/17 when a whole-number class ≥ 1 and a visibility in [0, 1] (or none)
/// read. The first row that fits only one layout decides the file (a later row that fits only
/// the other is then an error naming its line). When no row decides (every row fits both, or
/// neither), the file is MOT16/17 if any row has an 8th column, else MOT15 (no row has a class
/// to read).
fn detect_layout(rows: &[Fields]) -> (GtLayout, Option<usize>) {
    for fields in rows {
        match (mot15_tail(fields).is_ok(), mot16_tail(fields).is_ok()) {
            (true, false) => return (GtLayout::Mot15, Some(fields.line)),
            (false, true) => return (GtLayout::Mot16, Some(fields.line)),
            _ => {}
        }
    }
    if rows.iter().any(|f| f.str(7).is_some()) {
        (GtLayout::Mot16, None)
    } else {
        (GtLayout::Mot15, None)
    }
}

/// A row's columns 8 on under the file's layout; when a row decided that layout, a row that
/// does not fit it says which line did, and whether it fits only the other layout.
fn tail_in_file(
    fields: &Fields,
    layout: GtLayout,
    decided_at: Option<usize>,
) -> Result<Tail, ParseError> {
    tail(fields, layout).map_err(|e| {
        let Some(line) = decided_at else {
            return e;
        };
        let reason = if tail(fields, layout.other()).is_ok() {
            format!(
                "{}; line {line} reads only as {} ground truth, this line only as {}: the rows \
                 of a file must share one layout (--benchmark mot15|mot16|mot17 states it)",
                e.reason,
                layout.name(),
                layout.other().name()
            )
        } else {
            format!(
                "{} (line {line} made this file {} ground truth)",
                e.reason,
                layout.name()
            )
        };
        ParseError { reason, ..e }
    })
}

/// Reads ground truth in the layout `layout` states, or (`None`) in the layout its rows show
/// (decided once per file: the first row that fits only one of the two layouts decides; with no
/// such row, MOT16/17 if any row has an 8th column, else MOT15; then every row must fit it,
/// and a row that does not is an error naming its line and the line that decided). Returns the
/// layout read and the rows; MOT15 rows have no class and no visibility.
pub fn parse_ground_truth_as(
    text: &str,
    path: &Path,
    layout: Option<GtLayout>,
) -> Result<(GtLayout, Vec<MotGroundTruth>), ParseError> {
    let rows: Vec<Fields> = data_lines(text)
        .map(|(line, text)| Fields::split(path, line, text))
        .collect();
    let (layout, decided_at) = match layout {
        Some(layout) => (layout, None),
        None => detect_layout(&rows),
    };
    let gt = rows
        .iter()
        .map(|fields| {
            fields.expect_count(6, usize::MAX, LAYOUT_GT)?;
            let consider = match fields.str(6) {
                None => true,
                // Read as the reference tools do: truncated to an integer, non-zero = scored.
                Some(_) => fields.f64(6, "consider")?.trunc() != 0.0,
            };
            let frame = frame(fields)?;
            let id = id(fields)?;
            let bbox = bbox(fields)?;
            let Tail { class, visibility } = tail_in_file(fields, layout, decided_at)?;
            Ok(MotGroundTruth {
                frame,
                id,
                bbox,
                consider,
                class,
                visibility,
            })
        })
        .collect::<Result<_, ParseError>>()?;
    Ok((layout, gt))
}

/// Reads ground truth in the layout its rows show (see [`parse_ground_truth_as`]).
pub fn parse_ground_truth(text: &str, path: &Path) -> Result<Vec<MotGroundTruth>, ParseError> {
    parse_ground_truth_as(text, path, None).map(|(_, rows)| rows)
}

pub fn parse_results(text: &str, path: &Path) -> Result<Vec<MotTrackBox>, ParseError> {
    data_lines(text)
        .map(|(line, text)| {
            let fields = Fields::split(path, line, text);
            fields.expect_count(6, usize::MAX, LAYOUT_RESULTS)?;
            Ok(MotTrackBox {
                frame: frame(&fields)?,
                id: id(&fields)?,
                bbox: bbox(&fields)?,
                score: fields.opt_f64(6, "conf")?.unwrap_or(1.0),
            })
        })
        .collect()
}

pub fn read_detections(path: &Path) -> Result<Vec<MotDetection>, FormatError> {
    Ok(parse_detections(&read_text(path)?, path)?)
}

pub fn read_ground_truth(path: &Path) -> Result<Vec<MotGroundTruth>, FormatError> {
    Ok(parse_ground_truth(&read_text(path)?, path)?)
}

/// Reads ground truth in a stated layout, or (`None`) the one its rows show.
pub fn read_ground_truth_as(
    path: &Path,
    layout: Option<GtLayout>,
) -> Result<(GtLayout, Vec<MotGroundTruth>), FormatError> {
    Ok(parse_ground_truth_as(&read_text(path)?, path, layout)?)
}

pub fn read_results(path: &Path) -> Result<Vec<MotTrackBox>, FormatError> {
    Ok(parse_results(&read_text(path)?, path)?)
}

/// Writes detections as `frame,-1,x,y,w,h,score,-1,-1,-1` (MOTChallenge `det.txt`), numbers
/// in their shortest exact decimal form; [`parse_detections`] reads them back.
pub fn write_detections<W: Write>(mut out: W, boxes: &[MotDetection]) -> io::Result<()> {
    for d in boxes {
        writeln!(
            out,
            "{},-1,{},{},{},{},{},-1,-1,-1",
            d.frame, d.bbox.x, d.bbox.y, d.bbox.w, d.bbox.h, d.score
        )?;
    }
    Ok(())
}

/// Writes tracker results as `frame,id,x,y,w,h,conf,-1,-1,-1`, one line per box, numbers in
/// their shortest exact decimal form (so a reader gets back the same `f64`s).
pub fn write_results<W: Write>(mut out: W, boxes: &[MotTrackBox]) -> io::Result<()> {
    for b in boxes {
        writeln!(
            out,
            "{},{},{},{},{},{},{},-1,-1,-1",
            b.frame, b.id, b.bbox.x, b.bbox.y, b.bbox.w, b.bbox.h, b.score
        )?;
    }
    Ok(())
}

/// Writes ground truth as `frame,id,x,y,w,h,consider,class,visibility,-1` (consider 1 or 0; a
/// missing class or visibility as -1, so MOT15-style rows read `frame,id,x,y,w,h,1,-1,-1,-1`),
/// numbers in their shortest exact decimal form.
///
/// [`parse_ground_truth`] reads every field back (rows with a class as MOT16/17, rows without
/// as MOT15; a file should hold one kind).
pub fn write_ground_truth<W: Write>(mut out: W, boxes: &[MotGroundTruth]) -> io::Result<()> {
    for g in boxes {
        write!(
            out,
            "{},{},{},{},{},{},{},",
            g.frame,
            g.id,
            g.bbox.x,
            g.bbox.y,
            g.bbox.w,
            g.bbox.h,
            u8::from(g.consider)
        )?;
        match g.class {
            Some(class) => write!(out, "{class},")?,
            None => write!(out, "-1,")?,
        }
        match g.visibility {
            Some(visibility) => writeln!(out, "{visibility},-1")?,
            None => writeln!(out, "-1,-1")?,
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path() -> &'static Path {
        Path::new("seq/gt/gt.txt")
    }

    #[test]
    fn reads_mot15_ground_truth_without_classes() {
        let rows = parse_ground_truth(
            "1,1,399,182,121,229,1,-1,-1,-1\n\n2,3,1.5,2,3,4,0,-1,-1,-1\n",
            path(),
        )
        .unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].frame, 1);
        assert_eq!(rows[0].id, 1);
        assert_eq!(
            rows[0].bbox,
            BoxXywh {
                x: 399.0,
                y: 182.0,
                w: 121.0,
                h: 229.0
            }
        );
        assert!(rows[0].consider);
        assert_eq!(rows[0].class, None);
        assert!(!rows[1].consider);
    }

    #[test]
    fn reads_mot17_classes_and_visibility() {
        let rows = parse_ground_truth("5,2,10,20,30,40,1,7,0.25", path()).unwrap();
        assert_eq!(rows[0].class, Some(7));
        assert_eq!(rows[0].visibility, Some(0.25));
    }

    #[test]
    fn accepts_integer_valued_decimals_and_spaces() {
        let rows = parse_results("3.0, 7.000, 1, 2, 3, 4, 0.9, -1, -1, -1,", path()).unwrap();
        assert_eq!((rows[0].frame, rows[0].id, rows[0].score), (3, 7, 0.9));
        let rows = parse_results("3 7 1 2 3 4 0.9", path()).unwrap();
        assert_eq!(rows[0].bbox.h, 4.0);
    }

    fn error_of(text: &str) -> ParseError {
        parse_results(text, path()).unwrap_err()
    }

    #[test]
    fn malformed_lines_name_line_and_field() {
        let cases: &[(&str, usize, &str)] = &[
            ("1,1,0,0,1,1,1\n0,1,0,0,1,1,1", 2, "frame"),
            ("1.5,1,0,0,1,1,1", 1, "frame"),
            ("1,-3,0,0,1,1,1", 1, "id"),
            ("1,1,abc,0,1,1,1", 1, "x"),
            ("1,1,0,NaN,1,1,1", 1, "y"),
            ("1,1,0,0,-1,1,1", 1, "w"),
            ("1,1,0,0,1,inf,1", 1, "h"),
            ("1,1,0,0", 1, "line"),
            ("1,1,0,0,1,1,x", 1, "conf"),
        ];
        for &(text, line, field) in cases {
            let e = error_of(text);
            assert_eq!((e.line, e.field), (line, field), "{text}: {e}");
        }
        let e = error_of("1,1,abc,0,1,1,1");
        assert_eq!(
            e.to_string(),
            "seq/gt/gt.txt:1: field `x`: `abc` is not a number"
        );
    }

    #[test]
    fn ground_truth_class_must_be_known_form() {
        let e = parse_ground_truth("1,1,0,0,1,1,1,0,1", path()).unwrap_err();
        assert_eq!(e.field, "class");
    }

    #[test]
    fn detections_need_a_score() {
        let rows = parse_detections("1,-1,10,20,30,40,0.8,-1,-1,-1", path()).unwrap();
        assert_eq!(rows[0].score, 0.8);
        assert_eq!(
            parse_detections("1,-1,10,20,30,40", path())
                .unwrap_err()
                .field,
            "line"
        );
    }

    #[test]
    fn written_results_read_back_identically() {
        let boxes = vec![
            MotTrackBox {
                frame: 1,
                id: 4,
                bbox: BoxXywh {
                    x: 0.1 + 0.2,
                    y: 1e-7,
                    w: 123.456,
                    h: 7.0,
                },
                score: 0.5,
            },
            MotTrackBox {
                frame: 2,
                id: 0,
                bbox: BoxXywh {
                    x: -3.0,
                    y: 2.0,
                    w: 0.0,
                    h: 1.0,
                },
                score: 1.0,
            },
        ];
        let mut text = Vec::new();
        write_results(&mut text, &boxes).unwrap();
        let back = parse_results(std::str::from_utf8(&text).unwrap(), path()).unwrap();
        assert_eq!(back, boxes);
    }

    #[test]
    fn written_ground_truth_reads_back_identically() {
        let bbox = BoxXywh {
            x: 0.1 + 0.2,
            y: 1e-7,
            w: 123.456,
            h: 7.0,
        };
        let rows = vec![
            MotGroundTruth {
                frame: 1,
                id: 4,
                bbox,
                consider: true,
                class: Some(7),
                visibility: Some(0.25),
            },
            MotGroundTruth {
                frame: 3,
                id: 0,
                bbox,
                consider: false,
                class: Some(1),
                visibility: Some(1.0),
            },
        ];
        let mut text = Vec::new();
        write_ground_truth(&mut text, &rows).unwrap();
        let back = parse_ground_truth(std::str::from_utf8(&text).unwrap(), path()).unwrap();
        assert_eq!(back, rows);

        // MOT15 rows: no class, no visibility.
        let mot15 = MotGroundTruth {
            frame: 2,
            id: 9,
            bbox: BoxXywh {
                x: 10.0,
                y: 20.0,
                w: 30.0,
                h: 40.0,
            },
            consider: false,
            class: None,
            visibility: None,
        };
        let mut text = Vec::new();
        write_ground_truth(&mut text, std::slice::from_ref(&mot15)).unwrap();
        assert_eq!(
            std::str::from_utf8(&text).unwrap(),
            "2,9,10,20,30,40,0,-1,-1,-1\n"
        );
        let back = parse_ground_truth(std::str::from_utf8(&text).unwrap(), path()).unwrap();
        assert_eq!(back, [mot15]);
    }

    /// Rows of TUD-Stadtmitte's published ground truth: world coordinates in columns 8–10.
    const TUD_STADTMITTE: &str = "1,1,88,99,61.08,218.56,1,4.4852,5.5016,0\n\
                                  1,2,252,116,49.98,181.52,1,2.8103,10.7183,0\n\
                                  2,1,91,100,61.08,218.56,1,4.4707,5.4826,0\n";

    #[test]
    fn reads_mot15_ground_truth_with_world_coordinates() {
        let (layout, rows) = parse_ground_truth_as(TUD_STADTMITTE, path(), None).unwrap();
        assert_eq!(layout, GtLayout::Mot15);
        assert_eq!(rows.len(), 3);
        assert!(rows
            .iter()
            .all(|r| r.class.is_none() && r.visibility.is_none() && r.consider));
        assert_eq!(rows[1].bbox.w, 49.98);
        // Stated, the same.
        let stated = parse_ground_truth_as(TUD_STADTMITTE, path(), Some(GtLayout::Mot15)).unwrap();
        assert_eq!(stated, (layout, rows));
    }

    #[test]
    fn layout_is_decided_once_per_file() {
        // Row 1 fits both layouts (world 2, 0.5, 0 or class 2, visibility 0.5); row 2 only
        // MOT15: the whole file is MOT15, row 1 included.
        let text = "1,1,0,0,5,5,1,2,0.5,0\n1,2,0,0,5,5,1,3.25,1.5,0\n";
        let (layout, rows) = parse_ground_truth_as(text, path(), None).unwrap();
        assert_eq!(layout, GtLayout::Mot15);
        assert_eq!(rows[0].class, None);
        // Every row fits both: MOT16/17, as files with a class column have always been read.
        let (layout, rows) =
            parse_ground_truth_as("1,1,0,0,5,5,1,2,0.5,0\n", path(), None).unwrap();
        assert_eq!(layout, GtLayout::Mot16);
        assert_eq!((rows[0].class, rows[0].visibility), (Some(2), Some(0.5)));
        // No 8th column anywhere: nothing to read a class from.
        let (layout, _) = parse_ground_truth_as("1,1,0,0,5,5,1\n", path(), None).unwrap();
        assert_eq!(layout, GtLayout::Mot15);
        // MOT17 rows.
        let (layout, _) =
            parse_ground_truth_as("1,1,0,0,5,5,1,1,0.25\n2,1,0,0,5,5,0,7,1\n", path(), None)
                .unwrap();
        assert_eq!(layout, GtLayout::Mot16);
    }

    #[test]
    fn rows_of_two_layouts_are_an_error_naming_the_line() {
        // Line 1 only MOT15 (world coordinates), line 3 only MOT16/17 (nine columns).
        let text = "1,1,0,0,5,5,1,4.4852,5.5016,0\n1,2,0,0,5,5,1,2,0.5,0\n2,1,0,0,5,5,1,7,0.25\n";
        let e = parse_ground_truth_as(text, path(), None).unwrap_err();
        assert_eq!((e.line, e.field), (3, "world_z"), "{e}");
        assert!(e.reason.contains("line 1 reads only as MOT15"), "{e}");
        // And the other way round: MOT17 first, then a MOT15 row with -1.
        let text = "1,1,0,0,5,5,1,1,0.25\n1,2,0,0,5,5,1,-1,-1,-1\n";
        let e = parse_ground_truth_as(text, path(), None).unwrap_err();
        assert_eq!((e.line, e.field), (2, "class"), "{e}");
        assert!(e.reason.contains("line 1 reads only as MOT16/17"), "{e}");
    }

    #[test]
    fn a_stated_layout_is_not_guessed() {
        let check = |text: &str, layout: GtLayout, line: usize, field: &str, reason: &str| {
            let e = parse_ground_truth_as(text, path(), Some(layout)).unwrap_err();
            assert_eq!((e.line, e.field), (line, field), "{text}: {e}");
            assert!(e.reason.contains(reason), "{text}: {e}");
        };
        check(
            TUD_STADTMITTE,
            GtLayout::Mot16,
            1,
            "class",
            "`4.4852` is not a whole number",
        );
        check(
            "1,1,0,0,5,5,1,-1,-1,-1",
            GtLayout::Mot16,
            1,
            "class",
            "-1 is not a class id",
        );
        check("1,1,0,0,5,5,1", GtLayout::Mot16, 1, "class", "missing");
        check(
            "1,1,0,0,5,5,1,1,1.5",
            GtLayout::Mot16,
            1,
            "visibility",
            "outside [0, 1]",
        );
        check(
            "1,1,0,0,5,5,1,-1,-1,-1\n5,2,10,20,30,40,1,7,0.25",
            GtLayout::Mot15,
            2,
            "world_z",
            "missing",
        );
        check(
            "1,1,0,0,5,5,1,1,x,0",
            GtLayout::Mot15,
            1,
            "world_y",
            "not a number",
        );
        // A row that would fit the stated layout reads as it says, whatever it looks like.
        let (_, rows) =
            parse_ground_truth_as("1,1,0,0,5,5,1,2,0.5,0", path(), Some(GtLayout::Mot15)).unwrap();
        assert_eq!(rows[0].class, None);
        let (_, rows) =
            parse_ground_truth_as("1,1,0,0,5,5,1,2,0.5", path(), Some(GtLayout::Mot16)).unwrap();
        assert_eq!(rows[0].class, Some(2));
    }
}
