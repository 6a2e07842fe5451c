//! One control tick: watchdogs, schedule, IK, safety. Pure logic, driven by the caller's clock.
//!
//! What it is for: given the time and the newest inputs, decide each arm's command for this tick
//! and the status to publish. Running: the schedule's pose at `now` -> IK (warm-started from the
//! last command; with `ik_continuity`, the joints nearest it that nearly reach the pose, see
//! [`crate::kinematics::ArmKinematics::inverse_near`]) -> [`SafetyLayer::limit`] -> command.
//!
//! Holding: each arm's goal is frozen on the tick the hold starts and repeated until it ends; no
//! topic moves it (a second publisher on joint_states, a replay, a drifting measurement). The goal
//! is the last command sent, gripper included, so a hold during a grasp keeps the grasp and a
//! servo under gravity is not re-commanded to its own sag tick after tick. Two exceptions: a hold
//! that starts because a joint trails its command ([`HoldReason::TrackingError`]: an obstacle or a
//! stalled servo) stops at the *measured* joints at once, so the goal does not keep pushing the
//! arm (unless the lag is more than twice the limit or a second publisher speaks: then the
//! measurement is not trusted and the last command stays); and an arm that has never been
//! commanded freezes at its first finite measurement.
//! Every hold command still passes the safety layer.
//!
//! Latched reasons ([`HoldReason::TrackingError`], [`HoldReason::SecondPublisher`]) do not clear
//! when their cause does: the arms hold until the operator enables again, a new rising edge (the
//! enable seen off or expired after the latch, then on), so no new chunk releases them alone.
//!
//! Watchdogs (any one holds both arms; all are re-checked every tick, so a hold starts at the
//! first tick after the threshold is crossed, one control period at most):
//! operator disable or an expired enable; a measured joint trailing its command; a command
//! publish that has not returned; a joint state missing, stale or non-finite; a camera frame missing or stale;
//! no chunk, a chunk older than `heartbeat_timeout_ms`, a chunk run out, a non-finite chunk; IK
//! failing on a scheduled pose. Entering a hold drops the plan; control resumes only with a chunk
//! whose observation was taken after the hold began, and only on a tick where every watchdog is
//! clear. The reasons are in every [`Status`].
//!
//! What it must never do: panic, allocate per tick, block, publish a non-finite command, or
//! publish a command that did not pass the safety layer.

use flowactor_runtime::config::robot::{GripperConfig, RobotConfig};

use super::chunk::{ChunkError, Execution, Pose, Schedule, TimedChunk};
use crate::clock::{Nanos, ms_to_nanos};
use crate::kinematics::Joints;
use crate::observation::{ArmSample, HandPose, MAX_ARMS, MAX_CAMERAS};
use crate::safety::{ArmState, Interventions, SafetyError, SafetyLayer, Target, VelocityLimit};

/// Why the arms hold. A bitset: several can be true at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum HoldReason {
    /// No enable heard yet: the operator has not enabled motion.
    OperatorDisabled = 1 << 0,
    JointStateMissing = 1 << 1,
    JointStateStale = 1 << 2,
    JointStateNonFinite = 1 << 3,
    CameraMissing = 1 << 4,
    CameraStale = 1 << 5,
    NoChunk = 1 << 6,
    ChunkTimedOut = 1 << 7,
    ChunkRanOut = 1 << 8,
    PolicyNonFinite = 1 << 9,
    IkFailed = 1 << 10,
    /// The loop is stopping (Ctrl-C or the end of the run): the last ticks hold the arms.
    Shutdown = 1 << 11,
    /// The operator's last `true` is older than the enable timeout (a dead-man switch let go).
    EnableExpired = 1 << 12,
    /// A measured joint trails the last command by more than the tracking limit.
    TrackingError = 1 << 13,
    /// A command publish has not returned for longer than the stall limit (the link to the
    /// drivers is stuck; the hold goes out as soon as it moves).
    CommandLinkStalled = 1 << 14,
    /// A second publisher appeared on a driver topic (joint states, images or the enable), or the
    /// enable's sequence went backwards (a replay): latched until the operator enables again.
    SecondPublisher = 1 << 15,
    /// The policy thread panicked; its message is in the run's report and log.
    PolicyCrashed = 1 << 16,
    /// A camera's colour images arrive but none pairs with a depth image of its capture.
    CameraUnpaired = 1 << 17,
    /// The operator's newest enable is `false`: the dead-man switch was let go on purpose (the
    /// console publishes it when its key is pressed or it stops).
    EnableReleased = 1 << 18,
}

