//! Rotations as 3DFA represents them.
//!
//! - Quaternions are `[x, y, z, w]` (xyzw), the order of the policy's proprioception and actions.
//!   3DDA's released weights were broken once by a wxyz/xyzw mix-up; every function here names its
//!   order, and nothing else in flowactor converts between them.
//! - The 6D representation is the first two columns of the rotation matrix, column-major:
//!   `[R00, R10, R20, R01, R11, R21]`, not normalised further (what the model regresses).
//! - Its inverse is the Gram-Schmidt map of the official code: `x = normalize(c1)`,
//!   `z = normalize(x × c2)`, `y = z × x`, `R = [x y z]`.
//! - Matrix to quaternion picks the best-conditioned of the four standard candidates, then
//!   returns the canonical sign ([`canonical_quat_xyzw`]): `q` and `-q` are the same rotation, and
//!   one fixed choice makes outputs comparable and deterministic.
//!
//! Degenerate input (zero or non-finite quaternion, parallel 6D columns) is an error: the safety
//! layer holds the arm instead of acting on a rotation that was never predicted.

use nalgebra::{Matrix3, Vector3};

use super::GeometryError;

/// Below this norm a vector is treated as zero: far below anything a trained network or a sensor
/// produces, far above f32 rounding of unit vectors.
const DEGENERATE_NORM: f32 = 1e-6;

/// Whether `m` is orthonormal with determinant +1, to `tol` per element.
pub(crate) fn is_rotation(m: &Matrix3<f64>, tol: f64) -> bool {
    let gram = m.transpose() * m - Matrix3::identity();
    gram.iter().all(|x| x.abs() <= tol) && (m.determinant() - 1.0).abs() <= tol
}

/// `q` scaled to unit norm, or an error for a zero or non-finite quaternion.
pub fn normalize_quat_xyzw(q: [f32; 4]) -> Result<[f32; 4], GeometryError> {
    if q.iter().any(|x| !x.is_finite()) {
        return Err(GeometryError::Rotation { reason: "quaternion has a non-finite component" });
    }
    let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm < DEGENERATE_NORM {
        return Err(GeometryError::Rotation { reason: "quaternion has zero norm" });
    }
    Ok(q.map(|x| x / norm))
}

/// The canonical sign of a unit quaternion: `w > 0`, or `w = 0` and the first non-zero of
/// `x, y, z` positive.
pub fn canonical_quat_xyzw(q: [f32; 4]) -> [f32; 4] {
    let [x, y, z, w] = q;
    let first = [w, x, y, z].into_iter().find(|c| *c != 0.0).unwrap_or(0.0);
    if first < 0.0 { q.map(|c| -c) } else { q }
}

/// Rotation matrix of quaternion `q` (xyzw), normalised first.
pub fn quat_xyzw_to_matrix(q: [f32; 4]) -> Result<Matrix3<f32>, GeometryError> {
    let [x, y, z, w] = normalize_quat_xyzw(q)?;
    Ok(Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    ))
}

/// The 6D representation of `m`: its first two columns, `[R00, R10, R20, R01, R11, R21]`.
pub fn matrix_to_rot6d(m: &Matrix3<f32>) -> [f32; 6] {
    [m[(0, 0)], m[(1, 0)], m[(2, 0)], m[(0, 1)], m[(1, 1)], m[(2, 1)]]
}

/// The 6D representation of quaternion `q` (xyzw).
///
/// ```
/// use flowactor_runtime::geometry::rotation::{quat_xyzw_to_rot6d, rot6d_to_quat_xyzw};
/// // A quarter turn about z: the first column is y, the second -x.
/// let q = [0.0, 0.0, std::f32::consts::FRAC_1_SQRT_2, std::f32::consts::FRAC_1_SQRT_2];
/// let r = quat_xyzw_to_rot6d(q)?;
/// assert!(r.iter().zip([0.0, 1.0, 0.0, -1.0, 0.0, 0.0]).all(|(a, b)| (a - b).abs() < 1e-6));
/// // And back through the official Gram-Schmidt map, with the canonical sign (w > 0).
/// let back = rot6d_to_quat_xyzw(r)?;
/// assert!(back.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-6));
/// # Ok::<(), flowactor_runtime::geometry::GeometryError>(())
/// ```
pub fn quat_xyzw_to_rot6d(q: [f32; 4]) -> Result<[f32; 6], GeometryError> {
    Ok(matrix_to_rot6d(&quat_xyzw_to_matrix(q)?))
}

