//! The simulated scene's cameras: every pixel follows the simulated state.

use sim::scene::SceneRenderer;

const POSE: [f64; 6] = [0.0, -1.4, 1.6, -1.8, -1.57, 0.0];

#[test]
fn the_simulated_cameras_follow_the_arm() {
    let cam = SceneRenderer::new([0.0, 0.0, 0.15]);
    let a = cam.render(0, &POSE, 0.0, None);
    assert_eq!((a.width, a.height, a.rgb.len()), (640, 480, 640 * 480 * 3));
    let mut moved = POSE;
    moved[0] += 0.5;
    let b = cam.render(0, &moved, 0.0, None);
    let changed = a
        .rgb
        .chunks(3)
        .zip(b.rgb.chunks(3))
        .filter(|(x, y)| x != y)
        .count();
    assert!(changed > 3200, "front view: {changed} pixels changed");
    let h1 = cam.render(1, &POSE, 0.0, None);
    let h2 = cam.render(1, &moved, 0.0, None);
    assert_ne!(h1.rgb, h2.rgb, "the wrist camera moves with the arm");
    assert_ne!(h1.rgb, a.rgb);
    let closed = cam.render(1, &POSE, 1.0, None);
    assert_ne!(closed.rgb, h1.rgb, "the fingers follow the gripper");
    // More than two colours: table, board, groove, arm all visible from the front.
    let mut colours: Vec<&[u8]> = a.rgb.chunks(3).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() >= 5, "{} colours", colours.len());
}

#[test]
fn the_dlo_is_visible_in_both_views_for_every_task() {
    use dlo_config::{Material, Task};
    use sim::dlo::world::{EpisodeStart, World};
    use sim::scene::DLO_COLOUR;

    let tool = [0.0, 0.0, 0.15];
    let cam = SceneRenderer::new(tool);
    for task in Task::ALL {
        for m in [Material::Silicone, Material::ThinAcrylic] {
            let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
            let s = EpisodeStart::find(task, m, 4, tool, home).expect("the start is reachable");
            let (q, world) = (s.q, World::new(task, m, 4, s.tcp, s.tool_z));
            for which in 0..2 {
                let f = cam.render(which, &q, 1.0, Some(&world));
                let dlo = f.rgb.chunks(3).filter(|p| *p == DLO_COLOUR).count();
                // At the sensor's 640×480 (the pipeline's 160×120 is ml_worker's test).
                assert!(
                    dlo >= 240,
                    "{task:?} {m:?} camera {which}: {dlo} DLO pixels at 640×480"
                );
            }
        }
    }
}