impl HoldReason {
    pub const ALL: [HoldReason; 19] = [
        HoldReason::OperatorDisabled,
        HoldReason::JointStateMissing,
        HoldReason::JointStateStale,
        HoldReason::JointStateNonFinite,
        HoldReason::CameraMissing,
        HoldReason::CameraStale,
        HoldReason::NoChunk,
        HoldReason::ChunkTimedOut,
        HoldReason::ChunkRanOut,
        HoldReason::PolicyNonFinite,
        HoldReason::IkFailed,
        HoldReason::Shutdown,
        HoldReason::EnableExpired,
        HoldReason::TrackingError,
        HoldReason::CommandLinkStalled,
        HoldReason::SecondPublisher,
        HoldReason::PolicyCrashed,
        HoldReason::CameraUnpaired,
        HoldReason::EnableReleased,
    ];

    /// The name on the status topic.
    pub fn name(self) -> &'static str {
        match self {
            HoldReason::OperatorDisabled => "operator_disabled",
            HoldReason::JointStateMissing => "joint_state_missing",
            HoldReason::JointStateStale => "joint_state_stale",
            HoldReason::JointStateNonFinite => "joint_state_non_finite",
            HoldReason::CameraMissing => "camera_missing",
            HoldReason::CameraStale => "camera_stale",
            HoldReason::NoChunk => "no_chunk",
            HoldReason::ChunkTimedOut => "chunk_timed_out",
            HoldReason::ChunkRanOut => "chunk_ran_out",
            HoldReason::PolicyNonFinite => "policy_non_finite",
            HoldReason::IkFailed => "ik_failed",
            HoldReason::Shutdown => "shutdown",
            HoldReason::EnableExpired => "enable_expired",
            HoldReason::TrackingError => "tracking_error",
            HoldReason::CommandLinkStalled => "command_link_stalled",
            HoldReason::SecondPublisher => "second_publisher",
            HoldReason::PolicyCrashed => "policy_crashed",
            HoldReason::CameraUnpaired => "camera_unpaired",
            HoldReason::EnableReleased => "enable_released",
        }
    }
}

/// A set of [`HoldReason`]s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct HoldReasons(u32);

impl HoldReasons {
    /// The reasons that stay after their cause is gone, until the operator enables again.
    const LATCHING: u32 = HoldReason::TrackingError as u32 | HoldReason::SecondPublisher as u32;

    pub fn bits(self) -> u32 {
        self.0
    }
    pub fn contains(self, r: HoldReason) -> bool {
        self.0 & r as u32 != 0
    }
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    pub fn iter(self) -> impl Iterator<Item = HoldReason> {
        HoldReason::ALL.into_iter().filter(move |&r| self.contains(r))
    }
    fn insert(&mut self, r: HoldReason) {
        self.0 |= r as u32;
    }
    fn latching(self) -> Self {
        Self(self.0 & Self::LATCHING)
    }
    fn union(self, other: Self) -> Self {
        Self(self.0 | other.0)
    }
}

/// Where the IK starts from on each tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IkSeed {
    /// The last command sent (after the safety layer): when the velocity limit holds the arm
    /// back, this is behind the target, and the IK must cover the gap each tick.
    PreviousCommand,
    /// The last IK solution: the scheduled pose moves a little per tick, so the previous
    /// solution is one small step from the new one and on the same branch.
    PreviousSolution,
}

/// Timing and execution choices of the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlSettings {
    /// The servo period (1 / `control_hz`).
    pub period: Nanos,
    pub stale_camera: Nanos,
    pub stale_joint_state: Nanos,
    /// A chunk accepted longer ago than this holds the arms (`heartbeat_timeout_ms`).
    pub chunk_timeout: Nanos,
    /// How long a new chunk takes to blend in.
    pub blend: Nanos,
    pub ik_seed: IkSeed,
    /// Weight of the joint distance from the warm start in the IK (see
    /// [`crate::kinematics::ArmKinematics::inverse_near`]); 0: the exact solution.
    pub ik_continuity: f64,
    /// How the safety layer shortens a step too fast for some joint.
    pub velocity_limit: VelocityLimit,
    /// How successive chunks make one plan.
    pub execution: Execution,
    pub gripper: GripperRule,
    /// How long an operator's `true` enables motion.
    pub enable_timeout: Nanos,
    /// Largest lag of a measured joint behind the last command before the arms hold (radians).
    pub max_tracking_error: f64,
    /// Longest a command publish may take before the arms hold (`max_publish_stall_ms`).
    pub publish_stall: Nanos,
}

