//! The fixed-latency loop on the simulated backend with a simulated clock: commands land at
//! exactly t0 + L, overruns are counted and handled per policy, and every fault path (stop
//! request, camera fault, bad policy output, overrun under `stop`) ends with a stop command.

use core::time::Duration;
use runtime::clock::SimClock;
use runtime::config::OverrunPolicy;
use runtime::control::{ControlLoop, LoopConfig, LoopError, NeverArrive};
use runtime::features::Features;
use runtime::hal::{Clock, DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Frame, Instant, MotionReport};
use runtime::perception::{Extractor, PerceptionError};
use runtime::placeholder::{PatchExtractor, ServoPolicy};
use runtime::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};
use runtime::scan_memory::ScanMemory;
use runtime::template::TemplateMatch;
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::{Scene, SimBackend, SimConfig};
use std::cell::RefCell;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use support::{CaptureHook, ExtractHook, SpyCamera, SpyExtractor};

mod support;

const W: u32 = 160;
const H: u32 = 120;

/// What the spies saw, in order, with the simulated time of each call.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Event {
    Capture(Instant),
    /// A command the base was given, and when.
    Execute(Instant, Action),
    Stop(Instant),
}

type Log = Rc<RefCell<Vec<Event>>>;

/// Camera spy hook: records capture times; can fail at a given capture or raise the stop flag.
struct CaptureLog {
    clock: SimClock,
    log: Log,
    fail_at: Option<usize>,
    stop_at: Option<(usize, Arc<AtomicBool>)>,
}

impl CaptureHook for CaptureLog {
    fn before_capture(&mut self, n: usize) -> Result<(), HalError> {
        self.log.borrow_mut().push(Event::Capture(self.clock.now()));
        if let Some((k, flag)) = &self.stop_at {
            if n == *k {
                flag.store(true, Ordering::SeqCst);
            }
        }
        if Some(n) == self.fail_at {
            return Err(HalError::Timeout {
                what: "camera frame",
            });
        }
        Ok(())
    }
}

/// Drive-base spy: records when commands and stops are issued.
struct SpyBase<D> {
    inner: D,
    clock: SimClock,
    log: Log,
}

impl<D: DriveBase> DriveBase for SpyBase<D> {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        self.log
            .borrow_mut()
            .push(Event::Execute(self.clock.now(), action));
        self.inner.execute(action)
    }
    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        self.inner.poll_motion(now)
    }
    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        self.inner.keep_alive(now)
    }
    fn stop(&mut self) -> Result<(), HalError> {
        self.log.borrow_mut().push(Event::Stop(self.clock.now()));
        self.inner.stop()
    }
    fn status(&mut self) -> BaseStatus {
        self.inner.status()
    }
}

/// Extractor hook: the real (placeholder) extraction, plus simulated compute time per call
/// taken from a schedule (cycled), so the loop's deadline logic can be driven exactly.
struct Timed {
    clock: SimClock,
    costs_ms: Vec<u64>,
}

impl ExtractHook for Timed {
    const NAME: &'static str = "timed-placeholder";
    fn extract(
        &mut self,
        n: usize,
        inner: &mut PatchExtractor,
        frame: &Frame,
        out: &mut Features,
    ) -> Result<(), PerceptionError> {
        let cost = self.costs_ms[n % self.costs_ms.len()];
        self.clock.advance(Duration::from_millis(cost));
        inner.extract(frame, out)
    }
}

/// Policy that returns NaN logits at a given step (a broken model).
struct NanAt {
    inner: ServoPolicy,
    at: usize,
    n: usize,
}

impl Policy for NanAt {
    fn name(&self) -> &str {
        "nan-at"
    }
    fn reset(&mut self) {
        self.inner.reset();
        self.n = 0;
    }
    fn step(&mut self, i: &PolicyInput<'_>, o: &mut PolicyOutput) -> Result<(), PolicyError> {
        self.n += 1;
        self.inner.step(i, o)?;
        if self.n == self.at {
            o.logits[0] = f32::NAN;
        }
        Ok(())
    }
}

struct Rig {
    sim: SimBackend,
    clock: SimClock,
    log: Log,
    goal: Frame,
    stop: Arc<AtomicBool>,
}

fn rig(motion_ms: u64) -> Rig {
    let scene = Scene::default_scene();
    let ep = sample_episodes_in_scene(&scene, 1, 7, 0).unwrap().remove(0);
    let cfg = SimConfig {
        width: W,
        height: H,
        noise: false,
        seed: 1,
        motion_duration: Duration::from_millis(motion_ms),
    };
    let sim = SimBackend::new(scene, cfg);
    sim.set_episode(&ep).unwrap();
    let mut goal = Frame::new(W, H);
    sim.render_goal(&mut goal).unwrap();
    Rig {
        clock: sim.sim_clock().unwrap(),
        sim,
        log: Rc::default(),
        goal,
        stop: Arc::new(AtomicBool::new(false)),
    }
}

