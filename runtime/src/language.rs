//! Instruction features the runtime can compute itself: the deterministic fallback for users
//! without CLIP. Training (`flowactor-export`) and the robot (`flowactor run`) must use the
//! same function, so it lives here, where both can reach it.
//!
//! [`fallback_features`]: `FALLBACK_TOKENS` tokens of unit-variance noise from a generator seeded
//! by a hash of the normalised instruction (lower case, whitespace collapsed), each token
//! normalised to zero mean and unit variance like CLIP's final LayerNorm output. It carries no
//! meaning, only identity: a policy trained with it distinguishes tasks by their instruction
//! string and nothing more, and it must be used at both training and deployment.
//!
//! This module never loads a language model.

/// Tokens of a fallback instruction.
pub const FALLBACK_TOKENS: usize = 8;

/// The instruction as features are keyed: whitespace collapsed, lower case.
pub fn normalize(instruction: &str) -> String {
    instruction.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

/// The deterministic fallback features (FALLBACK_TOKENS, dim) of `instruction`.
pub fn fallback_features(instruction: &str, dim: usize) -> Vec<f32> {
    // FNV-1a of the normalised text seeds a SplitMix64 stream; Box-Muller makes it Gaussian.
    let mut state = normalize(instruction)
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    let mut next = move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut out = Vec::with_capacity(FALLBACK_TOKENS * dim);
    for _ in 0..FALLBACK_TOKENS {
        let token: Vec<f64> = (0..dim)
            .map(|_| {
                let (u1, u2) = (next().max(f64::MIN_POSITIVE), next());
                (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
            })
            .collect();
        let mean = token.iter().sum::<f64>() / dim as f64;
        let var = token.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / dim as f64;
        out.extend(token.iter().map(|x| ((x - mean) / (var + 1e-5).sqrt()) as f32));
    }
    out
}
