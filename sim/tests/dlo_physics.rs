//! The rod model against theory: beam sag, a large deflection against the elastica,
//! inextensibility, energy, determinism, friction and the groove's contact.

use dlo_config::Material;
use sim::dlo::board::{Centreline, Profile};
use sim::dlo::material::GRAVITY;
use sim::dlo::{
    Board, DloParams, FreeSpace, Locale, Obstacle, Rod, RodSettings, Vec3, crank_centreline,
};

const H: f64 = 0.002;

/// A horizontal cantilever of `params` (its length taken as is): nodes 0 and 1 clamped, along
/// +x. The discrete bending energy sits at the interior nodes, each standing for the half
/// segments on its two sides, so the first segment's middle is where the bending starts: the
/// free length is (N − ½)·l from there.
fn cantilever(params: DloParams, segments: usize) -> Rod {
    let settings = RodSettings {
        segments,
        sweeps: 8,
        ..RodSettings::default()
    };
    let mut rod = Rod::straight(params, settings, [0.0; 3], [1.0, 0.0, 0.0]);
    for i in 0..2 {
        let at = rod.nodes()[i];
        rod.pin(i, Some(at));
    }
    rod
}

fn mid3(a: Vec3, b: Vec3) -> Vec3 {
    [
        (a[0] + b[0]) / 2.0,
        (a[1] + b[1]) / 2.0,
        (a[2] + b[2]) / 2.0,
    ]
}

fn settle(rod: &mut Rod, seconds: f64, obstacle: &dyn Obstacle) {
    for _ in 0..(seconds / H) as usize {
        rod.step(H, obstacle);
    }
}

#[test]
fn a_cantilever_sags_as_euler_bernoulli_says_for_every_material() {
    for m in Material::ALL {
        let mut p = DloParams::of(m);
        let segments = 40;
        // Short enough for small deflection: δ/L = (L/L_b)³/8 ≈ 1.6 %.
        let free = 0.5 * p.bending_length();
        p.length = free * segments as f64 / (segments as f64 - 0.5);
        let mut rod = cantilever(p, segments);
        settle(&mut rod, 4.0, &FreeSpace);
        let tip = *rod.nodes().last().unwrap();
        let clamp = mid3(rod.nodes()[0], rod.nodes()[1]);
        let sag = clamp[2] - tip[2];
        let theory = p.linear_density * GRAVITY * free.powi(4) / (8.0 * p.bending_stiffness);
        let ratio = sag / theory;
        assert!(
            (ratio - 1.0).abs() < 0.02,
            "{m:?}: sag {sag:.6} m, Euler–Bernoulli {theory:.6} m (ratio {ratio:.4})"
        );
        assert!(rod.kinetic_energy() < 1e-12, "{m:?} settled");
    }
}

/// The heavy cantilever's elastica: EI·θ'' = −w·(L − s)·cos θ, θ(0) = 0, θ'(L) = 0, solved by
/// shooting on θ'(0) with RK4 over 20 000 steps. Returns the tip (x, z).
fn elastica_tip(ei: f64, w: f64, l: f64) -> (f64, f64) {
    let n = 20_000;
    let ds = l / n as f64;
    let shoot = |k0: f64| {
        // State: θ, θ', x, z.
        let f = |s: f64, y: [f64; 4]| {
            [
                y[1],
                -w * (l - s) * y[0].cos() / ei,
                y[0].cos(),
                -y[0].sin(),
            ]
        };
        let mut y = [0.0, k0, 0.0, 0.0];
        for i in 0..n {
            let s = i as f64 * ds;
            let k1 = f(s, y);
            let add = |y: [f64; 4], k: [f64; 4], a: f64| {
                [
                    y[0] + a * k[0],
                    y[1] + a * k[1],
                    y[2] + a * k[2],
                    y[3] + a * k[3],
                ]
            };
            let k2 = f(s + ds / 2.0, add(y, k1, ds / 2.0));
            let k3 = f(s + ds / 2.0, add(y, k2, ds / 2.0));
            let k4 = f(s + ds, add(y, k3, ds));
            for j in 0..4 {
                y[j] += ds / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
            }
        }
        y
    };
    // θ'(L) as a function of the initial curvature: bisect for zero between 0 and the
    // small-deflection value times 2.
    let (mut lo, mut hi) = (0.0, 2.0 * w * l * l / (2.0 * ei));
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if shoot(mid)[1] > 0.0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let y = shoot(0.5 * (lo + hi));
    (y[2], y[3])
}

