//! What a checkpoint's low-dimensional inputs and its actions are on the robot: which values of
//! a state input are the joints, the gripper, the material probabilities and the task one-hot,
//! and in which units the checkpoint sees the gripper.
//!
//! Trainers record this differently: RoboManipBaselines concatenates its `state/keys`
//! (`measured_joint_pos` is six joints and the gripper; a material- and task-conditioned run adds
//! its own keys to the same `state`), LeRobot has one `observation.state` and an optional
//! `observation.environment_state`, and RoboManipBaselines' UR5e environments give the gripper in
//! Robotiq register units (0 open to 255 closed) where this runtime uses a fraction of the stroke.
//! The mapping is read from the checkpoint where it says, detected from widths and statistics
//! where it does not, overridden by `[worker] state_layout` / `gripper_units`, and printed at
//! start-up. Everything inside the runtime (servo, chunks, gripper link) stays in fractions.

use dlo_config::{GripperUnits, StatePart};

use crate::normalize::Normalizer;

/// Robotiq register value of a closed gripper (the 2F-85's `POS` register, 0 = open).
pub const REGISTER_CLOSED: f64 = 255.0;

/// A gripper column whose statistics reach above this is in register units: a fraction never
/// exceeds 1, and a register column that never exceeds 1.5 would mean a gripper that never moved
/// past 0.6 % of its stroke.
pub const REGISTER_DETECT_ABOVE: f64 = 1.5;

/// The mapping a run configures over what a checkpoint says (`[worker] state_layout`,
/// `gripper_units`); the default detects both.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InputOptions {
    /// The state input's parts, in order; empty: detected.
    pub state_layout: Vec<StatePart>,
    /// The gripper units; `Auto`: from the action statistics.
    pub gripper_units: GripperUnits,
}

impl InputOptions {
    /// The options of a `[worker]` table.
    pub fn from_config(worker: &dlo_config::WorkerConfig) -> Self {
        Self {
            state_layout: worker.state_layout.clone(),
            gripper_units: worker.gripper_units,
        }
    }
}

/// The parts of one state input, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StateLayout {
    /// The parts.
    pub parts: Vec<StatePart>,
    /// How the layout was decided (printed at start-up).
    pub origin: String,
}

impl StateLayout {
    /// A layout decided by `origin`.
    pub fn new(parts: Vec<StatePart>, origin: impl Into<String>) -> Self {
        Self {
            parts,
            origin: origin.into(),
        }
    }

    /// Values in the input.
    pub fn width(&self) -> usize {
        self.parts.iter().map(|p| p.width()).sum()
    }

    /// Whether `part` is in it.
    pub fn has(&self, part: StatePart) -> bool {
        self.parts.contains(&part)
    }

    /// Offset of `part` in the input, if present.
    pub fn offset(&self, part: StatePart) -> Option<usize> {
        let mut at = 0;
        for p in &self.parts {
            if *p == part {
                return Some(at);
            }
            at += p.width();
        }
        None
    }

    /// `joints 6 + gripper 1 + material 4 + task 3`.
    pub fn describe(&self) -> String {
        self.parts
            .iter()
            .map(|p| format!("{} {}", p.name(), p.width()))
            .collect::<Vec<_>>()
            .join(" + ")
    }

    /// The layout of a state input of `dim` values that names no parts: the widths that have
    /// exactly one reading (joints first, then gripper, material, task, each at most once).
    /// `Err` says which readings a width has, or that it has none.
    pub fn detect(dim: usize) -> Result<Self, String> {
        let readings: Vec<Vec<StatePart>> = (0..8u8)
            .map(|mask| {
                let mut parts = vec![StatePart::Joints];
                for (bit, p) in [StatePart::Gripper, StatePart::Material, StatePart::Task]
                    .into_iter()
                    .enumerate()
                {
                    if mask & (1 << bit) != 0 {
                        parts.push(p);
                    }
                }
                parts
            })
            .filter(|parts| parts.iter().map(|p| p.width()).sum::<usize>() == dim)
            .collect();
        let say = |parts: &[StatePart]| StateLayout::new(parts.to_vec(), "").describe();
        match readings.as_slice() {
            [one] => Ok(Self::new(
                one.clone(),
                format!("detected from its width {dim}"),
            )),
            [] => Err(format!(
                "{dim} values are no combination of joints 6, gripper 1, material 4 and task 3"
            )),
            many => Err(format!(
                "{dim} values could be {}",
                many.iter().map(|p| say(p)).collect::<Vec<_>>().join(" or ")
            )),
        }
    }

    /// The layout of a conditioning-only input (LeRobot's `observation.environment_state`) of
    /// `dim` values: material 4, task 3, or both (7).
    pub fn detect_conditioning(dim: usize) -> Result<Self, String> {
        let parts = match dim {
            4 => vec![StatePart::Material],
            3 => vec![StatePart::Task],
            7 => vec![StatePart::Material, StatePart::Task],
            _ => {
                return Err(format!(
                    "{dim} values are none of material 4, task 3, material 4 + task 3"
                ));
            }
        };
        Ok(Self::new(parts, format!("detected from its width {dim}")))
    }

