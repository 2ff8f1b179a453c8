//! The DLO as a position-based discrete rod: nodes only (no twist), bending integrated linearly
//! implicitly, inextensibility and contact projected.
//!
//! Bending energy `E_b = Σ (EI / 2l³)·|x_{i−1} − 2x_i + x_{i+1}|²` over the interior nodes, which
//! is about `EI·θ²/2l` per node for the turning angle θ between its two edges of length l. Its
//! Hessian `H = (EI/l³)·DᵀD` (D the second-difference operator) is constant and pentadiagonal,
//! the same for x, y and z, so one step of backward Euler for bending, gravity and damping is
//! one banded solve per axis:
//!
//! `(M·(1 + c·h) + (h² + β·h)·H)·v⁺ = M·v + h·(f_gravity − H·x)`,
//!
//! exact for the linear part whatever the stiffness (plain XPBD, one Gauss–Seidel pass per
//! substep, is several times too soft for the stiff cords at 2 ms). β is the Rayleigh term that
//! damps the first bending mode at the material's damping ratio; c a small mass-proportional
//! (air) damping. Pinned nodes (the clamped end, the gripper's fingers) have their velocity
//! prescribed and are eliminated from the solve. Then a fixed number of projection passes, each
//! one linearised solve of all edge lengths together (XPBD with the compliance l/EA, so an
//! over-pull stretches and is reported instead of fighting; the edges' coupling through shared
//! nodes is tridiagonal, so the solve is direct and O(n): Gauss–Seidel sweeps would leave a heavy
//! rod stretched by percents) followed by one Gauss–Seidel pass over every contact sample (nodes
//! and segment midpoints) against the obstacle, with position-level Coulomb friction. Every loop
//! runs in a fixed order over f64: the same inputs give the same bits.

use super::banded::{Ldlt, Pentadiagonal, solve_tridiagonal};
use super::material::{DloParams, GRAVITY};
use super::self_contact;

/// A 3-D point or vector, m.
pub type Vec3 = [f64; 3];

/// What the rod collides with: a signed distance and its outward normal near a surface,
/// looked up in two stages so that a step finds each sample's neighbourhood once and then only
/// evaluates it in every pass.
pub trait Obstacle {
    /// Where the surface near `p` is (an obstacle-defined handle), or None when `p` is farther
    /// than `reach` from it and will stay so within a step (a few millimetres of motion).
    /// `previous` is the locale this sample had last step, if any (a hint to start from).
    fn locate(&self, p: Vec3, reach: f64, previous: Option<Locale>) -> Option<Locale>;

    /// Signed distance of `p` (negative inside the solid) and the unit normal pointing out of
    /// it, using the neighbourhood `locale` found for a point nearby.
    fn distance_at(&self, p: Vec3, locale: Locale) -> (f64, Vec3);

    /// Whether the surface around `locale` is flat (a plane): a segment whose two ends clear
    /// it clears it along its length, so its midpoint needs no test there.
    fn is_flat(&self, _locale: Locale) -> bool {
        false
    }

    /// Both stages at once.
    fn distance(&self, p: Vec3, reach: f64) -> Option<(f64, Vec3)> {
        self.locate(p, reach, None).map(|l| self.distance_at(p, l))
    }
}

/// A neighbourhood of an obstacle's surface, as [`Obstacle::locate`] found it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Locale(pub u32);

/// How far a sample may move within a step and still use the neighbourhood found at its start.
pub const LOCALE_MARGIN: f64 = 0.005;

/// No obstacle at all.
#[derive(Debug, Clone, Copy, Default)]
pub struct FreeSpace;

impl Obstacle for FreeSpace {
    fn locate(&self, _: Vec3, _: f64, _: Option<Locale>) -> Option<Locale> {
        None
    }

    fn distance_at(&self, _: Vec3, _: Locale) -> (f64, Vec3) {
        (f64::INFINITY, [0.0, 0.0, 1.0])
    }
}

/// Numerical settings of the rod.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RodSettings {
    /// Segments.
    pub segments: usize,
    /// Projection sweeps per step.
    pub sweeps: usize,
    /// Mass-proportional (air) damping, 1/s.
    pub air_damping: f64,
    /// Gravity on (the tests switch it off to check energy).
    pub gravity: bool,
    /// The rod collides with itself (segment against segment, frictionless; see
    /// [`super::self_contact`]). Off by default: no task of the boards needs it, and it costs
    /// a test of every pair of segments in every pass.
    pub self_contact: bool,
    /// The DLO keeps bends held beyond its yield ([`super::material::PlasticSet`], where its
    /// parameters have one). Off by default: the tasks' results are for elastic DLOs.
    pub plastic_set: bool,
}

impl Default for RodSettings {
    /// 55 segments (9.1 mm for the 0.50 m DLOs), 2 sweeps, air damping 0.2 1/s, no
    /// self-contact.
    fn default() -> Self {
        Self {
            segments: 55,
            sweeps: 2,
            air_damping: 0.2,
            gravity: true,
            self_contact: false,
            plastic_set: false,
        }
    }
}

/// What the last step measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepReport {
    /// Largest |edge length − rest length| / rest length after the projection (stretch or
    /// compression).
    pub max_strain: f64,
    /// Largest elongation (edge length / rest length − 1, 0 when every edge is compressed).
    pub max_elongation: f64,
    /// Largest edge tension, EA × the largest elongation, N.
    pub max_tension: f64,
    /// Contact samples touching the obstacle at the end of the step.
    pub contacts: usize,
    /// Deepest penetration of a sample's surface into the obstacle after the step, m.
    pub max_penetration: f64,
    /// With self-contact on: pairs of segments the last pass found closer than a diameter.
    pub self_contacts: usize,
    /// With self-contact on: the deepest overlap of two segments the last pass found, m.
    pub max_self_overlap: f64,
}

