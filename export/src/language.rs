//! Instruction features: what CLIP's text model gives (`last_hidden_state`, (Lt, 512)), taken as
//! an input because the CLIP text model cannot run here.
//!
//! Both are defined in the runtime, which reads them on the robot too:
//! - [`InstructionBank::load`]: a safetensors file whose tensor names are the instructions and
//!   whose values are their (Lt, 512) features, precomputed wherever CLIP can run.
//! - [`fallback_features`]: for users without CLIP, a deterministic stand-in per instruction:
//!   `FALLBACK_TOKENS` tokens of unit-variance noise from a generator seeded by a hash of the
//!   normalised instruction (lower case, whitespace collapsed), each token normalised to zero mean
//!   and unit variance like CLIP's final LayerNorm output. It carries no meaning, only identity:
//!   a policy trained with it distinguishes tasks by their instruction string and nothing more,
//!   and it must be used at both training and deployment.

pub use flowactor_runtime::language::{FALLBACK_TOKENS, InstructionBank, LanguageError, fallback_features, normalize};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fallback_is_deterministic_normalised_and_distinct() {
        let a = fallback_features("Pick up the  cube", 512);
        assert_eq!(a, fallback_features("pick up the cube", 512));
        assert_ne!(a, fallback_features("insert the peg", 512));
        assert_eq!(a.len(), FALLBACK_TOKENS * 512);
        for token in a.chunks(512) {
            let mean: f32 = token.iter().sum::<f32>() / 512.0;
            let var: f32 = token.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 512.0;
            assert!(mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3);
        }
    }
}
