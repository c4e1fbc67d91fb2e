//! Sprayer job route (seed 001 §1.1, Fig. 1) and progress along it.
//!
//! Frame: any right-handed planar frame in metres (the local ENU plane, or a nav
//! frame), headings counter-clockwise from its X axis in rad. The sprayer's body keeps
//! one heading for the whole job (the heading of the first row, A→B): rows are driven
//! alternately forward and in reverse, and the machine changes rows by moving sideways
//! (translation, wheels at 90°) or, at an oblique headland edge, diagonally, without
//! turning the body.
//!
//! Planned route for `rows = 3` (Fig. 1a):
//!
//! ```text
//!   S1 (lead-in, pump off)   A ──spray, forward──▶ B
//!                                                  │ translate
//!                            D ◀──spray, reverse── C
//!                            │ translate
//!                            E ──spray, forward──▶ F   (done)
//! ```
//!
//! Progress: the position is projected on the current segment (along-track s from its
//! start, cross-track d positive to the left of the segment's direction of motion). The
//! segment's end is reached when s ≥ length − `end_tolerance`, i.e. when the machine is
//! past the end along the segment's own direction. The index only moves forward, by at
//! most one segment per update (a position jump cannot skip a spray row), and never
//! back: that is the hysteresis that keeps the switch from chattering.

use heapless::Vec;
use nalgebra::Vector2;

use crate::control::{ParamError, StepError, check_finite, check_param};

/// A planar point, m.
pub type Point = Vector2<f64>;

/// Largest number of segments a route holds.
pub const MAX_SEGMENTS: usize = 256;

/// What the machine does on a segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentKind {
    /// Spray row: drive straight, pump on (FSM state S2).
    Spray,
    /// Lead-in or other straight drive with the pump off (S1).
    Transit,
    /// Line change perpendicular to the rows: wheels at 90°, body heading constant (S3).
    Translate,
    /// Line change along an oblique headland edge: wheels at the edge's angle (S3).
    Diagonal,
}

/// Direction of motion relative to the body's heading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// The body-x component of the motion is ≥ 0 (a pure sideways move counts here).
    Forward,
    /// The body-x component of the motion is < 0: driving backwards.
    Reverse,
}

/// One straight piece of the route.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// Start point, m.
    pub start: Point,
    /// End point, m.
    pub end: Point,
    /// What to do on it.
    pub kind: SegmentKind,
    /// Forward or reverse relative to the body heading.
    pub direction: Direction,
}

impl Segment {
    /// Length, m.
    pub fn length(&self) -> f64 {
        (self.end - self.start).norm()
    }

    /// Unit vector of the motion, start → end.
    pub fn unit(&self) -> Point {
        (self.end - self.start) / self.length()
    }

    /// Direction of motion, rad counter-clockwise from X.
    pub fn course(&self) -> f64 {
        let d = self.end - self.start;
        libm::atan2(d.y, d.x)
    }

    /// (along-track s from `start`, cross-track d, positive left of the motion).
    pub fn project(&self, p: Point) -> (f64, f64) {
        let u = self.unit();
        let r = p - self.start;
        (r.dot(&u), u.x * r.y - u.y * r.x)
    }
}

/// Which side of the first row the following rows lie on (looking from A to B).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Rows to the left of A→B.
    Left,
    /// Rows to the right of A→B.
    Right,
}

/// A field to plan, seed 001 Fig. 1. Row k (k = 0..rows) is the line through
/// `origin + k·row_spacing·n` parallel to A→B, n the unit normal towards `side`. Row k
/// starts on the start headland edge at along-track k·row_spacing·tan(start_edge_angle)
/// and ends on the end headland edge at row_length + k·row_spacing·tan(end_edge_angle).
/// Edge angles are measured from the perpendicular to the rows: 0 is a rectangle
/// (Fig. 1a), non-zero an oblique edge (Fig. 1b), positive moving the edge forward (in
/// the A→B direction) for rows further from the first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldPlan {
    /// Start A of the first row, m.
    pub origin: Point,
    /// Heading of the first row A→B (and of the body for the whole job), rad.
    pub row_heading: f64,
    /// Length of the first row A→B, m, in [1, 1e5].
    pub row_length: f64,
    /// Distance between rows (the boom's swath), m, in [0.1, 1000].
    pub row_spacing: f64,
    /// Number of rows, in [1, 100].
    pub rows: usize,
    /// Side the next rows lie on.
    pub side: Side,
    /// Start edge angle from the perpendicular, rad, in [−1.2, 1.2] (≈ ±69°).
    pub start_edge_angle: f64,
    /// End edge angle from the perpendicular, rad, in [−1.2, 1.2].
    pub end_edge_angle: f64,
    /// Lead-in before A along the first row with the pump off (S1), m, in [0, 1e4];
    /// 0 = none.
    pub lead_in: f64,
}

