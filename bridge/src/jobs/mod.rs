//! The bridge's jobs: what each `flowactor` robot subcommand runs, one module each.
//!
//! What it is for: [`run`] (the robot loop: inputs, policy thread, control ticks), [`record`]
//! (episodes from the robot's topics into the episode store), [`import`] (a rosbag2 bag of the
//! same topics into the store, through the recorder's sampler), [`replay`] (a recorded episode
//! published as the drivers would), [`gateway`] (the drivers' camera images served over
//! iceoryx2), [`enable`] (the operator's dead-man switch and the status it reads back),
//! [`bench`] (transport latency) and [`check`] (configuration files). A job is built
//! from the bridge's rooms (transport, observation, control, safety, kinematics, the store
//! layout).
//!
//! What it must never do: import another job: what two jobs share lives in the room that owns
//! its data.

pub mod bench;
pub mod check;
pub mod enable;
pub mod gateway;
pub mod import;
pub mod record;
pub mod replay;
pub mod run;
