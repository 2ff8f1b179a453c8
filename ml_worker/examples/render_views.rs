//! Writes what the policy sees of the simulated cameras at the start of each task (the silicone
//! tube, seed 4): rendered at the sensors' 640×480, resized to 160×120 by the pipeline's own
//! resize, `docs/images/view_{C,SV,SH}_{front,hand}.png`, and their depth maps at 160×120
//! (nearest-sampled, grey from near white to far dark over each map's own range, no return
//! black), `docs/images/depth_{C,SV,SH}_{front,hand}.png`, as `docs/dlo_world.md` shows them.
//!
//! `cargo run -p ml_worker --release --example render_views [OUT_DIR]`

use dlo_config::{Material, Task};
use sim::dlo::world::{EpisodeStart, World};
use sim::scene::SceneRenderer;

fn main() {
    let out = std::env::args().nth(1).unwrap_or("docs/images".into());
    std::fs::create_dir_all(&out).expect("output directory");
    let tool = [0.0, 0.0, 0.15];
    let cam = SceneRenderer::new(tool);
    for task in Task::ALL {
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let s = EpisodeStart::find(task, Material::Silicone, 4, tool, home).expect("reachable");
        let (q, world) = (
            s.q,
            World::new(task, Material::Silicone, 4, s.tcp, s.tool_z),
        );
        for (which, name) in cam.cameras().iter().enumerate() {
            let (f, depth) = cam.render_with_depth(which, &q, 1.0, Some(&world));
            let f = ml_worker::image::RgbImage::new(f.width, f.height, f.rgb)
                .expect("a whole frame")
                .resize_linear(160, 120);
            let path = format!("{out}/view_{}_{name}.png", task.name());
            write_png(&path, f.width, f.height, png::ColorType::Rgb, &f.data);
            println!("{path}");
            let d = depth.resize_nearest(160, 120);
            let hits = d.metres.iter().copied().filter(|&z| z > 0.0);
            let (near, far) = hits.fold((f32::INFINITY, 0.0f32), |(a, b), z| (a.min(z), b.max(z)));
            let grey: Vec<u8> = d
                .metres
                .iter()
                .map(|&z| {
                    if z > 0.0 {
                        (255.0 - 215.0 * (z - near) / (far - near).max(1e-6)) as u8
                    } else {
                        0
                    }
                })
                .collect();
            let path = format!("{out}/depth_{}_{name}.png", task.name());
            write_png(&path, d.width, d.height, png::ColorType::Grayscale, &grey);
            println!("{path}: {near:.3}–{far:.3} m");
        }
    }
}

/// Writes an 8-bit PNG of `data` (`colour` samples per pixel, rows top to bottom).
fn write_png(path: &str, width: usize, height: usize, colour: png::ColorType, data: &[u8]) {
    let file = std::fs::File::create(path).expect("create the picture");
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
    enc.set_color(colour);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .and_then(|mut w| w.write_image_data(data))
        .expect("write the picture");
}
