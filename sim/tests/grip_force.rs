//! What a held DLO puts on its holder (`Rod::pin_forces`, `World::grip_wrench`): the weight and
//! the moment of a cantilever on its clamp, the weight of a hanging DLO on the gripper, the
//! tension of a stretched one on both ends, the inertia of an accelerated one; and that a
//! released DLO puts nothing on the gripper.

use dlo_config::{Material, Task};
use sim::dlo::material::GRAVITY;
use sim::dlo::world::EpisodeStart;
use sim::dlo::{DloParams, FreeSpace, Rod, RodSettings, Vec3, World};

const H: f64 = 0.002;

fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: Vec3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// The force and the moment about `about` of the pinned nodes' forces.
fn on_the_pins(rod: &Rod, about: Vec3) -> (Vec3, Vec3) {
    let (mut f, mut t) = ([0.0; 3], [0.0; 3]);
    for (x, p) in rod.nodes().iter().zip(rod.pin_forces()) {
        let m = cross(sub(*x, about), *p);
        for ax in 0..3 {
            f[ax] += p[ax];
            t[ax] += m[ax];
        }
    }
    (f, t)
}

fn settings(segments: usize) -> RodSettings {
    RodSettings {
        segments,
        sweeps: 8,
        ..RodSettings::default()
    }
}

#[test]
fn a_cantilever_puts_its_weight_and_its_moment_on_its_clamp() {
    for m in Material::ALL {
        let mut p = DloParams::of(m);
        p.length = 0.8 * p.bending_length();
        let mut rod = Rod::straight(p, settings(40), [0.0; 3], [1.0, 0.0, 0.0]);
        for i in 0..2 {
            let at = rod.nodes()[i];
            rod.pin(i, Some(at));
        }
        for _ in 0..(4.0 / H) as usize {
            rod.step(H, &FreeSpace);
        }
        let weight = p.linear_density * p.length * GRAVITY;
        let clamp = rod.nodes()[0];
        let (f, t) = on_the_pins(&rod, clamp);
        assert!(
            (f[2] + weight).abs() < 0.005 * weight && f[0].abs().max(f[1].abs()) < 0.005 * weight,
            "{m:?}: force on the clamp {f:?} N, weight {weight:.5} N"
        );
        // At rest the clamp's moment balances the weight's about the same point: Σ (x − c) × m·g.
        let n = rod.nodes().len();
        let node_mass = p.linear_density * p.length / (n - 1) as f64;
        let mut gravity_moment = [0.0; 3];
        for (i, x) in rod.nodes().iter().enumerate() {
            let mass = if i == 0 || i == n - 1 {
                node_mass / 2.0
            } else {
                node_mass
            };
            let mm = cross(sub(*x, clamp), [0.0, 0.0, -mass * GRAVITY]);
            (0..3).for_each(|ax| gravity_moment[ax] += mm[ax]);
        }
        let scale = weight * p.length / 2.0;
        assert!(
            norm(sub(t, gravity_moment)) < 0.01 * scale,
            "{m:?}: moment on the clamp {t:?} N·m, the weight's {gravity_moment:?} N·m"
        );
        // Nearly straight, the weight's moment is about w·L²/2, about the y axis.
        assert!(
            (t[1] - scale).abs() < 0.05 * scale,
            "{m:?}: moment {:.6} N·m, w·L²/2 = {scale:.6} N·m",
            t[1]
        );
    }
}

/// A DLO hanging straight down from a gripper that holds its last two nodes, as the world's
/// gripper does.
fn hanging(material: Material, top: Vec3) -> Rod {
    let p = DloParams::of(material);
    let mut rod = Rod::straight(p, settings(30), top, [0.0, 0.0, -1.0]);
    // Rod::straight runs from `top` down; the gripper holds nodes 0 and 1 here.
    for i in 0..2 {
        let at = rod.nodes()[i];
        rod.pin(i, Some(at));
    }
    rod
}

