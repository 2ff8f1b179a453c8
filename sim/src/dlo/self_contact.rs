//! The DLO against itself: segment–segment contact, optional ([`super::RodSettings::self_contact`]).
//!
//! Two segments of the rod touch when their centrelines come closer than one diameter. Each
//! such pair is one unilateral position constraint `|c_e − c_f| ≥ 2r` between the closest points
//! `c_e` on segment e and `c_f` on segment f, projected in the rod's passes beside the board's
//! contacts and moving the four nodes by their inverse masses and their weights in the closest
//! points (the usual position-based edge–edge contact). It is frictionless: a rope sliding over
//! itself is not the effect the groove tasks depend on, a rope passing through itself is.
//!
//! Pairs whose segments lie closer along the rod than half a turn of radius r (π·r of arc
//! between their nearest ends) are never tested: they can only meet by folding the rod tighter
//! than its own thickness, which bending forbids, and their closest points inside a bend are not
//! a contact. Every other pair is tested brute force (1 378 pairs for 55 segments) behind a test
//! on the midpoints' distance, in a fixed order, so a step stays deterministic.

use super::rod::{Vec3, dot, mid, norm, sub};

/// What a pass of self-contact found.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SelfContacts {
    /// Pairs of segments closer than a diameter before the pass moved them.
    pub pairs: usize,
    /// Deepest overlap of two segments' surfaces before the pass, m (0 when none).
    pub deepest: f64,
}

/// The first pair offset tested: segments e and e + `first_gap(...)` or farther apart.
pub fn first_gap(radius: f64, segment_length: f64) -> usize {
    if segment_length <= 0.0 {
        return 2;
    }
    (1 + (std::f64::consts::PI * radius / segment_length).ceil() as usize).max(2)
}

