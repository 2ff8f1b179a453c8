//! The four DLOs' parameters, from `sim/data/materials.toml` (compiled in; each number's
//! derivation is written beside it there).

use dlo_config::Material;
use serde::Deserialize;

/// Standard gravity, m/s².
pub const GRAVITY: f64 = 9.81;

/// One DLO as the rod model takes it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DloParams {
    /// Outer diameter, m (contact and rendering; the rod itself is a centreline).
    pub diameter: f64,
    /// Length, m.
    pub length: f64,
    /// Mass per length ρA, kg/m.
    pub linear_density: f64,
    /// Bending stiffness EI, N·m².
    pub bending_stiffness: f64,
    /// Stretch stiffness EA, N (the inextensibility constraint's compliance is l/EA).
    pub stretch_stiffness: f64,
    /// Damping ratio of the first bending mode of a 0.2 m cantilever (sets the Rayleigh term).
    pub damping_ratio: f64,
    /// Static friction coefficient on the board.
    pub friction_static: f64,
    /// Kinetic friction coefficient on the board.
    pub friction_kinetic: f64,
    /// How the DLO keeps a bend (plastic set), where it does; the rod applies it only with
    /// [`super::RodSettings::plastic_set`] on.
    #[serde(default)]
    pub plastic: Option<PlasticSet>,
}

/// Plastic set: a bend held beyond the yield creeps into the DLO's rest shape, so that it
/// keeps part of the bend when let go (viscoplastic flow of the rest curvature).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlasticSet {
    /// Curvature beyond its rest curvature (1/m) that the DLO bears without flowing.
    pub yield_curvature: f64,
    /// Time constant of the flow, s: a bend held beyond the yield creeps towards it as
    /// `exp(−t / creep_time)`.
    pub creep_time: f64,
}

/// The four parameter sets as the data file holds them.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialsFile {
    silicone: DloParams,
    thick_acrylic: DloParams,
    thin_acrylic: DloParams,
    cotton: DloParams,
}

/// The data file, as compiled in.
pub const MATERIALS_TOML: &str = include_str!("../../data/materials.toml");

impl DloParams {
    /// The built-in parameters of `m`.
    pub fn of(m: Material) -> Self {
        let f: MaterialsFile =
            toml::from_str(MATERIALS_TOML).expect("sim/data/materials.toml is checked by its test");
        match m {
            Material::Silicone => f.silicone,
            Material::ThickAcrylic => f.thick_acrylic,
            Material::ThinAcrylic => f.thin_acrylic,
            Material::Cotton => f.cotton,
        }
    }

    /// These parameters varied from `seed`: bending stiffness, linear density, damping ratio and
    /// both friction coefficients each scaled by a factor drawn uniformly within ±`spread`
    /// (0.2: ±20 %, a material's spread between samples and the parameters' own uncertainty);
    /// the kinetic coefficient never above the static one. Size and stretch stiffness are kept.
    /// The same seed gives the same variation; `spread` is clamped to 0..0.5.
    pub fn varied(&self, spread: f64, seed: u64) -> Self {
        let spread = if spread.is_finite() {
            spread.clamp(0.0, 0.5)
        } else {
            0.0
        };
        let mut r = super::world::SplitMix(seed ^ 0x005E_ED0F_11A7_E5A1);
        let mut f = || r.uniform(1.0 - spread, 1.0 + spread);
        let mut p = *self;
        p.bending_stiffness *= f();
        p.linear_density *= f();
        p.damping_ratio *= f();
        p.friction_static *= f();
        p.friction_kinetic = (p.friction_kinetic * f()).min(p.friction_static);
        p
    }

    /// Bending length (EI / (ρA·g))^(1/3), m: the length over which gravity and stiffness balance.
    pub fn bending_length(&self) -> f64 {
        (self.bending_stiffness / (self.linear_density * GRAVITY)).cbrt()
    }

    /// Radius, m.
    pub fn radius(&self) -> f64 {
        self.diameter / 2.0
    }

    /// Checks that every value is finite and physical; names the first that is not.
    pub fn check(&self) -> Result<(), String> {
        let positive = [
            ("diameter", self.diameter),
            ("length", self.length),
            ("linear_density", self.linear_density),
            ("bending_stiffness", self.bending_stiffness),
            ("stretch_stiffness", self.stretch_stiffness),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} = {v}: must be a positive number"));
            }
        }
        let non_negative = [
            ("damping_ratio", self.damping_ratio),
            ("friction_static", self.friction_static),
            ("friction_kinetic", self.friction_kinetic),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} = {v}: must be zero or positive"));
            }
        }
        if let Some(set) = self.plastic {
            if !(set.yield_curvature.is_finite() && set.yield_curvature >= 0.0) {
                return Err(format!(
                    "plastic.yield_curvature = {}: must be zero or positive (1/m)",
                    set.yield_curvature
                ));
            }
            if !(set.creep_time.is_finite() && set.creep_time > 0.0) {
                return Err(format!(
                    "plastic.creep_time = {}: must be a positive number of seconds",
                    set.creep_time
                ));
            }
        }
        if self.friction_kinetic > self.friction_static {
            return Err(format!(
                "friction_kinetic = {} exceeds friction_static = {}: sliding never grips more than sticking",
                self.friction_kinetic, self.friction_static
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_data_file_parses_and_every_set_is_physical() {
        for m in Material::ALL {
            let p = DloParams::of(m);
            p.check().unwrap_or_else(|e| panic!("{m:?}: {e}"));
        }
    }

    #[test]
    fn the_four_look_alike_and_bend_differently() {
        let lb: Vec<f64> = Material::ALL
            .iter()
            .map(|m| DloParams::of(*m).bending_length())
            .collect();
        // Silicone, thick acrylic, thin acrylic, cotton: bending lengths of 7.6, 8, 5 and 2.4 cm
        // to the millimetre, and strictly decreasing bending stiffness.
        for (got, want) in lb.iter().zip([0.076, 0.080, 0.050, 0.024]) {
            assert!((got - want).abs() < 1.5e-3, "{lb:?}");
        }
        let ei: Vec<f64> = Material::ALL
            .iter()
            .map(|m| DloParams::of(*m).bending_stiffness)
            .collect();
        assert!(ei.windows(2).all(|w| w[0] > w[1]), "{ei:?}");
        for m in Material::ALL {
            let p = DloParams::of(m);
            assert_eq!(p.length, 0.50);
            // Varied within its spread, the same for the same seed, valid, unvaried at 0.
            for seed in 0..50 {
                let v = p.varied(0.2, seed);
                assert_eq!(v, p.varied(0.2, seed));
                assert!(v.check().is_ok(), "{v:?}");
                for (a, b) in [
                    (v.bending_stiffness, p.bending_stiffness),
                    (v.linear_density, p.linear_density),
                    (v.damping_ratio, p.damping_ratio),
                    (v.friction_static, p.friction_static),
                ] {
                    assert!((0.8 * b..=1.2 * b).contains(&a), "{a} from {b}");
                }
                assert!(v.friction_kinetic <= v.friction_static);
                assert_eq!((v.diameter, v.length), (p.diameter, p.length));
            }
            assert_ne!(p.varied(0.2, 1), p.varied(0.2, 2));
            assert_eq!(p.varied(0.0, 7), p);
            assert!((0.002..=0.008).contains(&p.diameter));
        }
    }
}
