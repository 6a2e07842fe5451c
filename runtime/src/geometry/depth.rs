//! Depth image to world-frame point map, with the 3DFA convention.
//!
//! For pixel `(u, v)` (`u` = column index, `v` = row index, integer coordinates, no half-pixel
//! offset) with metric depth `d` along the optical axis, the world point is
//! `X = R K^-1 [u d, v d, d]^T + c`, where `R`, `c` come from the camera-to-world extrinsics.
//! The official code builds and inverts a 4x4 projection matrix; this is the same map, computed in
//! f32 with `R K^-1` folded once per camera.
//!
//! Invalid depth (zero, negative, NaN, infinite, nearer than [`DepthRange::near`] or beyond
//! [`DepthRange::far`]) never reaches the output as NaN. [`InvalidDepth`] says where such a pixel's
//! point goes; [`UnprojectStats`] counts them so a caller can refuse a frame that is mostly holes.
//!
//! Output layout: three planes (x, y, z), each `height * width` long, row-major: the
//! `(3, H, W)` layout the encoder takes. Nothing here allocates.

use half::f16;
use nalgebra::{Matrix3, Matrix4, Vector3};

use super::{GeometryError, check_len};

/// A borrowed depth image in one of the encodings cameras and datasets use.
#[derive(Debug, Clone, Copy)]
pub enum DepthImage<'a> {
    /// Metres, f32 (simulators, ZED).
    F32Metres(&'a [f32]),
    /// Metres, f16 (3DFA's zarr datasets and flowactor's episode store).
    F16Metres(&'a [f16]),
    /// Millimetres, u16 (RealSense and most RGB-D drivers); 0 means no measurement.
    U16Millimetres(&'a [u16]),
}

impl DepthImage<'_> {
    /// Number of pixels.
    pub fn len(&self) -> usize {
        match self {
            DepthImage::F32Metres(d) => d.len(),
            DepthImage::F16Metres(d) => d.len(),
            DepthImage::U16Millimetres(d) => d.len(),
        }
    }

    /// Whether the image has no pixels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The depths accepted as measurements: `near < d <= far`, in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    /// Exclusive lower bound (0 rejects zero depth, the usual "no return" code).
    pub near: f32,
    /// Inclusive upper bound: the far plane.
    pub far: f32,
}

impl DepthRange {
    /// A range, checked: `0 <= near < far`, both finite.
    pub fn new(near: f32, far: f32) -> Result<Self, GeometryError> {
        if !(near.is_finite() && far.is_finite()) {
            return Err(GeometryError::DepthRange { reason: "near and far must be finite" });
        }
        if near < 0.0 || near >= far {
            return Err(GeometryError::DepthRange { reason: "need 0 <= near < far" });
        }
        Ok(Self { near, far })
    }

    fn accepts(&self, d: f32) -> bool {
        // NaN fails both comparisons, so it is rejected here too.
        d > self.near && d <= self.far
    }
}

/// Where the point of an invalid depth pixel goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InvalidDepth {
    /// On the pixel's ray at the far plane (`d = far`): finite, behind the scene the policy
    /// attends to, and deterministic. The default.
    #[default]
    FarPlane,
    /// At the camera centre (`d = 0`): what the official code computes for a zero depth, for
    /// parity with datasets processed that way.
    CameraOrigin,
}

/// Counts from one unprojection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct UnprojectStats {
    /// Pixels whose depth was accepted.
    pub valid: usize,
    /// Pixels replaced by the [`InvalidDepth`] rule.
    pub invalid: usize,
}

impl UnprojectStats {
    /// Fraction of pixels that were invalid (0 for an empty image).
    pub fn invalid_fraction(&self) -> f32 {
        let total = self.valid + self.invalid;
        if total == 0 { 0.0 } else { self.invalid as f32 / total as f32 }
    }
}

/// A calibrated pinhole camera: intrinsics for the image as given and its pose in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    width: usize,
    height: usize,
    /// `R K^-1`: maps `[u, v, 1]` to the world-frame ray direction scaled to unit depth.
    ray: Matrix3<f32>,
    /// Camera centre in the world frame.
    origin: Vector3<f32>,
}