#[test]
fn a_hanging_dlo_weighs_on_the_gripper_what_it_weighs_and_turns_it_nowhere() {
    for m in Material::ALL {
        let mut rod = hanging(m, [0.1, 0.2, 1.0]);
        for _ in 0..(2.0 / H) as usize {
            rod.step(H, &FreeSpace);
        }
        let p = rod.params();
        let weight = p.linear_density * p.length * GRAVITY;
        let (f, t) = on_the_pins(&rod, rod.nodes()[0]);
        assert!(
            (f[2] + weight).abs() < 0.002 * weight && f[0].abs().max(f[1].abs()) < 1e-6,
            "{m:?}: force {f:?} N, weight {weight:.5} N"
        );
        assert!(
            norm(t) < 1e-6 * weight,
            "{m:?}: a straight hanging DLO turns the gripper by {t:?} N·m"
        );
    }
}

#[test]
fn lifting_a_hanging_dlo_faster_and_faster_weighs_its_weight_and_its_inertia() {
    let accel = 2.0;
    let mut rod = hanging(Material::ThickAcrylic, [0.0, 0.0, 1.0]);
    for _ in 0..(2.0 / H) as usize {
        rod.step(H, &FreeSpace);
    }
    let start: Vec<Vec3> = rod.nodes()[..2].to_vec();
    let steps = (0.6 / H) as usize;
    let mut mean = 0.0;
    let mut counted = 0;
    for k in 1..=steps {
        let t = k as f64 * H;
        let rise = 0.5 * accel * t * t;
        for (i, s) in start.iter().enumerate() {
            rod.pin(i, Some([s[0], s[1], s[2] + rise]));
        }
        rod.step(H, &FreeSpace);
        if t > 0.4 {
            mean += on_the_pins(&rod, rod.nodes()[0]).0[2];
            counted += 1;
        }
    }
    mean /= counted as f64;
    let p = rod.params();
    let mass = p.linear_density * p.length;
    let expected = -mass * (GRAVITY + accel);
    assert!(
        (mean - expected).abs() < 0.02 * expected.abs(),
        "accelerated up at {accel} m/s²: {mean:.5} N on the gripper, m·(g + a) = {expected:.5} N"
    );
}

#[test]
fn a_stretched_dlo_pulls_both_ends_towards_each_other_with_its_tension() {
    let mut p = DloParams::of(Material::Cotton);
    p.length = 0.5;
    let s = RodSettings {
        gravity: false,
        ..settings(20)
    };
    let mut rod = Rod::straight(p, s, [0.0; 3], [1.0, 0.0, 0.0]);
    let n = rod.nodes().len();
    let strain = 0.002;
    rod.pin(0, Some([0.0; 3]));
    rod.pin(n - 1, Some([p.length * (1.0 + strain), 0.0, 0.0]));
    for _ in 0..(1.0 / H) as usize {
        rod.step(H, &FreeSpace);
    }
    let tension = p.stretch_stiffness * strain;
    let (a, b) = (rod.pin_forces()[0], rod.pin_forces()[n - 1]);
    assert!(
        (a[0] - tension).abs() < 0.02 * tension && (b[0] + tension).abs() < 0.02 * tension,
        "held {strain} beyond its length: {a:?} and {b:?} N on the ends, EA·strain {tension:.3} N"
    );
    assert!(rod.pin_forces()[1..n - 1].iter().all(|f| *f == [0.0; 3]));
}

#[test]
fn the_gripper_bears_part_of_a_limp_dlo_and_nothing_once_it_lets_go() {
    for task in Task::ALL {
        for material in Material::ALL {
            let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
            let s =
                EpisodeStart::find(task, material, 0, [0.0, 0.0, 0.15], home).expect("reachable");
            let mut world = World::new(task, material, 0, s.tcp, s.tool_z);
            for _ in 0..50 {
                world.step(s.tcp, s.tool_z, true);
            }
            let p = world.rod().params();
            let weight = p.linear_density * p.length * GRAVITY;
            let w = world.grip_wrench().expect("held");
            assert!(
                w.iter().all(|x| x.is_finite()),
                "{task:?}, {material:?}: {w:?}"
            );
            // A limp DLO hangs from the gripper: it pulls down by part of its weight (the rest
            // lies on the board). A stiff one may push the gripper up instead (its span is an
            // arch from the board).
            if material == Material::Cotton {
                assert!(
                    w[2] < 0.0 && -w[2] < weight,
                    "{task:?}: the gripper holds {w:?}, the whole rope weighs {weight:.4} N"
                );
            }
            world.step(s.tcp, s.tool_z, false);
            assert_eq!(
                world.grip_wrench(),
                None,
                "{task:?}, {material:?}: released"
            );
        }
    }
}
