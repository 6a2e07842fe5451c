//! Lifting a per-pixel point map to the token grid.
//!
//! 3DFA resizes the `(3, H, W)` world point map to the feature grid `(H/s, W/s)` (stride `s` = 8
//! for the FPN level it uses) with bilinear interpolation, `align_corners = False`, no antialias.
//! This module evaluates exactly that resize: output cell `i` samples source coordinate
//! `(i + 0.5) s - 0.5`. For the even strides the backbones use, that falls halfway between pixels
//! `s i + s/2 - 1` and `s i + s/2`, so a token's position is the mean of the central 2x2 pixels
//! of its patch (rows and columns 3 and 4 of each 8x8 patch): not the patch mean, and no depth
//! filtering (flying points at depth edges are what the model was trained on).
//!
//! Output layout: token-major `(N, 3)` with `N = (H/s) (W/s)`, tokens row-major over the grid,
//! the order of the encoder's scene tokens. Nothing here allocates.

use super::{GeometryError, check_len};

/// The token grid `(rows, cols)` of an `height x width` image at `stride`, checked.
pub fn token_grid(height: usize, width: usize, stride: usize) -> Result<(usize, usize), GeometryError> {
    if stride == 0 || height == 0 || width == 0 || !height.is_multiple_of(stride) || !width.is_multiple_of(stride) {
        return Err(GeometryError::StrideMismatch { height, width, stride });
    }
    Ok((height / stride, width / stride))
}

/// One axis of the bilinear resize: the two source indices and the weight of the second.
fn source_taps(out_index: usize, stride: usize, in_len: usize) -> (usize, usize, f32) {
    // PyTorch's area_pixel_compute_source_index for align_corners=False, clamped at 0.
    let src = ((out_index as f32 + 0.5) * stride as f32 - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(in_len - 1);
    let i1 = (i0 + 1).min(in_len - 1);
    (i0, i1, src - i0 as f32)
}

/// Resizes the point map `points` (planes x, y, z of `height * width`) to the token grid at
/// `stride`, writing `(N, 3)` token positions into `out`.
pub fn lift_point_map(
    points: &[f32],
    height: usize,
    width: usize,
    stride: usize,
    out: &mut [f32],
) -> Result<(), GeometryError> {
    let (rows, cols) = token_grid(height, width, stride)?;
    let plane = height * width;
    check_len("point map (3 x height x width)", 3 * plane, points.len())?;
    check_len("token positions (N x 3)", 3 * rows * cols, out.len())?;
    for i in 0..rows {
        let (y0, y1, ly) = source_taps(i, stride, height);
        for j in 0..cols {
            let (x0, x1, lx) = source_taps(j, stride, width);
            let token = i * cols + j;
            for axis in 0..3 {
                let p = &points[axis * plane..(axis + 1) * plane];
                let top = (1.0 - lx) * p[y0 * width + x0] + lx * p[y0 * width + x1];
                let bottom = (1.0 - lx) * p[y1 * width + x0] + lx * p[y1 * width + x1];
                out[token * 3 + axis] = (1.0 - ly) * top + ly * bottom;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stride_8_is_the_mean_of_the_central_2x2_pixels() {
        let (h, w) = (16, 24);
        let plane = h * w;
        let mut points = vec![0.0f32; 3 * plane];
        for (k, p) in points.iter_mut().enumerate() {
            *p = ((k * 7919) % 1000) as f32 * 0.01;
        }
        let mut out = vec![0.0f32; 3 * 2 * 3];
        lift_point_map(&points, h, w, 8, &mut out).unwrap();
        for i in 0..2 {
            for j in 0..3 {
                for axis in 0..3 {
                    let p = |r: usize, c: usize| points[axis * plane + r * w + c];
                    let (r, c) = (8 * i + 3, 8 * j + 3);
                    let mean = (p(r, c) + p(r, c + 1) + p(r + 1, c) + p(r + 1, c + 1)) / 4.0;
                    let got = out[(i * 3 + j) * 3 + axis];
                    assert!((got - mean).abs() < 1e-5, "token ({i},{j}) axis {axis}: {got} vs {mean}");
                }
            }
        }
    }

    #[test]
    fn rejects_sizes_that_are_not_multiples_of_the_stride() {
        let points = vec![0.0f32; 3 * 20 * 16];
        let mut out = vec![0.0f32; 3 * 4];
        let err = lift_point_map(&points, 20, 16, 8, &mut out).unwrap_err();
        assert!(matches!(err, GeometryError::StrideMismatch { height: 20, width: 16, stride: 8 }));
    }
}
