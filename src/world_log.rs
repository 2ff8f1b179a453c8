//! The simulated DLO world into the recording: its board and groove once, the DLO's shape at
//! 10 Hz, and each thing the world noticed (over-tension, release, the verdict) as it happens. The
//! world is read under the simulator's lock for the time it takes to copy 56 nodes.

use dlo_config::{Config, Material, Task};
use sim::dlo::{World, WorldEvent};
use sim::expert_episode::EpisodeRecord;
use viz::{DloSample, MeshRecord, WorldNote, WorldSetup};

use crate::recording::Recording;

/// How often the DLO's shape is recorded.
pub const DLO_PERIOD: std::time::Duration = std::time::Duration::from_millis(100);

/// What has been recorded of the world so far.
#[derive(Debug, Default)]
pub struct WorldLog {
    setup_done: bool,
    events_logged: usize,
}

/// The board's top (the outline the cameras draw, board frame, m) as two triangles.
fn board_mesh(w: &World) -> MeshRecord {
    let b = w.board();
    MeshRecord {
        vertices: sim::scene::BOARD_OUTLINE
            .iter()
            .map(|c| b.to_base([c[0], c[1], 0.0]).map(|v| v as f32))
            .collect(),
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        colour: sim::scene::BOARD_COLOUR,
    }
}

/// The groove's outline on the board's top: a strip of its width along the centreline, just
/// above the top so that it shows.
fn groove_mesh(w: &World) -> MeshRecord {
    let b = w.board();
    let line = &b.centreline;
    let half = b.profile.half_width;
    let n = line.points().len();
    let mut vertices = Vec::with_capacity(2 * n);
    for k in 0..n {
        let s = line.length() * k as f64 / (n - 1) as f64;
        let (p, t) = line.at(s);
        for side in [1.0, -1.0] {
            let q = [p[0] - side * half * t[1], p[1] + side * half * t[0], 0.0005];
            vertices.push(b.to_base(q).map(|v| v as f32));
        }
    }
    let triangles = (0..n as u32 - 1)
        .flat_map(|k| {
            [
                [2 * k, 2 * k + 1, 2 * k + 2],
                [2 * k + 1, 2 * k + 3, 2 * k + 2],
            ]
        })
        .collect();
    MeshRecord {
        vertices,
        triangles,
        colour: sim::scene::GROOVE_COLOUR,
    }
}

/// The world as placed, for a recording.
pub fn setup(world: &World) -> WorldSetup {
    WorldSetup {
        board: board_mesh(world),
        groove: groove_mesh(world),
        description: format!(
            "{} on the {} board",
            world.material().name(),
            world.task().name()
        ),
    }
}

/// The DLO through `nodes` at robot time `t`.
pub fn dlo_sample(world: &World, t: f64, nodes: &[sim::dlo::Vec3]) -> DloSample {
    DloSample {
        t,
        nodes: nodes.iter().map(|p| p.map(|v| v as f32)).collect(),
        radius: world.rod().params().radius() as f32,
        colour: sim::scene::DLO_COLOUR,
    }
}

/// Something the world noticed, on the robot clock (`t0`: the robot time the world's clock
/// started at).
pub fn note_at(e: &WorldEvent, t0: f64) -> WorldNote {
    let mut n = note(e);
    n.t += t0;
    n
}

fn note(e: &WorldEvent) -> WorldNote {
    match e {
        WorldEvent::OverTension { t, strain, tension } => WorldNote {
            t: *t,
            kind: "over_tension",
            text: format!(
                "pulled {:.1} % longer than it is ({tension:.1} N)",
                strain * 100.0
            ),
            verdict: None,
        },
        WorldEvent::Released { t } => WorldNote {
            t: *t,
            kind: "released",
            text: "the fingers opened: the DLO is free".into(),
            verdict: None,
        },
        WorldEvent::Judged { t, verdict } => WorldNote {
            t: *t,
            kind: "judged",
            text: verdict.to_string(),
            verdict: Some((verdict.success, verdict.inside_fraction)),
        },
    }
}

impl WorldLog {
    /// Records what is new in `world` at robot time `t` (world time runs from the placement;
    /// `t0` is the robot time it was placed at).
    pub fn record(&mut self, world: &World, t0: f64, rec: &mut Recording) {
        if !self.setup_done {
            rec.world_setup(&setup(world));
            self.setup_done = true;
        }
        rec.dlo(&dlo_sample(world, t0 + world.time(), world.rod().nodes()));
        for e in &world.events()[self.events_logged..] {
            rec.world_note(&note_at(e, t0));
        }
        self.events_logged = world.events().len();
    }
}

/// Writes one lock-step episode (`task` with `material`, run with `config`) as a Rerun recording
/// at `path`: the servo's telemetry and events, the board, the DLO at 10 Hz and what the world
/// noticed; `inspect` reads it. Returns the recording's summary line.
pub fn write_episode(
    path: &std::path::Path,
    config: &Config,
    task: Task,
    material: Material,
    r: &EpisodeRecord,
) -> Result<String, String> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| {
            format!(
                "cannot create the recording directory {}: {e}",
                dir.display()
            )
        })?;
    }
    let mut config = config.clone();
    config.worker.task = task;
    let mut rec = Recording::to_file(path, &config, Some(material))?;
    rec.world_setup(&setup(&r.world));
    for t in &r.telemetry {
        rec.tick(t);
    }
    for e in &r.events {
        rec.event(e);
    }
    for (t, nodes) in &r.dlo {
        rec.dlo(&dlo_sample(&r.world, *t, nodes));
    }
    for e in r.world.events() {
        rec.world_note(&note_at(e, r.world_t0));
    }
    Ok(rec.finish())
}
