//! Rigid-body maths on 4x4 homogeneous transforms and screws (Modern Robotics' notation): the
//! exponential of a revolute screw, the adjoint, the rotation logarithm, rigid inverses.
//!
//! Pure functions of fixed-size nalgebra values: no allocation, no panic.

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3, Vector6};

/// Axis times angle of a rotation matrix, angle in [0, pi]. Goes through a quaternion (Shepperd's
/// method in nalgebra), which stays accurate near pi where the skew-part formula breaks down.
pub(super) fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    let (mut w, mut v) = (q.w, q.imag());
    if w < 0.0 {
        // q and -q are the same rotation; w >= 0 picks the angle in [0, pi].
        w = -w;
        v = -v;
    }
    let s = v.norm();
    if s < 1e-12 {
        // sin(angle/2) ~ angle/2: the log is 2v to first order.
        return 2.0 * v;
    }
    v * (2.0 * s.atan2(w) / s)
}

/// The angle of the rotation between two rotation matrices (radians, in [0, pi]): the rotation
/// error [`IkSolution`] reports.
pub fn rotation_angle(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    rotation_log(&(a * b.transpose())).norm()
}

pub(super) fn translation(t: &Matrix4<f64>) -> Vector3<f64> {
    t.fixed_view::<3, 1>(0, 3).into_owned()
}

fn skew(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// `e^[S] theta` for a revolute screw (unit angular part), Modern Robotics eq. 3.88.
pub(super) fn exp_screw(s: &Vector6<f64>, theta: f64) -> Matrix4<f64> {
    let w = Vector3::new(s[0], s[1], s[2]);
    let v = Vector3::new(s[3], s[4], s[5]);
    let k = skew(&w);
    let k2 = k * k;
    let (sin, cos) = theta.sin_cos();
    let r = Matrix3::identity() + k * sin + k2 * (1.0 - cos);
    let p = (Matrix3::identity() * theta + k * (1.0 - cos) + k2 * (theta - sin)) * v;
    let mut t = Matrix4::<f64>::identity();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    t.fixed_view_mut::<3, 1>(0, 3).copy_from(&p);
    t
}

/// `Ad(T) S` for a twist `S = (w, v)`.
pub(super) fn adjoint(t: &Matrix4<f64>, s: &Vector6<f64>) -> Vector6<f64> {
    let r = t.fixed_view::<3, 3>(0, 0).into_owned();
    let p = translation(t);
    let w = r * Vector3::new(s[0], s[1], s[2]);
    let v = p.cross(&w) + r * Vector3::new(s[3], s[4], s[5]);
    Vector6::new(w.x, w.y, w.z, v.x, v.y, v.z)
}

/// Inverse of a rigid transform: `[R^T | -R^T t]` (exact for a rotation, unlike a general
/// inverse that could fail).
pub(super) fn rigid_inverse(t: &Matrix4<f64>) -> Matrix4<f64> {
    let rt = t.fixed_view::<3, 3>(0, 0).transpose();
    let p = -(rt * translation(t));
    let mut out = Matrix4::<f64>::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&p);
    out
}

#[cfg(test)]
mod tests {
    use std::f64::consts::PI;

    use super::*;

    #[test]
    fn exp_screw_matches_a_rotation_about_z() {
        let s = Vector6::new(0.0, 0.0, 1.0, 0.0, 0.0, 0.0);
        let t = exp_screw(&s, PI / 2.0);
        let expected = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!((t.fixed_view::<3, 3>(0, 0) - expected).abs().max() < 1e-12);
        assert!(translation(&t).norm() < 1e-12);
    }

    #[test]
    fn rotation_log_is_accurate_near_pi() {
        let axis = Vector3::new(1.0, 2.0, -0.5).normalize();
        for angle in [0.0, 1e-9, 0.3, PI - 1e-9, PI] {
            let r = Rotation3::from_scaled_axis(axis * angle).into_inner();
            let w = rotation_log(&r);
            assert!((w.norm() - angle).abs() < 1e-7, "angle {angle}: got {}", w.norm());
            // Near pi, the axis is defined up to sign.
            let r_back = Rotation3::from_scaled_axis(w).into_inner();
            assert!((r_back - r).abs().max() < 1e-7);
        }
    }

    #[test]
    fn rigid_inverse_inverts() {
        let r = Rotation3::from_euler_angles(0.1, -0.4, 2.0).into_inner();
        let mut t = Matrix4::<f64>::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        t.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(0.3, -1.0, 2.0));
        assert!((rigid_inverse(&t) * t - Matrix4::identity()).abs().max() < 1e-12);
    }
}
