//! The fixed-latency control loop.
//!
//! One step: capture a frame at `t0`; extract features; match against the goal; policy;
//! then issue the command at exactly `t0 + L` (sleep, then spin to the deadline), and wait
//! for the base to finish the motion. If the work ends after `t0 + L` the step is an
//! *overrun*: it is counted and handled by [`OverrunPolicy`] — never silently.
//!
//! Invariants:
//! - Every buffer the step touches is allocated in [`ControlLoop::new`]; `step` does not
//!   allocate (tested with a counting allocator in `tests/loop_alloc.rs`).
//! - Any error from any stage, an overrun under `stop`, a motion timeout or a stop request
//!   (Ctrl-C) ends the episode with [`DriveBase::stop`] called before the error is returned.
//! - Only the loop talks to the drive base.

pub use crate::arrival::{LogisticArrival, MatchCountArrival};
use crate::config::{Config, OverrunPolicy};
use crate::features::{
    cosine_distance, fusion_weight_from_cos_dist, match_features, DescriptorCode, Features,
    MatchRule, MatchSet,
};
use crate::hal::{Camera, Clock, DriveBase, HalError};
use crate::msg::{Action, BaseStatus, Frame, Instant, MotionReport};
use crate::perception::{Extractor, PerceptionError};
use crate::policy::{ActionSelection, Policy, PolicyError, PolicyInput, PolicyOutput};
use crate::scan_memory::ScanMemory;
use crate::stats::{LoopStats, Stage};
use crate::template::{GoalTemplate, TemplateMatch};
use core::time::Duration;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Loop settings (from `[control]` in the config).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopConfig {
    /// Latency budget L from capture to command.
    pub latency: Duration,
    /// Spin for this long before the deadline instead of sleeping.
    pub spin: Duration,
    pub overrun: OverrunPolicy,
    pub max_steps: u32,
    /// Poll period while waiting for a motion to finish.
    pub motion_poll: Duration,
    /// The matcher (`control.match_rule` and its threshold).
    pub match_rule: MatchRule,
    /// Keypoints per image, K (`models.keypoints`): the most matches and n_max.
    pub keypoints: usize,
    pub action_selection: ActionSelection,
    pub action_seed: u64,
    /// How the goal template search scores windows (`control.template_score`).
    pub template_score: crate::template::TemplateScore,
    /// The scan memory's free-space rules (`control.scan_open_min_m`, `scan_stop_min_m`,
    /// `scan_extend_to`).
    pub scan_gate: crate::scan_memory::OpenGate,
}

impl LoopConfig {
    pub fn from_config(cfg: &Config) -> Self {
        let c = &cfg.control;
        LoopConfig {
            latency: Duration::from_secs_f64(c.latency_ms / 1e3),
            spin: Duration::from_micros(c.spin_us as u64),
            overrun: c.overrun_policy,
            max_steps: c.max_steps as u32,
            motion_poll: Duration::from_secs_f64(c.motion_poll_ms / 1e3),
            match_rule: cfg.match_rule(),
            keypoints: cfg.keypoints(),
            action_selection: c.action_selection,
            action_seed: c.action_seed as u64,
            template_score: c.template_score,
            scan_gate: crate::scan_memory::OpenGate {
                open_min_m: c.scan_open_min_m as f32,
                stop_min_m: c.scan_stop_min_m as f32,
                extend_to: c.scan_extend_to as u32,
            },
        }
    }
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self::from_config(&Config::default())
    }
}

/// SplitMix64 step: a small, well-mixed generator that needs no allocation or crate.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Draws an action from softmax(`logits`) with the uniform number derived from `bits`.
fn sample_action(logits: &[f32; Action::COUNT], bits: u64) -> Action {
    let mx = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e = logits.map(|l| ((l - mx) as f64).exp());
    let u = (bits >> 11) as f64 / (1u64 << 53) as f64 * e.iter().sum::<f64>();
    let mut acc = 0.0;
    for (i, p) in e.iter().enumerate() {
        acc += p;
        if u < acc {
            return Action::ALL[i];
        }
    }
    Action::ALL[Action::COUNT - 1]
}