/// What the gripper is commanded, from the scheduled openness.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GripperRule {
    /// The openness as scheduled.
    Continuous,
    /// Fully open or fully closed: it closes when the openness falls below `close_below` and
    /// opens when it rises above `open_above` (hysteresis: a value between keeps the state).
    Threshold { close_below: f64, open_above: f64 },
}

impl GripperRule {
    /// Closes below 0.4, opens above 0.6.
    pub const THRESHOLD: Self = Self::Threshold { close_below: 0.4, open_above: 0.6 };
}

/// The controller's execution choices: what a model artifact's manifest and the command line
/// decide. The rest of [`ControlSettings`] comes from the robot file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExecutionChoices {
    /// How long a new chunk takes to blend in.
    pub blend: Nanos,
    pub ik_seed: IkSeed,
    /// As [`ControlSettings::ik_continuity`].
    pub ik_continuity: f64,
    pub velocity_limit: VelocityLimit,
    pub execution: Execution,
    pub gripper: GripperRule,
}

impl ExecutionChoices {
    /// The simplest execution: the newest chunk blended in over `blend`, IK warm-started from the
    /// last command, one scale for a step too fast for any joint, the openness as scheduled.
    pub const fn basic(blend: Nanos) -> Self {
        Self {
            blend,
            ik_seed: IkSeed::PreviousCommand,
            ik_continuity: 0.0,
            velocity_limit: VelocityLimit::Uniform,
            execution: Execution::Blend,
            gripper: GripperRule::Continuous,
        }
    }
}

impl ControlSettings {
    /// The robot file's rates and limits with these execution choices.
    pub fn from_robot(robot: &RobotConfig, choices: ExecutionChoices) -> Self {
        let ExecutionChoices { blend, ik_seed, ik_continuity, velocity_limit, execution, gripper } = choices;
        Self {
            period: ms_to_nanos(1000.0 / robot.rates.control_hz),
            stale_camera: ms_to_nanos(robot.safety.stale_camera_ms),
            stale_joint_state: ms_to_nanos(robot.safety.stale_joint_state_ms),
            chunk_timeout: ms_to_nanos(robot.safety.heartbeat_timeout_ms),
            blend,
            ik_seed,
            ik_continuity,
            velocity_limit,
            execution,
            gripper,
            enable_timeout: ms_to_nanos(robot.safety.enable_timeout_ms),
            max_tracking_error: robot.safety.max_tracking_error,
            publish_stall: ms_to_nanos(robot.safety.max_publish_stall_ms),
        }
    }
}

/// The newest inputs, as the control thread sees them.
#[derive(Debug, Clone, Copy)]
pub struct ControlInputs<'a> {
    /// Newest joint state per arm (robot-file order).
    pub arms: &'a [Option<ArmSample>],
    /// When the newest frame of each camera was received (bridge time).
    pub cameras_received: &'a [Option<Nanos>],
    /// The operator's newest enable input (`None`: none yet).
    pub enable: Option<Enable>,
    /// When the command publish in progress began (`None`: none in progress, or commands are
    /// published on the calling thread).
    pub publish_busy_since: Option<Nanos>,
    /// Driver topics on which a second publisher (or a replayed enable) was seen lately.
    pub second_publishers: SecondPublishers,
    /// The policy thread panicked (it runs no more).
    pub policy_crashed: bool,
    /// Bit i: camera i's colour images arrive, but none has paired with its depth image for
    /// longer than the camera staleness limit.
    pub cameras_unpaired: u8,
}

/// Which driver topics heard a publisher other than the one pinned first (see
/// `transport::zenoh_io::Pinning`): bit i of `arms` is arm i's joint states, bit i of `cameras`
/// camera i's images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SecondPublishers {
    pub arms: u8,
    pub cameras: u8,
    /// The enable topic, or an enable whose sequence number did not increase.
    pub enable: bool,
}

