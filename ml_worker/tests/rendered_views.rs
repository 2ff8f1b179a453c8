//! The simulated cameras as the policy sees them: rendered at the sensors' 640×480, brought to
//! 160×120 by the pipeline's own resize (the one real camera frames take), the DLO visible in
//! both views for every task.

use dlo_config::{Material, Task};
use ml_worker::image::RgbImage;
use sim::dlo::world::{EpisodeStart, World};
use sim::scene::{BOARD_COLOUR, SceneRenderer};

/// Pixels where the DLO changes the picture by at least `levels` (summed over the channels):
/// the same scene drawn with the DLO in its colour and in the board's.
fn dlo_pixels(with: &RgbImage, without: &RgbImage, levels: i32) -> usize {
    with.data
        .chunks(3)
        .zip(without.data.chunks(3))
        .filter(|(a, b)| {
            (0..3)
                .map(|c| (a[c] as i32 - b[c] as i32).abs())
                .sum::<i32>()
                >= levels
        })
        .count()
}

#[test]
fn the_dlo_is_visible_in_both_views_at_the_policys_160_by_120() {
    let tool = [0.0, 0.0, 0.15];
    let cam = SceneRenderer::new(tool);
    assert_eq!(cam.size(), (640, 480));
    let hidden = SceneRenderer::new(tool).with_dlo_colour(BOARD_COLOUR);
    for task in Task::ALL {
        for m in [Material::Silicone, Material::ThinAcrylic] {
            let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
            let s = EpisodeStart::find(task, m, 4, tool, home).expect("the start is reachable");
            let world = World::new(task, m, 4, s.tcp, s.tool_z);
            for which in 0..2 {
                let view = |r: &SceneRenderer| {
                    let f = r.render(which, &s.q, 1.0, Some(&world));
                    RgbImage::new(f.width, f.height, f.rgb)
                        .expect("a whole frame")
                        .resize_linear(160, 120)
                };
                let dlo = dlo_pixels(&view(&cam), &view(&hidden), 30);
                assert!(
                    dlo >= 10,
                    "{task:?} {m:?} camera {which}: {dlo} DLO pixels at 160×120"
                );
            }
        }
    }
}
