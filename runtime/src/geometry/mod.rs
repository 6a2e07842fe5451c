//! The geometry core shared by training (`flowactor-export`) and inference (this crate).
//!
//! Everything here follows the official 3DFA conventions (see `docs/ARCHITECTURE.md` and the spec):
//!
//! - [`depth`]: depth image to a world-frame point map, `X = R K^-1 [u d, v d, d] + c`, with
//!   `u` the column and `v` the row index (integer coordinates) and camera-to-world extrinsics;
//! - [`lift`]: the point map resized to the token grid exactly as 3DFA's bilinear interpolation does;
//! - [`resample`]: a camera frame of any size cropped and scaled to the policy's image size, its
//!   intrinsics adjusted (colour box-filtered, depth nearest);
//! - [`rotation`]: quaternion xyzw, rotation matrix and the 6D representation (first two columns);
//! - [`workspace`]: positions normalised to [-1, 1] by the workspace bounds, and back.
//!
//! Every function writes into buffers the caller owns (slices or fixed-size arrays) and never
//! allocates: the runtime calls them inside `Policy::step`. A wrong buffer size is an error, not a
//! panic, and no function here ever writes a NaN.

pub mod depth;
pub mod lift;
pub mod resample;
pub mod rotation;
pub mod workspace;

pub use depth::{DepthImage, DepthRange, InvalidDepth, PinholeCamera, UnprojectStats, unproject};
pub use lift::{lift_point_map, token_grid};
pub use resample::{Crop, Resample};
pub use rotation::{
    canonical_quat_xyzw, matrix_to_quat_xyzw, matrix_to_rot6d, quat_xyzw_to_matrix, quat_xyzw_to_rot6d,
    rot6d_to_matrix, rot6d_to_quat_xyzw,
};
pub use workspace::Workspace;

/// What went wrong in a geometry function. Every variant names the offending input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GeometryError {
    /// A caller buffer has the wrong number of elements.
    #[error("{what}: expected {expected} elements, got {got}")]
    BufferSize { what: &'static str, expected: usize, got: usize },
    /// An image size is not a multiple of the token stride (or is empty).
    #[error(
        "image {height}x{width} cannot be lifted with stride {stride}: both sides must be positive multiples of it"
    )]
    StrideMismatch { height: usize, width: usize, stride: usize },
    /// The intrinsics matrix cannot be inverted or is not a pinhole matrix.
    #[error("intrinsics: {reason}")]
    Intrinsics { reason: &'static str },
    /// The camera-to-world matrix is not a rigid transform.
    #[error("extrinsics: {reason}")]
    Extrinsics { reason: &'static str },
    /// The depth range is empty or not finite.
    #[error("depth range: {reason}")]
    DepthRange { reason: &'static str },
    /// A quaternion, matrix or 6D vector does not describe a rotation.
    #[error("rotation: {reason}")]
    Rotation { reason: &'static str },
    /// A frame cannot be taken to the policy's image size.
    #[error("resampling: {reason}")]
    Resample { reason: &'static str },
    /// The workspace bounds are empty or not finite.
    #[error("workspace bounds: {reason}")]
    Workspace { reason: &'static str },
}

pub(crate) fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), GeometryError> {
    if expected == got { Ok(()) } else { Err(GeometryError::BufferSize { what, expected, got }) }
}
