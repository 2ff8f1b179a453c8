//! Writes what the simulated cameras see at the start of each task (the silicone tube, seed 4):
//! `docs/images/view_{C,SV,SH}_{front,hand}.png`, 160×120, as `docs/dlo_world.md` shows them.
//!
//! `cargo run -p sim --example render_views [OUT_DIR]`

use dlo_config::{Material, Task};
use sim::dlo::world::{InitialState, World};
use sim::scene::SceneRenderer;

fn main() {
    let out = std::env::args().nth(1).unwrap_or("docs/images".into());
    std::fs::create_dir_all(&out).expect("output directory");
    let tool = [0.0, 0.0, 0.15];
    let kin = rt_core::kinematics::Ur5eKinematics::new(tool);
    let cam = SceneRenderer::new(tool);
    for task in Task::ALL {
        let start = InitialState::draw(task, 0.55, 4).start_tcp(task);
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let q = sim::ik::tool_down(&kin, home, start).expect("the start is reachable");
        let z = kin.link_frames(&q)[5].rotation * nalgebra::Vector3::z();
        let world = World::new(task, Material::Silicone, 4, start, [z.x, z.y, z.z]);
        for (which, name) in cam.cameras().iter().enumerate() {
            let f = cam.render(which, &q, 1.0, Some(&world));
            let path = format!("{out}/view_{}_{name}.png", task.name());
            let file = std::fs::File::create(&path).expect("create the picture");
            let mut enc = png::Encoder::new(
                std::io::BufWriter::new(file),
                f.width as u32,
                f.height as u32,
            );
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header()
                .and_then(|mut w| w.write_image_data(&f.rgb))
                .expect("write the picture");
            println!("{path}");
        }
    }
}