impl FieldPlan {
    /// A rectangular field of `rows` rows.
    pub fn rectangle(
        origin: Point,
        row_heading: f64,
        row_length: f64,
        row_spacing: f64,
        rows: usize,
        side: Side,
    ) -> Self {
        Self {
            origin,
            row_heading,
            row_length,
            row_spacing,
            rows,
            side,
            start_edge_angle: 0.0,
            end_edge_angle: 0.0,
            lead_in: 0.0,
        }
    }

    /// Validate every field.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_param("origin.x", self.origin.x, -1e7, 1e7)?;
        check_param("origin.y", self.origin.y, -1e7, 1e7)?;
        check_param("row_heading", self.row_heading, -10.0, 10.0)?;
        check_param("row_length", self.row_length, 1.0, 1e5)?;
        check_param("row_spacing", self.row_spacing, 0.1, 1000.0)?;
        check_param("rows", self.rows as f64, 1.0, 100.0)?;
        check_param("start_edge_angle", self.start_edge_angle, -1.2, 1.2)?;
        check_param("end_edge_angle", self.end_edge_angle, -1.2, 1.2)?;
        check_param("lead_in", self.lead_in, 0.0, 1e4)?;
        Ok(())
    }
}

/// Why a route could not be planned.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RouteError {
    /// A plan parameter is out of range.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The edges cross within the field: row `row` would be shorter than 1 m.
    #[error("row {row} would be {length} m long (edges too oblique for the field)")]
    RowTooShort {
        /// Row index, 0-based.
        row: usize,
        /// Its length, m.
        length: f64,
    },
    /// More segments than [`MAX_SEGMENTS`].
    #[error("route needs more than {max} segments")]
    TooManySegments {
        /// Capacity.
        max: usize,
    },
    /// A segment shorter than 1 cm (given explicitly to [`Route::from_segments`]).
    #[error("segment {index} is shorter than 1 cm")]
    DegenerateSegment {
        /// Its index.
        index: usize,
    },
}

/// A planned route: segments in order and the constant body heading.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    segments: Vec<Segment, MAX_SEGMENTS>,
    body_heading: f64,
}

impl Route {
    /// Plan the route of Fig. 1 for `plan`.
    pub fn plan(plan: &FieldPlan) -> Result<Self, RouteError> {
        plan.validate()?;
        let (s, c) = libm::sincos(plan.row_heading);
        let u = Point::new(c, s);
        let left = Point::new(-s, c);
        let n = match plan.side {
            Side::Left => left,
            Side::Right => -left,
        };
        let t_start = libm::tan(plan.start_edge_angle);
        let t_end = libm::tan(plan.end_edge_angle);
        let row_start = |k: usize| {
            let off = k as f64 * plan.row_spacing;
            plan.origin + n * off + u * (off * t_start)
        };
        let row_end = |k: usize| {
            let off = k as f64 * plan.row_spacing;
            plan.origin + n * off + u * (plan.row_length + off * t_end)
        };
        for k in 0..plan.rows {
            let length = (row_end(k) - row_start(k)).dot(&u);
            if length < 1.0 {
                return Err(RouteError::RowTooShort { row: k, length });
            }
        }

        let mut segs: Vec<Segment, MAX_SEGMENTS> = Vec::new();
        let mut push = |start: Point, end: Point, kind: SegmentKind| {
            let direction = if (end - start).dot(&u) < -1e-9 {
                Direction::Reverse
            } else {
                Direction::Forward
            };
            segs.push(Segment {
                start,
                end,
                kind,
                direction,
            })
            .map_err(|_| RouteError::TooManySegments { max: MAX_SEGMENTS })
        };
        if plan.lead_in > 0.0 {
            push(
                plan.origin - u * plan.lead_in,
                plan.origin,
                SegmentKind::Transit,
            )?;
        }
        for k in 0..plan.rows {
            let (a, b) = (row_start(k), row_end(k));
            let forward = k % 2 == 0;
            let (from, to) = if forward { (a, b) } else { (b, a) };
            push(from, to, SegmentKind::Spray)?;
            if k + 1 < plan.rows {
                // change lines at the edge where this row ended
                let (next, t) = if forward {
                    (row_end(k + 1), t_end)
                } else {
                    (row_start(k + 1), t_start)
                };
                let kind = if libm::fabs(t) < 1e-9 {
                    SegmentKind::Translate
                } else {
                    SegmentKind::Diagonal
                };
                push(to, next, kind)?;
            }
        }
        Ok(Self {
            segments: segs,
            body_heading: plan.row_heading,
        })
    }

