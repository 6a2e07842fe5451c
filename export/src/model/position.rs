//! Positional encodings of 3DFA (`3dfa/modeling/utils/position_encodings.py`).
//!
//! - [`sinusoid`]: `[sin(x w_j), cos(x w_j)]`, `w_j = exp(-j ln(10000) / (h - 1))`, `h = D/2`,
//!   for the denoising time t (not scaled by 1000) and the trajectory index.
//! - [`Rotary3d`]: 3D rotary encoding over the full C-dim vector: C is split into x/y/z blocks
//!   (`d = floor(C/3)`, made even; z takes the rest), each block rotates pairs `(2i, 2i+1)` by
//!   `p_axis * w_i` with `w_i = exp(-2i ln(10000) / d)`, positions in world metres. Rotation is
//!   applied to queries and keys after projection and before the head split, so with
//!   head_dim 15 some pairs straddle two heads, exactly as the official code does.

use burn::tensor::{Device, Tensor, TensorData};

/// Sinusoidal embedding of scalars `x` (B,) into (B, dim).
pub(crate) fn sinusoid(x: Tensor<1>, dim: usize) -> Tensor<2> {
    let half = dim / 2;
    let freqs = sinusoid_frequencies(dim);
    let device = x.device();
    let w = Tensor::<2>::from_data(TensorData::new(freqs, [1, half]), &device);
    let angles = x.unsqueeze_dim::<2>(1) * w; // (B, half)
    Tensor::cat(vec![angles.clone().sin(), angles.cos()], 1)
}

/// The `dim / 2` frequencies of [`sinusoid`], computed in f32 as the official code does.
pub(crate) fn sinusoid_frequencies(dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half as f64 - 1.0);
    (0..half).map(|j| (j as f32 * -(scale as f32)).exp()).collect()
}

/// Cosines and sines of the 3D rotary encoding for a set of positions, (B, L, C) each.
#[derive(Debug, Clone)]
pub(crate) struct Rotary3d {
    cos: Tensor<3>,
    sin: Tensor<3>,
}

impl Rotary3d {
    /// Encodes positions (B, L, 3) for width `dim`, every frequency multiplied by `scale`.
    pub(crate) fn new(positions: Tensor<3>, dim: usize, scale: f32) -> Self {
        let device = positions.device();
        let angles = positions.matmul(frequency_matrix(dim, scale, &device).unsqueeze_dim(0));
        Self { cos: angles.clone().cos(), sin: angles.sin() }
    }

    /// Rotates `x` (B, L, C): `x cos + rot(x) sin`, `rot(x)_{2i} = -x_{2i+1}`, `rot(x)_{2i+1} = x_{2i}`.
    pub(crate) fn apply(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, l, c] = x.dims();
        let pairs = x.clone().reshape([b, l, c / 2, 2]);
        let even = pairs.clone().narrow(3, 0, 1);
        let odd = pairs.narrow(3, 1, 1);
        let rotated = Tensor::cat(vec![odd.neg(), even], 3).reshape([b, l, c]);
        x * self.cos.clone() + rotated * self.sin.clone()
    }

    /// Concatenates two encodings along the token axis.
    pub(crate) fn cat(a: &Self, b: &Self) -> Self {
        Self {
            cos: Tensor::cat(vec![a.cos.clone(), b.cos.clone()], 1),
            sin: Tensor::cat(vec![a.sin.clone(), b.sin.clone()], 1),
        }
    }
}

/// (3, C): row `a` holds the angular frequency of every channel that axis `a` drives, 0 elsewhere,
/// so `positions @ M` gives each channel's angle with one exact product per entry.
fn frequency_matrix(dim: usize, scale: f32, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(rotary_frequency_matrix(dim, scale), [3, dim]), device)
}

/// The values of the (3, C) rotary frequency matrix, row-major, multiplied by `scale`
/// (`PolicyConfig::rotary_scale`; at 1.0 exactly the official values).
pub(crate) fn rotary_frequency_matrix(dim: usize, scale: f32) -> Vec<f32> {
    let mut d = dim / 3;
    if d % 2 == 1 {
        d -= 1;
    }
    let widths = [d, d, dim - 2 * d];
    let mut m = vec![0.0f32; 3 * dim];
    let mut offset = 0;
    for (axis, &w) in widths.iter().enumerate() {
        let decay = -(10000f64).ln() as f32 / w as f32;
        for i in 0..w / 2 {
            let f = ((2 * i) as f32 * decay).exp() * scale;
            m[axis * dim + offset + 2 * i] = f;
            m[axis * dim + offset + 2 * i + 1] = f;
        }
        offset += w;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rotary_scale_multiplies_every_frequency_and_one_keeps_the_official_values() {
        let official = rotary_frequency_matrix(60, 1.0);
        // Axis x drives channels 0..20 at 10000^(-2i/20), i = 0..9: 1 rad/m at the top.
        assert_eq!(official[0], 1.0);
        assert!((official[2] - 10000f32.powf(-0.1)).abs() < 1e-6, "{}", official[2]);
        let scaled = rotary_frequency_matrix(60, 30.0);
        for (a, b) in official.iter().zip(&scaled) {
            assert!((b - 30.0 * a).abs() <= 1e-5 * b.abs(), "{a} -> {b}");
        }
        assert_eq!(scaled.iter().filter(|f| **f != 0.0).count(), 60, "one axis per channel");
    }
}