type SpyLoop<P> = ControlLoop<
    SpyCamera<sim_backend::SimCamera, CaptureLog>,
    SpyBase<sim_backend::SimDriveBase>,
    SimClock,
    SpyExtractor<Timed>,
    P,
>;

fn build<P: Policy>(r: &Rig, costs_ms: Vec<u64>, cfg: LoopConfig, policy: P) -> SpyLoop<P> {
    ControlLoop::new(
        SpyCamera::new(
            r.sim.camera(),
            CaptureLog {
                clock: r.clock.clone(),
                log: r.log.clone(),
                fail_at: None,
                stop_at: None,
            },
        ),
        SpyBase {
            inner: r.sim.base(),
            clock: r.clock.clone(),
            log: r.log.clone(),
        },
        r.clock.clone(),
        SpyExtractor::new(
            PatchExtractor::new(W, H),
            Timed {
                clock: r.clock.clone(),
                costs_ms,
            },
        ),
        policy,
        cfg,
        r.stop.clone(),
    )
    .unwrap()
}

fn loop_cfg(latency_ms: u64, overrun: OverrunPolicy, max_steps: u32) -> LoopConfig {
    LoopConfig {
        latency: Duration::from_millis(latency_ms),
        spin: Duration::from_micros(200),
        overrun,
        max_steps,
        motion_poll: Duration::from_millis(5),
        ..LoopConfig::default()
    }
}

#[test]
fn commands_are_issued_exactly_at_t0_plus_latency() {
    let r = rig(40);
    // Goal extraction is the first extract call (cost 0); then varied work within budget.
    let mut lp = build(
        &r,
        vec![0, 3, 11, 7, 19],
        loop_cfg(20, OverrunPolicy::Skip, 30),
        ServoPolicy::default(),
    );
    let report = lp.run_episode(&r.goal, &mut NeverArrive).unwrap();
    assert_eq!(report.steps, 30);
    assert_eq!(lp.stats.overruns, 0);
    assert_eq!(lp.stats.commands, 30);
    let log = r.log.borrow();
    let captures: Vec<_> = log
        .iter()
        .filter_map(|e| match e {
            Event::Capture(t) => Some(*t),
            _ => None,
        })
        .collect();
    let executes: Vec<_> = log
        .iter()
        .filter_map(|e| match e {
            Event::Execute(t, _) => Some(*t),
            _ => None,
        })
        .collect();
    assert_eq!(captures.len(), 30);
    assert_eq!(executes.len(), 30);
    for (c, e) in captures.iter().zip(&executes) {
        assert_eq!(
            e.0 - c.0,
            20_000_000,
            "command must be issued at t0 + L exactly"
        );
    }
    // The loop waited for each 40 ms motion before the next capture.
    for w in captures.windows(2) {
        assert!(w[1].0 - w[0].0 >= 60_000_000, "{:?}", w);
    }
    // Stage timing saw the simulated extractor cost.
    let ex = lp.stats.stage(runtime::stats::Stage::Extract);
    assert!(ex.max_ns >= 19_000_000 && ex.p50_ns >= 3_000_000, "{ex:?}");
    assert_eq!(
        lp.stats.jitter().max_ns,
        1,
        "sim clock: zero jitter (recorded as the 1 ns floor)"
    );
    // The episode ends with a stop.
    assert!(matches!(log.last(), Some(Event::Stop(_))));
}

#[test]
fn overruns_are_counted_and_skipped_under_skip() {
    let r = rig(0);
    // The schedule cycles over extract calls: the goal takes index 0, then the steps see
    // 30, 10, 25, 5, ...: 2 of every 4 steps overrun the 20 ms budget.
    let mut lp = build(
        &r,
        vec![5, 30, 10, 25],
        loop_cfg(20, OverrunPolicy::Skip, 40),
        ServoPolicy::default(),
    );
    let report = lp.run_episode(&r.goal, &mut NeverArrive).unwrap();
    assert_eq!(report.steps, 40);
    assert_eq!(lp.stats.overruns, 20);
    assert_eq!(lp.stats.skipped, 20);
    assert_eq!(report.skipped, 20);
    assert_eq!(lp.stats.commands, 20);
    assert_eq!(lp.stats.worst_overrun_ns, 10_000_000);
    let executes = r
        .log
        .borrow()
        .iter()
        .filter(|e| matches!(e, Event::Execute(..)))
        .count();
    assert_eq!(executes, 20, "a skipped step must not command the base");
}