    /// A route from explicit segments (e.g. loaded from a job file). Every segment
    /// must be at least 1 cm long and finite.
    pub fn from_segments(segments: &[Segment], body_heading: f64) -> Result<Self, RouteError> {
        check_param("body_heading", body_heading, -10.0, 10.0)?;
        let mut segs = Vec::new();
        for (i, s) in segments.iter().enumerate() {
            let finite = [s.start.x, s.start.y, s.end.x, s.end.y]
                .iter()
                .all(|v| v.is_finite());
            if !finite || s.length() < 0.01 {
                return Err(RouteError::DegenerateSegment { index: i });
            }
            segs.push(*s)
                .map_err(|_| RouteError::TooManySegments { max: MAX_SEGMENTS })?;
        }
        if segs.is_empty() {
            return Err(RouteError::DegenerateSegment { index: 0 });
        }
        Ok(Self {
            segments: segs,
            body_heading,
        })
    }

    /// The segments in order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// The body heading held over the whole job, rad.
    pub fn body_heading(&self) -> f64 {
        self.body_heading
    }

    /// Total length, m.
    pub fn length(&self) -> f64 {
        self.segments.iter().map(Segment::length).sum()
    }
}

/// Parameters of [`RouteTracker`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerParams {
    /// A segment's end counts as reached this far before it, m, in [0, 1].
    pub end_tolerance: f64,
    /// |cross-track| beyond which the machine is off the route, m, in (0, 100].
    pub max_cross_track: f64,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            end_tolerance: 0.02,
            max_cross_track: 1.0,
        }
    }
}

/// Where the machine is on the route.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Index of the current segment (the last one once `done`).
    pub index: usize,
    /// The current segment.
    pub segment: Segment,
    /// Along-track distance from the segment's start, m.
    pub along: f64,
    /// Cross-track distance, m, positive left of the segment's motion.
    pub cross: f64,
    /// Distance left on the segment, m (negative once past its end).
    pub remaining: f64,
    /// The index moved on during this update.
    pub advanced: bool,
    /// The end of the last segment has been reached.
    pub done: bool,
    /// |cross| > `max_cross_track`.
    pub off_route: bool,
}

/// Follows a [`Route`] from positions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteTracker {
    params: TrackerParams,
    index: usize,
    done: bool,
}

impl RouteTracker {
    /// Build from validated parameters.
    pub fn new(params: TrackerParams) -> Result<Self, ParamError> {
        check_param("end_tolerance", params.end_tolerance, 0.0, 1.0)?;
        check_param("max_cross_track", params.max_cross_track, 1e-3, 100.0)?;
        Ok(Self {
            params,
            index: 0,
            done: false,
        })
    }

    /// Current segment index.
    pub fn index(&self) -> usize {
        self.index
    }

    /// The route is finished.
    pub fn done(&self) -> bool {
        self.done
    }

    /// Project `pos` on the route and move on when the current segment's end is passed.
    pub fn update(&mut self, route: &Route, pos: Point) -> Result<Progress, StepError> {
        check_finite("pos.x", pos.x)?;
        check_finite("pos.y", pos.y)?;
        let segs = route.segments();
        let mut index = self.index.min(segs.len() - 1);
        let mut advanced = false;
        let mut done = self.done;
        let mut seg = segs[index];
        let (mut along, mut cross) = seg.project(pos);
        if !done && along >= seg.length() - self.params.end_tolerance {
            if index + 1 < segs.len() {
                index += 1;
                advanced = true;
                seg = segs[index];
                (along, cross) = seg.project(pos);
            } else {
                done = true;
            }
        }
        self.index = index;
        self.done = done;
        Ok(Progress {
            index,
            segment: seg,
            along,
            cross,
            remaining: seg.length() - along,
            advanced,
            done,
            off_route: libm::fabs(cross) > self.params.max_cross_track,
        })
    }

