//! The success test of a laid DLO, as the benchmark judges a photograph from above: after release
//! and settling, the part of the DLO that belongs in the groove (from its fixed end until it
//! reaches the groove's end; the tail beyond is not judged) lies inside the groove's outline seen
//! from above, whatever its height. A DLO laid a little inside the bends is a few millimetres
//! shorter along the groove than the centreline: judged by arclength alone, its last samples
//! would fall past the groove's closed end, over wood a photograph shows as the tail. The strict variant asks for the whole cross-section inside; the
//! depth check (reported, not part of success) says whether it is down in the groove or bridging
//! over it. Every 2 mm of the centreline is one sample.

use super::board::Board;
use super::rod::Vec3;

/// Spacing of the judged samples along the DLO, m.
pub const SAMPLE_SPACING: f64 = 0.002;

/// How far above its resting height on the groove's bottom a sample may be and still count as
/// down in the groove, m.
pub const DEPTH_TOLERANCE: f64 = 0.001;

/// The verdict on one laid DLO.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// Every judged sample within the groove's outline seen from above.
    pub success: bool,
    /// Every judged sample's whole cross-section within it.
    pub strict: bool,
    /// Share of the judged samples inside the outline.
    pub inside_fraction: f64,
    /// Largest distance of a judged sample from the groove's centreline seen from above, m.
    pub max_deviation: f64,
    /// Share of the judged samples down on the groove's bottom (within [`DEPTH_TOLERANCE`]).
    pub down_fraction: f64,
    /// Arclength along the DLO (from its fixed end) of the first sample outside, m.
    pub first_outside: Option<f64>,
    /// Samples judged.
    pub samples: usize,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (strict {}), {:.0} % inside the groove, deviation up to {:.1} mm, {:.0} % down in it",
            if self.success { "success" } else { "failure" },
            if self.strict { "yes" } else { "no" },
            self.inside_fraction * 100.0,
            self.max_deviation * 1e3,
            self.down_fraction * 100.0
        )
    }
}

/// Judges the DLO through `nodes` (fixed end first, base frame) of radius `radius` on `board`.
pub fn judge(board: &Board, nodes: &[Vec3], radius: f64) -> Verdict {
    let w = board.profile.half_width;
    let groove_length = board.centreline.length();
    // Judged: up to the first sample whose closest centreline point is within the groove's
    // half-width of its end, at most a fifth longer than the groove (a DLO that never gets
    // there is judged over that length, and fails where it left).
    let end_zone = groove_length - w;
    let judged_length = 1.2 * groove_length;
    let resting = -board.profile.depth + radius;
    let mut samples = 0usize;
    let (mut inside, mut strict_inside, mut down) = (0usize, 0usize, 0usize);
    let mut max_deviation: f64 = 0.0;
    let mut first_outside = None;
    let mut s_edge = 0.0;
    'edges: for pair in nodes.windows(2) {
        let (a, b) = (board.to_board(pair[0]), board.to_board(pair[1]));
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
        // Samples at arclengths k·SAMPLE_SPACING that fall on this edge.
        let mut k = (s_edge / SAMPLE_SPACING).ceil() as usize;
        loop {
            let s = k as f64 * SAMPLE_SPACING;
            if s > judged_length {
                break 'edges;
            }
            if s > s_edge + len {
                break;
            }
            let u = if len > 0.0 { (s - s_edge) / len } else { 0.0 };
            let q = [
                a[0] + u * (b[0] - a[0]),
                a[1] + u * (b[1] - a[1]),
                a[2] + u * (b[2] - a[2]),
            ];
            let closest = board.centreline.closest_exhaustive([q[0], q[1]]);
            let d = closest.distance;
            samples += 1;
            max_deviation = max_deviation.max(d);
            if d <= w {
                inside += 1;
            } else if first_outside.is_none() {
                first_outside = Some(s);
            }
            if d + radius <= w {
                strict_inside += 1;
            }
            if q[2] <= resting + DEPTH_TOLERANCE {
                down += 1;
            }
            if closest.arclength >= end_zone && d <= w {
                break 'edges;
            }
            k += 1;
        }
        s_edge += len;
    }
    let share = |k: usize| {
        if samples == 0 {
            0.0
        } else {
            k as f64 / samples as f64
        }
    };
    Verdict {
        success: samples > 0 && inside == samples,
        strict: samples > 0 && strict_inside == samples,
        inside_fraction: share(inside),
        max_deviation,
        down_fraction: share(down),
        first_outside,
        samples,
    }
}

/// Whether a DLO has settled: its fastest node slower than 5 mm/s for half a second (or the
/// time limit passed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settling {
    still_for: f64,
    waited: f64,
}

impl Settling {
    /// Speed below which a node counts as still, m/s.
    pub const STILL_SPEED: f64 = 0.005;
    /// How long every node must stay still, s.
    pub const STILL_FOR: f64 = 0.5;
    /// The longest wait, s.
    pub const LIMIT: f64 = 3.0;

    /// Not settled, nothing waited.
    pub fn new() -> Self {
        Self {
            still_for: 0.0,
            waited: 0.0,
        }
    }

    /// Takes one step of `h` seconds with these node velocities; true once settled (still for
    /// [`STILL_FOR`](Self::STILL_FOR), or [`LIMIT`](Self::LIMIT) waited).
    pub fn step(&mut self, h: f64, velocities: &[Vec3]) -> bool {
        let fastest = velocities
            .iter()
            .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
            .fold(0.0, f64::max);
        self.waited += h;
        if fastest < Self::STILL_SPEED {
            self.still_for += h;
        } else {
            self.still_for = 0.0;
        }
        self.settled()
    }

