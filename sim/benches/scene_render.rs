//! One observation of the simulated cameras: both views (`front`, `hand`) rendered at the sensors' 640×480
//! with the DLO world of each task on the table, as the worker's camera source does per capture
//! (the world copied out of the simulator's state once, then both views), and the same with
//! their depth maps (what `collect --depth` renders). Reported, never asserted (BENCHMARKS.md).

use criterion::{Criterion, criterion_group, criterion_main};
use dlo_config::{Material, Task};
use sim::dlo::world::{EpisodeStart, World};
use sim::scene::SceneRenderer;

fn scene_render(c: &mut Criterion) {
    let tool = [0.0, 0.0, 0.15];
    let cam = SceneRenderer::new(tool);
    for task in Task::ALL {
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let s = EpisodeStart::find(task, Material::Cotton, 4, tool, home).expect("reachable");
        let (q, world) = (s.q, World::new(task, Material::Cotton, 4, s.tcp, s.tool_z));
        c.bench_function(&format!("both cameras, {} world", task.name()), |b| {
            b.iter(|| {
                let w = world.clone();
                let a = cam.render(0, &q, 1.0, Some(&w));
                let h = cam.render(1, &q, 1.0, Some(&w));
                (a.rgb.len(), h.rgb.len())
            })
        });
        c.bench_function(
            &format!("both cameras with depth, {} world", task.name()),
            |b| {
                b.iter(|| {
                    let w = world.clone();
                    let a = cam.render_with_depth(0, &q, 1.0, Some(&w));
                    let h = cam.render_with_depth(1, &q, 1.0, Some(&w));
                    (a.1.metres.len(), h.1.metres.len())
                })
            },
        );
    }
}

criterion_group!(benches, scene_render);
criterion_main!(benches);