#[test]
fn a_large_deflection_matches_the_elastica() {
    // A Shore 50A silicone tube (the world's is softer), 0.3 m free: w·L³/EI ≈ 18, the tip
    // droops by most of its length.
    let mut p = DloParams::of(Material::Silicone);
    p.bending_stiffness = 5.1e-4;
    p.stretch_stiffness = 92.0;
    let segments = 60;
    let free = 0.3;
    p.length = free * segments as f64 / (segments as f64 - 0.5);
    let mut rod = cantilever(p, segments);
    settle(&mut rod, 30.0, &FreeSpace);
    assert!(
        rod.kinetic_energy() < 1e-10,
        "settled: {}",
        rod.kinetic_energy()
    );
    let tip = *rod.nodes().last().unwrap();
    let clamp = mid3(rod.nodes()[0], rod.nodes()[1]);
    let (ex, ez) = elastica_tip(p.bending_stiffness, p.linear_density * GRAVITY, free);
    let (gx, gz) = (tip[0] - clamp[0], tip[2] - clamp[2]);
    let err = ((gx - ex).powi(2) + (gz - ez).powi(2)).sqrt();
    assert!(
        ez < -0.15,
        "a large deflection: elastica tip at ({ex:.4}, {ez:.4})"
    );
    assert!(
        err < 0.002 * free,
        "tip ({gx:.4}, {gz:.4}) vs elastica ({ex:.4}, {ez:.4}): {err:.5} m apart"
    );
}

#[test]
fn dragging_keeps_the_length_and_an_over_pull_stretches_without_exploding() {
    for m in Material::ALL {
        let p = DloParams::of(m);
        let mut rod = Rod::straight(p, RodSettings::default(), [0.0, 0.0, 0.3], [1.0, 0.0, 0.0]);
        let n = rod.nodes().len();
        rod.pin(0, Some(rod.nodes()[0]));
        // The held end first comes to 0.7 L from the fixed one over a second (the DLO hangs
        // between them), then swings on a 10 cm circle at one revolution per 2 s.
        let start = rod.nodes()[0];
        let centre = [start[0] + 0.6 * p.length, start[1], start[2]];
        let end0 = rod.nodes()[n - 1];
        let mut worst: f64 = 0.0;
        for k in 0..500 {
            let u = (k + 1) as f64 / 500.0;
            let u = u * u * (3.0 - 2.0 * u);
            let target = [centre[0] + 0.1, centre[1], centre[2]];
            let at = [end0[0] + u * (target[0] - end0[0]), end0[1], end0[2]];
            rod.pin(n - 1, Some(at));
            rod.step(H, &FreeSpace);
        }
        for k in 0..1500 {
            let a = std::f64::consts::PI * k as f64 * H;
            let at = [
                centre[0] + 0.1 * a.cos(),
                centre[1] + 0.1 * a.sin(),
                centre[2],
            ];
            rod.pin(n - 1, Some(at));
            rod.step(H, &FreeSpace);
            worst = worst.max(rod.report().max_strain);
        }
        assert!(worst < 5e-3, "{m:?}: strain {worst}");
        // Pull the ends 10 % further apart than the DLO is long.
        let start = rod.nodes()[0];
        let far = [start[0] + 1.1 * p.length, start[1], start[2]];
        rod.pin(n - 1, Some(far));
        for _ in 0..500 {
            rod.step(H, &FreeSpace);
        }
        let r = rod.report();
        assert!(
            rod.nodes().iter().flatten().all(|v| v.is_finite()),
            "{m:?}: finite"
        );
        assert!(
            r.max_strain > 0.05,
            "{m:?}: the over-pull shows as strain: {r:?}"
        );
        // The projection's tension is the pull the stretch stiffness resists: EA·strain.
        let expected = p.stretch_stiffness * 0.1;
        assert!(
            r.max_tension > 0.5 * expected && r.max_tension < 2.0 * expected,
            "{m:?}: tension {} N for a 10 % over-pull of EA = {} N",
            r.max_tension,
            p.stretch_stiffness
        );
    }
}

