//! xArm6 forward/inverse kinematics on the modified-DH parameters of the UFACTORY docs
//! (`kinematic-and-dynamic-parameters/xarm-series/xarm-6.md`). Units: mm and rad.
//! Orientation is roll/pitch/yaw with R = Rz(yaw) Ry(pitch) Rx(roll), as the controller reports it.

#![allow(clippy::needless_range_loop)] // parallel fixed-size arrays read better indexed

pub type Mat3 = [[f64; 3]; 3];

/// (theta offset, d, alpha_{i-1}, a_{i-1}) per joint, modified DH.
const DH: [(f64, f64, f64, f64); 6] = [
    (0.0, 267.0, 0.0, 0.0),
    (-1.384_917_9, 0.0, -std::f64::consts::FRAC_PI_2, 0.0),
    (1.384_917_9, 0.0, 0.0, 289.488_66),
    (0.0, 342.5, -std::f64::consts::FRAC_PI_2, 77.5),
    (0.0, 0.0, std::f64::consts::FRAC_PI_2, 0.0),
    (0.0, 97.0, -std::f64::consts::FRAC_PI_2, 76.0),
];

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    r
}

fn mat_vec(a: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

fn transpose(a: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[j][i];
        }
    }
    r
}

/// Rotation matrix of roll/pitch/yaw.
pub fn rpy_to_mat(roll: f64, pitch: f64, yaw: f64) -> Mat3 {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

pub fn mat_to_rpy(r: &Mat3) -> [f64; 3] {
    let pitch = (-r[2][0]).atan2((r[0][0] * r[0][0] + r[1][0] * r[1][0]).sqrt());
    let roll = r[2][1].atan2(r[2][2]);
    let yaw = r[1][0].atan2(r[0][0]);
    [roll, pitch, yaw]
}

/// Rotation vector (axis * angle) of a rotation matrix.
pub fn mat_to_rotvec(r: &Mat3) -> [f64; 3] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let cos = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0);
    let angle = cos.acos();
    let v = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    if angle < 1e-9 {
        return [v[0] / 2.0, v[1] / 2.0, v[2] / 2.0];
    }
    if std::f64::consts::PI - angle < 1e-6 {
        // Near pi the antisymmetric part vanishes; take the axis from the diagonal.
        let x = ((r[0][0] + 1.0) / 2.0).max(0.0).sqrt();
        let y = ((r[1][1] + 1.0) / 2.0).max(0.0).sqrt();
        let z = ((r[2][2] + 1.0) / 2.0).max(0.0).sqrt();
        let (mut ax, mut ay, mut az) = (x, y, z);
        if x >= y && x >= z {
            ay = if r[0][1] < 0.0 { -y } else { y };
            az = if r[0][2] < 0.0 { -z } else { z };
        } else if y >= z {
            ax = if r[0][1] < 0.0 { -x } else { x };
            az = if r[1][2] < 0.0 { -z } else { z };
        } else {
            ax = if r[0][2] < 0.0 { -x } else { x };
            ay = if r[1][2] < 0.0 { -y } else { y };
        }
        return [ax * angle, ay * angle, az * angle];
    }
    let k = angle / (2.0 * angle.sin());
    [v[0] * k, v[1] * k, v[2] * k]
}

