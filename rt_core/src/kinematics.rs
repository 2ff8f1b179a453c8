//! UR5e forward kinematics (nominal DH parameters) and the TCP workspace box.
//!
//! Parameters from UR's `ur5e/default_kinematics.yaml` (d1 0.1625, a2 −0.425, a3 −0.3922,
//! d4 0.1333, d5 0.0997, d6 0.0996). A real robot's calibration differs by millimetres; the
//! workspace box should keep a margin of that order.

use nalgebra::{Isometry3, Matrix4, Point3, Vector3};

use crate::JOINTS;

/// Standard DH `d` of the UR5e, m.
pub const DH_D: [f64; JOINTS] = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996];
/// Standard DH `a` of the UR5e, m.
pub const DH_A: [f64; JOINTS] = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0];
/// Standard DH `alpha` of the UR5e, rad.
pub const DH_ALPHA: [f64; JOINTS] = [
    std::f64::consts::FRAC_PI_2,
    0.0,
    0.0,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> Matrix4<f64> {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    Matrix4::new(
        ct,
        -st * ca,
        st * sa,
        a * ct, //
        st,
        ct * ca,
        -ct * sa,
        a * st, //
        0.0,
        sa,
        ca,
        d, //
        0.0,
        0.0,
        0.0,
        1.0,
    )
}

/// UR5e forward kinematics with a tool offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ur5eKinematics {
    /// TCP in the flange frame, m.
    pub tool_offset: Vector3<f64>,
}

impl Ur5eKinematics {
    /// Kinematics with the TCP at `tool_offset` in the flange frame.
    pub fn new(tool_offset: [f64; 3]) -> Self {
        Self {
            tool_offset: Vector3::from(tool_offset),
        }
    }

    /// Base → frame transforms after each joint (index 5 is the flange), for drawing the arm.
    pub fn link_frames(&self, q: &[f64; JOINTS]) -> [Isometry3<f64>; JOINTS] {
        let mut t = Matrix4::identity();
        let mut out = [Isometry3::identity(); JOINTS];
        for i in 0..JOINTS {
            t *= dh(q[i], DH_D[i], DH_A[i], DH_ALPHA[i]);
            out[i] = to_isometry(&t);
        }
        out
    }

    /// TCP position in the base frame, m.
    pub fn tcp(&self, q: &[f64; JOINTS]) -> Vector3<f64> {
        let mut t = Matrix4::identity();
        for i in 0..JOINTS {
            t *= dh(q[i], DH_D[i], DH_A[i], DH_ALPHA[i]);
        }
        let p = t.transform_point(&Point3::from(self.tool_offset));
        p.coords
    }

    /// For each joint, an upper bound on the TCP's distance from that joint's axis in any pose, m:
    /// a joint motion of Δθ moves the TCP by at most this × |Δθ|. Sums of the link offsets beyond
    /// the joint (triangle inequality), plus the tool.
    pub fn lever_arms(&self) -> [f64; JOINTS] {
        let tool = self.tool_offset.norm();
        let mut arms = [0.0; JOINTS];
        let mut beyond = tool;
        for i in (0..JOINTS).rev() {
            arms[i] = beyond;
            beyond += DH_A[i].abs() + DH_D[i].abs();
        }
        // Joint i's axis passes through frame i−1's origin; the offsets of link i itself lie
        // beyond that axis too.
        for (i, arm) in arms.iter_mut().enumerate() {
            *arm += DH_A[i].abs() + DH_D[i].abs();
        }
        arms
    }
}

fn to_isometry(t: &Matrix4<f64>) -> Isometry3<f64> {
    let r = t.fixed_view::<3, 3>(0, 0).into_owned();
    // A product of DH rotations is orthonormal to rounding: the closed-form conversion, not the
    // iterative fit of an arbitrary matrix (which cost the simulated controller and the expert's
    // inverse kinematics most of their time).
    let rot = nalgebra::UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(r),
    );
    Isometry3::from_parts(Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]).into(), rot)
}

/// An axis-aligned box in the base frame that the TCP must stay in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkspaceBox {
    /// Lower corner, m.
    pub min: [f64; 3],
    /// Upper corner, m.
    pub max: [f64; 3],
}

impl WorkspaceBox {
    /// Distance from `p` to the nearest face, m: positive inside, negative outside.
    #[inline]
    pub fn margin(&self, p: &Vector3<f64>) -> f64 {
        let mut m = f64::INFINITY;
        for k in 0..3 {
            m = m.min(p[k] - self.min[k]).min(self.max[k] - p[k]);
        }
        m
    }

    /// Whether `p` is inside (faces included).
    #[inline]
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        self.margin(p) >= 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn zero_pose_flange_matches_the_published_dh_result() {
        let k = Ur5eKinematics::new([0.0; 3]);
        let p = k.tcp(&[0.0; 6]);
        // x = a2 + a3, y = −(d4 + d6), z = d1 − d5.
        assert!(
            (p - Vector3::new(-0.8172, -0.2329, 0.0628)).norm() < 1e-12,
            "{p}"
        );
    }

    #[test]
    fn tool_offset_is_applied_along_the_flange_z_axis() {
        let q = [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0];
        let flange = Ur5eKinematics::new([0.0; 3]).tcp(&q);
        let tcp = Ur5eKinematics::new([0.0, 0.0, 0.15]).tcp(&q);
        assert!(((tcp - flange).norm() - 0.15).abs() < 1e-12);
        // In this home pose the flange points straight down.
        assert!((tcp.z - (flange.z - 0.15)).abs() < 1e-12, "{flange} {tcp}");
        let frames = Ur5eKinematics::new([0.0; 3]).link_frames(&q);
        assert!((frames[5].translation.vector - flange).norm() < 1e-12);
    }

    #[test]
    fn lever_arms_bound_tcp_motion_for_single_joint_moves() {
        let k = Ur5eKinematics::new([0.02, -0.03, 0.15]);
        let arms = k.lever_arms();
        let mut x: u64 = 88172645463325252;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for _ in 0..2000 {
            let q: [f64; 6] = std::array::from_fn(|_| rnd() * 3.0);
            for i in 0..6 {
                let mut q2 = q;
                let d = rnd() * 0.01;
                q2[i] += d;
                let moved = (k.tcp(&q2) - k.tcp(&q)).norm();
                assert!(
                    moved <= arms[i] * d.abs() + 1e-12,
                    "joint {i}: {moved} > {} ",
                    arms[i] * d.abs()
                );
            }
        }
    }

    #[test]
    fn box_margin_signs() {
        let b = WorkspaceBox {
            min: [-1.0, -1.0, 0.0],
            max: [1.0, 1.0, 1.0],
        };
        assert!((b.margin(&Vector3::new(0.0, 0.0, 0.25)) - 0.25).abs() < 1e-15);
        assert!(b.margin(&Vector3::new(0.0, 0.0, -0.1)) < 0.0);
        assert!(!b.contains(&Vector3::new(1.5, 0.0, 0.5)));
    }
}