#[test]
fn overrun_under_stop_policy_stops_the_base_and_faults() {
    let r = rig(0);
    let mut lp = build(
        &r,
        vec![0, 5, 5, 30],
        loop_cfg(20, OverrunPolicy::Stop, 40),
        ServoPolicy::default(),
    );
    let err = lp.run_episode(&r.goal, &mut NeverArrive).unwrap_err();
    assert_eq!(
        err,
        LoopError::Overrun {
            step: 2,
            late_ns: 10_000_000
        }
    );
    let log = r.log.borrow();
    let n_exec = log
        .iter()
        .filter(|e| matches!(e, Event::Execute(..)))
        .count();
    assert_eq!(n_exec, 2, "the late step's command must not be sent");
    assert!(matches!(log.last(), Some(Event::Stop(_))), "{log:?}");
    assert!(!r.sim.base().status().moving);
}

#[test]
fn stop_request_stops_the_base_before_returning() {
    let r = rig(30);
    let mut lp = build(
        &r,
        vec![0, 2],
        loop_cfg(10, OverrunPolicy::Skip, 100),
        ServoPolicy::default(),
    );
    lp.camera.hook.stop_at = Some((5, r.stop.clone()));
    let err = lp.run_episode(&r.goal, &mut NeverArrive).unwrap_err();
    assert_eq!(err, LoopError::Interrupted);
    let log = r.log.borrow();
    let stop_idx = log
        .iter()
        .rposition(|e| matches!(e, Event::Stop(_)))
        .unwrap();
    assert_eq!(
        stop_idx,
        log.len() - 1,
        "stop must be the last thing sent: {log:?}"
    );
    let n_exec = log
        .iter()
        .filter(|e| matches!(e, Event::Execute(..)))
        .count();
    assert_eq!(n_exec, 4, "the 5th step was interrupted before its command");
}

#[test]
fn camera_fault_stops_the_base() {
    let r = rig(0);
    let mut lp = build(
        &r,
        vec![0, 2],
        loop_cfg(10, OverrunPolicy::Skip, 100),
        ServoPolicy::default(),
    );
    lp.camera.hook.fail_at = Some(3);
    let err = lp.run_episode(&r.goal, &mut NeverArrive).unwrap_err();
    assert_eq!(
        err,
        LoopError::Camera(HalError::Timeout {
            what: "camera frame"
        })
    );
    assert!(err.is_hardware());
    assert!(matches!(r.log.borrow().last(), Some(Event::Stop(_))));
}

#[test]
fn non_finite_policy_output_is_a_fault_and_stops_the_base() {
    let r = rig(0);
    let pol = NanAt {
        inner: ServoPolicy::default(),
        at: 4,
        n: 0,
    };
    let mut lp = build(&r, vec![0, 2], loop_cfg(10, OverrunPolicy::Skip, 100), pol);
    let err = lp.run_episode(&r.goal, &mut NeverArrive).unwrap_err();
    assert_eq!(err, LoopError::Policy(PolicyError::NonFinite));
    let log = r.log.borrow();
    assert_eq!(
        log.iter()
            .filter(|e| matches!(e, Event::Execute(..)))
            .count(),
        3
    );
    assert!(matches!(log.last(), Some(Event::Stop(_))));
}

#[test]
fn a_motion_that_never_finishes_times_out_and_stops() {
    // A 10 s motion exceeds the base's 5 s motion timeout.
    let r = rig(10_000);
    let mut lp = build(
        &r,
        vec![0, 1],
        loop_cfg(10, OverrunPolicy::Skip, 5),
        ServoPolicy::default(),
    );
    let err = lp.run_episode(&r.goal, &mut NeverArrive).unwrap_err();
    assert_eq!(err, LoopError::MotionTimeout { timeout_ms: 5000 });
    assert!(matches!(r.log.borrow().last(), Some(Event::Stop(_))));
}

/// Records the template search each step; `wants` is its [`Policy::uses_template`].
struct TemplateSpy {
    inner: ServoPolicy,
    wants: bool,
    scores: Vec<f32>,
}

impl Policy for TemplateSpy {
    fn name(&self) -> &str {
        "template-spy"
    }
    fn reset(&mut self) {
        self.inner.reset();
    }
    fn uses_template(&self) -> bool {
        self.wants
    }
    fn step(&mut self, i: &PolicyInput<'_>, o: &mut PolicyOutput) -> Result<(), PolicyError> {
        self.scores.push(i.template.score);
        self.inner.step(i, o)
    }
}

