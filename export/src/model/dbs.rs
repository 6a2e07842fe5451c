//! Density-biased sampling (`3dfa/modeling/encoder/multimodal/base_encoder.py`): keep the scene
//! tokens that are most distinct in feature space.
//!
//! Pairwise Euclidean distances between the (language-conditioned) token features, computed as
//! `sqrt(max(|a|^2 + |b|^2 - 2 a.b, 1e-30))` like `torch.cdist` does for large sets; each token's
//! score is the mean of its k = 8 smallest distances (itself, at distance ~0, included); the
//! M = N / f tokens with the largest scores are kept, sorted by score. Deterministic, and no
//! gradient flows through the choice. Cost O(N^2 C) time and N^2 memory.

use burn::tensor::{Int, Tensor};

/// Neighbours in the score, self included (official value).
pub(crate) const NEIGHBOURS: usize = 8;

/// Indices (B, M) of the kept tokens of `feats` (B, N, C), by descending score.
pub(crate) fn sample_indices(feats: &Tensor<3>, keep: usize) -> Tensor<2, Int> {
    let feats = feats.clone().detach();
    let [b, n, _] = feats.dims();
    let sq = feats.clone().powf_scalar(2.0).sum_dim(2); // (B, N, 1)
    let gram = feats.clone().matmul(feats.swap_dims(1, 2)); // (B, N, N)
    let d2 = sq.clone() + sq.swap_dims(1, 2) - gram * 2.0;
    let dist = d2.clamp_min(1e-30).sqrt();
    let k = NEIGHBOURS.min(n);
    let nearest = dist.neg().topk(k, 2); // the k smallest, negated
    let score = nearest.sum_dim(2).reshape([b, n]) / -(k as f64);
    let (_, idx) = score.topk_with_indices(keep, 1);
    idx
}

/// Gathers rows `idx` (B, M) of `x` (B, N, D).
pub(crate) fn gather_tokens(x: Tensor<3>, idx: &Tensor<2, Int>) -> Tensor<3> {
    let [b, m] = idx.dims();
    let [_, _, d] = x.dims();
    x.gather(1, idx.clone().reshape([b, m, 1]).expand([b, m, d]))
}
