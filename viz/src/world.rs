//! The DLO world in a recording: the board and its groove as meshes (once), the DLO as a line
//! strip of its radius (10 Hz), and what the world noticed (over-tension, release, the verdict)
//! as text entries with their kind. The records are plain data: the binary fills them from the
//! simulator, so that this crate knows nothing of it.

use rerun::components::{Scalar, Text};
use rerun::{AnyValues, AsComponents, Color, LineStrips3D, Mesh3D, TextLog};

use crate::logger::RolloutLogger;
use crate::sink::VizError;

/// A triangle mesh, base frame, m.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshRecord {
    /// Vertex positions.
    pub vertices: Vec<[f32; 3]>,
    /// Vertex indices, three per triangle.
    pub triangles: Vec<[u32; 3]>,
    /// Its colour.
    pub colour: [u8; 3],
}

/// The world as placed.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSetup {
    /// The board's top.
    pub board: MeshRecord,
    /// The groove's outline on the board's top.
    pub groove: MeshRecord,
    /// Task, material and seed, in words.
    pub description: String,
}

/// The DLO at one moment.
#[derive(Debug, Clone, PartialEq)]
pub struct DloSample {
    /// Robot time, s.
    pub t: f64,
    /// Its nodes from the fixed end, base frame, m.
    pub nodes: Vec<[f32; 3]>,
    /// Its radius, m.
    pub radius: f32,
    /// Its colour.
    pub colour: [u8; 3],
}

/// Something the world noticed.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldNote {
    /// Robot time, s.
    pub t: f64,
    /// `over_tension`, `released` or `judged`.
    pub kind: &'static str,
    /// In words.
    pub text: String,
    /// For a verdict: success and the share of the DLO inside the groove.
    pub verdict: Option<(bool, f64)>,
}

fn rerun_err(e: impl std::fmt::Display) -> VizError {
    VizError::Rerun(e.to_string())
}

fn mesh(m: &MeshRecord) -> Mesh3D {
    Mesh3D::new(m.vertices.iter().copied())
        .with_triangle_indices(m.triangles.iter().copied())
        .with_albedo_factor(rerun::datatypes::Rgba32::from_rgb(
            m.colour[0],
            m.colour[1],
            m.colour[2],
        ))
}

impl RolloutLogger {
    /// Logs the world as placed (static).
    pub fn world_setup(&mut self, w: &WorldSetup) -> Result<(), VizError> {
        self.rec
            .log_static("world/board", &mesh(&w.board))
            .map_err(rerun_err)?;
        self.rec
            .log_static("world/groove", &mesh(&w.groove))
            .map_err(rerun_err)?;
        self.rec
            .log_static("world/info", &TextLog::new(w.description.clone()))
            .map_err(rerun_err)
    }

    /// Logs the DLO's shape.
    pub fn dlo(&mut self, d: &DloSample) -> Result<(), VizError> {
        self.rec.set_duration_secs("robot_time", d.t);
        self.rec
            .log(
                "world/dlo",
                &LineStrips3D::new([d.nodes.iter().copied()])
                    .with_radii([d.radius])
                    .with_colors([Color::from_rgb(d.colour[0], d.colour[1], d.colour[2])]),
            )
            .map_err(rerun_err)
    }

    /// Logs something the world noticed.
    pub fn world_note(&mut self, n: &WorldNote) -> Result<(), VizError> {
        self.rec.set_duration_secs("robot_time", n.t);
        let level = match (n.kind, n.verdict) {
            ("over_tension", _) => "WARN",
            (_, Some((false, _))) => "WARN",
            _ => "INFO",
        };
        let mut values = AnyValues::default().with_component::<Text>("kind", [n.kind]);
        if let Some((success, inside)) = n.verdict {
            values = values
                .with_component::<Scalar>("success", [f64::from(u8::from(success))])
                .with_component::<Scalar>("inside_fraction", [inside]);
        }
        let entry = TextLog::new(n.text.clone()).with_level(level);
        self.rec
            .log(
                "world/events",
                &[&entry as &dyn AsComponents, &values as &dyn AsComponents],
            )
            .map_err(rerun_err)
    }
}