impl SecondPublishers {
    pub fn any(&self) -> bool {
        self.arms != 0 || self.cameras != 0 || self.enable
    }
}

/// An operator enable input: its value and when it was received (bridge time).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Enable {
    pub on: bool,
    pub received: Nanos,
}

impl Enable {
    /// Enabled as of `now`: for loops without an operator (lockstep evaluation, tests).
    pub fn at(now: Nanos) -> Option<Self> {
        Some(Self { on: true, received: now })
    }
}

/// One arm's command for this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmCommand {
    pub arm: usize,
    /// Six joint angles and the gripper motor angle (radians), through the safety layer.
    pub command: ArmState,
    pub interventions: Interventions,
}

/// What the status topic carries after each tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Status {
    pub time: Nanos,
    /// Ticks so far.
    pub tick: u64,
    pub holding: bool,
    pub reasons: HoldReasons,
    /// Bit i: arm i's joint state is missing, stale or non-finite.
    pub arms_affected: u8,
    /// Bit i: camera i's frame is missing or stale.
    pub cameras_affected: u8,
    /// Safety-layer interventions per arm this tick.
    pub interventions: [Interventions; MAX_ARMS],
    /// Chunks accepted and refused so far.
    pub chunks_accepted: u64,
    pub chunks_refused: u64,
    /// Per arm, this tick's IK: which seed won (0 is the warm start; `u8::MAX` when no IK ran)
    /// and the largest joint change from the warm start to the solution (radians).
    pub ik_seeds: [u8; MAX_ARMS],
    pub ik_jumps: [f64; MAX_ARMS],
    /// Per arm: how far (metres) the sent command's tool position is from the scheduled pose's
    /// (0 while holding): what the velocity and speed limits left undone this tick.
    pub tracking_errors: [f64; MAX_ARMS],
    /// Per arm: the largest lag of a measured joint behind the last command sent (radians; 0
    /// before the first command), which [`HoldReason::TrackingError`] limits.
    pub joint_lags: [f64; MAX_ARMS],
}

struct ArmControl {
    safety: SafetyLayer,
    gripper: GripperConfig,
    previous: Option<ArmState>,
    /// The velocity of the last command (radians per second), what acceleration limits apply
    /// to; `None` after a hold or before the first command (the arm is taken to be at rest).
    velocity: Option<Joints>,
    /// The last IK solution (cleared by a hold).
    solution: Option<Joints>,
    /// The thresholded gripper's state ([`GripperRule::Threshold`]); `None` until first decided.
    gripper_open: Option<bool>,
    /// The goal of the current hold, frozen when it began (`None` while running, or while
    /// holding an arm that has never been commanded nor measured finite).
    hold_goal: Option<ArmState>,
}

impl std::fmt::Debug for ArmControl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArmControl").field("arm", &self.safety.kinematics().arm()).finish_non_exhaustive()
    }
}

/// The control loop's state between ticks.
#[derive(Debug)]
pub struct Controller {
    settings: ControlSettings,
    arms: Vec<ArmControl>,
    cameras: usize,
    schedule: Option<Schedule>,
    /// When the newest chunk was accepted.
    chunk_accepted_at: Option<Nanos>,
    /// Set by a non-finite chunk, cleared by the next good one.
    policy_fault: bool,
    /// Start of the current hold; `Some(0)` before the first chunk.
    hold_since: Option<Nanos>,
    last_tick: Option<Nanos>,
    status: Status,
    /// Set by [`Controller::shut_down`]: every later tick holds.
    shutting_down: bool,
    /// Latched reasons ([`HoldReasons::LATCHING`]) still in force.
    latched: HoldReasons,
    /// Whether the enable was seen off or expired since the latch was set: the first half of the
    /// rising edge that clears it.
    latch_saw_disable: bool,
}