/// Closest points of segments `a0 a1` and `b0 b1`: the parameters (s, t) in [0, 1] along each.
/// Degenerate (zero-length) segments are points.
pub fn closest_parameters(a0: Vec3, a1: Vec3, b0: Vec3, b1: Vec3) -> (f64, f64) {
    let d1 = sub(a1, a0);
    let d2 = sub(b1, b0);
    let r = sub(a0, b0);
    let (a, e, f) = (dot(d1, d1), dot(d2, d2), dot(d2, r));
    const EPS: f64 = 1e-18;
    if a <= EPS && e <= EPS {
        return (0.0, 0.0);
    }
    if a <= EPS {
        return (0.0, (f / e).clamp(0.0, 1.0));
    }
    let c = dot(d1, r);
    if e <= EPS {
        return ((-c / a).clamp(0.0, 1.0), 0.0);
    }
    let b = dot(d1, d2);
    let denom = a * e - b * b;
    // Parallel segments (denom 0): any s works; take the start and clamp t from it.
    let mut s = if denom > EPS * a * e {
        ((b * f - c * e) / denom).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut t = (b * s + f) / e;
    if t < 0.0 {
        t = 0.0;
        s = (-c / a).clamp(0.0, 1.0);
    } else if t > 1.0 {
        t = 1.0;
        s = ((b - c) / a).clamp(0.0, 1.0);
    }
    (s, t)
}

/// The closest points of segments `a0 a1` and `b0 b1` ([`closest_parameters`]) and the vector
/// from the second to the first.
pub fn closest_gap(a0: Vec3, a1: Vec3, b0: Vec3, b1: Vec3) -> (f64, f64, Vec3) {
    let (s, t) = closest_parameters(a0, a1, b0, b1);
    (s, t, sub(lerp(a0, a1, s), lerp(b0, b1, t)))
}

/// Each segment's midpoint and half length, as the broad test of [`project`] reads them
/// (kept by the rod, so that a pass allocates nothing).
#[derive(Debug, Clone, Default)]
pub struct Bounds {
    mid: Vec<Vec3>,
    half: Vec<f64>,
}

impl Bounds {
    /// Room for a rod of `nodes` nodes.
    pub fn for_nodes(nodes: usize) -> Self {
        let segments = nodes.saturating_sub(1);
        Self {
            mid: vec![[0.0; 3]; segments],
            half: vec![0.0; segments],
        }
    }
}

/// One Gauss–Seidel pass of every self-contact of the rod at `p` (nodes, inverse masses `w`,
/// 0 for pinned ones): each pair of segments closer than `2·radius` is pushed apart to exactly
/// that distance. `gap` is [`first_gap`]'s offset; `bounds` is scratch for `p.len()` nodes.
pub fn project(
    p: &mut [Vec3],
    w: &[f64],
    radius: f64,
    gap: usize,
    bounds: &mut Bounds,
) -> SelfContacts {
    let n = p.len();
    let mut found = SelfContacts::default();
    if n < 2 {
        return found;
    }
    let segments = n - 1;
    assert!(
        bounds.mid.len() >= segments && bounds.half.len() >= segments,
        "self-contact bounds for {n} nodes"
    );
    let touch = 2.0 * radius;
    // The bounds are taken once, at the start of the pass, while its pushes move nodes: the
    // narrow test always reads the present positions, and the margin of one diameter covers
    // what pushes (each under an overlap) move a segment within the pass. A pair it still
    // misses is found by the next pass or step.
    for e in 0..segments {
        bounds.mid[e] = mid(p[e], p[e + 1]);
        bounds.half[e] = 0.5 * norm(sub(p[e + 1], p[e]));
    }
    let margin = touch;
    for e in 0..segments {
        for f in (e + gap)..segments {
            // Broad test: two segments farther apart at their midpoints than their half
            // lengths plus a diameter (and the margin) cannot touch.
            let reach = bounds.half[e] + bounds.half[f] + touch + margin;
            let dm = sub(bounds.mid[e], bounds.mid[f]);
            if dot(dm, dm) >= reach * reach {
                continue;
            }
            let (a0, a1, b0, b1) = (p[e], p[e + 1], p[f], p[f + 1]);
            let (s, t, d) = closest_gap(a0, a1, b0, b1);
            let dist = norm(d);
            if dist >= touch {
                continue;
            }
            found.pairs += 1;
            found.deepest = found.deepest.max(touch - dist);
            // The direction apart: along the closest points' difference, or, for centrelines
            // that cross exactly, across both segments.
            let nrm = if dist > 1e-12 {
                [d[0] / dist, d[1] / dist, d[2] / dist]
            } else {
                unit(cross(sub(a1, a0), sub(b1, b0))).unwrap_or([0.0, 0.0, 1.0])
            };
            let weights = [
                (e, 1.0 - s, w[e]),
                (e + 1, s, w[e + 1]),
                (f, -(1.0 - t), w[f]),
                (f + 1, -t, w[f + 1]),
            ];
            let denom: f64 = weights.iter().map(|(_, g, wi)| wi * g * g).sum();
            if denom <= 0.0 {
                continue;
            }
            let lambda = (touch - dist) / denom;
            for (i, g, wi) in weights {
                let k = wi * g * lambda;
                for ax in 0..3 {
                    p[i][ax] += k * nrm[ax];
                }
            }
        }
    }
    found
}

/// The smallest distance between the centrelines of two segments at least `gap` apart (the
/// pairs [`project`] tests), or infinity when there are none.
pub fn min_distance(p: &[Vec3], gap: usize) -> f64 {
    let mut best = f64::INFINITY;
    let segments = p.len().saturating_sub(1);
    for e in 0..segments {
        for f in (e + gap)..segments {
            best = best.min(norm(closest_gap(p[e], p[e + 1], p[f], p[f + 1]).2));
        }
    }
    best
}

fn lerp(a: Vec3, b: Vec3, s: f64) -> Vec3 {
    [
        a[0] + s * (b[0] - a[0]),
        a[1] + s * (b[1] - a[1]),
        a[2] + s * (b[2] - a[2]),
    ]
}

fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn unit(a: Vec3) -> Option<Vec3> {
    let l = norm(a);
    (l > 1e-12).then(|| [a[0] / l, a[1] / l, a[2] / l])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dist(a0: Vec3, a1: Vec3, b0: Vec3, b1: Vec3) -> f64 {
        norm(closest_gap(a0, a1, b0, b1).2)
    }

    #[test]
    fn closest_points_of_crossing_parallel_skew_and_end_to_end_segments() {
        // Crossing at right angles 3 mm apart in z: the middle of both.
        let (s, t) = closest_parameters(
            [-1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, -1.0, 0.003],
            [0.0, 1.0, 0.003],
        );
        assert!((s - 0.5).abs() < 1e-12 && (t - 0.5).abs() < 1e-12);
        // Parallel, overlapping in x, 2 mm apart.
        let d = dist(
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 0.002, 0.0],
            [1.5, 0.002, 0.0],
        );
        assert!((d - 0.002).abs() < 1e-12, "{d}");
        // Collinear, end to end with a 1 cm gap: the nearest ends.
        let d = dist(
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.01, 0.0, 0.0],
            [2.0, 0.0, 0.0],
        );
        assert!((d - 0.01).abs() < 1e-12, "{d}");
        // Skew, the closest point past one end: clamped to it. Segment b lies along y at x = 2,
        // z = 1, so the nearest point of a (x in [0, 1]) is its end, and of b its middle.
        let (s, t) = closest_parameters(
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [2.0, -1.0, 1.0],
            [2.0, 1.0, 1.0],
        );
        assert_eq!(s, 1.0);
        assert!((t - 0.5).abs() < 1e-12);
        // A point against a segment.
        let d = dist(
            [0.3, 0.5, 0.0],
            [0.3, 0.5, 0.0],
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
        );
        assert!((d - 0.5).abs() < 1e-12, "{d}");
    }

    #[test]
    fn a_pass_separates_two_overlapping_strands_to_one_diameter_and_keeps_their_centre() {
        // Segment 0 along x and segment 3 along y cross at their middles 1 mm apart, radius 2
        // mm (segments 1 and 2 join them far from the crossing). One pass puts them exactly 4
        // mm apart, each moving half (equal masses), and leaves the centre of mass in place.
        let mut p = vec![
            [-0.01, 0.0, 0.0],
            [0.01, 0.0, 0.0],
            [0.03, 0.03, 0.0],
            [0.0, 0.01, 0.001],
            [0.0, -0.01, 0.001],
        ];
        let w = vec![1.0; p.len()];
        let before: Vec3 = centre(&p);
        let found = project(&mut p, &w, 0.002, 2, &mut Bounds::for_nodes(5));
        assert_eq!(found.pairs, 1, "{found:?}");
        assert!((found.deepest - 0.003).abs() < 1e-12, "{found:?}");
        let after = centre(&p);
        for ax in 0..3 {
            assert!((after[ax] - before[ax]).abs() < 1e-15);
        }
        let d = dist(p[0], p[1], p[3], p[4]);
        assert!((d - 0.004).abs() < 1e-12, "crossing {d} after one pass");
        assert!((p[0][2] + 0.0015).abs() < 1e-12 && (p[3][2] - 0.0025).abs() < 1e-12);
        assert!((min_distance(&p, 2) - 0.004).abs() < 1e-12);
        // A pinned node does not move.
        let mut q = vec![
            [-0.01, 0.0, 0.0],
            [0.01, 0.0, 0.0],
            [0.0, 0.0, 0.05],
            [0.0, -0.01, 0.001],
            [0.0, 0.01, 0.001],
        ];
        let pinned = [0.0, 0.0, 1.0, 1.0, 1.0];
        let (a, b) = (q[0], q[1]);
        project(&mut q, &pinned, 0.002, 2, &mut Bounds::for_nodes(5));
        assert_eq!((q[0], q[1]), (a, b));
        assert!((q[3][2] - 0.004).abs() < 1e-9 && (q[4][2] - 0.004).abs() < 1e-9);
    }

    #[test]
    fn neighbours_along_the_rod_are_never_pairs() {
        // Half a turn of radius r must fit between a pair's nearest ends.
        assert_eq!(first_gap(0.002, 0.009), 2);
        assert_eq!(first_gap(0.004, 0.009), 3);
        assert_eq!(first_gap(0.004, 0.002), 8);
        // A tight zigzag of adjacent segments: no pair is tested, nothing moves.
        let mut p = vec![[0.0, 0.0, 0.0], [0.009, 0.0, 0.0], [0.0, 0.001, 0.0]];
        let before = p.clone();
        let found = project(&mut p, &[1.0; 3], 0.002, 2, &mut Bounds::for_nodes(3));
        assert_eq!(found, SelfContacts::default());
        assert_eq!(p, before);
    }

    fn centre(p: &[Vec3]) -> Vec3 {
        let n = p.len() as f64;
        let mut c = [0.0; 3];
        for q in p {
            for ax in 0..3 {
                c[ax] += q[ax] / n;
            }
        }
        c
    }
}
