//! The simulated scene's cameras: every pixel follows the simulated state.

use sim::scene::SceneRenderer;

const POSE: [f64; 6] = [0.0, -1.4, 1.6, -1.8, -1.57, 0.0];

#[test]
fn the_simulated_cameras_follow_the_arm() {
    let cam = SceneRenderer::new([0.0, 0.0, 0.15]);
    let a = cam.render(0, &POSE, 0.0);
    assert_eq!((a.width, a.height, a.rgb.len()), (160, 120, 160 * 120 * 3));
    let mut moved = POSE;
    moved[0] += 0.5;
    let b = cam.render(0, &moved, 0.0);
    let changed = a
        .rgb
        .chunks(3)
        .zip(b.rgb.chunks(3))
        .filter(|(x, y)| x != y)
        .count();
    assert!(changed > 200, "front view: {changed} pixels changed");
    let h1 = cam.render(1, &POSE, 0.0);
    let h2 = cam.render(1, &moved, 0.0);
    assert_ne!(h1.rgb, h2.rgb, "the wrist camera moves with the arm");
    assert_ne!(h1.rgb, a.rgb);
    let closed = cam.render(1, &POSE, 1.0);
    assert_ne!(closed.rgb, h1.rgb, "the fingers follow the gripper");
    // More than two colours: table, board, groove, arm all visible from the front.
    let mut colours: Vec<&[u8]> = a.rgb.chunks(3).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() >= 5, "{} colours", colours.len());
}
