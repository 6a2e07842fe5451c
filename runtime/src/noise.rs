//! A small, fast, seedable source of uniform and normal numbers (SplitMix64 and Box-Muller): the
//! same seed gives the same stream on every machine, with no dependency and no allocation.
//!
//! It draws the policy's denoising noise and the simulator oracles' perturbations. It is not for
//! anything that needs cryptographic or statistical-suite quality.

/// SplitMix64 state.
#[derive(Debug, Clone)]
pub struct Noise(u64);

impl Noise {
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
}

#[cfg(test)]
mod tests {
    use super::Noise;

    #[test]
    fn the_same_seed_gives_the_same_stream_and_the_moments_are_normal() {
        let (mut a, mut b) = (Noise::new(7), Noise::new(7));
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
        assert_ne!(Noise::new(8).next_u64(), Noise::new(7).next_u64());
    }
}