impl Controller {
    pub fn new(robot: &RobotConfig, settings: ControlSettings) -> Result<Self, SafetyError> {
        let arms = robot
            .arms
            .iter()
            .take(MAX_ARMS)
            .map(|a| {
                let safety = SafetyLayer::new(a, &robot.safety)?.with_velocity_limit(settings.velocity_limit);
                Ok(ArmControl {
                    safety,
                    gripper: a.gripper,
                    previous: None,
                    velocity: None,
                    solution: None,
                    gripper_open: None,
                    hold_goal: None,
                })
            })
            .collect::<Result<Vec<_>, SafetyError>>()?;
        Ok(Self {
            settings,
            arms,
            cameras: robot.cameras.len().min(MAX_CAMERAS),
            schedule: None,
            chunk_accepted_at: None,
            policy_fault: false,
            hold_since: Some(0),
            last_tick: None,
            status: Status { holding: true, ik_seeds: [u8::MAX; MAX_ARMS], ..Status::default() },
            shutting_down: false,
            latched: HoldReasons::default(),
            latch_saw_disable: false,
        })
    }

    /// The safety layer of arm `i` (for tests and for limits on the status topic).
    pub fn safety(&self, i: usize) -> Option<&SafetyLayer> {
        self.arms.get(i).map(|a| &a.safety)
    }

    /// The last status.
    pub fn status(&self) -> &Status {
        &self.status
    }

    /// Holds the arms from the next tick on, for good ([`HoldReason::Shutdown`]): how the loop
    /// stops, so the last commands the drivers get go to the measured position.
    pub fn shut_down(&mut self) {
        self.shutting_down = true;
    }

    /// Offers a new chunk at `now`. A non-finite chunk raises [`HoldReason::PolicyNonFinite`]
    /// until a good one arrives; a chunk observed before the current hold began (or before the
    /// chunk in flight) is refused, so a hold ends only on a plan made after it.
    pub fn offer_chunk(&mut self, chunk: Box<TimedChunk>, now: Nanos) -> Result<(), ChunkError> {
        if let Err(e) = chunk.validate(self.arms.len()) {
            if matches!(e, ChunkError::NonFinite { .. } | ChunkError::DegenerateRotation { .. }) {
                self.policy_fault = true;
            }
            self.status.chunks_refused += 1;
            return Err(e);
        }
        let newest = match (&self.schedule, self.hold_since) {
            (_, Some(h)) => Some(h),
            (Some(s), None) => Some(s.chunk().observation_time),
            (None, None) => None,
        };
        if let Some(newest) = newest
            && chunk.observation_time <= newest
        {
            self.status.chunks_refused += 1;
            return Err(ChunkError::NotNewer { observation_time: chunk.observation_time, newest });
        }
        self.policy_fault = false;
        self.chunk_accepted_at = Some(now);
        self.status.chunks_accepted += 1;
        self.schedule = Some(match self.schedule.take() {
            Some(s) => s.replace(chunk, now),
            None => {
                let st = &self.settings;
                Schedule::with_execution(self.commanded_poses(), chunk, now, st.blend, st.execution)
            }
        });
        Ok(())
    }

    /// Poses of the last commands (FK), for blending from stillness.
    fn commanded_poses(&self) -> [Option<Pose>; MAX_ARMS] {
        let mut out = [None; MAX_ARMS];
        for (i, a) in self.arms.iter().enumerate() {
            if let Some(p) = a.previous {
                let pose = a.safety.kinematics().forward(&p.joints);
                let openness = gripper_openness(&a.gripper, p.gripper);
                out[i] = Some(Pose::from_hand_pose(&HandPose { pose, gripper_openness: openness }));
            }
        }
        out
    }