    /// The layout a trainer recorded as the state's keys, in order (RoboManipBaselines'
    /// `state/keys`): `measured_joint_pos` / `command_joint_pos` are the six joints and the
    /// gripper, `*_gripper_joint_pos` the gripper, `material*` the material probabilities,
    /// `task*` the task one-hot. A key this runtime cannot supply is refused by name.
    pub fn from_keys(keys: &[String]) -> Result<Self, String> {
        let mut parts = Vec::new();
        for key in keys {
            let k = key.as_str();
            if k.ends_with("gripper_joint_pos") {
                parts.push(StatePart::Gripper);
            } else if k == "measured_joint_pos" || k == "command_joint_pos" {
                parts.extend([StatePart::Joints, StatePart::Gripper]);
            } else if k.starts_with("material") {
                parts.push(StatePart::Material);
            } else if k.starts_with("task") {
                parts.push(StatePart::Task);
            } else {
                return Err(format!(
                    "state key `{k}` is not one this runtime supplies (measured_joint_pos, \
                     measured_gripper_joint_pos, material…, task…)"
                ));
            }
        }
        Ok(Self::new(
            parts,
            format!("from the recorded state keys {keys:?}"),
        ))
    }

    /// The layout configured in `[worker] state_layout`.
    pub fn configured(parts: &[StatePart]) -> Self {
        Self::new(parts.to_vec(), "from worker.state_layout")
    }
}

/// The gripper units a checkpoint uses, resolved (never `auto`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripperScale {
    /// A fraction of the stroke, 0 open to 1 closed (the runtime's own unit).
    Fraction,
    /// Robotiq register units, 0 open to 255 closed.
    Register,
}

impl GripperScale {
    /// A gripper position given as a fraction of the stroke, in the checkpoint's units.
    pub fn from_fraction(self, fraction: f64) -> f64 {
        match self {
            Self::Fraction => fraction,
            Self::Register => fraction * REGISTER_CLOSED,
        }
    }

    /// A gripper position in the checkpoint's units, as a fraction of the stroke.
    pub fn to_fraction(self, value: f64) -> f64 {
        match self {
            Self::Fraction => value,
            Self::Register => value / REGISTER_CLOSED,
        }
    }

    /// `fraction (0–1)` / `Robotiq register (0–255)`.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Fraction => "fraction of the stroke (0 open – 1 closed)",
            Self::Register => "Robotiq register units (0 open – 255 closed)",
        }
    }

    /// The units `configured` says, or for `auto` the ones the statistics of the gripper column
    /// show (`norm` at `index`; a checkpoint without statistics there is taken as fractions).
    /// Also returns how they were decided.
    pub fn resolve(
        configured: GripperUnits,
        norm: &Normalizer,
        index: Option<usize>,
    ) -> (Self, String) {
        match configured {
            GripperUnits::Fraction => (Self::Fraction, "from worker.gripper_units".into()),
            GripperUnits::Register => (Self::Register, "from worker.gripper_units".into()),
            GripperUnits::Auto => match index.and_then(|i| norm.typical_high(i)) {
                Some(high) if high > REGISTER_DETECT_ABOVE => (
                    Self::Register,
                    format!("detected: the action's gripper statistics reach {high:.1}"),
                ),
                Some(high) => (
                    Self::Fraction,
                    format!("detected: the action's gripper statistics reach {high:.3}"),
                ),
                None => (
                    Self::Fraction,
                    "no gripper statistics: taken as fractions".into(),
                ),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use StatePart::*;

    #[test]
    fn widths_with_one_reading_are_detected_and_ambiguous_ones_named() {
        assert_eq!(StateLayout::detect(7).unwrap().parts, [Joints, Gripper]);
        assert_eq!(
            StateLayout::detect(14).unwrap().parts,
            [Joints, Gripper, Material, Task]
        );
        assert_eq!(
            StateLayout::detect(11).unwrap().parts,
            [Joints, Gripper, Material]
        );
        assert_eq!(StateLayout::detect(6).unwrap().parts, [Joints]);
        let e = StateLayout::detect(10).unwrap_err();
        assert!(
            e.contains("joints 6 + gripper 1 + task 3") && e.contains("joints 6 + material 4"),
            "{e}"
        );
        assert!(
            StateLayout::detect(5)
                .unwrap_err()
                .contains("no combination")
        );
    }

    #[test]
    fn recorded_keys_give_the_layout_and_foreign_keys_are_refused() {
        let keys = |k: &[&str]| k.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let l = StateLayout::from_keys(&keys(&["measured_joint_pos", "material", "task"])).unwrap();
        assert_eq!(l.parts, [Joints, Gripper, Material, Task]);
        assert_eq!(l.width(), 14);
        assert_eq!(l.offset(Material), Some(7));
        assert_eq!(l.offset(Task), Some(11));
        let e = StateLayout::from_keys(&keys(&["measured_eef_pose"])).unwrap_err();
        assert!(e.contains("measured_eef_pose"), "{e}");
    }

    #[test]
    fn gripper_units_convert_both_ways_and_are_detected_from_statistics() {
        assert_eq!(GripperScale::Register.from_fraction(1.0), 255.0);
        assert_eq!(GripperScale::Register.to_fraction(127.5), 0.5);
        assert_eq!(GripperScale::Fraction.from_fraction(0.25), 0.25);
        let register = Normalizer::limits(vec![0.0; 7], vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 255.0]);
        let fraction = Normalizer::limits(vec![0.0; 7], vec![1.0; 7]);
        let auto = GripperUnits::Auto;
        assert_eq!(
            GripperScale::resolve(auto, &register, Some(6)).0,
            GripperScale::Register
        );
        assert_eq!(
            GripperScale::resolve(auto, &fraction, Some(6)).0,
            GripperScale::Fraction
        );
        assert_eq!(
            GripperScale::resolve(GripperUnits::Register, &fraction, Some(6)).0,
            GripperScale::Register,
            "configuration wins"
        );
    }
}