/// The damping ratio's reference: the first bending mode of a clamped cantilever this long.
const DAMPING_REFERENCE_LENGTH: f64 = 0.2;

/// Strain beyond which a rod is projected as an over-pulled one (edge by edge), 3 %.
const STRETCHED: f64 = 0.03;

/// Edge-by-edge passes per projection for a stretched rod within reach.
const RELAX_PASSES: usize = 8;

/// The rod.
#[derive(Debug, Clone)]
pub struct Rod {
    params: DloParams,
    settings: RodSettings,
    rest_len: f64,
    x: Vec<Vec3>,
    v: Vec<Vec3>,
    mass: Vec<f64>,
    /// Prescribed position at the end of the next step, per node.
    pins: Vec<Option<Vec3>>,
    /// Rayleigh stiffness-proportional damping, s.
    beta: f64,
    /// Per node, the second difference `x_{i−1} − 2x_i + x_{i+1}` of the rest shape (zero for a
    /// straight DLO; the ends' entries unused), m: where plastic set has moved it, or a
    /// pre-curved rest shape.
    rest_bend: Vec<Vec3>,
    /// Whether any rest bend is not zero (they then turn with the rod every step).
    curved: bool,
    // Scratch, kept so that a step allocates nothing.
    full: Pentadiagonal,
    system: Pentadiagonal,
    factor: Ldlt,
    factored: Option<(f64, Vec<bool>)>,
    rhs: [Vec<f64>; 3],
    p: Vec<Vec3>,
    lambda: Vec<f64>,
    /// Inverse masses this step (0 for pinned nodes).
    winv: Vec<f64>,
    /// Whether this step found the rod over-pulled (its tensions are then not carried over).
    over_pull: bool,
    /// Whether the rod is still stretched from an over-pull (relaxed edge by edge until no edge
    /// is stretched beyond [`STRETCHED`]).
    recovering: bool,
    /// Per contact sample, the obstacle's neighbourhood found at the step's prediction (None
    /// also for midpoints over a flat surface, which need no test).
    locales: Vec<Option<Locale>>,
    /// Per contact sample, the neighbourhood as found (the next step's hint).
    located: Vec<Option<Locale>>,
    /// Per contact sample, the normal push of this step (m) and the last normal.
    pushed: Vec<f64>,
    normal: Vec<Vec3>,
    /// Per contact sample, every correction the contacts and friction applied this step.
    applied: Vec<Vec3>,
    /// Per contact sample, the contact's whole correction at the end of the last step (zero
    /// when it was not touching), carried into the next prediction as an impulse.
    carry: Vec<Vec3>,
    edges: EdgeScratch,
    /// Scratch of the self-contact passes.
    self_bounds: self_contact::Bounds,
    /// Per node, the force it puts on whatever pins it at the end of the last step (zero for a
    /// free node), N: see [`Rod::pin_forces`].
    pin_force: Vec<Vec3>,
    report: StepReport,
}

/// Scratch of the edge-length solve.
#[derive(Debug, Clone, Default)]
struct EdgeScratch {
    dir: Vec<Vec3>,
    diag: Vec<f64>,
    off: Vec<f64>,
    rhs: Vec<f64>,
    tmp: Vec<f64>,
}

pub(super) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(super) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(super) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// `x_{c−1} − 2x_c + x_{c+1}`: node c's bend (about its curvature times l²).
fn second_difference(x: &[Vec3], c: usize) -> Vec3 {
    let (a, b, d) = (x[c - 1], x[c], x[c + 1]);
    [
        a[0] - 2.0 * b[0] + d[0],
        a[1] - 2.0 * b[1] + d[1],
        a[2] - 2.0 * b[2] + d[2],
    ]
}

/// The nodes of contact sample `s` of a rod of `n` nodes: nodes first, then segment midpoints.
fn sample_nodes(s: usize, n: usize) -> (usize, usize) {
    if s < n { (s, s) } else { (s - n, s - n + 1) }
}

pub(super) fn mid(a: Vec3, b: Vec3) -> Vec3 {
    [
        0.5 * (a[0] + b[0]),
        0.5 * (a[1] + b[1]),
        0.5 * (a[2] + b[2]),
    ]
}

impl Rod {
    /// A straight rod of `params` from `start` along the unit vector `dir`, at rest.
    pub fn straight(params: DloParams, settings: RodSettings, start: Vec3, dir: Vec3) -> Self {
        let n = settings.segments.max(2) + 1;
        let rest_len = params.length / (n - 1) as f64;
        let d = norm(dir);
        let u = [dir[0] / d, dir[1] / d, dir[2] / d];
        let x: Vec<Vec3> = (0..n)
            .map(|i| {
                let s = i as f64 * rest_len;
                [
                    start[0] + s * u[0],
                    start[1] + s * u[1],
                    start[2] + s * u[2],
                ]
            })
            .collect();
        Self::from_nodes(params, settings, x)
    }