    /// Why the arms must hold at `now`, and which arms and cameras are affected; `joint_lags`
    /// is each arm's largest lag of a measured joint behind its last command.
    fn watchdogs(&self, now: Nanos, inputs: &ControlInputs<'_>, joint_lags: &[f64; MAX_ARMS]) -> (HoldReasons, u8, u8) {
        let st = &self.settings;
        let mut r = HoldReasons::default();
        let (mut arms_bad, mut cams_bad) = (0u8, 0u8);
        match inputs.enable {
            Some(Enable { on: true, received }) if now.saturating_sub(received) > st.enable_timeout => {
                r.insert(HoldReason::EnableExpired)
            }
            Some(Enable { on: true, .. }) => {}
            Some(Enable { on: false, .. }) => r.insert(HoldReason::EnableReleased),
            None => r.insert(HoldReason::OperatorDisabled),
        }
        if inputs.publish_busy_since.is_some_and(|t| now.saturating_sub(t) > st.publish_stall) {
            r.insert(HoldReason::CommandLinkStalled);
        }
        for (i, &lag) in joint_lags.iter().enumerate().take(self.arms.len()) {
            if lag > st.max_tracking_error {
                r.insert(HoldReason::TrackingError);
                arms_bad |= 1 << i;
            }
        }
        for i in 0..self.arms.len() {
            match inputs.arms.get(i).copied().flatten() {
                None => {
                    r.insert(HoldReason::JointStateMissing);
                    arms_bad |= 1 << i;
                }
                Some(s) => {
                    if now.saturating_sub(s.received) > st.stale_joint_state {
                        r.insert(HoldReason::JointStateStale);
                        arms_bad |= 1 << i;
                    }
                    if !(s.joints.iter().all(|x| x.is_finite()) && s.gripper_joint.is_finite()) {
                        r.insert(HoldReason::JointStateNonFinite);
                        arms_bad |= 1 << i;
                    }
                }
            }
        }
        for i in 0..self.cameras {
            match inputs.cameras_received.get(i).copied().flatten() {
                None => {
                    r.insert(HoldReason::CameraMissing);
                    cams_bad |= 1 << i;
                }
                Some(t) if now.saturating_sub(t) > st.stale_camera => {
                    r.insert(HoldReason::CameraStale);
                    cams_bad |= 1 << i;
                }
                Some(_) => {}
            }
        }
        if self.policy_fault {
            r.insert(HoldReason::PolicyNonFinite);
        }
        if inputs.policy_crashed {
            r.insert(HoldReason::PolicyCrashed);
        }
        if inputs.cameras_unpaired != 0 {
            r.insert(HoldReason::CameraUnpaired);
            cams_bad |= inputs.cameras_unpaired;
        }
        let second = inputs.second_publishers;
        if second.any() {
            r.insert(HoldReason::SecondPublisher);
            arms_bad |= second.arms;
            cams_bad |= second.cameras;
        }
        if self.shutting_down {
            r.insert(HoldReason::Shutdown);
        }
        match (&self.schedule, self.chunk_accepted_at) {
            (Some(s), Some(at)) => {
                if now.saturating_sub(at) > st.chunk_timeout {
                    r.insert(HoldReason::ChunkTimedOut);
                }
                if now > s.chunk().end_time() {
                    r.insert(HoldReason::ChunkRanOut);
                }
            }
            _ => r.insert(HoldReason::NoChunk),
        }
        (r, arms_bad, cams_bad)
    }

    /// Adds the latched reasons to this tick's `reasons`, and clears the latch on the operator's
    /// new rising edge once the cause is gone.
    fn latch(&mut self, reasons: HoldReasons) -> HoldReasons {
        if self.latched.is_empty() {
            self.latched = reasons.latching();
            self.latch_saw_disable = false;
            return reasons;
        }
        let enabled = !(reasons.contains(HoldReason::OperatorDisabled)
            || reasons.contains(HoldReason::EnableExpired)
            || reasons.contains(HoldReason::EnableReleased));
        if !enabled {
            self.latch_saw_disable = true;
        } else if self.latch_saw_disable && reasons.latching().is_empty() {
            self.latched = HoldReasons::default();
            self.latch_saw_disable = false;
            return reasons;
        }
        self.latched = self.latched.union(reasons.latching());
        reasons.union(self.latched)
    }