#[test]
fn the_template_search_runs_only_for_policies_that_read_it() {
    for wants in [false, true] {
        let r = rig(10);
        let spy = TemplateSpy {
            inner: ServoPolicy::default(),
            wants,
            scores: Vec::new(),
        };
        let mut lp = build(&r, vec![0], loop_cfg(20, OverrunPolicy::Skip, 12), spy);
        lp.run_episode(&r.goal, &mut NeverArrive).unwrap();
        let scores = &lp.policy().scores;
        assert_eq!(scores.len(), 12);
        let searched = scores.iter().filter(|s| **s != 0.0).count();
        if wants {
            // The start view shares the scene's colours with the goal: NCC is never exactly 0.
            assert_eq!(searched, 12, "{scores:?}");
        } else {
            assert_eq!(searched, 0, "searched although unused: {scores:?}");
        }
    }
}

/// Drives a fixed action script and records what the loop told it each step.
struct MemorySpy {
    script: [Action; 6],
    seen: Vec<(TemplateMatch, ScanMemory, Action)>,
}

impl Policy for MemorySpy {
    fn name(&self) -> &str {
        "memory-spy"
    }
    fn reset(&mut self) {}
    fn uses_template(&self) -> bool {
        true
    }
    fn step(&mut self, i: &PolicyInput<'_>, o: &mut PolicyOutput) -> Result<(), PolicyError> {
        let action = self.script[self.seen.len() % self.script.len()];
        self.seen.push((i.template, i.memory, action));
        o.logits = [0.0; 3];
        o.logits[action.index()] = 1.0;
        Ok(())
    }
}

/// The scan memory the policy gets is the views' template searches and the commands that
/// were sent: a step skipped for overrunning its deadline sends nothing and is not counted.
#[test]
fn the_scan_memory_counts_the_commands_sent_not_the_ones_chosen() {
    let r = rig(0);
    let spy = MemorySpy {
        script: [
            Action::TurnLeft,
            Action::TurnLeft,
            Action::TurnRight,
            Action::Forward,
            Action::Forward,
            Action::TurnLeft,
        ],
        seen: Vec::new(),
    };
    // As in `overruns_are_counted_and_skipped_under_skip`: steps 0, 2, 4, ... overrun.
    // The free-space gate off: its estimates are not in the policy's input, so the
    // replay below could not reproduce them (scan_memory's unit tests cover the gate).
    let cfg = LoopConfig {
        scan_gate: runtime::scan_memory::OpenGate::default(),
        ..loop_cfg(20, OverrunPolicy::Skip, 36)
    };
    let mut lp = build(&r, vec![5, 30, 10, 25], cfg, spy);
    lp.run_episode(&r.goal, &mut NeverArrive).unwrap();
    assert_eq!(lp.stats.commands, 18);
    let seen = &lp.policy().seen;
    assert_eq!(seen.len(), 36);
    let mut expected = ScanMemory::default();
    for (k, (template, memory, action)) in seen.iter().enumerate() {
        expected.observe(template, f32::INFINITY);
        assert_eq!(*memory, expected, "step {k}");
        if k % 2 == 1 {
            expected.commit(*action);
        }
    }
    // The counters again, from their definition and not through ScanMemory: over the
    // commands the drive base was given before step k's capture (read from the base's own
    // log), the turns since the last forward step and the forward steps since the last turn.
    let log = r.log.borrow();
    let captures = log
        .iter()
        .filter(|e| matches!(e, Event::Capture(_)))
        .count();
    assert_eq!(captures, seen.len(), "one capture per step");
    let mut sent_before: Vec<Vec<Action>> = Vec::new();
    let mut sent = Vec::new();
    for e in log.iter() {
        match e {
            Event::Capture(_) => sent_before.push(sent.clone()),
            Event::Execute(_, a) => sent.push(*a),
            Event::Stop(_) => {}
        }
    }
    // Only the odd steps' choices went out (the even ones overran).
    let odd: Vec<Action> = (0..seen.len())
        .filter(|j| j % 2 == 1)
        .map(|j| seen[j].2)
        .collect();
    assert_eq!(sent, odd);
    for (k, (_, memory, _)) in seen.iter().enumerate() {
        let sent = &sent_before[k];
        let mut turns = 0u32;
        let mut forwards = 0u32;
        for a in sent.iter().rev() {
            if *a == Action::Forward {
                break;
            }
            turns += 1;
        }
        for a in sent.iter().rev() {
            if *a != Action::Forward {
                break;
            }
            forwards += 1;
        }
        assert_eq!(
            (memory.turns(), memory.forwards()),
            (turns, forwards),
            "step {k}: after {sent:?}"
        );
    }
    // The script's turns and forwards did register (the odd steps send L, F, L, L, F, L, ...).
    assert!(seen.iter().any(|(_, m, _)| m.turns() > 0));
    assert!(seen.iter().any(|(_, m, _)| m.forwards() > 0));
}