    /// A rod through `nodes` (at rest; its segment length is the DLO's length over the number
    /// of segments, whatever the spacing of `nodes`).
    pub fn from_nodes(params: DloParams, mut settings: RodSettings, nodes: Vec<Vec3>) -> Self {
        let n = nodes.len().max(3);
        settings.segments = n - 1;
        let rest_len = params.length / (n - 1) as f64;
        let m = params.linear_density * rest_len;
        let mut mass = vec![m; n];
        mass[0] *= 0.5;
        mass[n - 1] *= 0.5;
        let k = params.bending_stiffness;
        let rho = params.linear_density;
        // First cantilever mode: ω₁ = 1.875²·√(EI / (ρA·L⁴)); ζ = β·ω₁/2.
        let l_ref = DAMPING_REFERENCE_LENGTH;
        let omega1 = 1.875f64.powi(2) * (k / (rho * l_ref.powi(4))).sqrt();
        let beta = 2.0 * params.damping_ratio / omega1;
        Self {
            params,
            settings,
            rest_len,
            v: vec![[0.0; 3]; n],
            x: nodes,
            mass,
            pins: vec![None; n],
            beta,
            rest_bend: vec![[0.0; 3]; n],
            curved: false,
            full: Pentadiagonal::zeros(n),
            system: Pentadiagonal::zeros(n),
            factor: Ldlt::default(),
            factored: None,
            rhs: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
            p: vec![[0.0; 3]; n],
            lambda: vec![0.0; n - 1],
            over_pull: false,
            recovering: false,
            winv: vec![0.0; n],
            locales: vec![None; 2 * n - 1],
            located: vec![None; 2 * n - 1],
            pushed: vec![0.0; 2 * n - 1],
            applied: vec![[0.0; 3]; 2 * n - 1],
            carry: vec![[0.0; 3]; 2 * n - 1],
            normal: vec![[0.0; 3]; 2 * n - 1],
            edges: EdgeScratch {
                dir: vec![[0.0; 3]; n - 1],
                diag: vec![0.0; n - 1],
                off: vec![0.0; n - 1],
                rhs: vec![0.0; n - 1],
                tmp: vec![0.0; n - 1],
            },
            self_bounds: self_contact::Bounds::for_nodes(n),
            pin_force: vec![[0.0; 3]; n],
            report: StepReport::default(),
        }
    }

    /// This rod as it is now (shape, velocities, pins) with the physics of `params` (its
    /// length kept: the nodes stay where they are).
    pub fn with_params(&self, params: DloParams) -> Rod {
        let params = DloParams {
            length: self.params.length,
            ..params
        };
        let mut rod = Rod::from_nodes(params, self.settings, self.x.clone());
        rod.v.clone_from(&self.v);
        rod.pins.clone_from(&self.pins);
        rod.rest_bend.clone_from(&self.rest_bend);
        rod.curved = self.curved;
        rod
    }

    /// The DLO's parameters.
    pub fn params(&self) -> &DloParams {
        &self.params
    }

    /// The numerical settings.
    pub fn settings(&self) -> &RodSettings {
        &self.settings
    }

    /// Node positions, m.
    pub fn nodes(&self) -> &[Vec3] {
        &self.x
    }

    /// Node velocities, m/s.
    pub fn velocities(&self) -> &[Vec3] {
        &self.v
    }

    /// Sets every node's velocity (m/s), e.g. to start a test in motion.
    ///
    /// # Panics
    /// When `v` does not have one velocity per node.
    pub fn set_velocities(&mut self, v: &[Vec3]) {
        assert_eq!(v.len(), self.v.len(), "one velocity per node");
        self.v.copy_from_slice(v);
    }

    /// Rest length of a segment, m.
    pub fn segment_length(&self) -> f64 {
        self.rest_len
    }

    /// What the last step measured.
    pub fn report(&self) -> StepReport {
        self.report
    }

    /// Changes the air damping (1/s), e.g. to settle a drawn shape quickly before an episode.
    pub fn set_air_damping(&mut self, per_second: f64) {
        self.settings.air_damping = per_second;
        self.factored = None;
    }

    /// Turns the rod's contact with itself on or off from the next step
    /// ([`RodSettings::self_contact`]).
    pub fn set_self_contact(&mut self, on: bool) {
        self.settings.self_contact = on;
        if !on {
            self.report.self_contacts = 0;
            self.report.max_self_overlap = 0.0;
        }
    }

    /// Turns plastic set on or off from the next step ([`RodSettings::plastic_set`]); the rest
    /// shape it has set so far stays.
    pub fn set_plastic_set(&mut self, on: bool) {
        self.settings.plastic_set = on;
    }

    /// Per node, the second difference of the rest shape (`x_{i−1} − 2x_i + x_{i+1}`, m; the
    /// ends' entries are zero): about the rest curvature times the segment length squared.
    pub fn rest_bends(&self) -> &[Vec3] {
        &self.rest_bend
    }

    /// Makes the present shape the rest shape (a pre-curved DLO, or one set on its spool).
    pub fn set_rest_shape_to_current(&mut self) {
        for c in 1..self.x.len() - 1 {
            self.rest_bend[c] = second_difference(&self.x, c);
        }
        self.curved = self.rest_bend.iter().any(|r| *r != [0.0; 3]);
    }

    /// Pins node `i` to `at` at the end of every following step (None releases it). The node's
    /// velocity over a step is then (at − position)/h: moving the pin drives the node.
    pub fn pin(&mut self, i: usize, at: Option<Vec3>) {
        self.pins[i] = at;
    }

    /// Whether node `i` is pinned.
    pub fn is_pinned(&self, i: usize) -> bool {
        self.pins[i].is_some()
    }

    /// Kinetic energy, J.
    pub fn kinetic_energy(&self) -> f64 {
        self.v
            .iter()
            .zip(&self.mass)
            .map(|(v, m)| 0.5 * m * dot(*v, *v))
            .sum()
    }