    /// Whether it has settled (or waited the longest).
    pub fn settled(&self) -> bool {
        // A microsecond short still counts (sums of 2 ms steps round).
        self.came_to_rest() || self.waited >= Self::LIMIT - 1e-6
    }

    /// Whether it settled by itself rather than by the time limit.
    pub fn came_to_rest(&self) -> bool {
        self.still_for >= Self::STILL_FOR - 1e-6
    }
}

impl Default for Settling {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dlo::board::crank_centreline;

    fn board() -> Board {
        Board::new([0.5, 0.1, 0.02], 0.4, crank_centreline())
    }

    /// Nodes along the centreline every 1 cm, shifted sideways by `offset` (board frame, left of
    /// the path) and at height `z`, continued 5 cm straight past the groove's end.
    fn along(b: &Board, offset: impl Fn(f64) -> f64, z: f64) -> Vec<Vec3> {
        let len = b.centreline.length();
        (0..=((len + 0.05) / 0.01) as usize)
            .map(|i| {
                let s = i as f64 * 0.01;
                let (p, t) = b.centreline.at(s.min(len));
                let extra = (s - len).max(0.0);
                let (nx, ny) = (-t[1], t[0]);
                let o = offset(s);
                b.to_base([
                    p[0] + extra * t[0] + o * nx,
                    p[1] + extra * t[1] + o * ny,
                    z,
                ])
            })
            .collect()
    }

    #[test]
    fn a_dlo_on_the_centreline_succeeds_and_a_tail_past_the_groove_is_not_judged() {
        let b = board();
        let r = 0.003;
        let v = judge(&b, &along(&b, |_| 0.0, -b.profile.depth + r), r);
        assert!(v.success && v.strict, "{v:?}");
        assert_eq!(v.inside_fraction, 1.0);
        assert!(v.down_fraction > 0.99, "{v:?}");
        assert!(v.samples as f64 >= b.centreline.length() / SAMPLE_SPACING - 2.0);
    }

    #[test]
    fn a_dlo_laid_a_little_inside_the_bends_is_judged_up_to_the_grooves_end_not_past_it() {
        // 3 mm to the inside of every bend (the crank's first corner turns left, its second
        // right): about 5 mm shorter along the groove than the centreline, its tail straight
        // past the end. Judged by arclength alone its last samples would lie past the closed end.
        let b = board();
        let r = 0.003;
        let line = b.centreline.clone();
        let inside = |s: f64| {
            // The crank's corners: 7–13.3 cm (left), 21.3–27.6 cm (right).
            if (0.07..0.133).contains(&s) {
                0.003
            } else if (0.213..0.276).contains(&s) {
                -0.003
            } else {
                0.0
            }
        };
        let nodes = along(&b, inside, -b.profile.depth + r);
        let v = judge(&b, &nodes, r);
        assert!(v.success, "{v:?}");
        // It stopped at the groove's end: the judged samples cover about the groove's length.
        let judged = v.samples as f64 * SAMPLE_SPACING;
        assert!(
            (judged - line.length()).abs() < 0.02,
            "{judged} of {}",
            line.length()
        );
        // A DLO that turns off sideways before the end still fails there.
        let off = |s: f64| {
            if s > 0.30 {
                0.02 * (s - 0.30) / 0.02
            } else {
                0.0
            }
        };
        let v = judge(&b, &along(&b, off, -0.005), r);
        assert!(!v.success, "{v:?}");
        assert!(
            v.first_outside.is_some_and(|s| s > 0.30 && s < 0.32),
            "{v:?}"
        );
    }

    #[test]
    fn a_dlo_lifted_above_the_groove_counts_as_inside_but_not_down() {
        let b = board();
        let v = judge(&b, &along(&b, |_| 0.0, 0.05), 0.003);
        assert!(v.success, "{v:?}");
        assert_eq!(v.down_fraction, 0.0);
    }

    #[test]
    fn off_by_five_millimetres_passes_but_not_strictly_and_a_centimetre_fails_where_it_leaves() {
        let b = board();
        let r = 0.004;
        let v = judge(&b, &along(&b, |_| 0.005, -0.005), r);
        assert!(v.success && !v.strict, "{v:?}");
        // A bulge of 1 cm between 15 and 20 cm along the DLO.
        let v = judge(
            &b,
            &along(
                &b,
                |s| if (0.15..0.20).contains(&s) { 0.01 } else { 0.0 },
                -0.005,
            ),
            r,
        );
        assert!(!v.success, "{v:?}");
        let left = v.first_outside.expect("a sample outside");
        assert!((0.14..0.16).contains(&left), "left the groove at {left}");
        assert!(v.inside_fraction > 0.7 && v.inside_fraction < 0.95, "{v:?}");
        assert!((v.max_deviation - 0.01).abs() < 1e-3, "{v:?}");
    }

    #[test]
    fn settling_waits_for_half_a_second_of_stillness_or_three_seconds() {
        let mut s = Settling::new();
        let still = [[0.001, 0.0, 0.0]; 3];
        let moving = [[0.0, 0.02, 0.0]; 3];
        for _ in 0..200 {
            assert!(!s.step(0.002, &still));
        }
        assert!(!s.step(0.002, &moving), "motion restarts the wait");
        for _ in 0..249 {
            assert!(!s.step(0.002, &still));
        }
        assert!(s.step(0.002, &still) && s.came_to_rest());
        let mut s = Settling::new();
        for _ in 0..1499 {
            assert!(!s.step(0.002, &moving));
        }
        assert!(s.step(0.002, &moving) && !s.came_to_rest());
    }
}