#[test]
fn coming_back_from_an_over_pull_settles_instead_of_exploding() {
    // Both ends held by two nodes, as the world holds them (fixed end and fingers); the held
    // end is pulled 8 % beyond the DLO's length, then brought back through taut to slack: the
    // rod must pass from the over-pulled projection to the global one without a kick.
    for m in Material::ALL {
        let p = DloParams::of(m);
        let mut rod = Rod::straight(p, RodSettings::default(), [0.0, 0.0, 0.3], [1.0, 0.0, 0.0]);
        let n = rod.nodes().len();
        let l = rod.segment_length();
        rod.pin(0, Some(rod.nodes()[0]));
        rod.pin(1, Some(rod.nodes()[1]));
        let start = rod.nodes()[0];
        let at = |x: f64| {
            (
                [start[0] + x, start[1], start[2]],
                [start[0] + x - l, start[1], start[2]],
            )
        };
        let mut worst_after: f64 = 0.0;
        let steps = 3000;
        for k in 0..steps {
            // Out to 1.08 L over the first third, held, then back to 0.95 L and held.
            let u = k as f64 / steps as f64;
            let x = if u < 0.3 {
                p.length * (1.0 + 0.08 * u / 0.3)
            } else if u < 0.4 {
                1.08 * p.length
            } else if u < 0.7 {
                p.length * (1.08 - 0.13 * (u - 0.4) / 0.3)
            } else {
                0.95 * p.length
            };
            let (tip, next) = at(x);
            rod.pin(n - 1, Some(tip));
            rod.pin(n - 2, Some(next));
            rod.step(H, &FreeSpace);
            assert!(
                rod.nodes().iter().flatten().all(|v| v.is_finite()),
                "{m:?}: finite at step {k}"
            );
            if u > 0.75 {
                worst_after = worst_after.max(rod.report().max_elongation);
            }
        }
        assert!(
            worst_after < 0.01,
            "{m:?}: back within its length, the DLO is not stretched: {worst_after}"
        );
    }
}

#[test]
fn a_held_end_that_jumps_never_makes_the_rod_explode() {
    // A held end teleported by up to 2 cm every 0.1 s (what a TCP trajectory with seams asks
    // for), hanging above the crank board: the rod follows, stays finite and keeps its length
    // once the jumps stop.
    let board = Board::new([0.0; 3], 0.0, crank_centreline());
    for m in Material::ALL {
        let p = DloParams::of(m);
        let mut rod = Rod::straight(
            p,
            RodSettings::default(),
            [0.0, 0.0, 0.003],
            [1.0, 0.0, 0.0],
        );
        let n = rod.nodes().len();
        let l = rod.segment_length();
        rod.pin(0, Some(rod.nodes()[0]));
        rod.pin(1, Some(rod.nodes()[1]));
        let mut seed = 0x2545_F491_4F6C_DD1Du64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let start = rod.nodes()[n - 1];
        let mut tip = start;
        for k in 0..4500 {
            if k < 500 {
                // Smoothly up to 0.25 m over the board first.
                let u = (k + 1) as f64 / 500.0;
                let goal = [0.25, 0.0, 0.30];
                tip = std::array::from_fn(|d| start[d] + u * (goal[d] - start[d]));
            } else if k < 3500 && k % 50 == 0 {
                tip = [
                    tip[0] + 0.04 * next(),
                    tip[1] + 0.04 * next(),
                    tip[2] + 0.04 * next(),
                ];
                tip[2] = tip[2].clamp(0.05, 0.35);
            }
            rod.pin(n - 1, Some(tip));
            rod.pin(n - 2, Some([tip[0], tip[1], tip[2] - l]));
            rod.step(H, &board);
            assert!(
                rod.nodes().iter().flatten().all(|v| v.is_finite()),
                "{m:?}: finite at step {k}"
            );
            // A 2 cm jump stretches the edges at the fingers for a step or two; an explosion
            // is orders of magnitude more.
            assert!(
                rod.report().max_strain < 3.0,
                "{m:?} step {k}: {:?}",
                rod.report()
            );
        }
        assert!(
            rod.report().max_elongation < 0.01,
            "{m:?}: {:?}",
            rod.report()
        );
    }
}