    /// Bending energy relative to the rest shape, J.
    pub fn bending_energy(&self) -> f64 {
        let k = self.params.bending_stiffness / self.rest_len.powi(3);
        (1..self.x.len() - 1)
            .map(|i| {
                let dd = sub(second_difference(&self.x, i), self.rest_bend[i]);
                0.5 * k * dot(dd, dd)
            })
            .sum()
    }

    /// Gravitational potential energy relative to z = 0, J.
    pub fn gravity_energy(&self) -> f64 {
        self.x
            .iter()
            .zip(&self.mass)
            .map(|(x, m)| m * GRAVITY * x[2])
            .sum()
    }

    /// (A with the pins, the pin mask) for step `h`, factored when either changed.
    fn prepare(&mut self, h: f64) {
        if self.factored.as_ref().is_some_and(|(fh, m)| {
            *fh == h && m.iter().zip(&self.pins).all(|(a, b)| *a == b.is_some())
        }) {
            return;
        }
        let mask: Vec<bool> = self.pins.iter().map(Option::is_some).collect();
        let n = self.x.len();
        let k = self.params.bending_stiffness / self.rest_len.powi(3);
        let s = (h * h + self.beta * h) * k;
        let a = &mut self.full;
        for i in 0..n {
            a.diag[i] = self.mass[i] * (1.0 + self.settings.air_damping * h);
            a.sub1[i] = 0.0;
            a.sub2[i] = 0.0;
        }
        // DᵀD, one interior node's stencil (1, −2, 1) at a time.
        const ST: [f64; 3] = [1.0, -2.0, 1.0];
        for c in 1..n - 1 {
            for (p, sp) in ST.iter().enumerate() {
                for (q, sq) in ST.iter().enumerate().take(p + 1) {
                    let (row, col) = (c - 1 + p, c - 1 + q);
                    match row - col {
                        0 => a.diag[col] += s * sp * sq,
                        1 => a.sub1[col] += s * sp * sq,
                        _ => a.sub2[col] += s * sp * sq,
                    }
                }
            }
        }
        // Pinned rows and columns become the identity (their velocity is known).
        self.system.clone_from(&self.full);
        for (i, pinned) in mask.iter().enumerate() {
            if *pinned {
                self.system.diag[i] = 1.0;
                self.system.sub1[i] = 0.0;
                self.system.sub2[i] = 0.0;
                if i >= 1 {
                    self.system.sub1[i - 1] = 0.0;
                }
                if i >= 2 {
                    self.system.sub2[i - 2] = 0.0;
                }
            }
        }
        self.factor
            .factor(&self.system)
            .expect("mass plus a positive semi-definite stiffness is positive definite");
        self.factored = Some((h, mask));
    }

    /// Advances the rod by `h` seconds against `obstacle`.
    pub fn step(&mut self, h: f64, obstacle: &dyn Obstacle) {
        self.prepare(h);
        for i in 0..self.x.len() {
            self.winv[i] = if self.pins[i].is_some() {
                0.0
            } else {
                1.0 / self.mass[i]
            };
        }
        let n = self.x.len();
        let k = self.params.bending_stiffness / self.rest_len.powi(3);
        let g = if self.settings.gravity { GRAVITY } else { 0.0 };
        // Right-hand sides: M·v + h·(f_gravity − k·DᵀD·x).
        let [rx, ry, rz] = &mut self.rhs;
        let (rx, ry, rz) = (&mut rx[..n], &mut ry[..n], &mut rz[..n]);
        for i in 0..n {
            let m = self.mass[i];
            rx[i] = m * self.v[i][0];
            ry[i] = m * self.v[i][1];
            rz[i] = m * (self.v[i][2] - h * g);
        }
        let hk = h * k;
        for c in 1..n - 1 {
            let (a, b, d) = (self.x[c - 1], self.x[c], self.x[c + 1]);
            let rest = self.rest_bend[c];
            for (ax, r) in [&mut *rx, &mut *ry, &mut *rz].into_iter().enumerate() {
                let dd = hk * (a[ax] - 2.0 * b[ax] + d[ax] - rest[ax]);
                r[c - 1] -= dd;
                r[c] += 2.0 * dd;
                r[c + 1] -= dd;
            }
        }
        // The last step's edge tensions, as an impulse: at rest the prediction then needs no
        // correction, so the rest state is the true constrained equilibrium (projecting in the
        // mass metric alone would filter the tension through M·(M + h²K)⁻¹).
        for e in 0..n - 1 {
            let l = self.lambda[e] / h;
            if l == 0.0 {
                continue;
            }
            let u = self.edges.dir[e];
            for (ax, r) in [&mut *rx, &mut *ry, &mut *rz].into_iter().enumerate() {
                r[e] -= l * u[ax];
                r[e + 1] += l * u[ax];
            }
        }
        // The same for the contacts still touching at the end of the last step: a DLO resting
        // on the board is then predicted where it rests.
        for (smp, c) in self.carry.iter().enumerate() {
            if *c == [0.0; 3] {
                continue;
            }
            let (a, b) = sample_nodes(smp, n);
            let (wa, wb) = (self.winv[a], self.winv[b]);
            // move_sample moves node a by 2·w_a/(w_a + w_b) of a midpoint's correction.
            let (fa, fb) = if a == b {
                (if wa > 0.0 { self.mass[a] / h } else { 0.0 }, 0.0)
            } else if wa + wb > 0.0 {
                (
                    2.0 * wa * self.mass[a] / (wa + wb) / h,
                    2.0 * wb * self.mass[b] / (wa + wb) / h,
                )
            } else {
                (0.0, 0.0)
            };
            for (ax, r) in [&mut *rx, &mut *ry, &mut *rz].into_iter().enumerate() {
                r[a] += fa * c[ax];
                if a != b {
                    r[b] += fb * c[ax];
                }
            }
        }
        // Pinned velocities are known: their row is the identity, their column moves to the
        // right-hand side of the free rows.
        for i in 0..n {
            let Some(at) = self.pins[i] else { continue };
            let vp = [
                (at[0] - self.x[i][0]) / h,
                (at[1] - self.x[i][1]) / h,
                (at[2] - self.x[i][2]) / h,
            ];
            for j in i.saturating_sub(2)..=(i + 2).min(n - 1) {
                if j != i && self.pins[j].is_none() {
                    let a = self.full.get(j, i);
                    rx[j] -= a * vp[0];
                    ry[j] -= a * vp[1];
                    rz[j] -= a * vp[2];
                }
            }
        }
        for i in 0..n {
            if let Some(at) = self.pins[i] {
                rx[i] = (at[0] - self.x[i][0]) / h;
                ry[i] = (at[1] - self.x[i][1]) / h;
                rz[i] = (at[2] - self.x[i][2]) / h;
            }
        }
        self.factor.solve3(&mut self.rhs);
        for i in 0..n {
            self.p[i] = match self.pins[i] {
                Some(at) => at,
                None => [
                    self.x[i][0] + h * self.rhs[0][i],
                    self.x[i][1] + h * self.rhs[1][i],
                    self.x[i][2] + h * self.rhs[2][i],
                ],
            };
        }
        let r = self.params.radius();
        for smp in 0..2 * n - 1 {
            let (a, b) = sample_nodes(smp, n);
            let previous = self.located[smp];
            let locale = obstacle.locate(mid(self.p[a], self.p[b]), r + LOCALE_MARGIN, previous);
            self.located[smp] = locale;
            self.locales[smp] = locale.filter(|l| a == b || !obstacle.is_flat(*l));
        }
        self.pin_forces_at_prediction(h, g);
        self.project(h, obstacle);
        let (mut max_strain, mut max_stretch): (f64, f64) = (0.0, 0.0);
        for e in 0..n - 1 {
            let strain = norm(sub(self.p[e + 1], self.p[e])) / self.rest_len - 1.0;
            max_strain = max_strain.max(strain.abs());
            max_stretch = max_stretch.max(strain);
        }
        self.report.max_strain = max_strain;
        self.report.max_elongation = max_stretch.max(0.0);
        // The constitutive law of the stretch compliance: tension = EA·strain.
        self.report.max_tension = self.params.stretch_stiffness * max_stretch;
        let (deepest, contacts) = self.finish_contacts(obstacle);
        self.report.max_penetration = deepest;
        self.report.contacts = contacts;
        let set = self.params.plastic.filter(|_| self.settings.plastic_set);
        if self.curved || set.is_some() {
            self.follow_rest_shape(h, set);
        }
        for i in 0..n {
            for ax in 0..3 {
                self.v[i][ax] = (self.p[i][ax] - self.x[i][ax]) / h;
            }
            self.x[i] = self.p[i];
        }
    }

