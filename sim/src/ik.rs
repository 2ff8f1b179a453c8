//! Joint positions that put the TCP at a point with the tool pointing straight down (where the
//! simulated UR5e starts an episode of the DLO world) or along a given axis (the scripted
//! expert's tilted grip). Levenberg–Marquardt on the forward kinematics (a numerical Jacobian;
//! it runs for episode starts and the expert's chunks, never in the servo's tick).

use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
use rt_core::contract::{JOINTS, Joints};
use rt_core::kinematics::Ur5eKinematics;

/// The TCP's position error and the orientation error (rotation vector, rad) from tool-down of
/// joint configuration `q`.
fn error(
    kin: &Ur5eKinematics,
    q: &Joints,
    target: Vector3<f64>,
    want: &Rotation3<f64>,
) -> Vector6<f64> {
    let flange = kin.link_frames(q)[JOINTS - 1];
    let tcp = flange * nalgebra::Point3::from(kin.tool_offset);
    let r = want * flange.rotation.to_rotation_matrix().inverse();
    let rv = r.scaled_axis();
    let p = tcp.coords - target;
    Vector6::new(p.x, p.y, p.z, rv.x, rv.y, rv.z)
}

/// Tool down as in the home pose: the flange's z axis along the base's −z, its x axis along the
/// base's +y.
fn down() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        0.0, 1.0, 0.0, //
        1.0, 0.0, 0.0, //
        0.0, 0.0, -1.0,
    ))
}

/// Joints near `start` whose TCP is at `tcp` (base frame, m) with the tool pointing down, or
/// None when the point is out of reach (the error stays above 0.1 mm).
pub fn tool_down(kin: &Ur5eKinematics, start: Joints, tcp: [f64; 3]) -> Option<Joints> {
    solve(kin, start, tcp, &down())
}

/// Joints near `start` whose TCP is at `tcp` with the tool's z axis along `tool_z` (base frame;
/// the tool-down orientation turned the shortest way onto it), or None when out of reach.
pub fn tool_along(
    kin: &Ur5eKinematics,
    start: Joints,
    tcp: [f64; 3],
    tool_z: [f64; 3],
) -> Option<Joints> {
    let z = Vector3::from(tool_z);
    let turn = Rotation3::rotation_between(&-Vector3::z(), &z).unwrap_or_else(|| {
        // Straight up: half a turn about the base's x axis.
        Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    solve(kin, start, tcp, &(turn * down()))
}

/// Levenberg–Marquardt on the TCP position and the flange orientation `want`.
fn solve(
    kin: &Ur5eKinematics,
    start: Joints,
    tcp: [f64; 3],
    want: &Rotation3<f64>,
) -> Option<Joints> {
    let target = Vector3::from(tcp);
    let mut q = start;
    let mut e = error(kin, &q, target, want);
    // Levenberg–Marquardt: a step is taken only when it lowers the error, else the damping
    // grows (plain damped least squares cycles near the wrist's singular poses).
    let mut lambda = 1e-4;
    for _ in 0..300 {
        if e.norm() < 1e-7 {
            return Some(q);
        }
        let mut jac = Matrix6::zeros();
        let h = 1e-6;
        for j in 0..JOINTS {
            let mut qp = q;
            qp[j] += h;
            let col = (error(kin, &qp, target, want) - e) / h;
            jac.set_column(j, &col);
        }
        let jt = jac.transpose();
        let step = (jt * jac + Matrix6::identity() * lambda).try_inverse()? * (jt * e);
        if !step.iter().all(|v| v.is_finite()) {
            return None;
        }
        let trial: Joints = std::array::from_fn(|j| q[j] - step[j].clamp(-0.2, 0.2));
        let et = error(kin, &trial, target, want);
        if et.norm() < e.norm() {
            q = trial;
            e = et;
            lambda = (lambda * 0.3).max(1e-9);
        } else {
            lambda *= 10.0;
            if lambda > 1e6 {
                break;
            }
        }
    }
    (e.fixed_rows::<3>(0).norm() < 1e-4 && e.fixed_rows::<3>(3).norm() < 1e-3).then_some(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_home_pose_is_tool_down_and_a_point_nearby_is_reached_tool_down() {
        let kin = Ur5eKinematics::new([0.0, 0.0, 0.15]);
        let home = [
            0.0,
            -std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2,
            -std::f64::consts::FRAC_PI_2,
            -std::f64::consts::FRAC_PI_2,
            0.0,
        ];
        let t = kin.tcp(&home);
        let e = error(&kin, &home, t, &down());
        assert!(
            e.fixed_rows::<3>(3).norm() < 1e-6,
            "home is tool down: {e:?}"
        );
        for target in [[-0.09, -0.35, 0.05], [-0.35, -0.3, 0.5], [-0.45, 0.1, 0.2]] {
            let q = tool_down(&kin, home, target).expect("reachable");
            let got = kin.tcp(&q);
            assert!(
                (got - Vector3::from(target)).norm() < 1e-4,
                "{target:?}: {got:?}"
            );
            let z = kin.link_frames(&q)[JOINTS - 1].rotation * Vector3::z();
            assert!((z + Vector3::z()).norm() < 1e-3, "tool down: {z:?}");
        }
        assert!(
            tool_down(&kin, home, [2.0, 0.0, 0.3]).is_none(),
            "out of reach"
        );
        // Tilted 30° from down towards +x.
        let want = [0.5, 0.0, -(0.75f64).sqrt()];
        let q = tool_along(&kin, home, [-0.4, -0.3, 0.2], want).expect("reachable tilted");
        let z = kin.link_frames(&q)[JOINTS - 1].rotation * Vector3::z();
        assert!((z - Vector3::from(want)).norm() < 1e-3, "tilted: {z:?}");
        assert!((kin.tcp(&q) - Vector3::new(-0.4, -0.3, 0.2)).norm() < 1e-4);
    }
}