    /// Back to the first segment.
    pub fn reset(&mut self) {
        self.index = 0;
        self.done = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::FRAC_PI_2;

    fn close(a: Point, b: Point) -> bool {
        (a - b).norm() < 1e-9
    }

    #[test]
    fn rectangle_matches_fig1a() {
        // rows along +X (east), 50 m long, 3 m apart, next rows to the left (+Y)
        let plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 50.0, 3.0, 4, Side::Left);
        let r = Route::plan(&plan).unwrap();
        let s = r.segments();
        assert_eq!(s.len(), 7);
        use SegmentKind::*;
        let kinds: [SegmentKind; 7] = core::array::from_fn(|i| s[i].kind);
        assert_eq!(
            kinds,
            [Spray, Translate, Spray, Translate, Spray, Translate, Spray]
        );
        // A->B spray forward, B->C translate, C->D spray in reverse, D->E translate
        assert!(close(s[0].start, Point::new(0.0, 0.0)) && close(s[0].end, Point::new(50.0, 0.0)));
        assert_eq!(s[0].direction, Direction::Forward);
        assert!(close(s[1].end, Point::new(50.0, 3.0)));
        assert!((s[1].course() - FRAC_PI_2).abs() < 1e-12);
        assert!(close(s[2].start, Point::new(50.0, 3.0)) && close(s[2].end, Point::new(0.0, 3.0)));
        assert_eq!(s[2].direction, Direction::Reverse);
        assert!(close(s[3].end, Point::new(0.0, 6.0)));
        assert_eq!(s[4].direction, Direction::Forward);
        assert!(close(s[6].end, Point::new(0.0, 9.0)));
        assert_eq!(r.body_heading(), 0.0);
        assert!((r.length() - (4.0 * 50.0 + 3.0 * 3.0)).abs() < 1e-9);
    }

    #[test]
    fn right_side_and_heading() {
        // rows heading north (pi/2), next rows to the right = east (+X)
        let plan =
            FieldPlan::rectangle(Point::new(10.0, 20.0), FRAC_PI_2, 30.0, 2.0, 2, Side::Right);
        let r = Route::plan(&plan).unwrap();
        let s = r.segments();
        assert!(close(s[0].end, Point::new(10.0, 50.0)));
        assert!(close(s[1].end, Point::new(12.0, 50.0)));
        assert!(close(s[2].end, Point::new(12.0, 20.0)));
    }