/// Why an episode ended with a fault. The base has been stopped when this is returned.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LoopError {
    #[error("camera: {0}")]
    Camera(HalError),
    #[error("drive base: {0}")]
    Base(HalError),
    #[error("{0}")]
    Perception(PerceptionError),
    #[error("{0}")]
    Policy(PolicyError),
    /// `step` is the episode's 0-based step index; the message counts from 1, as
    /// `--sim-fault KIND@STEP` does.
    #[error("deadline overrun at step {} of the episode (counted from 1): work ended {late_ns} ns after t0 + L (overrun_policy = stop)", step + 1)]
    Overrun { step: u32, late_ns: u64 },
    #[error("motion did not finish within {timeout_ms} ms")]
    MotionTimeout { timeout_ms: u64 },
    #[error("stop requested (Ctrl-C)")]
    Interrupted,
}

impl LoopError {
    /// True for errors that come from hardware (camera, base), as opposed to models or policy.
    pub fn is_hardware(&self) -> bool {
        matches!(
            self,
            LoopError::Camera(_) | LoopError::Base(_) | LoopError::MotionTimeout { .. }
        )
    }
}

/// What the loop knows after the policy ran, before the command is issued.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepRecord {
    pub step: u32,
    pub t0: Instant,
    pub n_match: usize,
    /// Cosine distance between the observation's and the goal's global descriptors.
    pub cos_dist: f32,
    pub w_global: f32,
    /// The goal template search on this frame ([`crate::template`]); the default when the
    /// policy does not use it ([`Policy::uses_template`]).
    pub template: TemplateMatch,
    /// Free distance ahead estimated from this frame (metres, [`crate::open_space`]);
    /// infinite when the scan memory's gate is off.
    pub ahead_m: f32,
    pub output: PolicyOutput,
    /// The action the loop chose from `output` (greedy or sampled, per
    /// `control.action_selection`); `None` only in records not made by the loop.
    pub chosen: Option<Action>,
    /// The command issued to the base (`None`: skipped or arrived).
    pub action: Option<Action>,
    /// This step's stage durations in nanoseconds, indexed by [`Stage`] as `Stage::X as
    /// usize` (command is 0 when no command was issued).
    pub stage_ns: [u64; Stage::ALL.len()],
    /// Command issue time minus the deadline `t0 + L`, nanoseconds (0 when not issued).
    pub jitter_ns: i64,
}

/// What an observer sees after each step (borrowed from the loop's buffers).
pub struct StepView<'a> {
    pub record: &'a StepRecord,
    pub outcome: StepOutcome,
    pub motion: &'a MotionReport,
    /// The base's status after the step.
    pub status: BaseStatus,
    pub frame: &'a Frame,
    pub observation: &'a Features,
    pub goal: &'a Features,
    pub matches: &'a MatchSet,
}

/// Called after every completed step of [`ControlLoop::run_episode_observed`] (after the
/// command and the motion, outside the timed t0..command span), e.g. by a recorder. It runs
/// on the loop thread, so it must be quick and should not allocate.
pub trait StepObserver {
    fn after_step(&mut self, view: &StepView<'_>);
}

/// Observes nothing.
pub struct NoObserver;
impl StepObserver for NoObserver {
    fn after_step(&mut self, _: &StepView<'_>) {}
}

/// Decides whether the agent has arrived: the simulator's oracle in evaluation, or a
/// keypoint rule on a robot (no success signal exists there).
pub trait ArrivalCheck {
    fn arrived(&mut self, record: &StepRecord) -> bool;
}

impl ArrivalCheck for MatchCountArrival {
    fn arrived(&mut self, record: &StepRecord) -> bool {
        record.n_match >= self.min_matches
    }
}

impl ArrivalCheck for LogisticArrival {
    fn arrived(&mut self, record: &StepRecord) -> bool {
        self.probability(record.n_match, record.cos_dist) >= self.p_min
    }
}

/// The self-decided arrival rule a robot runs, as configured (`control.arrival`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelfArrival {
    MatchCount(MatchCountArrival),
    Logistic(LogisticArrival),
}

impl SelfArrival {
    /// The configured rule; unset thresholds follow the matcher (see
    /// [`MatchCountArrival::default_for`] and [`LogisticArrival::default_for`]).
    pub fn from_config(c: &crate::config::Config) -> Self {
        match c.control.arrival {
            crate::config::ArrivalRule::MatchCount => SelfArrival::MatchCount(MatchCountArrival {
                min_matches: c.arrival_min_matches(),
            }),
            crate::config::ArrivalRule::Logistic => SelfArrival::Logistic(c.arrival_logistic()),
        }
    }