/// The rotation matrix of a 6D vector by the official Gram-Schmidt map.
pub fn rot6d_to_matrix(r: [f32; 6]) -> Result<Matrix3<f32>, GeometryError> {
    if r.iter().any(|x| !x.is_finite()) {
        return Err(GeometryError::Rotation { reason: "6D rotation has a non-finite component" });
    }
    let c1 = Vector3::new(r[0], r[1], r[2]);
    let c2 = Vector3::new(r[3], r[4], r[5]);
    let n1 = c1.norm();
    if n1 < DEGENERATE_NORM {
        return Err(GeometryError::Rotation { reason: "6D rotation: first column is zero" });
    }
    let x = c1 / n1;
    let z = x.cross(&c2);
    let nz = z.norm();
    if nz < DEGENERATE_NORM {
        return Err(GeometryError::Rotation { reason: "6D rotation: second column is zero or parallel to the first" });
    }
    let z = z / nz;
    let y = z.cross(&x);
    Ok(Matrix3::from_columns(&[x, y, z]))
}

/// The quaternion (xyzw, canonical sign) of rotation matrix `m`.
///
/// Of the four candidates (each computed from the largest of `1 ± m00 ± m11 ± m22`), the one with
/// the largest denominator is taken, so the result is well conditioned for every rotation.
pub fn matrix_to_quat_xyzw(m: &Matrix3<f32>) -> Result<[f32; 4], GeometryError> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err(GeometryError::Rotation { reason: "matrix has a non-finite element" });
    }
    let (m00, m11, m22) = (m[(0, 0)], m[(1, 1)], m[(2, 2)]);
    // 4 w^2, 4 x^2, 4 y^2, 4 z^2 of the quaternion.
    let four_sq = [1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22];
    let mut best = 0;
    for k in 1..4 {
        if four_sq[k] > four_sq[best] {
            best = k;
        }
    }
    let s = 2.0 * four_sq[best].max(0.0).sqrt();
    if s < DEGENERATE_NORM {
        return Err(GeometryError::Rotation { reason: "matrix is not a rotation" });
    }
    let (w, x, y, z) = match best {
        0 => (s / 4.0, (m[(2, 1)] - m[(1, 2)]) / s, (m[(0, 2)] - m[(2, 0)]) / s, (m[(1, 0)] - m[(0, 1)]) / s),
        1 => ((m[(2, 1)] - m[(1, 2)]) / s, s / 4.0, (m[(1, 0)] + m[(0, 1)]) / s, (m[(0, 2)] + m[(2, 0)]) / s),
        2 => ((m[(0, 2)] - m[(2, 0)]) / s, (m[(1, 0)] + m[(0, 1)]) / s, s / 4.0, (m[(2, 1)] + m[(1, 2)]) / s),
        _ => ((m[(1, 0)] - m[(0, 1)]) / s, (m[(0, 2)] + m[(2, 0)]) / s, (m[(2, 1)] + m[(1, 2)]) / s, s / 4.0),
    };
    Ok(canonical_quat_xyzw(normalize_quat_xyzw([x, y, z, w])?))
}

/// The quaternion (xyzw, canonical sign) of a 6D vector: Gram-Schmidt, then
/// [`matrix_to_quat_xyzw`].
pub fn rot6d_to_quat_xyzw(r: [f32; 6]) -> Result<[f32; 4], GeometryError> {
    matrix_to_quat_xyzw(&rot6d_to_matrix(r)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_half_turn() {
        assert_eq!(quat_xyzw_to_rot6d([0.0, 0.0, 0.0, 1.0]).unwrap(), [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        // Half turn about z: w = 0, canonical sign makes z positive.
        let m = Matrix3::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0);
        assert_eq!(matrix_to_quat_xyzw(&m).unwrap(), [0.0, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        assert!(normalize_quat_xyzw([0.0; 4]).is_err());
        assert!(normalize_quat_xyzw([f32::NAN, 0.0, 0.0, 1.0]).is_err());
        assert!(rot6d_to_matrix([1.0, 0.0, 0.0, 2.0, 0.0, 0.0]).is_err());
        assert!(rot6d_to_matrix([0.0; 6]).is_err());
    }
}