    #[test]
    fn oblique_edge_gives_diagonal_changes() {
        let mut plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 40.0, 4.0, 3, Side::Left);
        plan.end_edge_angle = 30f64.to_radians();
        plan.lead_in = 5.0;
        let r = Route::plan(&plan).unwrap();
        let s = r.segments();
        use SegmentKind::*;
        assert_eq!(s.len(), 6);
        assert_eq!(s[0].kind, Transit);
        assert!(close(s[0].start, Point::new(-5.0, 0.0)));
        assert_eq!(s[1].kind, Spray);
        // end edge oblique: B->C is diagonal, along the edge
        assert_eq!(s[2].kind, Diagonal);
        let t = 30f64.to_radians().tan();
        assert!(close(s[2].end, Point::new(40.0 + 4.0 * t, 4.0)));
        assert_eq!(s[2].direction, Direction::Forward);
        // the edge direction: 30° from the perpendicular
        assert!((s[2].course() - (FRAC_PI_2 - 30f64.to_radians())).abs() < 1e-12);
        // start edge is square: D->E translate
        assert_eq!(s[4].kind, Translate);
        assert_eq!(s[3].direction, Direction::Reverse);
        assert!((s[3].length() - (40.0 + 4.0 * t)).abs() < 1e-9);
        // negative angle at the end edge: diagonal going backwards
        plan.end_edge_angle = -0.5;
        let r = Route::plan(&plan).unwrap();
        assert_eq!(r.segments()[2].direction, Direction::Reverse);
        assert_eq!(r.segments()[2].kind, Diagonal);
    }

    #[test]
    fn plan_rejects_bad_fields() {
        let mut plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 10.0, 4.0, 5, Side::Left);
        plan.end_edge_angle = -0.55; // edge runs back 2.45 m per row: row 4 is 0.19 m
        assert!(matches!(
            Route::plan(&plan),
            Err(RouteError::RowTooShort { row: 4, .. })
        ));
        let mut plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 10.0, 4.0, 0, Side::Left);
        assert!(matches!(
            Route::plan(&plan),
            Err(RouteError::Param(ParamError { field: "rows", .. }))
        ));
        plan.rows = 2;
        plan.row_spacing = f64::NAN;
        assert!(matches!(
            Route::plan(&plan),
            Err(RouteError::Param(ParamError {
                field: "row_spacing",
                ..
            }))
        ));
    }

    #[test]
    fn capacity_is_enforced() {
        let plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 10.0, 1.0, 100, Side::Left);
        // 100 rows -> 199 segments fits
        assert_eq!(Route::plan(&plan).unwrap().segments().len(), 199);
        let seg = Segment {
            start: Point::new(0.0, 0.0),
            end: Point::new(1.0, 0.0),
            kind: SegmentKind::Spray,
            direction: Direction::Forward,
        };
        let many = [seg; MAX_SEGMENTS + 1];
        assert!(matches!(
            Route::from_segments(&many, 0.0),
            Err(RouteError::TooManySegments { .. })
        ));
        let short = Segment {
            end: Point::new(0.001, 0.0),
            ..seg
        };
        assert!(matches!(
            Route::from_segments(&[seg, short], 0.0),
            Err(RouteError::DegenerateSegment { index: 1 })
        ));
    }

    #[test]
    fn projection_signs() {
        let seg = Segment {
            start: Point::new(50.0, 3.0),
            end: Point::new(0.0, 3.0),
            kind: SegmentKind::Spray,
            direction: Direction::Reverse,
        };
        // moving towards -X: left of the motion is -Y
        let (s, d) = seg.project(Point::new(40.0, 2.5));
        assert!((s - 10.0).abs() < 1e-12);
        assert!((d - 0.5).abs() < 1e-12);
    }

    #[test]
    fn tracker_advances_past_end_only_forward_one_at_a_time() {
        let plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 50.0, 3.0, 2, Side::Left);
        let r = Route::plan(&plan).unwrap();
        let mut t = RouteTracker::new(TrackerParams::default()).unwrap();
        let p = t.update(&r, Point::new(10.0, 0.1)).unwrap();
        assert_eq!((p.index, p.advanced, p.done), (0, false, false));
        assert!((p.remaining - 40.0).abs() < 1e-12);
        assert!((p.cross - 0.1).abs() < 1e-12);
        // not yet past the end
        assert_eq!(t.update(&r, Point::new(49.9, 0.0)).unwrap().index, 0);
        // past the end of row 0 -> translate
        let p = t.update(&r, Point::new(50.0, 0.0)).unwrap();
        assert!(p.advanced);
        assert_eq!(p.segment.kind, SegmentKind::Translate);
        // noise back before the end does not return to row 0 (hysteresis)
        assert_eq!(t.update(&r, Point::new(49.5, 0.0)).unwrap().index, 1);
        // a jump to the far end moves on by one segment only
        let p = t.update(&r, Point::new(0.0, 3.0)).unwrap();
        assert_eq!(p.index, 2);
        assert!(!p.done);
        // now past the end of the last segment
        let p = t.update(&r, Point::new(-0.1, 3.0)).unwrap();
        assert!(p.done && !p.advanced);
        assert!(t.update(&r, Point::new(20.0, 3.0)).unwrap().done);
        t.reset();
        assert_eq!((t.index(), t.done()), (0, false));
    }

    #[test]
    fn tracker_flags_off_route_and_rejects_nan() {
        let plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 50.0, 3.0, 2, Side::Left);
        let r = Route::plan(&plan).unwrap();
        let mut t = RouteTracker::new(TrackerParams::default()).unwrap();
        assert!(t.update(&r, Point::new(10.0, 1.5)).unwrap().off_route);
        assert!(!t.update(&r, Point::new(10.0, -0.9)).unwrap().off_route);
        let before = t;
        assert!(t.update(&r, Point::new(f64::NAN, 0.0)).is_err());
        assert_eq!(t, before);
        assert!(
            RouteTracker::new(TrackerParams {
                end_tolerance: -1.0,
                max_cross_track: 1.0
            })
            .is_err()
        );
    }
}