    /// Runs one tick at `now`; returns the commands to publish (possibly none for an arm that has
    /// never reported a finite state) and the status.
    pub fn tick(&mut self, now: Nanos, inputs: &ControlInputs<'_>) -> (heapless::Vec<ArmCommand, MAX_ARMS>, Status) {
        let dt_ns = self.last_tick.map_or(self.settings.period, |t| now.saturating_sub(t));
        self.last_tick = Some(now);
        let dt = dt_ns as f64 * 1e-9;
        let mut joint_lags = [0.0; MAX_ARMS];
        for ((lag, a), m) in joint_lags.iter_mut().zip(&self.arms).zip(inputs.arms) {
            if let (Some(sent), Some(m)) = (a.previous, m) {
                *lag = (m.joints - sent.joints).amax();
            }
        }
        let (mut reasons, arms_bad, cams_bad) = self.watchdogs(now, inputs, &joint_lags);
        reasons = self.latch(reasons);

        let mut targets = [None::<Target>; MAX_ARMS];
        let mut scheduled = [None::<Pose>; MAX_ARMS];
        let (mut ik_seeds, mut ik_jumps) = ([u8::MAX; MAX_ARMS], [0.0; MAX_ARMS]);
        if reasons.is_empty()
            && let Some(schedule) = &self.schedule
        {
            for (i, a) in self.arms.iter_mut().enumerate() {
                let Some(pose) = schedule.sample(i, now) else {
                    reasons.insert(HoldReason::ChunkRanOut);
                    break;
                };
                let command = a.previous.map(|p| p.joints);
                let warm = match self.settings.ik_seed {
                    IkSeed::PreviousCommand => command,
                    IkSeed::PreviousSolution => a.solution.or(command),
                };
                let seed =
                    warm.or(inputs.arms.get(i).copied().flatten().map(|s| s.joints)).unwrap_or_else(Joints::zeros);
                match a.safety.kinematics().inverse_near(&pose.matrix(), &seed, self.settings.ik_continuity) {
                    Ok(sol) => {
                        ik_seeds[i] = u8::try_from(sol.seed).unwrap_or(u8::MAX - 1);
                        ik_jumps[i] = (sol.joints - seed).amax();
                        a.solution = Some(sol.joints);
                        scheduled[i] = Some(pose);
                        let gripper_openness = match self.settings.gripper {
                            GripperRule::Continuous => pose.gripper_openness,
                            GripperRule::Threshold { close_below, open_above } => {
                                let o = pose.gripper_openness;
                                let open = if o > open_above {
                                    true
                                } else if o < close_below {
                                    false
                                } else {
                                    a.gripper_open.unwrap_or(o >= 0.5 * (close_below + open_above))
                                };
                                a.gripper_open = Some(open);
                                if open { 1.0 } else { 0.0 }
                            }
                        };
                        targets[i] = Some(Target { joints: sol.joints, gripper_openness })
                    }
                    Err(_) => {
                        reasons.insert(HoldReason::IkFailed);
                        break;
                    }
                }
            }
        }

        let holding = !reasons.is_empty();
        let hold_starts = holding && self.hold_since.is_none();
        if holding {
            if hold_starts {
                self.hold_since = Some(now);
            }
            // A hold ends only with a plan made after it began.
            self.schedule = None;
            self.chunk_accepted_at = None;
            for a in &mut self.arms {
                a.solution = None;
            }
        } else {
            self.hold_since = None;
        }

        let mut commands = heapless::Vec::new();
        let mut interventions = [Interventions::default(); MAX_ARMS];
        let mut tracking_errors = [0.0; MAX_ARMS];
        for (i, a) in self.arms.iter_mut().enumerate() {
            let measured = inputs.arms.get(i).copied().flatten();
            let measured_state = measured
                .map(|m| ArmState { joints: m.joints, gripper: m.gripper_joint })
                .filter(|m| m.joints.iter().all(|x| x.is_finite()) && m.gripper.is_finite());
            let target = if holding {
                if hold_starts || a.hold_goal.is_none() {
                    // Only a lag that grew as a blocked arm's does (past the limit by at most
                    // the limit again), and never with a second publisher on the topics: a
                    // measurement far off in one tick is more likely a false one than the arm.
                    let limit = self.settings.max_tracking_error;
                    let trailing = hold_starts
                        && joint_lags[i] > limit
                        && joint_lags[i] <= 2.0 * limit
                        && !reasons.contains(HoldReason::SecondPublisher);
                    a.hold_goal = hold_goal(a.previous, measured_state, trailing);
                    // Stopping at the measured joints means stopping there now: the step back to
                    // where the arm is must not ramp at joint speed while the goal pushes on.
                    if trailing && a.previous.is_some() && measured_state.is_some() {
                        a.previous = a.hold_goal;
                    }
                }
                let Some(g) = a.hold_goal else { continue };
                Target { joints: g.joints, gripper_openness: gripper_openness(&a.gripper, g.gripper) }
            } else {
                a.hold_goal = None;
                match targets[i] {
                    Some(t) => t,
                    None => continue,
                }
            };
            let Some(reference) = a.previous.or(measured_state) else { continue };
            // In motion the acceleration limits apply from the last command's velocity (from rest
            // after a hold); a hold itself stops at once.
            let velocity = if holding { None } else { Some(a.velocity.unwrap_or_else(Joints::zeros)) };
            match a.safety.limit_moving(a.previous.as_ref(), velocity.as_ref(), &reference, &target, dt) {
                Ok(safe) if safe.command.joints.iter().all(|x| x.is_finite()) && safe.command.gripper.is_finite() => {
                    let step_dt = dt.min(crate::safety::MAX_DT);
                    a.velocity = match (holding || safe.interventions.is_hold(), a.previous) {
                        (false, Some(p)) if step_dt > 0.0 => Some((safe.command.joints - p.joints) / step_dt),
                        _ => None,
                    };
                    a.previous = Some(safe.command);
                    interventions[i] = safe.interventions;
                    if let (false, Some(p)) = (holding, scheduled[i]) {
                        tracking_errors[i] =
                            (a.safety.kinematics().tool_position(&safe.command.joints) - p.position).norm();
                    }
                    // Capacity: at most MAX_ARMS arms were configured.
                    let _ =
                        commands.push(ArmCommand { arm: i, command: safe.command, interventions: safe.interventions });
                }
                // No safe reference (never had a finite state): publish nothing for this arm.
                _ => {}
            }
        }

        self.status = Status {
            time: now,
            tick: self.status.tick + 1,
            holding,
            reasons,
            arms_affected: arms_bad,
            cameras_affected: cams_bad,
            interventions,
            chunks_accepted: self.status.chunks_accepted,
            chunks_refused: self.status.chunks_refused,
            ik_seeds: if holding { [u8::MAX; MAX_ARMS] } else { ik_seeds },
            ik_jumps: if holding { [0.0; MAX_ARMS] } else { ik_jumps },
            tracking_errors,
            joint_lags,
        };
        (commands, self.status)
    }
}

