//! The stability rule with general polygon geometry, the parry3d route.
//!
//! Where [`super::stability`] exploits axis-aligned boxes (the contact region is an interval
//! product), this module works with arbitrary convex footprints (e.g. blocks rotated about z):
//! the contact region of two stacked blocks is the intersection of their footprint polygons,
//! containment is [`parry3d::utils::point_in_convex_poly2d`] and distances are parry
//! [`Segment`] point queries. It cross-checks the closed form.
//!
//! The intersection itself is computed here by Sutherland–Hodgman clipping (in f64), not with
//! parry 0.31's `convex_polygons_intersection_points`: that routine returns wrong polygons
//! when edges are collinear — two identical footprints give the polygon twice (double area),
//! flush edges give an empty or spurious polygon — and with its default collinearity tolerance
//! (1.2e-5, absolute, in m²) edges a few micrometres apart count as collinear. On random towers
//! with dimensions and positions on a millimetre grid, 1.2 % of its contact polygons were wrong.
//!
//! parry3d works in f32, so the point queries are made relative to the combined COM: their
//! rounding error is ~1e-8 m.

use parry3d::math::{Vector, Vector2};
use parry3d::query::PointQuery;
use parry3d::shape::Segment;
use parry3d::utils::point_in_convex_poly2d;
use serde::{Deserialize, Serialize};

use super::stability::combined_coms;
use super::tower::Tower;

/// A 2-D point (m).
pub type Point2 = [f64; 2];

fn cross(o: Point2, a: Point2, b: Point2) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

fn signed_area(poly: &[Point2]) -> f64 {
    0.5 * (0..poly.len())
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f64>()
}

fn counter_clockwise(poly: &[Point2]) -> Vec<Point2> {
    let mut v = poly.to_vec();
    if signed_area(&v) < 0.0 {
        v.reverse();
    }
    v
}

/// The intersection of two convex polygons (either orientation), counter-clockwise, or `None`
/// if they share no area.
///
/// Each edge of `lower` clips `upper` in turn; points on a clipping line are kept, so shared
/// and collinear edges are handled exactly. Consecutive duplicate vertices are removed.
pub fn contact_polygon(lower: &[Point2], upper: &[Point2]) -> Option<Vec<Point2>> {
    let clip = counter_clockwise(lower);
    let mut poly = counter_clockwise(upper);
    for i in 0..clip.len() {
        if poly.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % clip.len()]);
        let mut out = Vec::with_capacity(poly.len() + 1);
        for j in 0..poly.len() {
            let (p, q) = (poly[j], poly[(j + 1) % poly.len()]);
            let (sp, sq) = (cross(a, b, p), cross(a, b, q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp > 0.0 && sq < 0.0) || (sp < 0.0 && sq > 0.0) {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
        out.dedup();
        while out.len() > 1 && out.first() == out.last() {
            out.pop();
        }
        poly = out;
    }
    (poly.len() >= 3 && signed_area(&poly) > 0.0).then_some(poly)
}

/// Signed distance of `p` to the convex polygon `poly` (≥ 3 vertices, either orientation),
/// by parry queries: positive inside (distance to the nearest edge), negative outside.
pub fn polygon_signed_distance(poly: &[Vector2], p: Vector2) -> f32 {
    let pt = Vector::new(p.x, p.y, 0.0);
    let dist = (0..poly.len())
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            Segment::new(Vector::new(a.x, a.y, 0.0), Vector::new(b.x, b.y, 0.0))
                .distance_to_local_point(pt, true)
        })
        .fold(f32::INFINITY, f32::min);
    if point_in_convex_poly2d(p, poly) {
        dist
    } else {
        -dist
    }
}

/// Signed support margin (m) of `com` over the contact of `lower` and `upper` (`lower = None`:
/// the ground, which supports all of `upper`); `None` if the footprints share no area.
pub fn support_margin(lower: Option<&[Point2]>, upper: &[Point2], com: Point2) -> Option<f64> {
    let region = match lower {
        None => upper.to_vec(),
        Some(lower) => contact_polygon(lower, upper)?,
    };
    let local: Vec<Vector2> = region
        .iter()
        .map(|v| Vector2::new((v[0] - com[0]) as f32, (v[1] - com[1]) as f32))
        .collect();
    Some(f64::from(polygon_signed_distance(&local, Vector2::ZERO)))
}