pub fn rotvec_to_mat(v: &[f64; 3]) -> Mat3 {
    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if angle < 1e-12 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let (x, y, z) = (v[0] / angle, v[1] / angle, v[2] / angle);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

/// Rotation and position of the flange for six joint angles.
pub fn fk_mat(q: &[f64; 6]) -> (Mat3, [f64; 3]) {
    let mut r: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut p = [0.0; 3];
    for (i, &(off, d, alpha, a)) in DH.iter().enumerate() {
        let th = q[i] + off;
        let (sa, ca) = alpha.sin_cos();
        let (st, ct) = th.sin_cos();
        // Modified DH: RotX(alpha) TransX(a) RotZ(theta) TransZ(d).
        let local_r: Mat3 = [
            [ct, -st, 0.0],
            [st * ca, ct * ca, -sa],
            [st * sa, ct * sa, ca],
        ];
        let local_p = [a, -sa * d, ca * d];
        let dp = mat_vec(&r, &local_p);
        p = [p[0] + dp[0], p[1] + dp[1], p[2] + dp[2]];
        r = mat_mul(&r, &local_r);
    }
    (r, p)
}

/// Pose `[x, y, z, roll, pitch, yaw]` for six joint angles.
pub fn fk(q: &[f64; 6]) -> [f64; 6] {
    let (r, p) = fk_mat(q);
    let rpy = mat_to_rpy(&r);
    [p[0], p[1], p[2], rpy[0], rpy[1], rpy[2]]
}

/// Pose error (position mm, orientation as rotation vector rad), target minus current.
fn pose_error(target_r: &Mat3, target_p: &[f64; 3], q: &[f64; 6]) -> [f64; 6] {
    let (r, p) = fk_mat(q);
    let re = mat_mul(target_r, &transpose(&r));
    let w = mat_to_rotvec(&re);
    [
        target_p[0] - p[0],
        target_p[1] - p[1],
        target_p[2] - p[2],
        w[0],
        w[1],
        w[2],
    ]
}

/// Solves `a x = b` for 6x6 by Gaussian elimination with partial pivoting.
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> Option<[f64; 6]> {
    for col in 0..6 {
        let piv = (col..6).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..6 {
            let f = a[row][col] / a[col][col];
            for k in col..6 {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 6];
    for row in (0..6).rev() {
        let mut s = b[row];
        for k in row + 1..6 {
            s -= a[row][k] * x[k];
        }
        x[row] = s / a[row][row];
    }
    Some(x)
}

/// Joint limits used while solving IK, `[lo, hi]` per joint.
pub type JointLimits = [[f64; 2]; 6];

/// Damped-least-squares IK from a seed. Returns the joints and the final error norms
/// (position mm, orientation rad); `None` when it does not converge.
pub fn ik(pose: &[f64; 6], seed: &[f64; 6], limits: &JointLimits) -> Option<[f64; 6]> {
    let target_r = rpy_to_mat(pose[3], pose[4], pose[5]);
    let target_p = [pose[0], pose[1], pose[2]];
    let mut q = *seed;
    // Millimetres are scaled so that 100 mm weighs like 1 rad.
    let w = [0.01, 0.01, 0.01, 1.0, 1.0, 1.0];
    let lambda2 = 1e-4;
    for _ in 0..300 {
        let e = pose_error(&target_r, &target_p, &q);
        let pos_err = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
        let rot_err = (e[3] * e[3] + e[4] * e[4] + e[5] * e[5]).sqrt();
        if pos_err < 1e-3 && rot_err < 1e-5 {
            return Some(q);
        }
        let mut jac = [[0.0; 6]; 6];
        let h = 1e-6;
        for j in 0..6 {
            let mut qh = q;
            qh[j] += h;
            let eh = pose_error(&target_r, &target_p, &qh);
            for i in 0..6 {
                // d(current)/dq = -(d error/dq)
                jac[i][j] = -(eh[i] - e[i]) / h * w[i];
            }
        }
        let ew: [f64; 6] = std::array::from_fn(|i| e[i] * w[i]);
        let mut jtj = [[0.0; 6]; 6];
        let mut jte = [0.0; 6];
        for a in 0..6 {
            for b in 0..6 {
                jtj[a][b] = (0..6).map(|i| jac[i][a] * jac[i][b]).sum();
            }
            jtj[a][a] += lambda2;
            jte[a] = (0..6).map(|i| jac[i][a] * ew[i]).sum();
        }
        let dq = solve6(jtj, jte)?;
        let norm = dq.iter().map(|d| d * d).sum::<f64>().sqrt();
        let scale = if norm > 0.3 { 0.3 / norm } else { 1.0 };
        for j in 0..6 {
            q[j] = (q[j] + dq[j] * scale).clamp(limits[j][0], limits[j][1]);
        }
    }
    None
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut r = a % two_pi;
    if r > std::f64::consts::PI {
        r -= two_pi;
    } else if r <= -std::f64::consts::PI {
        r += two_pi;
    }
    r
}

/// Standard xArm6 joint limits (x_config.py JOINT_LIMITS, non-1305 table).
pub const XARM6_JOINT_LIMITS: JointLimits = [
    [-2.0 * std::f64::consts::PI, 2.0 * std::f64::consts::PI],
    [-2.059_488, 2.094_395],
    [-3.926_99, 0.191_986],
    [-2.0 * std::f64::consts::PI, 2.0 * std::f64::consts::PI],
    [-1.692_969, std::f64::consts::PI],
    [-2.0 * std::f64::consts::PI, 2.0 * std::f64::consts::PI],
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fk_at_zero_matches_docs() {
        let p = fk(&[0.0; 6]);
        assert!((p[0] - 207.0).abs() < 0.1, "{p:?}");
        assert!(p[1].abs() < 0.1, "{p:?}");
        assert!((p[2] - 112.0).abs() < 0.1, "{p:?}");
        assert!(
            (wrap_angle(p[3]).abs() - std::f64::consts::PI).abs() < 1e-4,
            "{p:?}"
        );
        assert!(p[4].abs() < 1e-4 && p[5].abs() < 1e-4, "{p:?}");
    }

    #[test]
    fn fk_matches_sdk_log_for_bent_pose() {
        // The log's FK of [0,-0.3,-0.5,0,0.8,0] came back as (342.72, 0, 274.58, pi, 0, 0).
        let p = fk(&[0.0, -0.3, -0.5, 0.0, 0.8, 0.0]);
        assert!(
            (p[0] - 342.724).abs() < 0.05 && (p[2] - 274.577).abs() < 0.05,
            "{p:?}"
        );
    }

    #[test]
    fn ik_inverts_fk() {
        let q = [0.3, -0.4, -0.6, 0.2, 0.9, -0.3];
        let pose = fk(&q);
        let sol = ik(
            &pose,
            &[0.0, -0.3, -0.5, 0.0, 0.8, 0.0],
            &XARM6_JOINT_LIMITS,
        )
        .expect("converges");
        let back = fk(&sol);
        for i in 0..3 {
            assert!((back[i] - pose[i]).abs() < 0.01, "{back:?} vs {pose:?}");
        }
    }

    #[test]
    fn rotvec_roundtrip() {
        for v in [[0.1, -0.2, 0.3], [0.0, 0.0, 3.1], [3.0, 0.1, 0.0]] {
            let r = rotvec_to_mat(&v);
            let back = mat_to_rotvec(&r);
            for i in 0..3 {
                assert!((back[i] - v[i]).abs() < 1e-6, "{back:?} vs {v:?}");
            }
        }
    }
}