impl PinholeCamera {
    /// Checks `intrinsics` (an invertible pinhole `K` with positive focal lengths and last row
    /// `[0, 0, 1]`) and `camera_to_world` (rotation orthonormal with determinant +1, last row
    /// `[0, 0, 0, 1]`), then folds them for unprojection.
    pub fn new(
        width: usize,
        height: usize,
        intrinsics: &Matrix3<f32>,
        camera_to_world: &Matrix4<f32>,
    ) -> Result<Self, GeometryError> {
        let k = intrinsics;
        if k.iter().any(|x| !x.is_finite()) {
            return Err(GeometryError::Intrinsics { reason: "contains a non-finite value" });
        }
        if k[(0, 0)] <= 0.0 || k[(1, 1)] <= 0.0 {
            return Err(GeometryError::Intrinsics { reason: "focal lengths fx and fy must be positive" });
        }
        if k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || (k[(2, 2)] - 1.0).abs() > 1e-3 {
            return Err(GeometryError::Intrinsics {
                reason: "not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]",
            });
        }
        let k_inv = k.cast::<f64>().try_inverse().ok_or(GeometryError::Intrinsics { reason: "matrix is singular" })?;
        let e = camera_to_world;
        if e.iter().any(|x| !x.is_finite()) {
            return Err(GeometryError::Extrinsics { reason: "contains a non-finite value" });
        }
        let bottom = [e[(3, 0)], e[(3, 1)], e[(3, 2)], e[(3, 3)]];
        if bottom.iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > 1e-3) {
            return Err(GeometryError::Extrinsics { reason: "last row must be [0, 0, 0, 1]" });
        }
        let r: Matrix3<f64> = e.fixed_view::<3, 3>(0, 0).into_owned().cast::<f64>();
        if !super::rotation::is_rotation(&r, 1e-3) {
            return Err(GeometryError::Extrinsics { reason: "rotation block is not orthonormal with determinant +1" });
        }
        let origin = Vector3::new(e[(0, 3)], e[(1, 3)], e[(2, 3)]);
        Ok(Self { width, height, ray: (r * k_inv).cast::<f32>(), origin })
    }

    /// Image width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Image height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Camera centre in the world frame.
    pub fn origin(&self) -> Vector3<f32> {
        self.origin
    }

    /// The world point of pixel `(u, v)` at depth `d` (no validity check).
    pub fn point(&self, u: f32, v: f32, d: f32) -> Vector3<f32> {
        self.ray * Vector3::new(u, v, 1.0) * d + self.origin
    }
}

/// Unprojects `depth` (row-major, `height * width`) into `out`: three planes x, y, z of
/// `height * width` each (the `(3, H, W)` layout). Invalid pixels follow `invalid`.
pub fn unproject(
    camera: &PinholeCamera,
    depth: DepthImage<'_>,
    range: DepthRange,
    invalid: InvalidDepth,
    out: &mut [f32],
) -> Result<UnprojectStats, GeometryError> {
    let pixels = camera.width * camera.height;
    check_len("depth image", pixels, depth.len())?;
    check_len("point map (3 x height x width)", 3 * pixels, out.len())?;
    let fallback = match invalid {
        InvalidDepth::FarPlane => range.far,
        InvalidDepth::CameraOrigin => 0.0,
    };
    let (xs, rest) = out.split_at_mut(pixels);
    let (ys, zs) = rest.split_at_mut(pixels);
    let mut stats = UnprojectStats::default();
    let m = &camera.ray;
    let c = &camera.origin;
    for v in 0..camera.height {
        let vf = v as f32;
        // Row part of R K^-1 [u, v, 1]: computed once per row, not accumulated, so every
        // pixel's ray has the same rounding as a direct evaluation.
        let row = [m[(0, 1)] * vf + m[(0, 2)], m[(1, 1)] * vf + m[(1, 2)], m[(2, 1)] * vf + m[(2, 2)]];
        for u in 0..camera.width {
            let i = v * camera.width + u;
            let d = match depth {
                DepthImage::F32Metres(d) => d[i],
                DepthImage::F16Metres(d) => d[i].to_f32(),
                DepthImage::U16Millimetres(d) => f32::from(d[i]) * 1e-3,
            };
            let d = if range.accepts(d) {
                stats.valid += 1;
                d
            } else {
                stats.invalid += 1;
                fallback
            };
            let uf = u as f32;
            xs[i] = (m[(0, 0)] * uf + row[0]) * d + c.x;
            ys[i] = (m[(1, 0)] * uf + row[1]) * d + c.y;
            zs[i] = (m[(2, 0)] * uf + row[2]) * d + c.z;
        }
    }
    Ok(stats)
}