/// The footprint of block `k` of a tower as a counter-clockwise rectangle.
pub fn footprint_polygon(tower: &Tower, k: usize) -> Vec<Point2> {
    let [[x0, x1], [y0, y1]] = tower.footprint(k);
    vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
}

/// Per-interface result of the parry route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParryStability {
    /// Signed margins (m); `None` where two footprints share no area.
    pub margins: Vec<Option<f64>>,
    /// Every interface has contact and a margin ≥ 0.
    pub stable: bool,
    /// The lowest interface with no contact or a negative margin.
    pub first_failure: Option<usize>,
}

/// The stability of `tower` computed with polygon geometry.
pub fn analyze(tower: &Tower) -> ParryStability {
    let coms = combined_coms(tower);
    let margins: Vec<Option<f64>> = coms
        .iter()
        .enumerate()
        .map(|(k, &com)| {
            let upper = footprint_polygon(tower, k);
            let lower = (k > 0).then(|| footprint_polygon(tower, k - 1));
            support_margin(lower.as_deref(), &upper, com)
        })
        .collect();
    let first_failure = margins
        .iter()
        .position(|m| !matches!(m, Some(x) if *x >= 0.0));
    ParryStability {
        stable: first_failure.is_none(),
        margins,
        first_failure,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x0: f64, y0: f64, side: f64) -> Vec<Point2> {
        vec![
            [x0, y0],
            [x0 + side, y0],
            [x0 + side, y0 + side],
            [x0, y0 + side],
        ]
    }

    fn area(p: &[Point2]) -> f64 {
        signed_area(p)
    }

    #[test]
    fn rotated_footprint_contact() {
        // A unit square and a diamond (a square rotated 45°, half-diagonal r) centred on the
        // square's corner (1, 1): the contact is the diamond's quarter inside the square, the
        // triangle (1, 1), (1 − r, 1), (1, 1 − r) of area r²/2.
        let s = square(0.0, 0.0, 1.0);
        let r = 0.5;
        let diamond = vec![
            [1.0, 1.0 - r],
            [1.0 + r, 1.0],
            [1.0, 1.0 + r],
            [1.0 - r, 1.0],
        ];
        let c = contact_polygon(&s, &diamond).unwrap();
        assert!((area(&c) - r * r / 2.0).abs() < 1e-12, "{c:?}");
        // (0.9, 0.9) is 0.1 from both legs (x = 1, y = 1) and (1.8 − 1.5)/√2 = 0.21 from the
        // hypotenuse x + y = 1.5, so its margin is 0.1.
        let m = support_margin(Some(&s), &diamond, [0.9, 0.9]).unwrap();
        assert!((m - 0.1).abs() < 1e-6, "{m}");
        assert!(support_margin(Some(&s), &diamond, [1.1, 1.1]).unwrap() < 0.0);
    }

    #[test]
    fn collinear_and_shared_edges() {
        // Identical footprints: contact = the footprint, once.
        let a = square(0.0, 0.0, 1.0);
        assert!((area(&contact_polygon(&a, &a).unwrap()) - 1.0).abs() < 1e-15);
        // Flush on two sides.
        let b = vec![[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.0, 0.5]];
        assert!((area(&contact_polygon(&a, &b).unwrap()) - 0.5).abs() < 1e-15);
        // Touching along an edge only: no area.
        assert!(contact_polygon(&a, &square(1.0, 0.0, 1.0)).is_none());
        // Clockwise input is accepted.
        let mut cw = square(0.5, 0.5, 1.0);
        cw.reverse();
        assert!((area(&contact_polygon(&a, &cw).unwrap()) - 0.25).abs() < 1e-15);
    }

    #[test]
    fn disjoint_footprints_have_no_contact() {
        assert!(contact_polygon(&square(0.0, 0.0, 1.0), &square(2.0, 0.0, 1.0)).is_none());
    }

    #[test]
    fn nested_footprints() {
        // The upper footprint lies entirely inside the lower one: contact = upper footprint.
        let m = support_margin(
            Some(&square(0.0, 0.0, 1.0)),
            &square(0.25, 0.25, 0.5),
            [0.5, 0.6],
        )
        .unwrap();
        assert!((m - 0.15).abs() < 1e-6, "{m}");
    }
}
