//! KITTI tracking: ground truth in `label_02/<seq>.txt` and the AB3DMOT/PointRCNN detection CSV.
//!
//! Ground truth, one object per line, space separated, frames 0-based:
//! `frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]`
//! (`DontCare` rows have track id -1 and mark regions to ignore; boxes in pixels of the left
//! colour camera, 3D fields in metres and radians, camera coordinates).
//!
//! Detections, comma separated, frames 0-based:
//! `frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,ry,alpha` with type 1 = Pedestrian, 2 = Car,
//! 3 = Cyclist and raw (logit-like, unthresholded) scores.

use std::path::Path;

use super::{data_lines, read_text, Fields, FormatError, ParseError};
use crate::core::geometry::BoxXyxy;

/// Object types of the KITTI tracking benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum KittiClass {
    Car,
    Van,
    Truck,
    Pedestrian,
    /// `Person_sitting` in the object benchmark; the tracking labels write `Person`.
    PersonSitting,
    Cyclist,
    Tram,
    Misc,
    DontCare,
}

impl KittiClass {
    /// Parses a type name as the labels write it (case-insensitive, as the devkit reads it).
    pub fn from_label(name: &str) -> Option<Self> {
        Some(match name.to_ascii_lowercase().as_str() {
            "car" => Self::Car,
            "van" => Self::Van,
            "truck" => Self::Truck,
            "pedestrian" => Self::Pedestrian,
            "person" | "person_sitting" => Self::PersonSitting,
            "cyclist" => Self::Cyclist,
            "tram" => Self::Tram,
            "misc" => Self::Misc,
            "dontcare" => Self::DontCare,
            _ => return None,
        })
    }

    /// The detection CSV's type code: 1 = Pedestrian, 2 = Car, 3 = Cyclist.
    pub fn from_detection_code(code: i64) -> Option<Self> {
        match code {
            1 => Some(Self::Pedestrian),
            2 => Some(Self::Car),
            3 => Some(Self::Cyclist),
            _ => None,
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Self::Car => "Car",
            Self::Van => "Van",
            Self::Truck => "Truck",
            Self::Pedestrian => "Pedestrian",
            Self::PersonSitting => "Person",
            Self::Cyclist => "Cyclist",
            Self::Tram => "Tram",
            Self::Misc => "Misc",
            Self::DontCare => "DontCare",
        }
    }
}

/// Size, position and heading of an object in 3D (camera coordinates).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Box3d {
    pub height_m: f64,
    pub width_m: f64,
    pub length_m: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    pub rotation_y_rad: f64,
}

/// One ground-truth line of `label_02`.
#[derive(Clone, Debug, PartialEq)]
pub struct KittiLabel {
    /// 0-based frame index.
    pub frame: u32,
    /// Track id, ≥ 0 except for `DontCare` regions (-1).
    pub track_id: i64,
    pub class: KittiClass,
    /// 0 (fully visible in the image) … 2 (heavily truncated); -1 for `DontCare`.
    pub truncated: i32,
    /// 0 (fully visible) … 3 (unknown); -1 for `DontCare`.
    pub occluded: i32,
    pub alpha_rad: f64,
    pub bbox: BoxXyxy,
    pub box_3d: Box3d,
    pub score: Option<f64>,
}

/// One line of the PointRCNN detection CSV.
#[derive(Clone, Debug, PartialEq)]
pub struct KittiDetection {
    /// 0-based frame index.
    pub frame: u32,
    pub class: KittiClass,
    pub bbox: BoxXyxy,
    /// Raw detector score (logit-like, not a probability).
    pub score: f64,
    pub box_3d: Box3d,
    pub alpha_rad: f64,
}

const LAYOUT_LABEL: &str =
    "frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]";
const LAYOUT_DETECTION: &str = "frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,ry,alpha";

fn frame(fields: &Fields) -> Result<u32, ParseError> {
    Ok(fields.int_in(0, "frame", 0, i64::from(u32::MAX))? as u32)
}