    /// Per node, the force it put on whatever pinned it over the last step, N (zero for a free
    /// node): its weight, the pull of its edges, the bending forces of the stencils it is in
    /// (with their stiffness-proportional damping), less what accelerating it took. Summed over
    /// the nodes a gripper holds, it is what a force sensor in the gripper reads of the DLO.
    /// Contact with the obstacle at a pinned node is not included (the holder, not the node,
    /// touches it).
    pub fn pin_forces(&self) -> &[Vec3] {
        &self.pin_force
    }

    /// Starts [`Rod::pin_forces`] for this step from the prediction `p` (the implicit solve's
    /// positions, before the projection): each pinned node's weight, less what moving it as
    /// its pin does takes, and the bending forces the solve applied to it, which are those of
    /// the predicted shape (the linearly implicit scheme evaluates K at x + h·v⁺) with their
    /// stiffness-proportional damping.
    fn pin_forces_at_prediction(&mut self, h: f64, g: f64) {
        let n = self.x.len();
        let k = self.params.bending_stiffness / self.rest_len.powi(3);
        let (p, x) = (&self.p, &self.x);
        let vel = |j: usize, ax: usize| (p[j][ax] - x[j][ax]) / h;
        for i in 0..n {
            if self.pins[i].is_none() {
                self.pin_force[i] = [0.0; 3];
                continue;
            }
            let m = self.mass[i];
            let mut f = [0.0, 0.0, -m * g];
            for (ax, fa) in f.iter_mut().enumerate() {
                let a = (vel(i, ax) - self.v[i][ax]) / h;
                *fa -= m * a;
            }
            // E = k/2·Σ_c |s_c|², s_c the second difference at c less its rest value: node i
            // feels −k·Σ_c w_ci·s_c, w = −2 at the stencil's centre and 1 beside it.
            for c in i.saturating_sub(1).max(1)..=(i + 1).min(n - 2) {
                let w = if c == i { -2.0 } else { 1.0 };
                for (ax, fa) in f.iter_mut().enumerate() {
                    let s = p[c - 1][ax] - 2.0 * p[c][ax] + p[c + 1][ax] - self.rest_bend[c][ax];
                    let sv = vel(c - 1, ax) - 2.0 * vel(c, ax) + vel(c + 1, ax);
                    *fa -= k * w * (s + self.beta * sv);
                }
            }
            self.pin_force[i] = f;
        }
    }

