//! Workspace normalisation of positions.
//!
//! 3DFA regresses positions normalised per axis to [-1, 1] by the workspace bounds:
//! `n = 2 (p - min) / (max - min) - 1`. The bounds are computed from the training set's action
//! positions (plus a buffer) and travel with the model, so training and inference use the same
//! numbers by construction.

use nalgebra::Point3;

use super::{GeometryError, check_len};

/// Per-axis workspace bounds in world metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    min: [f32; 3],
    max: [f32; 3],
}

impl Workspace {
    /// Bounds, checked: finite and `min < max` on every axis.
    ///
    /// ```
    /// use flowactor_runtime::geometry::Workspace;
    /// use nalgebra::Point3;
    /// let w = Workspace::new([-0.5, 0.0, 0.0], [0.5, 1.0, 0.5])?;
    /// // The workspace maps onto [-1, 1] on every axis, and back.
    /// let n = w.normalize(&Point3::new(0.0, 1.0, 0.125));
    /// assert_eq!(n, Point3::new(0.0, 1.0, -0.5));
    /// assert_eq!(w.denormalize(&n), Point3::new(0.0, 1.0, 0.125));
    /// // Impossible bounds are an error, not a division by zero later.
    /// assert!(Workspace::new([0.0; 3], [0.0, 1.0, 1.0]).is_err());
    /// # Ok::<(), flowactor_runtime::geometry::GeometryError>(())
    /// ```
    pub fn new(min: [f32; 3], max: [f32; 3]) -> Result<Self, GeometryError> {
        if min.iter().chain(max.iter()).any(|x| !x.is_finite()) {
            return Err(GeometryError::Workspace { reason: "bounds must be finite" });
        }
        if min.iter().zip(max.iter()).any(|(lo, hi)| lo >= hi) {
            return Err(GeometryError::Workspace { reason: "min must be below max on every axis" });
        }
        Ok(Self { min, max })
    }

    /// Lower bounds (x, y, z).
    pub fn min(&self) -> [f32; 3] {
        self.min
    }

    /// Upper bounds (x, y, z).
    pub fn max(&self) -> [f32; 3] {
        self.max
    }

    /// World position to normalised coordinates.
    pub fn normalize(&self, p: &Point3<f32>) -> Point3<f32> {
        Point3::from(std::array::from_fn(|a| 2.0 * (p[a] - self.min[a]) / (self.max[a] - self.min[a]) - 1.0))
    }

    /// Normalised coordinates to world position.
    pub fn denormalize(&self, n: &Point3<f32>) -> Point3<f32> {
        Point3::from(std::array::from_fn(|a| (n[a] + 1.0) * 0.5 * (self.max[a] - self.min[a]) + self.min[a]))
    }

    /// Normalises packed `[x, y, z, x, y, z, ...]` positions in place.
    pub fn normalize_in_place(&self, xyz: &mut [f32]) -> Result<(), GeometryError> {
        self.map_in_place(xyz, |p| self.normalize(p))
    }

    /// Denormalises packed `[x, y, z, x, y, z, ...]` positions in place.
    pub fn denormalize_in_place(&self, xyz: &mut [f32]) -> Result<(), GeometryError> {
        self.map_in_place(xyz, |p| self.denormalize(p))
    }

    fn map_in_place(&self, xyz: &mut [f32], f: impl Fn(&Point3<f32>) -> Point3<f32>) -> Result<(), GeometryError> {
        check_len("packed positions (multiple of 3)", xyz.len() / 3 * 3, xyz.len())?;
        for p in xyz.chunks_exact_mut(3) {
            let q = f(&Point3::new(p[0], p[1], p[2]));
            p.copy_from_slice(&[q.x, q.y, q.z]);
        }
        Ok(())
    }
}