#[test]
fn without_input_the_energy_never_grows() {
    for m in Material::ALL {
        let p = DloParams::of(m);
        let settings = RodSettings {
            gravity: false,
            ..RodSettings::default()
        };
        // Bent into a quarter circle, at rest, free: it springs back and rings down.
        let n = settings.segments + 1;
        // Chords of exactly the rest length, so the first projection has nothing to correct.
        let step = std::f64::consts::FRAC_PI_2 / (n - 1) as f64;
        let radius = p.length / (n - 1) as f64 / (2.0 * (step / 2.0).sin());
        let nodes: Vec<Vec3> = (0..n)
            .map(|i| {
                let a = std::f64::consts::FRAC_PI_2 * i as f64 / (n - 1) as f64;
                [radius * a.sin(), 0.0, radius * (1.0 - a.cos())]
            })
            .collect();
        let mut rod = Rod::from_nodes(p, settings, nodes);
        let energy = |r: &Rod| r.kinetic_energy() + r.bending_energy();
        let e0 = energy(&rod);
        let mut last = e0;
        for k in 0..2000 {
            rod.step(H, &FreeSpace);
            let e = energy(&rod);
            assert!(
                e <= last * (1.0 + 1e-9) + 1e-15,
                "{m:?}: energy grew at step {k}: {last} → {e}"
            );
            last = e;
        }
        assert!(last < 0.5 * e0, "{m:?}: {e0} → {last}");
    }
}

#[test]
fn the_same_inputs_give_the_same_bits() {
    let run = || {
        let board = Board::new([0.0; 3], 0.0, crank_centreline());
        let p = DloParams::of(Material::ThickAcrylic);
        let mut rod = Rod::straight(p, RodSettings::default(), [0.0, 0.0, 0.05], [1.0, 0.0, 0.0]);
        let n = rod.nodes().len();
        rod.pin(0, Some(rod.nodes()[0]));
        for k in 0..3000 {
            let t = k as f64 * H;
            rod.pin(
                n - 1,
                Some([0.5 + 0.05 * (3.0 * t).sin(), 0.1 * (2.0 * t).sin(), 0.05]),
            );
            rod.step(H, &board);
        }
        rod.nodes()
            .iter()
            .flatten()
            .map(|v| v.to_bits())
            .collect::<Vec<u64>>()
    };
    assert_eq!(run(), run());
}

/// A plane through the origin, tilted about the y axis by `angle` (rises towards −x).
struct Slope {
    angle: f64,
}

impl Obstacle for Slope {
    fn locate(&self, _: Vec3, _: f64, _: Option<Locale>) -> Option<Locale> {
        Some(Locale(0))
    }

    fn distance_at(&self, p: Vec3, _: Locale) -> (f64, Vec3) {
        let (s, c) = self.angle.sin_cos();
        let n = [s, 0.0, c];
        (p[0] * n[0] + p[2] * n[2], n)
    }
}

/// How far a short rod laid on `slope` slides down it in one second, m.
fn slide(p: DloParams, angle: f64) -> f64 {
    let mut q = p;
    q.length = 0.1;
    let settings = RodSettings {
        segments: 10,
        ..RodSettings::default()
    };
    let (s, c) = angle.sin_cos();
    let r = q.radius();
    // Along the slope's downhill direction (+x, −z), resting on it.
    let start = [r * s, 0.2, r * c];
    let mut rod = Rod::straight(q, settings, start, [0.0, 1.0, 0.0]);
    let slope = Slope { angle };
    settle(&mut rod, 0.1, &slope);
    let before = rod.nodes()[5];
    settle(&mut rod, 1.0, &slope);
    let after = rod.nodes()[5];
    ((after[0] - before[0]).powi(2) + (after[2] - before[2]).powi(2)).sqrt()
}

#[test]
fn friction_holds_below_the_static_coefficient_and_lets_go_above() {
    for m in Material::ALL {
        let p = DloParams::of(m);
        let held = slide(p, (0.8 * p.friction_static).atan());
        let slid = slide(p, (1.25 * p.friction_static).atan());
        assert!(held < 1e-3, "{m:?}: slid {held} m at tan θ = 0.8 μ_s");
        assert!(slid > 0.05, "{m:?}: only {slid} m at tan θ = 1.25 μ_s");
    }
}