    /// Adds to [`Rod::pin_forces`] what the edges of each pinned node pulled it with over the
    /// step: an edge's multiplier after the projection is its whole impulse of the step times
    /// h (the part carried into the prediction plus the projection's corrections), acting on
    /// its two nodes in opposite directions along it. Called before an over-pull discards the
    /// multipliers. A rod held farther apart than its length (or still stretched from it) is
    /// relaxed edge by edge from zero multipliers every step, which neither reaches its stretch
    /// equilibrium nor spreads the stretch evenly; its ends are pulled with the constitutive
    /// law's tension of its mean stretch, EA·(length now / rest length − 1), instead.
    fn add_pin_tensions(&mut self, h: f64) {
        let n = self.p.len();
        let over_pulled_tension = if self.recovering {
            let now: f64 = (0..n - 1)
                .map(|e| norm(sub(self.p[e + 1], self.p[e])))
                .sum();
            self.params.stretch_stiffness * (now / (self.rest_len * (n - 1) as f64) - 1.0)
        } else {
            0.0
        };
        for i in 0..n {
            if self.pins[i].is_none() {
                continue;
            }
            for (e, sign) in [(i.wrapping_sub(1), 1.0), (i, -1.0)] {
                if e >= n - 1 {
                    continue;
                }
                let d = sub(self.p[e + 1], self.p[e]);
                let len = norm(d).max(1e-12);
                let f = if self.recovering {
                    // Tension pulls node i towards the edge's other node.
                    -sign * over_pulled_tension / len
                } else {
                    sign * self.lambda[e] / (h * h * len)
                };
                for ax in 0..3 {
                    self.pin_force[i][ax] += f * d[ax];
                }
            }
        }
    }

    fn inverse_mass(&self, i: usize) -> f64 {
        self.winv[i]
    }

    /// The Gauss–Seidel sweeps over edges and contact samples.
    fn project(&mut self, h: f64, obstacle: &dyn Obstacle) {
        let n = self.x.len();
        let compliance = self.rest_len / self.params.stretch_stiffness / (h * h);
        // λ starts from the last step's (already in the prediction): the compliance term then
        // sees the whole tension.
        self.over_pull = false;
        let r = self.params.radius();
        let (mu_s, mu_k) = (self.params.friction_static, self.params.friction_kinetic);
        let self_gap = self_contact::first_gap(r, self.rest_len);
        for _ in 0..self.settings.sweeps {
            self.project_lengths(compliance);
            // Samples: every node, then every segment midpoint (a midpoint stops a segment from
            // bridging the groove's lip).
            for s in 0..2 * n - 1 {
                let (a, b) = sample_nodes(s, n);
                let (wa, wb) = (self.inverse_mass(a), self.inverse_mass(b));
                if wa + wb == 0.0 {
                    continue;
                }
                let Some(locale) = self.locales[s] else {
                    continue;
                };
                let now = mid(self.p[a], self.p[b]);
                let (phi, nrm) = obstacle.distance_at(now, locale);
                // A unilateral contact with a warm start: the carried push (in the prediction
                // already) plus this step's is the contact's whole push, which may shrink back
                // to zero when the gap reopens but never pull.
                let whole = dot(self.carry[s], nrm).max(0.0) + self.pushed[s];
                let want = r - phi;
                let pen = if want > 0.0 { want } else { want.max(-whole) };
                if pen == 0.0 {
                    continue;
                }
                self.pushed[s] += pen;
                self.normal[s] = nrm;
                let delta = [nrm[0] * pen, nrm[1] * pen, nrm[2] * pen];
                self.move_sample(a, b, delta);
                for ax in 0..3 {
                    self.applied[s][ax] += delta[ax];
                }
            }
            if self.settings.self_contact {
                // In the same passes as the lengths and the board, so that each sees the
                // others' corrections (the next pass's lengths restore what this one bends).
                let found = self_contact::project(
                    &mut self.p,
                    &self.winv,
                    r,
                    self_gap,
                    &mut self.self_bounds,
                );
                self.report.self_contacts = found.pairs;
                self.report.max_self_overlap = found.deepest;
            }
        }
        self.apply_friction(mu_s, mu_k);
        // Friction moved samples back independently: restore the lengths once more.
        self.project_lengths(compliance);

        self.add_pin_tensions(h);
        if self.over_pull {
            // An over-pulled rod's multipliers are not an equilibrium's: carried into the next
            // prediction (an explicit push of the stiff stretch spring) they would yank the
            // nodes beside the held ones and grow from step to step.
            self.lambda.iter_mut().for_each(|l| *l = 0.0);
        }
    }

    /// Moves sample (a, b) by `delta`: a node directly, a midpoint through both nodes in
    /// proportion to their inverse masses.
    fn move_sample(&mut self, a: usize, b: usize, delta: Vec3) {
        if a == b {
            for ax in 0..3 {
                self.p[a][ax] += delta[ax];
            }
            return;
        }
        let (wa, wb) = (self.inverse_mass(a), self.inverse_mass(b));
        let (fa, fb) = (2.0 * wa / (wa + wb), 2.0 * wb / (wa + wb));
        for ax in 0..3 {
            self.p[a][ax] += fa * delta[ax];
            self.p[b][ax] += fb * delta[ax];
        }
    }