/// The goal a hold freezes for one arm: the last command, gripper included; the measured joints
/// (with the last gripper command) when the hold starts for a joint trailing its command; the
/// first finite measurement for an arm never commanded; `None` when there is neither.
fn hold_goal(previous: Option<ArmState>, measured: Option<ArmState>, tracking: bool) -> Option<ArmState> {
    match (previous, measured) {
        (Some(p), Some(m)) if tracking => Some(ArmState { joints: m.joints, gripper: p.gripper }),
        (Some(p), _) => Some(p),
        (None, m) => m,
    }
}

/// The openness a gripper motor angle corresponds to (inverse of the safety layer's mapping).
pub fn gripper_openness(g: &GripperConfig, joint: f64) -> f64 {
    (joint - g.joint_close) / (g.joint_open - g.joint_close)
}

/// Writes `status` as one line of `key=value` pairs (what the status topic carries), reusing
/// `out`'s buffer:
/// `tick=812 time_ns=16240000000 state=hold reasons=joint_state_stale,no_chunk arms=01 cameras=0
/// interventions=0000,0010 chunks_accepted=80 chunks_refused=1 joint_lags=0.012,0.031`.
pub fn status_text(status: &Status, out: &mut String) {
    use std::fmt::Write as _;
    out.clear();
    let state = if status.holding { "hold" } else { "run" };
    // Writing to a String cannot fail.
    let _ = write!(out, "tick={} time_ns={} state={state} reasons=", status.tick, status.time);
    let mut first = true;
    for r in status.reasons.iter() {
        if !first {
            out.push(',');
        }
        out.push_str(r.name());
        first = false;
    }
    if first {
        out.push_str("none");
    }
    let _ = write!(out, " arms={:02b} cameras={:b} interventions=", status.arms_affected, status.cameras_affected);
    for (i, iv) in status.interventions.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let _ = write!(out, "{:04x}", iv.bits());
    }
    let _ = write!(out, " chunks_accepted={} chunks_refused={}", status.chunks_accepted, status.chunks_refused);
    // Each arm's largest lag of a measured joint behind its last command (radians): what
    // `safety.max_tracking_error` is set from, with margin.
    out.push_str(" joint_lags=");
    for (i, lag) in status.joint_lags.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let _ = write!(out, "{lag:.3}");
    }
}
