//! MOTChallenge text: `frame,id,x,y,w,h,conf,...`, frames 1-based, boxes as top-left corner and
//! size in pixels.
//!
//! Three roles share the layout:
//! - detections `frame,-1,x,y,w,h,score,...` (the id column is ignored);
//! - ground truth `frame,id,x,y,w,h,consider,class,visibility` (MOT16/17/20), or
//!   `frame,id,x,y,w,h,1,-1,-1,-1` (MOT15, no classes); `consider = 0` marks boxes not to score;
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
    /// which write -1.
    pub class: Option<u32>,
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

pub fn parse_ground_truth(text: &str, path: &Path) -> Result<Vec<MotGroundTruth>, ParseError> {
    data_lines(text)
        .map(|(line, text)| {
            let fields = Fields::split(path, line, text);
            fields.expect_count(6, usize::MAX, LAYOUT_GT)?;
            let consider = match fields.str(6) {
                None => true,
                // Read as the reference tools do: truncated to an integer, non-zero = scored.
                Some(_) => fields.f64(6, "consider")?.trunc() != 0.0,
            };
            let class = match fields.str(7) {
                None => None,
                Some(_) => match fields.int(7, "class")? {
                    -1 => None,
                    c if c >= 1 && c <= i64::from(u32::MAX) => Some(c as u32),
                    c => {
                        return Err(
                            fields.error("class", format!("{c} is not -1 or a class id ≥ 1"))
                        )
                    }
                },
            };
            Ok(MotGroundTruth {
                frame: frame(&fields)?,
                id: id(&fields)?,
                bbox: bbox(&fields)?,
                consider,
                class,
                visibility: fields.opt_f64(8, "visibility")?,
            })
        })
        .collect()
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

pub fn read_results(path: &Path) -> Result<Vec<MotTrackBox>, FormatError> {
    Ok(parse_results(&read_text(path)?, path)?)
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
/// [`parse_ground_truth`] reads every field back, except that a missing visibility comes back
/// as `Some(-1.0)`: the reader keeps that column as written.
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
        assert_eq!(
            back,
            [MotGroundTruth {
                visibility: Some(-1.0),
                ..mot15
            }]
        );
    }
}