#[test]
fn a_dlo_laid_into_the_groove_stays_in_it_and_never_sinks_into_the_wood() {
    let board = Board::new([0.4, -0.1, 0.0], 0.3, crank_centreline());
    let line = &board.centreline;
    for m in Material::ALL {
        let mut p = DloParams::of(m);
        let segments = 50;
        p.length = line.length() - 0.01;
        let l = p.length / segments as f64;
        let floor = -board.profile.depth;
        // On the groove's centreline, its surface touching the bottom.
        let nodes: Vec<Vec3> = (0..=segments)
            .map(|i| {
                let (q, _) = line.at(i as f64 * l);
                board.to_base([q[0], q[1], floor + p.radius() + 1e-4])
            })
            .collect();
        let settings = RodSettings {
            segments,
            ..RodSettings::default()
        };
        let mut rod = Rod::from_nodes(p, settings, nodes);
        rod.pin(0, Some(rod.nodes()[0]));
        rod.pin(1, Some(rod.nodes()[1]));
        let mut deepest: f64 = 0.0;
        for _ in 0..1000 {
            rod.step(H, &board);
            deepest = deepest.max(rod.report().max_penetration);
        }
        for (i, x) in rod.nodes().iter().enumerate() {
            let q = board.to_board(*x);
            let c = line.closest_exhaustive([q[0], q[1]]);
            assert!(
                c.distance <= board.profile.half_width,
                "{m:?}: node {i} {:.1} mm off the centreline",
                c.distance * 1e3
            );
            assert!(
                q[2] < 0.0,
                "{m:?}: node {i} left the groove (z {:.4})",
                q[2]
            );
        }
        assert!(
            deepest < 5e-4,
            "{m:?}: a sample sank {:.2} mm into the wood",
            deepest * 1e3
        );
    }
}