fn corners(fields: &Fields, first: usize) -> Result<BoxXyxy, ParseError> {
    let bbox = BoxXyxy {
        x1: fields.f64(first, "x1")?,
        y1: fields.f64(first + 1, "y1")?,
        x2: fields.f64(first + 2, "x2")?,
        y2: fields.f64(first + 3, "y2")?,
    };
    if bbox.x2 < bbox.x1 {
        return Err(fields.error("x2", format!("x2 {} is left of x1 {}", bbox.x2, bbox.x1)));
    }
    if bbox.y2 < bbox.y1 {
        return Err(fields.error("y2", format!("y2 {} is above y1 {}", bbox.y2, bbox.y1)));
    }
    Ok(bbox)
}

fn box_3d(fields: &Fields, first: usize, rotation: usize) -> Result<Box3d, ParseError> {
    Ok(Box3d {
        height_m: fields.f64(first, "h")?,
        width_m: fields.f64(first + 1, "w")?,
        length_m: fields.f64(first + 2, "l")?,
        x_m: fields.f64(first + 3, "x")?,
        y_m: fields.f64(first + 4, "y")?,
        z_m: fields.f64(first + 5, "z")?,
        rotation_y_rad: fields.f64(rotation, "ry")?,
    })
}

/// An integer level written as a whole number or a decimal; the devkit truncates it.
fn level(fields: &Fields, index: usize, name: &'static str, max: i32) -> Result<i32, ParseError> {
    let value = fields.f64(index, name)?.trunc();
    if !(-1.0..=f64::from(max)).contains(&value) {
        return Err(fields.error(name, format!("{value} is outside -1..={max}")));
    }
    Ok(value as i32)
}

pub fn parse_labels(text: &str, path: &Path) -> Result<Vec<KittiLabel>, ParseError> {
    data_lines(text)
        .map(|(line, text)| {
            let fields = Fields::split(path, line, text);
            fields.expect_count(17, 18, LAYOUT_LABEL)?;
            let type_name = fields.str(2).unwrap_or_default();
            let class = KittiClass::from_label(type_name)
                .ok_or_else(|| fields.error("type", format!("unknown KITTI type `{type_name}`")))?;
            let track_id = fields.int(1, "track_id")?;
            if track_id < 0 && class != KittiClass::DontCare {
                return Err(fields.error(
                    "track_id",
                    format!("{track_id} is negative on a {type_name} row"),
                ));
            }
            Ok(KittiLabel {
                frame: frame(&fields)?,
                track_id,
                class,
                truncated: level(&fields, 3, "truncated", 2)?,
                occluded: level(&fields, 4, "occluded", 3)?,
                alpha_rad: fields.f64(5, "alpha")?,
                bbox: corners(&fields, 6)?,
                box_3d: box_3d(&fields, 10, 16)?,
                score: fields.opt_f64(17, "score")?,
            })
        })
        .collect()
}

pub fn parse_detections(text: &str, path: &Path) -> Result<Vec<KittiDetection>, ParseError> {
    data_lines(text)
        .map(|(line, text)| {
            let fields = Fields::split(path, line, text);
            fields.expect_count(15, 15, LAYOUT_DETECTION)?;
            let code = fields.int(1, "type")?;
            let class = KittiClass::from_detection_code(code).ok_or_else(|| {
                fields.error(
                    "type",
                    format!("{code} is not 1 (Pedestrian), 2 (Car) or 3 (Cyclist)"),
                )
            })?;
            Ok(KittiDetection {
                frame: frame(&fields)?,
                class,
                bbox: corners(&fields, 2)?,
                score: fields.f64(6, "score")?,
                box_3d: box_3d(&fields, 7, 13)?,
                alpha_rad: fields.f64(14, "alpha")?,
            })
        })
        .collect()
}

