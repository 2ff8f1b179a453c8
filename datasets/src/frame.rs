//! What one frame of an episode holds, and what an episode is.

use dlo_config::{Material, Task};

/// Width of the state and the action: six joints and the gripper.
pub const STATE_DIM: usize = 7;

/// The names of the state's and the action's elements (the UR5e's joints, then the gripper).
pub const STATE_NAMES: [&str; STATE_DIM] = [
    "shoulder_pan",
    "shoulder_lift",
    "elbow",
    "wrist_1",
    "wrist_2",
    "wrist_3",
    "gripper",
];

/// Width of the wrench: the force and the moment the tool's sensor reads.
pub const WRENCH_DIM: usize = 6;

/// The names of the wrench's elements: force (N), then moment (N·m), in the robot's base
/// frame, the moment about the TCP (RTDE `actual_TCP_force`'s order).
pub const WRENCH_NAMES: [&str; WRENCH_DIM] = ["fx", "fy", "fz", "tx", "ty", "tz"];

/// One camera's image of a frame: RGB, 8 bits per channel, rows top to bottom (HWC).
#[derive(Debug, Clone, Copy)]
pub struct CameraImage<'a> {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `height · width · 3` bytes.
    pub rgb: &'a [u8],
    /// The same view's depth map, if the camera gives one: `height · width` z-depths (the
    /// distance along the optical axis), m, 0 where nothing returned. Only RMB's layouts
    /// record it (the LeRobot writer's features are RGB).
    pub depth: Option<&'a [f32]>,
}

/// One frame: what the robot measured, what the servo commanded, what the cameras saw.
#[derive(Debug, Clone, Copy)]
pub struct FrameData<'a> {
    /// Measured joints (rad) and gripper (0 open … 1 closed).
    pub state: [f64; STATE_DIM],
    /// Commanded joints (rad) and gripper (0 open … 1 closed) at the frame's instant: what the
    /// servo sent after its limits, so the data shows what the robot was told to do.
    pub action: [f64; STATE_DIM],
    /// What the tool's force/torque sensor read ([`WRENCH_NAMES`]): on a UR5e its built-in
    /// sensor, the payload compensated; in the simulated world what the held DLO puts on
    /// the fingers.
    pub wrench: [f64; WRENCH_DIM],
    /// One image per camera, in the dataset's camera order.
    pub images: &'a [CameraImage<'a>],
}

/// What an episode was.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// The task.
    pub task: Task,
    /// The DLO's material (the label the estimator learns).
    pub material: Material,
    /// The seed its start was drawn from (the same seed gives the same start).
    pub seed: u64,
    /// Who acted: `expert`, `spacemouse`, `policy:<checkpoint>`.
    pub source: String,
    /// Whether the success test passed (None: not judged).
    pub success: Option<bool>,
    /// How the simulated world was set beyond task, material and seed (None: a real robot,
    /// or a dataset that did not record it).
    pub sim: Option<SimWorld>,
}

/// The largest share by which `collect --vary` varies a DLO's parameters.
pub const MAX_SIM_VARY: f64 = 0.5;

/// How the simulated world of an episode was set beyond its task, material and seed: with
/// those, what it takes to take the same episode again.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimWorld {
    /// The DLO's parameters were varied by up to this share, drawn from the seed (0: the
    /// material's own).
    pub vary: f64,
    /// The world's optional physics, as the configuration's `[world]` set them.
    pub physics: dlo_config::WorldConfig,
}

impl SimWorld {
    /// In words, as `dataset info` lists it.
    pub fn describe(&self) -> String {
        let on = |b: bool| if b { "on" } else { "off" };
        format!(
            "simulated, parameters varied by up to {} %, self-contact {}, plastic set {}",
            // A share such as 0.07 is 7.000000000000001 % in floats.
            (self.vary * 1e5).round() / 1e3,
            on(self.physics.self_contact),
            on(self.physics.plastic_set)
        )
    }

    /// What a reader should refuse: a variation outside what `collect --vary` takes.
    pub fn problem(&self) -> Option<String> {
        (!(0.0..=MAX_SIM_VARY).contains(&self.vary)).then(|| {
            format!(
                "sim_vary {} is not a share from 0 to {MAX_SIM_VARY} (how far the DLO's \
                 parameters were varied)",
                self.vary
            )
        })
    }
}

impl EpisodeMeta {
    /// The task string LeRobot stores with every frame (`task_index` points at it).
    pub fn task_string(&self) -> String {
        task_string(self.task, self.material)
    }
}

/// The task string of `task` with `material`: what a language-conditioned trainer reads, naming
/// both labels so that one string identifies one cell.
pub fn task_string(task: Task, material: Material) -> String {
    let groove = match task {
        Task::C => "crank groove (C)",
        Task::SV => "S groove, starting vertical (SV)",
        Task::SH => "S groove, starting horizontal (SH)",
    };
    format!("lay the {} into the {groove}", material_words(material))
}

fn material_words(m: Material) -> &'static str {
    match m {
        Material::Silicone => "silicone tube",
        Material::ThickAcrylic => "thick acrylic cord",
        Material::ThinAcrylic => "thin acrylic cord",
        Material::Cotton => "cotton rope",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_cell_has_its_own_task_string() {
        let mut all: Vec<String> = Task::ALL
            .iter()
            .flat_map(|&t| Material::ALL.iter().map(move |&m| task_string(t, m)))
            .collect();
        let n = all.len();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), n);
        assert_eq!(
            task_string(Task::SV, Material::Cotton),
            "lay the cotton rope into the S groove, starting vertical (SV)"
        );
    }
}