#[test]
fn the_groove_distance_matches_brute_force() {
    let prof = Profile::standard();
    // The profile's boundary, sampled densely: the top, the wall, the bottom arc.
    let mut boundary: Vec<[f64; 2]> = Vec::new();
    for i in 0..=20_000 {
        let d = i as f64 * 0.03 / 20_000.0;
        boundary.push([d, prof.surface(d)]);
    }
    // (The walls are 10° from vertical: a 1.5 µm step in d is a 9 µm step up them.)
    for i in 0..40 {
        for j in 0..40 {
            let d = 0.02 * i as f64 / 39.0;
            let z = -0.015 + 0.025 * j as f64 / 39.0;
            let (phi, n) = prof.distance(d, z);
            let brute = boundary
                .iter()
                .map(|b| ((b[0] - d).powi(2) + (b[1] - z).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(
                (phi.abs() - brute).abs() < 5e-5,
                "({d:.4}, {z:.4}): {phi} vs {brute}"
            );
            assert_eq!(phi < 0.0, z < prof.surface(d), "sign at ({d:.4}, {z:.4})");
            assert!(((n[0] * n[0] + n[1] * n[1]).sqrt() - 1.0).abs() < 1e-9);
        }
    }
    let line = Centreline::new(crank_centreline(), 0.03);
    for i in 0..60 {
        for j in 0..60 {
            let p = [-0.05 + 0.3 * i as f64 / 59.0, -0.05 + 0.2 * j as f64 / 59.0];
            let exact = line.closest_exhaustive(p);
            match line.closest(p) {
                Some(c) => assert!((c.distance - exact.distance).abs() < 1e-12, "{p:?}"),
                None => assert!(exact.distance > 0.03, "{p:?}: {exact:?}"),
            }
        }
    }
}

/// A hairpin of `params` on the floor (z = 0): a bottom arm along +x resting on it, a vertical
/// half turn of radius 2r at x = 0, and a top arm 4r above the bottom one (one diameter of air
/// between their surfaces), released to fall onto it.
fn stacked_hairpin(params: DloParams, self_contact: bool) -> Rod {
    let r = params.radius();
    let arm = 0.15;
    let turn = 2.0 * r;
    let mut p = params;
    let length = 2.0 * arm + std::f64::consts::PI * turn;
    let segments = 60;
    p.length = length;
    let l = length / segments as f64;
    let at = |s: f64| -> Vec3 {
        if s <= arm {
            [arm - s, 0.0, r]
        } else if s <= arm + std::f64::consts::PI * turn {
            let a = (s - arm) / turn;
            [-turn * a.sin(), 0.0, r + turn - turn * a.cos()]
        } else {
            [s - arm - std::f64::consts::PI * turn, 0.0, r + 2.0 * turn]
        }
    };
    let nodes: Vec<Vec3> = (0..=segments).map(|i| at(i as f64 * l)).collect();
    let settings = RodSettings {
        self_contact,
        ..RodSettings::default()
    };
    Rod::from_nodes(p, settings, nodes)
}

/// Mean height of the nodes of the arm that starts at node `from` (`count` of them).
fn arm_height(rod: &Rod, from: usize, count: usize) -> f64 {
    rod.nodes()[from..from + count]
        .iter()
        .map(|x| x[2])
        .sum::<f64>()
        / count as f64
}

#[test]
fn with_self_contact_a_strand_falling_onto_another_rests_on_it_and_without_falls_through() {
    let floor = Slope { angle: 0.0 };
    let p = DloParams::of(Material::Cotton);
    let r = p.radius();
    let mut outcomes = Vec::new();
    for self_contact in [true, false] {
        let mut rod = stacked_hairpin(p, self_contact);
        let n = rod.nodes().len();
        let mut closest = f64::INFINITY;
        for _ in 0..(1.5 / H) as usize {
            rod.step(H, &floor);
            let gap = sim::dlo::self_contact::first_gap(r, rod.segment_length());
            closest = closest.min(sim::dlo::self_contact::min_distance(rod.nodes(), gap));
        }
        // The arms' first 15 nodes from each end: well away from the turn.
        let (bottom, top) = (arm_height(&rod, 0, 15), arm_height(&rod, n - 15, 15));
        outcomes.push((self_contact, closest, bottom, top, rod.report()));
    }
    let (_, closest, bottom, top, report) = outcomes[0];
    // Resting on the bottom arm: one diameter above it, never closer than 90 % of one on the
    // way down or at rest.
    assert!(
        closest > 1.8 * r,
        "self-contact: the strands came within {closest} m (diameter {})",
        2.0 * r
    );
    assert!(
        (top - bottom - 2.0 * r).abs() < 0.3 * r,
        "self-contact: the top arm at {top} m over the bottom one at {bottom} m"
    );
    assert!(report.self_contacts > 0, "{report:?}");
    let (_, closest, bottom, top, report) = outcomes[1];
    assert!(
        closest < 0.5 * r && (top - bottom).abs() < 0.3 * r,
        "without self-contact the top arm falls through to the floor: closest {closest}, \
         arms at {bottom} and {top}"
    );
    assert_eq!((report.self_contacts, report.max_self_overlap), (0, 0.0));
}

#[test]
fn self_contact_is_deterministic_and_settles() {
    let floor = Slope { angle: 0.0 };
    let run = || {
        let mut rod = stacked_hairpin(DloParams::of(Material::ThinAcrylic), true);
        let energy0 = rod.gravity_energy() + rod.bending_energy();
        settle(&mut rod, 2.0, &floor);
        let energy = rod.gravity_energy() + rod.bending_energy() + rod.kinetic_energy();
        let bits: Vec<u64> = rod.nodes().iter().flatten().map(|v| v.to_bits()).collect();
        (bits, energy0, energy, rod.kinetic_energy())
    };
    let (a, e0, e1, kinetic) = run();
    let (b, ..) = run();
    assert_eq!(a, b, "the same inputs give the same bits with self-contact");
    // No energy from nowhere: the strands' contact only dissipates.
    assert!(e1 < e0, "energy grew from {e0} to {e1} J");
    assert!(
        kinetic < 1e-3 * (e0 - e1).max(1e-9),
        "still moving: {kinetic} J"
    );
}

/// A 3-node rod of `params` held bent by pins at all three nodes: its middle node's second
/// difference is 8 mm along −y.
fn held_bend(params: DloParams) -> Rod {
    let nodes = vec![[-0.01, 0.0, 0.0], [0.0, 0.004, 0.0], [0.01, 0.0, 0.0]];
    let mut p = params;
    p.length = 2.0 * (0.01f64.powi(2) + 0.004f64.powi(2)).sqrt();
    let settings = RodSettings {
        gravity: false,
        plastic_set: true,
        ..RodSettings::default()
    };
    let mut rod = Rod::from_nodes(p, settings, nodes.clone());
    for (i, at) in nodes.into_iter().enumerate() {
        rod.pin(i, Some(at));
    }
    rod
}

#[test]
fn a_bend_held_beyond_the_yield_creeps_towards_it_by_the_flow_law() {
    let l = (0.01f64.powi(2) + 0.004f64.powi(2)).sqrt();
    // Yield at a second difference of 2 mm (of the 8 mm held), τ = 0.5 s, held for 1 s.
    let (yield_bend, tau, steps) = (0.002, 0.5, 500);
    let mut p = DloParams::of(Material::Cotton);
    p.plastic = Some(sim::dlo::PlasticSet {
        yield_curvature: yield_bend / (l * l),
        creep_time: tau,
    });
    let mut rod = held_bend(p);
    for _ in 0..steps {
        rod.step(H, &FreeSpace);
    }
    // The excess over the rest bend falls as (1 − h/τ) per step towards the yield:
    // yield + 6 mm × (1 − h/τ)^N, within 0.2 % of yield + 6 mm × e^(−t/τ).
    let excess = yield_bend + 0.006 * (1.0 - H / tau).powi(steps);
    let rest = rod.rest_bends()[1];
    assert!(rest[0].abs() < 1e-15 && rest[2].abs() < 1e-15, "{rest:?}");
    assert!(
        (-rest[1] - (0.008 - excess)).abs() < 1e-9,
        "rest bend {rest:?}, want {} along −y",
        0.008 - excess
    );
    let continuous = yield_bend + 0.006 * (-(steps as f64) * H / tau).exp();
    assert!((excess / continuous - 1.0).abs() < 0.002);
    // Below the yield nothing flows; without plastic set nothing does either.
    p.plastic = Some(sim::dlo::PlasticSet {
        yield_curvature: 0.009 / (l * l),
        creep_time: tau,
    });
    for (params, on) in [(p, true), (DloParams::of(Material::Cotton), false)] {
        let mut rod = held_bend(params);
        rod.set_plastic_set(on);
        for _ in 0..steps {
            rod.step(H, &FreeSpace);
        }
        assert!(rod.rest_bends().iter().all(|r| *r == [0.0; 3]));
    }
}

/// A 10 cm DLO of `material` held bent 90° around a pin of 1 cm radius (its centreline on a
/// 1 cm + r arc, 3 cm straight before it) for `hold` seconds, then released but for its clamped
/// first two nodes, without gravity: the angle between its first and last segments once settled,
/// degrees.
fn residual_angle(material: Material, plastic: bool, hold: f64) -> f64 {
    let mut p = DloParams::of(material);
    p.length = 0.1;
    let radius = 0.01 + p.radius();
    let (straight, arc) = (0.03, std::f64::consts::FRAC_PI_2 * radius);
    let at = |s: f64| -> Vec3 {
        if s <= straight {
            [s, 0.0, 0.0]
        } else if s <= straight + arc {
            let a = (s - straight) / radius;
            [straight + radius * a.sin(), radius * (1.0 - a.cos()), 0.0]
        } else {
            [straight + radius, radius + s - straight - arc, 0.0]
        }
    };
    let segments = 40;
    let nodes: Vec<Vec3> = (0..=segments)
        .map(|i| at(i as f64 * 0.1 / segments as f64))
        .collect();
    let settings = RodSettings {
        gravity: false,
        plastic_set: plastic,
        ..RodSettings::default()
    };
    let mut rod = Rod::from_nodes(p, settings, nodes.clone());
    for (i, at) in nodes.iter().enumerate() {
        rod.pin(i, Some(*at));
    }
    settle(&mut rod, hold, &FreeSpace);
    for i in 2..nodes.len() {
        rod.pin(i, None);
    }
    // Damped by air so that even cotton, limp and without gravity to pull it, has sprung back
    // as far as it will within the 10 s.
    rod.set_air_damping(5.0);
    settle(&mut rod, 10.0, &FreeSpace);
    let x = rod.nodes();
    let first = [x[1][0] - x[0][0], x[1][1] - x[0][1], x[1][2] - x[0][2]];
    let k = x.len() - 1;
    let last = [
        x[k][0] - x[k - 1][0],
        x[k][1] - x[k - 1][1],
        x[k][2] - x[k - 1][2],
    ];
    let dot: f64 = (0..3).map(|a| first[a] * last[a]).sum();
    let norm = |v: Vec3| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (dot / (norm(first) * norm(last)))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

#[test]
fn the_pin_test_cotton_keeps_its_bend_the_cords_a_little_and_elastic_dlos_none() {
    // The identification procedure of docs/dlo_world.md on the data file's estimates: held 10 s,
    // cotton keeps (κ − κ_y)(1 − e^(−10/τ))/κ of 90° ≈ 84°, the thick cord ≈ 13°; silicone has no
    // plastic set, and without the setting nothing keeps a bend. (Measured: 83.1°, 11.1°, and
    // 22.0° after a 30 s hold, where the law says 25°; the arc's ends, bent less, keep less.)
    let cotton = residual_angle(Material::Cotton, true, 10.0);
    assert!((78.0..88.0).contains(&cotton), "cotton kept {cotton}°");
    let thick = residual_angle(Material::ThickAcrylic, true, 10.0);
    assert!((9.0..15.0).contains(&thick), "thick acrylic kept {thick}°");
    // A longer hold sets more.
    let thick_longer = residual_angle(Material::ThickAcrylic, true, 30.0);
    assert!(
        thick_longer > thick + 7.0,
        "{thick_longer}° after 30 s, {thick}° after 10 s"
    );
    let silicone = residual_angle(Material::Silicone, true, 10.0);
    let elastic = residual_angle(Material::Cotton, false, 10.0);
    assert!(silicone < 1.0 && elastic < 1.0, "{silicone}°, {elastic}°");
}

#[test]
fn a_set_bend_turns_with_the_dlo_and_plastic_flow_only_dissipates() {
    // A half circle of 5 cm radius made its own rest shape, spun about its plane's normal at
    // 2 rad/s for a second without gravity: it keeps its shape (the rest bends turn with it),
    // with the energy of its deviation from the rest shape below 1 % of what straightening it
    // would cost.
    let mut p = DloParams::of(Material::Cotton);
    let radius = 0.05;
    p.length = std::f64::consts::PI * radius;
    let segments = 40;
    let nodes: Vec<Vec3> = (0..=segments)
        .map(|i| {
            let a = std::f64::consts::PI * i as f64 / segments as f64;
            [radius * a.cos(), radius * a.sin(), 0.3]
        })
        .collect();
    let settings = RodSettings {
        gravity: false,
        plastic_set: true,
        air_damping: 0.0,
        ..RodSettings::default()
    };
    let mut rod = Rod::from_nodes(p, settings, nodes.clone());
    let straightening = rod.bending_energy();
    rod.set_rest_shape_to_current();
    assert!(rod.bending_energy() < 1e-12 * straightening);
    // Spin about the centre of the circle (0, 0), ω = 2 rad/s about +z: v = ω × x.
    let mut spun = Rod::from_nodes(p, settings, nodes.clone());
    spun.set_rest_shape_to_current();
    let moving: Vec<Vec3> = nodes
        .iter()
        .map(|x| [-2.0 * x[1], 2.0 * x[0], 0.0])
        .collect();
    spun.set_velocities(&moving);
    let chord = |r: &Rod| {
        let x = r.nodes();
        let (a, b) = (x[0], x[x.len() - 1]);
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let mut worst: f64 = 0.0;
    for _ in 0..500 {
        spun.step(H, &FreeSpace);
        worst = worst.max(spun.bending_energy());
    }
    assert!(
        worst < 0.01 * straightening,
        "deviation energy {worst} J against {straightening} J"
    );
    assert!(
        (chord(&spun) / (2.0 * radius) - 1.0).abs() < 0.01,
        "{}",
        chord(&spun)
    );
    // Released from a bend beyond its yield, free, without gravity: the energy of the deviation
    // from the rest shape plus the kinetic energy never grows while the bend flows.
    let mut bent = Rod::from_nodes(p, settings, nodes);
    let mut last = bent.bending_energy() + bent.kinetic_energy();
    for k in 0..1000 {
        bent.step(H, &FreeSpace);
        let e = bent.bending_energy() + bent.kinetic_energy();
        assert!(
            e <= last * (1.0 + 1e-9) + 1e-15,
            "step {k}: energy {last} → {e}"
        );
        last = e;
    }
    assert!(bent.rest_bends().iter().any(|r| *r != [0.0; 3]));
}