    /// Whether the rule fires on `record` (no state: the same record gives the same answer).
    pub fn fires(&self, record: &StepRecord) -> bool {
        match *self {
            SelfArrival::MatchCount(mut m) => m.arrived(record),
            SelfArrival::Logistic(mut l) => l.arrived(record),
        }
    }

    /// One line for logs and tables.
    pub fn describe(&self) -> String {
        match self {
            SelfArrival::MatchCount(m) => format!("n_match >= {}", m.min_matches),
            SelfArrival::Logistic(l) => format!(
                "logistic P(arrived; n_match, cos_dist) >= {} (bias {}, w_match {}, w_cos {}, match_scale {})",
                l.p_min, l.bias, l.w_match, l.w_cos, l.match_scale
            ),
        }
    }
}

impl ArrivalCheck for SelfArrival {
    fn arrived(&mut self, record: &StepRecord) -> bool {
        self.fires(record)
    }
}

/// Never arrives (run to `max_steps`).
pub struct NeverArrive;
impl ArrivalCheck for NeverArrive {
    fn arrived(&mut self, _: &StepRecord) -> bool {
        false
    }
}

/// How one step ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepOutcome {
    /// The command was issued and the motion finished.
    Moved,
    /// The work overran the deadline; under `skip` no command was issued.
    Skipped,
    /// The arrival check fired; no command was issued.
    Arrived,
}

/// How an episode ended (without a fault).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeReport {
    pub steps: u32,
    pub arrived: bool,
    pub skipped: u32,
    pub collisions: u32,
    /// Summed distance of the executed motions (odometry or simulator), metres.
    pub path_length_m: f64,
}

/// The control loop over a camera `C`, a drive base `D`, a clock `K`, an extractor `E` and
/// a policy `P`.
pub struct ControlLoop<C, D, K, E, P> {
    pub camera: C,
    pub base: D,
    pub clock: K,
    pub extractor: E,
    pub policy: P,
    pub cfg: LoopConfig,
    pub stats: LoopStats,
    stop_requested: Arc<AtomicBool>,
    code: DescriptorCode,
    frame: Frame,
    obs: Box<Features>,
    goal: Box<Features>,
    matches: Box<MatchSet>,
    template: GoalTemplate,
    /// The policy reads the template search ([`Policy::uses_template`]); asked once.
    template_used: bool,
    /// Turns sent since the last forward step and the best template heading among them.
    memory: ScanMemory,
    /// Free distance ahead of each view, for the memory's gate (estimated only when on).
    open_space: crate::open_space::OpenSpace,
    last: StepRecord,
    /// Episodes begun so far (derives each episode's sampling stream).
    episodes_begun: u64,
    /// State of the action sampler (`action_selection = "sample"`).
    sampler: u64,
}

