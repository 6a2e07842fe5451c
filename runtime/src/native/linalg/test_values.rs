//! Deterministic test inputs for the kernels' tests: values in [-1, 1] from the workspace's
//! generator ([`crate::rng::Rng`]).

/// `len` values in [-1, 1] (steps of 0.001), the same for the same `seed`.
pub(crate) fn values(len: usize, seed: u32) -> Vec<f32> {
    let mut rng = crate::rng::Rng::new(u64::from(seed));
    (0..len).map(|_| (rng.next_u64() % 2001) as f32 / 1000.0 - 1.0).collect()
}
