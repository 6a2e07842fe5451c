//! Deterministic test inputs for the kernels' tests: values in [-1, 1] from a xorshift stream.

/// `len` values in [-1, 1] (steps of 0.001), the same for the same `seed`.
pub(crate) fn values(len: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s % 2001) as f32 / 1000.0 - 1.0
        })
        .collect()
}