impl<C, D, K, E, P> ControlLoop<C, D, K, E, P>
where
    C: Camera,
    D: DriveBase,
    K: Clock,
    E: Extractor,
    P: Policy,
{
    /// Allocates every buffer the loop needs. `stop_requested` is the Ctrl-C flag: when it
    /// becomes true, the loop stops the base and returns [`LoopError::Interrupted`].
    pub fn new(
        camera: C,
        base: D,
        clock: K,
        extractor: E,
        policy: P,
        cfg: LoopConfig,
        stop_requested: Arc<AtomicBool>,
    ) -> Result<Self, HalError> {
        let (w, h) = camera.resolution();
        let (ew, eh) = extractor.input_size();
        if (w, h) != (ew, eh) {
            return Err(HalError::FrameSize {
                expected_w: ew,
                expected_h: eh,
                got_w: w,
                got_h: h,
            });
        }
        let d = extractor.desc_dim();
        let mut cfg = cfg;
        if cfg.action_selection == ActionSelection::Auto {
            cfg.action_selection = policy.preferred_action_selection();
        }
        Ok(ControlLoop {
            code: DescriptorCode::default_for(d),
            frame: Frame::new(w, h),
            obs: Features::boxed(w, h, d),
            goal: Features::boxed(w, h, d),
            matches: Box::default(),
            template: GoalTemplate::with_score(w, h, cfg.template_score),
            template_used: policy.uses_template(),
            memory: ScanMemory::new(cfg.scan_gate),
            open_space: crate::open_space::OpenSpace::embedded(),
            last: StepRecord::default(),
            episodes_begun: 0,
            sampler: 0,
            camera,
            base,
            clock,
            extractor,
            policy,
            cfg,
            stats: LoopStats::new(),
            stop_requested,
        })
    }

    /// How logits become actions (`control.action_selection`, with `auto` resolved).
    pub fn action_selection(&self) -> ActionSelection {
        self.cfg.action_selection
    }

    /// Uses a fitted descriptor projection for the 3-d code (e.g. from the extractor file).
    pub fn set_descriptor_code(&mut self, code: DescriptorCode) {
        self.code = code;
    }

    /// The policy the loop drives.
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// The last step's record (for logging and recording).
    pub fn last_step(&self) -> &StepRecord {
        &self.last
    }

    /// The most recent observation frame.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    pub fn matches(&self) -> &MatchSet {
        &self.matches
    }

    /// The last observation's features.
    pub fn observation(&self) -> &Features {
        &self.obs
    }

    /// The goal image's features (set by [`Self::begin_episode`]).
    pub fn goal_features(&self) -> &Features {
        &self.goal
    }

    /// Extracts the goal image's features (once per episode) and resets the policy state.
    /// Episode `k` of a run (counted by the loop) draws from its own sampling stream
    /// derived from (`action_seed`, k). Setting the index makes that stream independent of
    /// how episodes are split between loops (evaluation threads) or skipped (a replay).
    pub fn set_next_episode_index(&mut self, index: u64) {
        self.episodes_begun = index;
    }

    pub fn begin_episode(&mut self, goal_image: &Frame) -> Result<(), LoopError> {
        self.extractor
            .extract(goal_image, &mut self.goal)
            .map_err(LoopError::Perception)?;
        self.template.set_goal(goal_image);
        self.memory.reset();
        self.policy.reset();
        self.sampler = splitmix64(self.cfg.action_seed ^ splitmix64(self.episodes_begun));
        self.episodes_begun += 1;
        Ok(())
    }

    /// Runs one episode to arrival or `max_steps`. On any fault the base is stopped first.
    pub fn run_episode(
        &mut self,
        goal_image: &Frame,
        arrival: &mut dyn ArrivalCheck,
    ) -> Result<EpisodeReport, LoopError> {
        self.run_episode_observed(goal_image, arrival, &mut NoObserver)
    }

    /// [`Self::run_episode`], calling `observer` after every completed step.
    pub fn run_episode_observed(
        &mut self,
        goal_image: &Frame,
        arrival: &mut dyn ArrivalCheck,
        observer: &mut dyn StepObserver,
    ) -> Result<EpisodeReport, LoopError> {
        let result = self.run_episode_inner(goal_image, arrival, observer);
        // Stop at the end of every episode, faulted or not: the wheels never keep a setpoint
        // past the loop's control. A stop error during fault handling must not hide the fault.
        let stopped = self.base.stop();
        match result {
            Ok(report) => stopped.map(|_| report).map_err(LoopError::Base),
            Err(e) => Err(e),
        }
    }

    fn run_episode_inner(
        &mut self,
        goal_image: &Frame,
        arrival: &mut dyn ArrivalCheck,
        observer: &mut dyn StepObserver,
    ) -> Result<EpisodeReport, LoopError> {
        self.begin_episode(goal_image)?;
        let mut report = EpisodeReport::default();
        for step in 0..self.cfg.max_steps {
            let (outcome, motion) = self.step(step, arrival)?;
            observer.after_step(&StepView {
                record: &self.last,
                outcome,
                motion: &motion,
                status: self.base.status(),
                frame: &self.frame,
                observation: &self.obs,
                goal: &self.goal,
                matches: &self.matches,
            });
            report.steps = step + 1;
            match outcome {
                StepOutcome::Arrived => {
                    report.arrived = true;
                    break;
                }
                StepOutcome::Skipped => report.skipped += 1,
                StepOutcome::Moved => {
                    report.path_length_m += motion.distance_m;
                    report.collisions += motion.collided as u32;
                }
            }
        }
        Ok(report)
    }

    fn check_stop_request(&mut self) -> Result<(), LoopError> {
        if self.stop_requested.load(Ordering::Relaxed) {
            return Err(LoopError::Interrupted);
        }
        Ok(())
    }

    /// One control step. Callers other than `run_episode` must call [`Self::begin_episode`]
    /// first and [`DriveBase::stop`] after an error.
    pub fn step(
        &mut self,
        step: u32,
        arrival: &mut dyn ArrivalCheck,
    ) -> Result<(StepOutcome, MotionReport), LoopError> {
        self.check_stop_request()?;
        self.stats.steps += 1;
        let t0 = self.clock.now();
        self.camera
            .capture(&mut self.frame)
            .map_err(LoopError::Camera)?;
        let t1 = self.clock.now();
        self.extractor
            .extract(&self.frame, &mut self.obs)
            .map_err(LoopError::Perception)?;
        let t2 = self.clock.now();
        match_features(
            &self.obs,
            &self.goal,
            &self.code,
            self.cfg.match_rule,
            self.cfg.keypoints,
            &mut self.matches,
        );
        let n_match = self.matches.n_match();
        let cos_dist = cosine_distance(&self.obs.global, &self.goal.global);
        let w_global = fusion_weight_from_cos_dist(cos_dist, n_match, self.cfg.keypoints);
        let template = if self.template_used {
            self.template.search(&self.frame)
        } else {
            TemplateMatch::default()
        };
        let ahead_m = if self.template_used && self.cfg.scan_gate.is_on() {
            self.open_space.estimate(&self.frame)
        } else {
            f32::INFINITY
        };
        self.memory.observe(&template, ahead_m);
        let t3 = self.clock.now();
        let mut output = PolicyOutput::default();
        let input = PolicyInput {
            matches: &self.matches,
            g_obs: &self.obs.global,
            g_goal: &self.goal.global,
            w_global,
            template,
            memory: self.memory,
        };
        self.policy
            .step(&input, &mut output)
            .map_err(LoopError::Policy)?;
        if output.logits.iter().any(|v| !v.is_finite()) {
            return Err(LoopError::Policy(PolicyError::NonFinite));
        }
        let t4 = self.clock.now();
        // The step's record holds its stage times; the stats histograms are fed from it.
        let mut stage_ns = [0; Stage::ALL.len()];
        for (stage, from, to) in [
            (Stage::Capture, t0, t1),
            (Stage::Extract, t1, t2),
            (Stage::Match, t2, t3),
            (Stage::Policy, t3, t4),
            (Stage::Work, t0, t4),
        ] {
            stage_ns[stage as usize] = to.0 - from.0;
            self.stats.record(stage, stage_ns[stage as usize]);
        }

        let action = match self.cfg.action_selection {
            // `Auto` was resolved in `new`; a policy answering `Auto` gets argmax.
            ActionSelection::Greedy | ActionSelection::Auto => output.greedy_action(),
            ActionSelection::Sample => {
                self.sampler = splitmix64(self.sampler);
                sample_action(&output.logits, self.sampler)
            }
        };
        self.last = StepRecord {
            step,
            t0,
            n_match,
            cos_dist,
            w_global,
            template,
            ahead_m,
            output,
            chosen: Some(action),
            action: None,
            stage_ns,
            jitter_ns: 0,
        };
        if arrival.arrived(&self.last) {
            return Ok((StepOutcome::Arrived, MotionReport::default()));
        }

        let deadline = t0 + self.cfg.latency;
        if t4 > deadline {
            let late_ns = t4.0 - deadline.0;
            self.stats.overruns += 1;
            self.stats.worst_overrun_ns = self.stats.worst_overrun_ns.max(late_ns);
            match self.cfg.overrun {
                OverrunPolicy::Stop => return Err(LoopError::Overrun { step, late_ns }),
                OverrunPolicy::Skip => {
                    self.stats.skipped += 1;
                    // No command this step, but the drives must hear from a live loop.
                    self.base
                        .keep_alive(self.clock.now())
                        .map_err(LoopError::Base)?;
                    return Ok((StepOutcome::Skipped, MotionReport::default()));
                }
            }
        }
        self.clock.sleep_until(deadline, self.cfg.spin);
        self.check_stop_request()?;
        let t_issue = self.clock.now();
        self.base.execute(action).map_err(LoopError::Base)?;
        // Dead reckoning from what was sent, as the robot would.
        self.memory.commit(action);
        let t5 = self.clock.now();
        self.last.action = Some(action);
        self.last.stage_ns[Stage::Command as usize] = t5.0 - t_issue.0;
        self.last.jitter_ns = t_issue.signed_nanos_since(deadline);
        self.stats
            .record(Stage::Command, self.last.stage_ns[Stage::Command as usize]);
        self.stats.record_jitter(self.last.jitter_ns);
        self.stats.commands += 1;

        let motion = self.wait_motion(t5)?;
        Ok((StepOutcome::Moved, motion))
    }

    /// Polls the base until the motion finishes; a stop request or a timeout ends it.
    fn wait_motion(&mut self, started: Instant) -> Result<MotionReport, LoopError> {
        let timeout = self.base.motion_timeout();
        loop {
            let now = self.clock.now();
            if let Some(report) = self.base.poll_motion(now).map_err(LoopError::Base)? {
                return Ok(report);
            }
            self.check_stop_request()?;
            if now.saturating_since(started) > timeout {
                return Err(LoopError::MotionTimeout {
                    timeout_ms: timeout.as_millis() as u64,
                });
            }
            self.clock
                .sleep_until(now + self.cfg.motion_poll, Duration::ZERO);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_gate_keys_parse_and_are_range_checked() {
        let c = crate::config::Config::from_toml_str(
            "[control]\nscan_open_min_m = 1.0\nscan_stop_min_m = 0.3\n",
            "x",
        )
        .unwrap();
        let gate = LoopConfig::from_config(&c).scan_gate;
        assert_eq!((gate.open_min_m, gate.stop_min_m), (1.0, 0.3));
        // The default is what the shipped policy was trained with.
        let d = LoopConfig::default().scan_gate;
        assert_eq!((d.open_min_m, d.stop_min_m, d.extend_to), (1.0, 0.3, 8));
        let msg = crate::config::Config::from_toml_str("[control]\nscan_stop_min_m = -0.5\n", "x")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("control.scan_stop_min_m = -0.5 is out of range"),
            "{msg}"
        );
    }

    #[test]
    fn self_arrival_rules_fire_on_what_they_read() {
        let rec = |n_match, cos_dist| StepRecord {
            n_match,
            cos_dist,
            ..StepRecord::default()
        };
        let count = SelfArrival::MatchCount(MatchCountArrival { min_matches: 15 });
        assert!(count.fires(&rec(15, 2.0)) && !count.fires(&rec(14, 0.0)));
        // P = sigmoid(2 + 8 n/48 - 8 cos): 0.5 at n = 0, cos = 0.25.
        let lg = LogisticArrival {
            bias: 2.0,
            w_match: 8.0,
            w_cos: -8.0,
            match_scale: 48,
            p_min: 0.5,
        };
        assert!((lg.probability(0, 0.25) - 0.5).abs() < 1e-6);
        let rule = SelfArrival::Logistic(lg);
        assert!(rule.fires(&rec(0, 0.2)) && !rule.fires(&rec(0, 0.3)));
        assert!(rule.fires(&rec(6, 0.3)), "matches raise the probability");
        // More than 48 matches cannot push it further than 48.
        assert_eq!(lg.probability(500, 1.0), lg.probability(48, 1.0));
        // At a scale of 256 they can, up to 256.
        let wide = LogisticArrival {
            match_scale: 256,
            ..lg
        };
        assert!(wide.probability(200, 1.0) > wide.probability(48, 1.0));
        assert_eq!(wide.probability(500, 1.0), wide.probability(256, 1.0));
        assert!((wide.probability(256, 1.0) - lg.probability(48, 1.0)).abs() < 1e-6);
        let mut c = crate::config::Config::default();
        assert_eq!(
            SelfArrival::from_config(&c),
            SelfArrival::Logistic(LogisticArrival::COSINE_K256)
        );
        c.control.match_rule = Some(crate::config::MatchRuleKind::Ratio);
        assert_eq!(
            SelfArrival::from_config(&c),
            SelfArrival::Logistic(LogisticArrival::RATIO_K48)
        );
        c.control.arrival_logistic = Some(lg);
        assert_eq!(SelfArrival::from_config(&c), rule);
        c.control.arrival = crate::config::ArrivalRule::MatchCount;
        c.control.arrival_min_matches = Some(15);
        assert_eq!(SelfArrival::from_config(&c), count);
        c.control.arrival_min_matches = None;
        assert_eq!(
            SelfArrival::from_config(&c),
            SelfArrival::MatchCount(MatchCountArrival {
                min_matches: MatchCountArrival::RATIO_MIN_MATCHES
            })
        );
        c.control.match_rule = None;
        assert_eq!(
            SelfArrival::from_config(&c),
            SelfArrival::MatchCount(MatchCountArrival {
                min_matches: MatchCountArrival::COSINE_MIN_MATCHES
            })
        );
        assert!(rule.describe().contains("logistic"));
    }

    #[test]
    fn sampled_actions_follow_the_softmax_and_are_reproducible() {
        // softmax([1, 0, -1]) = [0.665, 0.245, 0.090]
        let logits = [1.0f32, 0.0, -1.0];
        let mut counts = [0usize; Action::COUNT];
        let mut state = splitmix64(7);
        let mut first = Vec::new();
        for i in 0..20_000 {
            state = splitmix64(state);
            let a = sample_action(&logits, state);
            counts[a.index()] += 1;
            if i < 32 {
                first.push(a);
            }
        }
        let p = counts.map(|c| c as f64 / 20_000.0);
        for (got, want) in p.iter().zip([0.665, 0.245, 0.090]) {
            assert!((got - want).abs() < 0.015, "frequencies {p:?}");
        }
        // Same seed, same stream; another seed, another stream.
        let replay = |seed: u64| {
            let mut s = splitmix64(seed);
            (0..32)
                .map(|_| {
                    s = splitmix64(s);
                    sample_action(&logits, s)
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(replay(7), first);
        assert_ne!(replay(8), first);
    }

    #[test]
    fn sampling_never_picks_an_action_with_zero_probability() {
        let logits = [0.0f32, -200.0, 50.0];
        let mut s = 1u64;
        for _ in 0..1000 {
            s = splitmix64(s);
            assert_eq!(sample_action(&logits, s), Action::TurnRight);
        }
        // Extreme uniform draws stay in range.
        assert_eq!(sample_action(&[0.0; 3], 0), Action::Forward);
        assert_eq!(sample_action(&[0.0; 3], u64::MAX), Action::TurnRight);
    }
}
