//! The training run's random numbers: data order, augmentation, flow noise and times all come
//! from one host-side generator, the workspace's ([`Rng`], SplitMix64), whose whole state is
//! saved in every checkpoint, so that a resumed run draws exactly what the uninterrupted run would
//! have drawn.
//!
//! It must never be replaced by the device's generator (whose state a checkpoint cannot capture)
//! for anything that changes a training step.

pub use flowactor_runtime::rng::Rng;
