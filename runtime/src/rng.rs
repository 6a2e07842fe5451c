//! The workspace's one generator of random numbers: SplitMix64, seedable, with uniform and normal
//! values drawn from it (Box-Muller). The same seed gives the same stream on every machine, with
//! no dependency and no allocation; its whole state is one u64.
//!
//! It draws the policy's denoising noise and the simulator oracles' perturbations, the fallback
//! instruction features, the check command's inputs, training's data order, augmentation and flow
//! noise (its state saved in every checkpoint, so a resumed run draws what the uninterrupted run
//! would have drawn), and the kernels' test inputs. What it must never do: change what an existing
//! method returns for a seed (the committed policy's chunks depend on [`Rng::fill_normal`] bit for
//! bit), or serve anything that needs cryptographic or statistical-suite quality.

use serde::{Deserialize, Serialize};

/// SplitMix64 state.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1): 53 random bits, never 0 (so its logarithm is finite).
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Uniform in [0, 1) on the grid of 2^-53.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [0, 1) on the grid of 2^-24, in f32.
    pub fn unit_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// One standard normal value.
    pub fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// Standard normal values, two per pair of uniforms.
    pub fn fill_normal(&mut self, out: &mut [f32]) {
        for pair in out.chunks_mut(2) {
            let (u, v) = (self.uniform(), self.uniform());
            let r = (-2.0 * u.ln()).sqrt();
            let a = std::f64::consts::TAU * v;
            pair[0] = (r * a.cos()) as f32;
            if pair.len() > 1 {
                pair[1] = (r * a.sin()) as f32;
            }
        }
    }

    /// `sigmoid(u)`, `u ~ N(0, std^2)`: 3DFA's logit-normal flow time.
    pub fn logit_normal(&mut self, std: f64) -> f64 {
        1.0 / (1.0 + (-std * self.normal()).exp())
    }

    /// A uniformly random permutation of `0..n` (Fisher-Yates).
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut p: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = (self.next_u64() % (i as u64 + 1)) as usize;
            p.swap(i, j);
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::Rng;

    #[test]
    fn the_same_seed_gives_the_same_stream_and_the_moments_are_normal() {
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        let mut x = vec![0.0f32; 20_001];
        a.fill_normal(&mut x);
        let mut y = vec![0.0f32; 20_001];
        b.fill_normal(&mut y);
        assert_eq!(x, y);
        let n = x.len() as f64;
        let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = x.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
        let single: Vec<f64> = (0..20_000).map(|_| a.normal()).collect();
        let m = single.iter().sum::<f64>() / single.len() as f64;
        assert!(m.abs() < 0.03 && single.iter().all(|v| v.is_finite()), "mean {m}");
        assert_ne!(Rng::new(8).next_u64(), Rng::new(7).next_u64());
    }

    #[test]
    fn the_uniforms_of_one_draw_share_its_bits() {
        // Each uniform is the top bits of one `next_u64`, so streams that use different ones stay
        // in step, and [0, 1) reaches neither 1 nor, in (0, 1), 0.
        let mut r = Rng::new(3);
        let draws: Vec<u64> = (0..1000).map(|_| r.next_u64()).collect();
        let (mut a, mut b, mut c) = (Rng::new(3), Rng::new(3), Rng::new(3));
        for &d in &draws {
            assert_eq!(a.unit(), (d >> 11) as f64 / (1u64 << 53) as f64);
            assert_eq!(b.unit_f32(), (d >> 40) as f32 / (1u64 << 24) as f32);
            let u = c.uniform();
            assert!(u > 0.0 && u < 1.0);
        }
    }

    #[test]
    fn permutations_hold_every_index_once_and_logit_normal_times_lie_in_the_unit_interval() {
        let mut r = Rng::new(11);
        let mut p = r.permutation(50);
        p.sort_unstable();
        assert_eq!(p, (0..50).collect::<Vec<_>>());
        assert!((0..1000).map(|_| r.logit_normal(1.0)).all(|t| t > 0.0 && t < 1.0));
    }
}
