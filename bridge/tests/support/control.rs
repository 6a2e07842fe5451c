//! Shared by the control tests: a simulated robot around a [`Controller`] on a manual clock.

#![allow(dead_code)]

use flowactor_bridge::clock::{MS, Nanos};
use flowactor_bridge::control::{
    ArmCommand, ControlInputs, ControlSettings, Controller, Enable, ExecutionChoices, HandAction, SecondPublishers,
    Status, TimedChunk,
};
use flowactor_bridge::kinematics::{Joints, START_ARM_POSE};
use flowactor_bridge::observation::{ArmSample, MAX_ARMS};
use flowactor_runtime::config::RobotConfig;

/// A robot whose arms follow every command exactly, and whose inputs a test can freeze.
pub struct Rig {
    pub robot: RobotConfig,
    pub ctl: Controller,
    pub now: Nanos,
    pub measured: [ArmSample; MAX_ARMS],
    pub camera_received: Option<Nanos>,
    pub operator_enabled: bool,
    /// The operator's publisher refreshes its input every tick while true.
    pub operator_live: bool,
    pub enable_received: Nanos,
    /// Joint states stop updating while false.
    pub joints_live: bool,
    pub camera_live: bool,
    pub history: Vec<(Nanos, Status, Vec<ArmCommand>)>,
    /// When `run` last offered a chunk.
    pub last_offer: Nanos,
    /// A command publish in progress since this time (a stuck link), as the command link reports it.
    pub publish_busy_since: Option<Nanos>,
    /// What the transports report of second publishers on this tick.
    pub second_publishers: SecondPublishers,
    /// The policy thread panicked.
    pub policy_crashed: bool,
}

pub const PERIOD: Nanos = 20 * MS;

impl Rig {
    pub fn new() -> Self {
        Self::with_robot(super::sim_robot())
    }

    /// The rig around `robot` (the simulated ALOHA's file, changed by a test).
    pub fn with_robot(robot: RobotConfig) -> Self {
        let settings = ControlSettings::from_robot(&robot, ExecutionChoices::basic(100 * MS));
        let ctl = Controller::new(&robot, settings).unwrap();
        let start = Joints::from(START_ARM_POSE);
        let s = ArmSample { joints: start, gripper_joint: 0.0, gripper_openness: 0.3, stamp: 0, received: 0 };
        Self {
            robot,
            ctl,
            now: 1_000 * MS,
            measured: [s; MAX_ARMS],
            camera_received: None,
            operator_enabled: true,
            operator_live: true,
            enable_received: 0,
            joints_live: true,
            camera_live: true,
            history: Vec::new(),
            last_offer: 0,
            publish_busy_since: None,
            second_publishers: SecondPublishers::default(),
            policy_crashed: false,
        }
    }

    /// The start pose of every arm as a chunk of `steps` 20 ms steps observed at `obs`, shifted by `dx`.
    pub fn chunk(&self, obs: Nanos, steps: usize, dx: f64) -> Box<TimedChunk> {
        let mut actions = heapless::Vec::new();
        for i in 0..steps {
            let mut step =
                [HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.5 };
                    MAX_ARMS];
            for (a, h) in step.iter_mut().enumerate() {
                let k = self.ctl.safety(a).unwrap().kinematics();
                let pose = k.forward(&Joints::from(START_ARM_POSE));
                let mut act = HandAction::from_hand_pose(&flowactor_bridge::observation::HandPose {
                    pose,
                    gripper_openness: 0.5,
                });
                act.position[0] += dx * (i as f64 / steps as f64);
                *h = act;
            }
            actions.push(step).unwrap();
        }
        Box::new(TimedChunk { observation_time: obs, step: PERIOD, hands: 2, actions })
    }

    /// One 20 ms tick: inputs refresh (unless frozen), then the controller runs; the arms then
    /// move to the commanded positions.
    pub fn tick(&mut self) -> (Status, Vec<ArmCommand>) {
        self.now += PERIOD;
        if self.joints_live {
            for m in &mut self.measured {
                m.received = self.now - 2 * MS;
                m.stamp = self.now - 3 * MS;
            }
        }
        if self.camera_live {
            self.camera_received = Some(self.now - 5 * MS);
        }
        let arms = [Some(self.measured[0]), Some(self.measured[1])];
        let cams = [self.camera_received];
        if self.operator_live {
            self.enable_received = self.now - MS;
        }
        let enable = Some(Enable { on: self.operator_enabled, received: self.enable_received });
        let inputs = ControlInputs {
            arms: &arms,
            cameras_received: &cams,
            enable,
            publish_busy_since: self.publish_busy_since,
            second_publishers: self.second_publishers,
            policy_crashed: self.policy_crashed,
            cameras_unpaired: 0,
        };
        let (cmds, status) = self.ctl.tick(self.now, &inputs);
        let cmds: Vec<ArmCommand> = cmds.into_iter().collect();
        if self.joints_live {
            for c in &cmds {
                self.measured[c.arm].joints = c.command.joints;
                self.measured[c.arm].gripper_joint = c.command.gripper;
            }
        }
        self.history.push((self.now, status, cmds.clone()));
        (status, cmds)
    }

    /// Ticks for `d`, offering a new chunk (observed 5 ms ago) every 100 ms when `policy` is on.
    pub fn run(&mut self, d: Nanos, policy: bool) {
        let end = self.now + d;
        while self.now < end {
            if policy && (self.now / MS).is_multiple_of(100) {
                let c = self.chunk(self.now - 5 * MS, 30, 0.0);
                let _ = self.ctl.offer_chunk(c, self.now);
                self.last_offer = self.now;
            }
            self.tick();
        }
    }

    /// Time of the first tick at or after `from` that holds for `reason`.
    pub fn first_hold_since(&self, from: Nanos, reason: flowactor_bridge::control::HoldReason) -> Option<Nanos> {
        self.history.iter().find(|(t, s, _)| *t >= from && s.holding && s.reasons.contains(reason)).map(|(t, _, _)| *t)
    }

    /// Time of the first running tick at or after `from`.
    pub fn first_run_since(&self, from: Nanos) -> Option<Nanos> {
        self.history.iter().find(|(t, s, _)| *t >= from && !s.holding).map(|(t, _, _)| *t)
    }
}