    /// Position-level Coulomb friction, once per step, for every sample the contacts pushed:
    /// its tangential displacement over the step is cancelled when it is within μ_s times the
    /// step's normal push (sticking), else shortened by μ_k times it (sliding). Applied after
    /// all passes, so that no later projection slides a sample that should stick.
    fn apply_friction(&mut self, mu_s: f64, mu_k: f64) {
        let n = self.p.len();
        for s in 0..2 * n - 1 {
            let nrm = self.normal[s];
            // The contact's whole normal push, the carried one included (at rest the prediction
            // already holds it and this step pushes almost nothing).
            let pushed = (self.pushed[s] + dot(self.carry[s], nrm).max(0.0)).max(0.0);
            if pushed == 0.0 {
                continue;
            }
            let (a, b) = sample_nodes(s, n);
            let now = mid(self.p[a], self.p[b]);
            let before = mid(self.x[a], self.x[b]);
            // The displacement friction must answer for: the step's, less what the carried
            // correction already did (its tangential part is last step's friction, which has to
            // pass the Coulomb test again like any other).
            let carry = self.carry[s];
            let moved = sub(sub(now, before), carry);
            let tangential = |v: Vec3| {
                let along = dot(v, nrm);
                [
                    v[0] - along * nrm[0],
                    v[1] - along * nrm[1],
                    v[2] - along * nrm[2],
                ]
            };
            let t = tangential(moved);
            let carried = tangential(carry);
            let tl = norm(t);
            let keep = if tl <= mu_s * pushed {
                1.0
            } else {
                (mu_k * pushed / tl).min(1.0)
            };
            // The whole friction correction is −keep·t; the carry applied `carried` of it.
            let delta = [
                -keep * t[0] - carried[0],
                -keep * t[1] - carried[1],
                -keep * t[2] - carried[2],
            ];
            self.move_sample(a, b, delta);
            for ax in 0..3 {
                self.applied[s][ax] += delta[ax];
            }
        }
    }

    /// One linearised XPBD solve of every edge length at once:
    /// `(J·W·Jᵀ + α̃)·Δλ = −C − α̃·λ`, tridiagonal because neighbouring edges share a node.
    fn project_lengths(&mut self, compliance: f64) {
        if self.over_pulled() {
            self.over_pull = true;
            self.recovering = true;
            self.project_lengths_locally(compliance);
            return;
        }
        if self.recovering && !self.stretched() {
            self.recovering = false;
        }
        if self.recovering {
            // Within reach again but still stretched: relaxed edge by edge, a few passes per
            // call so that it does not stay stretched for seconds.
            self.over_pull = true;
            for _ in 0..RELAX_PASSES {
                self.project_lengths_locally(compliance);
            }
            return;
        }
        let n = self.p.len();
        let m = n - 1;
        let w = &self.winv;
        let ed = &mut self.edges;
        let mut largest_error: f64 = 0.0;
        for e in 0..m {
            let d = sub(self.p[e + 1], self.p[e]);
            let len = norm(d).max(1e-12);
            let inv = 1.0 / len;
            ed.dir[e] = [d[0] * inv, d[1] * inv, d[2] * inv];
            let c = len - self.rest_len;
            largest_error = largest_error.max(c.abs());
            ed.diag[e] = w[e] + w[e + 1] + compliance;
            ed.rhs[e] = -c - compliance * self.lambda[e];
        }
        for e in 0..m.saturating_sub(1) {
            // Edges e and e+1 share node e+1: ∂C_e/∂x = +n_e there, ∂C_{e+1}/∂x = −n_{e+1}.
            ed.off[e] = -w[e + 1] * dot(ed.dir[e], ed.dir[e + 1]);
        }
        solve_tridiagonal(
            &ed.diag[..m],
            &ed.off[..m],
            &mut ed.rhs[..m],
            &mut ed.tmp[..m],
        );
        // Near a taut configuration (the rod almost straight between two held points) the
        // system is nearly singular: shortening a slightly sagging rod by C takes a sideways move
        // of C over its sag angle, and the linearised step overshoots. The step is damped so that
        // no node moves more than four times the largest length error: a slack rod gets the
        // exact step, a taut one a Gauss–Seidel-sized one.
        let mut largest_move2: f64 = 0.0;
        for k in 0..n {
            let mut d = [0.0; 3];
            for ax in 0..3 {
                if k < m {
                    d[ax] -= ed.rhs[k] * ed.dir[k][ax];
                }
                if k >= 1 {
                    d[ax] += ed.rhs[k - 1] * ed.dir[k - 1][ax];
                }
            }
            largest_move2 = largest_move2.max(w[k] * w[k] * dot(d, d));
        }
        let limit = 4.0 * largest_error;
        let scale = if largest_move2 > limit * limit {
            // A damped step leaves the multipliers short of an equilibrium's: carried into the
            // next prediction they would push the stiff stretch spring explicitly.
            self.over_pull = true;
            limit / largest_move2.sqrt()
        } else {
            1.0
        };
        for e in 0..m {
            let dl = scale * ed.rhs[e];
            self.lambda[e] += dl;
            let u = ed.dir[e];
            let (wa, wb) = (w[e], w[e + 1]);
            for ax in 0..3 {
                self.p[e][ax] -= wa * dl * u[ax];
                self.p[e + 1][ax] += wb * dl * u[ax];
            }
        }
    }

    /// Whether two pinned nodes are held at least as far apart as the rod between them is long:
    /// no inextensible shape joins them, and the global solve would chase an impossible target.
    fn over_pulled(&self) -> bool {
        let mut last: Option<usize> = None;
        for (i, pin) in self.pins.iter().enumerate() {
            if pin.is_none() {
                continue;
            }
            if let Some(j) = last
                && i > j + 1
                && norm(sub(self.p[i], self.p[j])) >= (i - j) as f64 * self.rest_len
            {
                return true;
            }
            last = Some(i);
        }
        false
    }