pub fn read_labels(path: &Path) -> Result<Vec<KittiLabel>, FormatError> {
    Ok(parse_labels(&read_text(path)?, path)?)
}

pub fn read_detections(path: &Path) -> Result<Vec<KittiDetection>, FormatError> {
    Ok(parse_detections(&read_text(path)?, path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LABELS: &str = "\
0 -1 DontCare -1 -1 -10.000000 555.030000 169.080000 564.740000 178.780000 -1000.000000 -1000.000000 -1000.000000 -10.000000 -1.000000 -1.000000 -1.000000
0 0 Car 0 1 2.618113 286.703158 187.113715 527.953102 292.563529 1.416544 1.474971 3.520100 -3.241406 1.675621 11.796207 2.354755
3 7 Person 1 2 0 1 2 3 4 1 1 1 1 1 1 1 0.5
";

    #[test]
    fn reads_labels_with_dontcare_and_person() {
        let rows = parse_labels(LABELS, Path::new("label_02/0006.txt")).unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(
            (rows[0].class, rows[0].track_id, rows[0].occluded),
            (KittiClass::DontCare, -1, -1)
        );
        assert_eq!(
            (rows[1].class, rows[1].truncated, rows[1].occluded),
            (KittiClass::Car, 0, 1)
        );
        assert_eq!(rows[1].bbox.x2, 527.953102);
        assert_eq!(rows[1].box_3d.z_m, 11.796207);
        assert_eq!(
            (rows[2].frame, rows[2].class, rows[2].score),
            (3, KittiClass::PersonSitting, Some(0.5))
        );
    }

    #[test]
    fn malformed_labels_name_the_field() {
        let path = Path::new("0006.txt");
        let good = "0 0 Car 0 1 2.6 286 187 527 292 1.4 1.4 3.5 -3.2 1.6 11.7 2.3";
        let cases: &[(&str, &str)] = &[
            (
                "0 0 Bus 0 1 2.6 286 187 527 292 1.4 1.4 3.5 -3.2 1.6 11.7 2.3",
                "type",
            ),
            (
                "0 -1 Car 0 1 2.6 286 187 527 292 1.4 1.4 3.5 -3.2 1.6 11.7 2.3",
                "track_id",
            ),
            (
                "0 0 Car 0 9 2.6 286 187 527 292 1.4 1.4 3.5 -3.2 1.6 11.7 2.3",
                "occluded",
            ),
            (
                "0 0 Car 0 1 2.6 286 187 27 292 1.4 1.4 3.5 -3.2 1.6 11.7 2.3",
                "x2",
            ),
            (
                "-1 0 Car 0 1 2.6 286 187 527 292 1.4 1.4 3.5 -3.2 1.6 11.7 2.3",
                "frame",
            ),
            (
                "0 0 Car 0 1 2.6 286 187 527 292 1.4 1.4 3.5 -3.2 1.6 11.7",
                "line",
            ),
        ];
        for &(bad, field) in cases {
            let text = format!("{good}\n{bad}\n");
            let e = parse_labels(&text, path).unwrap_err();
            assert_eq!((e.line, e.field), (2, field), "{bad}: {e}");
        }
    }

    #[test]
    fn reads_pointrcnn_detections() {
        let text = "0,2,286.5713,181.4275,530.7764,290.7451,9.7218,1.4706,1.5469,3.5756,-3.2212,1.6333,11.8271,2.3206,2.5865\n";
        let rows = parse_detections(text, Path::new("0006.txt")).unwrap();
        assert_eq!(rows[0].class, KittiClass::Car);
        assert_eq!(rows[0].score, 9.7218);
        assert_eq!(rows[0].bbox.y2, 290.7451);
        assert_eq!(rows[0].alpha_rad, 2.5865);
        let bad = text.replacen("0,2,", "0,4,", 1);
        assert_eq!(
            parse_detections(&bad, Path::new("x")).unwrap_err().field,
            "type"
        );
    }
}
