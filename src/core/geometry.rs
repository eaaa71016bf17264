//! Boxes in image space (pixels, origin top-left, y down) and their overlaps.
//!
//! The overlap arithmetic is written to give the same `f64` results as the reference scorers
//! (TrackEval's `_calculate_box_ious`, which py-motmetrics matches): corners are formed once as
//! `x + w`, areas from corners, and degenerate boxes (area ≤ machine epsilon) overlap nothing.
//! Matching decisions in evaluation hinge on exact comparisons with thresholds, so the order of
//! operations here is part of the contract; see `docs/EVALUATION.md`.

/// `f64::EPSILON`, the tolerance the reference scorers use around every threshold.
pub const EPS: f64 = f64::EPSILON;

/// A box given by its top-left corner and size, in pixels (the MOTChallenge layout).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BoxXywh {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
}

/// A box given by its centre and size, in pixels (the layout of vision_msgs/BoundingBox2D and
/// of the trackers' states). Converting from [`BoxXywh`] and back is not exact in floating
/// point, so every path that must agree bit for bit (replay and the service) converts at the
/// same place with the same expression: [`BoxCxcywh::from_xywh`] and [`BoxCxcywh::to_xywh`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BoxCxcywh {
    pub cx: f64,
    pub cy: f64,
    pub w: f64,
    pub h: f64,
}

impl BoxCxcywh {
    pub fn from_xywh(b: BoxXywh) -> Self {
        BoxCxcywh {
            cx: b.x + b.w / 2.0,
            cy: b.y + b.h / 2.0,
            w: b.w,
            h: b.h,
        }
    }

    /// Whether the box can be a measurement: positive width and height (detectors emit a
    /// few boxes without area; no tracker can use them).
    pub fn has_area(&self) -> bool {
        self.w > 0.0 && self.h > 0.0
    }

    pub fn to_xywh(self) -> BoxXywh {
        BoxXywh {
            x: self.cx - self.w / 2.0,
            y: self.cy - self.h / 2.0,
            w: self.w,
            h: self.h,
        }
    }
}

/// A box given by its top-left and bottom-right corners, in pixels (the KITTI layout).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BoxXyxy {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

impl BoxXywh {
    pub fn to_xyxy(self) -> BoxXyxy {
        BoxXyxy {
            x1: self.x,
            y1: self.y,
            x2: self.x + self.w,
            y2: self.y + self.h,
        }
    }
}

impl BoxXyxy {
    pub fn to_xywh(self) -> BoxXywh {
        BoxXywh {
            x: self.x1,
            y: self.y1,
            w: self.x2 - self.x1,
            h: self.y2 - self.y1,
        }
    }

    pub fn height(&self) -> f64 {
        self.y2 - self.y1
    }

    pub fn area(&self) -> f64 {
        (self.x2 - self.x1) * (self.y2 - self.y1)
    }

    /// The part of the box inside the image `[0, width_px] × [0, height_px]` (a box wholly
    /// outside collapses onto the border, with no area).
    pub fn clipped_to(&self, width_px: f64, height_px: f64) -> BoxXyxy {
        let x1 = self.x1.clamp(0.0, width_px);
        let y1 = self.y1.clamp(0.0, height_px);
        BoxXyxy {
            x1,
            y1,
            x2: self.x2.clamp(x1, width_px),
            y2: self.y2.clamp(y1, height_px),
        }
    }

    /// Area of the overlap of two boxes, zero when they are disjoint.
    pub fn intersection_area(&self, other: &BoxXyxy) -> f64 {
        let w = (self.x2.min(other.x2) - self.x1.max(other.x1)).max(0.0);
        let h = (self.y2.min(other.y2) - self.y1.max(other.y1)).max(0.0);
        w * h
    }
}

/// Intersection over union; 0 when either box (or the union) has no area.
pub fn iou(a: &BoxXyxy, b: &BoxXyxy) -> f64 {
    let intersection = a.intersection_area(b);
    let area_a = a.area();
    let area_b = b.area();
    let union = area_a + area_b - intersection;
    if area_a <= EPS || area_b <= EPS || union <= EPS {
        return 0.0;
    }
    let value = intersection / union;
    // Boxes near f64::MAX overflow to inf − inf; such input overlaps nothing rather than
    // poisoning a matching with NaN.
    if value.is_finite() {
        value
    } else {
        0.0
    }
}

/// Fraction of `a`'s area that lies inside `region`; 0 when `a` has no area. Used for
/// "is this tracker box inside an ignore region".
pub fn intersection_over_area(a: &BoxXyxy, region: &BoxXyxy) -> f64 {
    let area_a = a.area();
    if area_a <= EPS {
        return 0.0;
    }
    let value = a.intersection_area(region) / area_a;
    if value.is_finite() {
        value
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x1: f64, y1: f64, x2: f64, y2: f64) -> BoxXyxy {
        BoxXyxy { x1, y1, x2, y2 }
    }

    #[test]
    fn iou_of_identical_boxes_is_one() {
        assert_eq!(iou(&b(0.0, 0.0, 10.0, 20.0), &b(0.0, 0.0, 10.0, 20.0)), 1.0);
    }

    #[test]
    fn iou_of_half_overlap_is_one_third() {
        let v = iou(&b(0.0, 0.0, 10.0, 10.0), &b(5.0, 0.0, 15.0, 10.0));
        assert!((v - 1.0 / 3.0).abs() < 1e-15, "{v}");
    }

    #[test]
    fn disjoint_and_touching_boxes_do_not_overlap() {
        assert_eq!(
            iou(&b(0.0, 0.0, 10.0, 10.0), &b(20.0, 0.0, 30.0, 10.0)),
            0.0
        );
        assert_eq!(
            iou(&b(0.0, 0.0, 10.0, 10.0), &b(10.0, 0.0, 20.0, 10.0)),
            0.0
        );
    }

    #[test]
    fn degenerate_boxes_overlap_nothing() {
        let zero_width = b(5.0, 0.0, 5.0, 10.0);
        assert_eq!(iou(&zero_width, &b(0.0, 0.0, 10.0, 10.0)), 0.0);
        assert_eq!(iou(&zero_width, &zero_width), 0.0);
        assert_eq!(
            intersection_over_area(&zero_width, &b(0.0, 0.0, 10.0, 10.0)),
            0.0
        );
    }

    #[test]
    fn overflowing_boxes_overlap_nothing() {
        let huge = b(-f64::MAX, -f64::MAX, f64::MAX, f64::MAX);
        assert_eq!(iou(&huge, &huge), 0.0);
        assert_eq!(intersection_over_area(&huge, &huge), 0.0);
    }

    #[test]
    fn intersection_over_area_is_relative_to_the_first_box() {
        let small = b(0.0, 0.0, 10.0, 10.0);
        let region = b(5.0, 0.0, 100.0, 100.0);
        assert_eq!(intersection_over_area(&small, &region), 0.5);
        assert!(intersection_over_area(&region, &small) < 0.01);
    }

    #[test]
    fn xywh_round_trip_keeps_corners() {
        let xywh = BoxXywh {
            x: 1.5,
            y: 2.0,
            w: 3.0,
            h: 4.0,
        };
        assert_eq!(xywh.to_xyxy(), b(1.5, 2.0, 4.5, 6.0));
        assert_eq!(xywh.to_xyxy().to_xywh(), xywh);
    }
}