    /// Whether an edge is stretched by more than [`STRETCHED`]: what an over-pull leaves
    /// behind for a while after the held ends come back within the rod's length. The global
    /// solve of a stretched, nearly straight rod is nearly singular, and its damped steps leave
    /// multipliers that, carried into the next prediction (an explicit push of the stiff
    /// stretch spring), kick the rod harder every step; the local passes relax it instead.
    fn stretched(&self) -> bool {
        self.p
            .windows(2)
            .any(|e| norm(sub(e[1], e[0])) > (1.0 + STRETCHED) * self.rest_len)
    }

    /// One Gauss–Seidel XPBD pass over the edges, each on its own: what an over-pulled rod
    /// gets (each correction moves only its edge's nodes along the edge, so a rod held too far
    /// apart stretches evenly instead of being thrown sideways).
    fn project_lengths_locally(&mut self, compliance: f64) {
        for e in 0..self.p.len() - 1 {
            let (wa, wb) = (self.inverse_mass(e), self.inverse_mass(e + 1));
            if wa + wb == 0.0 {
                continue;
            }
            let d = sub(self.p[e + 1], self.p[e]);
            let len = norm(d);
            if len < 1e-12 {
                continue;
            }
            let c = len - self.rest_len;
            let dl = (-c - compliance * self.lambda[e]) / (wa + wb + compliance);
            self.lambda[e] += dl;
            self.edges.dir[e] = [d[0] / len, d[1] / len, d[2] / len];
            for ax in 0..3 {
                let u = d[ax] / len;
                self.p[e][ax] -= wa * dl * u;
                self.p[e + 1][ax] += wb * dl * u;
            }
        }
    }

    /// Deepest penetration of the rod's surface into the obstacle at the projected positions;
    /// also decides which contacts carry their correction into the next step (those still
    /// pressing at the end of this one).
    fn finish_contacts(&mut self, obstacle: &dyn Obstacle) -> (f64, usize) {
        let n = self.p.len();
        let r = self.params.radius();
        let mut worst: f64 = 0.0;
        let mut contacts = 0;
        for s in 0..2 * n - 1 {
            let (a, b) = sample_nodes(s, n);
            let touching = match self.locales[s] {
                Some(locale) => {
                    let (phi, _) = obstacle.distance_at(mid(self.p[a], self.p[b]), locale);
                    worst = worst.max(r - phi);
                    // Still pressing: the contact's whole push is positive.
                    dot(self.carry[s], self.normal[s]).max(0.0) + self.pushed[s] > 1e-12
                }
                None => false,
            };
            contacts += usize::from(touching);
            let applied = std::mem::take(&mut self.applied[s]);
            self.pushed[s] = 0.0;
            self.carry[s] = if touching && (self.winv[a] + self.winv[b]) > 0.0 {
                [
                    self.carry[s][0] + applied[0],
                    self.carry[s][1] + applied[1],
                    self.carry[s][2] + applied[2],
                ]
            } else {
                [0.0; 3]
            };
        }
        (worst, contacts)
    }

    /// The rest shape over one step, from the shape before it (`x`) to the one after (`p`):
    /// each node's rest bend turns with the rod's tangent there (the smallest rotation taking
    /// the old tangent to the new one, so that a set or pre-curved bend moves with the DLO
    /// rather than stay fixed in space; without twist the rod cannot follow a spin about its own
    /// tangent), then, with plastic set, flows towards the present bend by `h/τ` of its excess
    /// over the yield.
    fn follow_rest_shape(&mut self, h: f64, set: Option<super::material::PlasticSet>) {
        let n = self.p.len();
        let l2 = self.rest_len * self.rest_len;
        // Curvature × l² is the second difference of a circle's nodes l apart.
        let flow = set.map(|set| (set.yield_curvature * l2, (h / set.creep_time).min(1.0)));
        let mut curved = false;
        for c in 1..n - 1 {
            let mut rest = self.rest_bend[c];
            if rest != [0.0; 3] {
                let before = sub(self.x[c + 1], self.x[c - 1]);
                let after = sub(self.p[c + 1], self.p[c - 1]);
                rest = rotate_with(before, after, rest);
            }
            if let Some((yield_bend, rate)) = flow {
                let excess = sub(second_difference(&self.p, c), rest);
                let size = norm(excess);
                if size > yield_bend {
                    let flow = rate * (size - yield_bend) / size;
                    for ax in 0..3 {
                        rest[ax] += flow * excess[ax];
                    }
                }
            }
            self.rest_bend[c] = rest;
            curved |= rest != [0.0; 3];
        }
        self.curved = curved;
    }
}

/// `v` turned by the smallest rotation that takes the direction of `from` to that of `to`
/// (unchanged when either is zero or they are parallel or opposite).
fn rotate_with(from: Vec3, to: Vec3, v: Vec3) -> Vec3 {
    let (lf, lt) = (norm(from), norm(to));
    if lf == 0.0 || lt == 0.0 {
        return v;
    }
    let a = [from[0] / lf, from[1] / lf, from[2] / lf];
    let b = [to[0] / lt, to[1] / lt, to[2] / lt];
    let k = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ];
    let s2 = dot(k, k);
    let c = dot(a, b);
    if s2 < 1e-24 || c <= -1.0 + 1e-12 {
        return v;
    }
    // Rodrigues: v·c + k × v + k·(k·v)·(1 − c)/|k|², with |k| = sin θ and c = cos θ.
    let kv = [
        k[1] * v[2] - k[2] * v[1],
        k[2] * v[0] - k[0] * v[2],
        k[0] * v[1] - k[1] * v[0],
    ];
    let f = dot(k, v) * (1.0 - c) / s2;
    [
        v[0] * c + kv[0] + k[0] * f,
        v[1] * c + kv[1] + k[1] * f,
        v[2] * c + kv[2] + k[2] * f,
    ]
}
