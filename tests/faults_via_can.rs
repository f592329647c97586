//! Fault injection through the real CAN stack: the real `ControlLoop` with the simulator's
//! camera and a `ViaCanBase` (real `OdriveBase` + CAN Simple codec on the in-process bus,
//! simulated ODrive nodes), on a `SimClock`, with bus recording on. One test per fault:
//! camera timeout, model error, deadline overrun under `overrun_policy = stop`, heartbeat
//! error bits, stop request (Ctrl-C flag), panic in the loop's caller (drop guard).
//!
//! For each loop fault the test asserts the `LoopError`, the documented exit code
//! (`ExitKind::of_loop_error`: 3 hardware, 4 model/overrun, 130 interrupt), that the first
//! Set_Input_Vel each axis receives on the wire after the fault's detection time is zero and
//! lands within one command period (10 ms) of it, and that no non-zero setpoint follows.
//!
//! Time base: all reaction times are on the *bus* clock. `SimCanDrive` keeps its own clock,
//! which follows the loop clock only when the base is polled (`poll_motion(now)`), so work
//! the loop does between polls (perception, the overrun) does not move the bus clock. The
//! detection time is therefore read from the bus clock (`InProcBus::now`) at the moment the
//! fault is detected; the loop-clock time is printed alongside.
//!
//! The panic case (6): `panic_mid_motion_drop_guard_stop_and_idle_reach_the_wire`.

use core::time::Duration;
use drivers::inproc::{InProcBus, PortId};
use drivers::odrive::protocol::axis_state;
use drivers::odrive::{Codec, Msg, OdriveConfig, ProtocolVersion};
use kprl::exit::ExitKind;
use kprl::via_can::ViaCanBase;
use runtime::clock::SimClock;
use runtime::config::OverrunPolicy;
use runtime::control::{ControlLoop, LoopConfig, LoopError, NeverArrive};
use runtime::features::Features;
use runtime::hal::{Camera, Clock, DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Frame, Instant, MotionReport};
use runtime::perception::{Extractor, PerceptionError};
use runtime::placeholder::PatchExtractor;
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::{Scene, SimBackend, SimConfig};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
// The policy is the simulator's shortest-path expert (`support::Expert`, as in
// `tests/via_can.rs`): the episode does real motions, so faults land while the robot is
// really driving.
use support::{CaptureHook, Expert, ExtractHook, SpyCamera, SpyExtractor};

mod support;

/// The step (1-based) at which every fault is injected.
const K: usize = 3;
/// For faults injected mid-motion: the poll of step K's motion at which they happen.
const POLL_N: usize = 5;
/// Error bits raised in the right node (an arbitrary non-zero axis error).
const AXIS_ERROR_BITS: u32 = 0x0000_0020;

/// When a fault was detected: on the bus clock (what reaction times are measured against)
/// and on the loop clock.
#[derive(Clone, Copy, Debug, Default)]
struct Detection {
    bus: Instant,
    loop_clock: Instant,
    /// When the fault was injected, if that differs from detection (heartbeat bits).
    injected_bus: Option<Instant>,
    /// Host port `tx_frames` / `tx_discarded` at detection, before any reaction: splits the
    /// host's frames on the wire into "queued before detection" and "sent in reaction".
    tx: u64,
    disc: u64,
}

/// Detection slot value while a heartbeat fault is injected but not yet detected.
const PENDING: Instant = Instant(u64::MAX);

type Det = Rc<Cell<Option<Detection>>>;

/// Clocks and the detection slot shared by the spies.
#[derive(Clone)]
struct Probe {
    bus: InProcBus,
    host: PortId,
    clock: SimClock,
    det: Det,
    /// Host port `tx_discarded` right after the first stop following detection.
    disc_after_stop: Rc<Cell<Option<u64>>>,
}

impl Probe {
    /// The frames port `host` put on the wire since the log was last taken, in order.
    fn host_wire(&self, host: PortId) -> Vec<drivers::CanFrame> {
        self.bus
            .take_log()
            .into_iter()
            .filter(|(p, _)| *p == host)
            .map(|(_, f)| f)
            .collect()
    }

    fn detect(&self) {
        if self.det.get().is_none() {
            let st = self.bus.stats(self.host);
            self.det.set(Some(Detection {
                bus: self.bus.now(),
                loop_clock: self.clock.now(),
                injected_bus: None,
                tx: st.tx_frames,
                disc: st.tx_discarded,
            }));
        }
    }
}

/// Camera hook: capture number `at` returns `HalError::Timeout`.
struct CameraTimeout {
    probe: Probe,
    at: Option<usize>,
}

impl CaptureHook for CameraTimeout {
    fn before_capture(&mut self, n: usize) -> Result<(), HalError> {
        if Some(n) == self.at {
            self.probe.detect();
            return Err(HalError::Timeout {
                what: "camera frame",
            });
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum ExtractFault {
    /// Step `K`'s extraction returns `PerceptionError::Inference`.
    Error,
    /// Step `K`'s extraction takes this long (advances the loop clock).
    Slow(Duration),
    /// Every step's extraction takes this long (the loop clock; nothing detected).
    SlowEvery(Duration),
}

/// Extractor hook around the placeholder; call 0 is the goal image, call `K` is step `K`.
struct ExtractFaults {
    probe: Probe,
    fault: Option<ExtractFault>,
}

impl ExtractHook for ExtractFaults {
    const NAME: &'static str = "spy-placeholder";
    fn extract(
        &mut self,
        n: usize,
        inner: &mut PatchExtractor,
        frame: &Frame,
        out: &mut Features,
    ) -> Result<(), PerceptionError> {
        if let (Some(ExtractFault::SlowEvery(d)), true) = (self.fault, n > 0) {
            self.probe.clock.advance(d);
            return inner.extract(frame, out);
        }
        if n == K {
            match self.fault {
                Some(ExtractFault::Error) => {
                    self.probe.detect();
                    return Err(PerceptionError::Inference("injected model fault"));
                }
                Some(ExtractFault::Slow(d)) => {
                    self.probe.clock.advance(d);
                    let r = inner.extract(frame, out);
                    // The loop checks the deadline right after the (fast) match and policy
                    // stages; neither clock moves in between.
                    self.probe.detect();
                    return r;
                }
                Some(ExtractFault::SlowEvery(_)) | None => {}
            }
        }
        inner.extract(frame, out)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum BaseFault {
    /// Raise axis error bits in the right simulated node (it disarms at once; the base sees
    /// the bits in its next heartbeat).
    HeartbeatBits(u32),
    /// Set the Ctrl-C flag (as the signal handler does).
    StopRequest,
    /// Panic (a bug anywhere in the process while the loop is mid-motion).
    Panic,
}

/// A pass-through around the real `ViaCanBase` that injects a fault at poll `POLL_N` of step
/// `K`'s motion and records the bus time of detection.
struct TapBase {
    inner: ViaCanBase,
    probe: Probe,
    stop_flag: Arc<AtomicBool>,
    fault: Option<BaseFault>,
    host: PortId,
    executes: usize,
    polls: usize,
    /// Host-port `tx_frames` just before the injected panic.
    tx_before_panic: Rc<Cell<Option<(u64, Instant)>>>,
}

impl DriveBase for TapBase {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        self.executes += 1;
        self.polls = 0;
        self.inner.execute(action)
    }
    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        self.polls += 1;
        let here = self.executes == K && self.polls == POLL_N;
        match (here, self.fault) {
            (true, Some(BaseFault::HeartbeatBits(bits))) => {
                // Bring the nodes to `now` first so the injection happens at the poll time.
                self.inner.drive.advance_to(now);
                self.inner.drive.pair.right.inject_error(bits);
                let injected = self.inner.drive.now();
                // Detection is the first poll that returns the fault (see `poll_checked`).
                self.probe.det.set(Some(Detection {
                    bus: PENDING,
                    injected_bus: Some(injected),
                    ..Detection::default()
                }));
                return self.poll_checked(now);
            }
            (true, Some(BaseFault::Panic)) => {
                self.tx_before_panic.set(Some((
                    self.probe.bus.stats(self.host).tx_frames,
                    self.probe.bus.now(),
                )));
                panic!("injected panic mid-motion (step {K}, poll {POLL_N})");
            }
            (true, Some(BaseFault::StopRequest)) => {
                let r = self.inner.poll_motion(now);
                assert!(matches!(r, Ok(None)), "motion must still be running: {r:?}");
                self.stop_flag.store(true, Ordering::SeqCst);
                // The loop checks the flag right after this poll returns.
                self.probe.detect();
                return r;
            }
            _ => {}
        }
        self.poll_checked(now)
    }
    fn stop(&mut self) -> Result<(), HalError> {
        let r = self.inner.stop();
        if self.probe.det.get().is_some() && self.probe.disc_after_stop.get().is_none() {
            let st = self.probe.bus.stats(self.host);
            self.probe.disc_after_stop.set(Some(st.tx_discarded));
        }
        r
    }
    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        self.inner.keep_alive(now)
    }
    fn status(&mut self) -> BaseStatus {
        self.inner.status()
    }
    fn motion_timeout(&self) -> Duration {
        self.inner.motion_timeout()
    }
}

impl TapBase {
    /// Polls; records the bus time of the first poll that returns a drive fault after an
    /// injection (the base detects the heartbeat's error bits inside that poll and sends its
    /// stop in the same call, before anything else).
    fn poll_checked(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        let pre = self.probe.bus.stats(self.host);
        let r = self.inner.poll_motion(now);
        if let (Err(_), Some(d)) = (&r, self.probe.det.get()) {
            if d.bus == PENDING {
                self.probe.det.set(Some(Detection {
                    bus: self.inner.drive.now(),
                    loop_clock: self.probe.clock.now(),
                    injected_bus: d.injected_bus,
                    tx: pre.tx_frames,
                    disc: pre.tx_discarded,
                }));
                let st = self.probe.bus.stats(self.host);
                self.probe.disc_after_stop.set(Some(st.tx_discarded));
            }
        }
        r
    }
}

type FaultLoop = ControlLoop<
    SpyCamera<sim_backend::SimCamera, CameraTimeout>,
    TapBase,
    SimClock,
    SpyExtractor<ExtractFaults>,
    Expert,
>;

struct Rig {
    lp: FaultLoop,
    /// Host port stats when recording started.
    rec0: drivers::BusStats,
    goal: Frame,
    probe: Probe,
    host: PortId,
    tx_before_panic: Rc<Cell<Option<(u64, Instant)>>>,
}

#[derive(Clone, Copy, Debug, Default)]
struct Faults {
    camera_timeout: bool,
    extract: Option<ExtractFault>,
    base: Option<BaseFault>,
}

fn rig(faults: Faults, cfg: LoopConfig) -> Rig {
    let scene = Scene::default_scene();
    let ep = sample_episodes_in_scene(&scene, 1, 11, 0)
        .unwrap()
        .remove(0);
    let sim = SimBackend::new(scene, SimConfig::default());
    sim.set_episode(&ep).unwrap();
    let clock: SimClock = sim.sim_clock().unwrap();
    let mut base = ViaCanBase::start(sim.clone(), OdriveConfig::default(), clock.now()).unwrap();
    // Let the start-up traffic finish on the wire, then record from an empty host queue.
    let settled = base.drive.now() + Duration::from_millis(2);
    base.drive.advance_to(settled);
    // Start-up ran at the loop's time 0; the loop clock joins the bus clock where it is.
    clock.set(base.drive.now());
    let bus = base.drive.bus().clone();
    let host = (0..3)
        .map(PortId)
        .find(|p| bus.port_name(*p) == "host")
        .expect("host port");
    assert_eq!(bus.pending_tx(host), 0);
    bus.record();
    let rec0 = bus.stats(host);
    let probe = Probe {
        bus,
        host,
        clock: clock.clone(),
        det: Rc::default(),
        disc_after_stop: Rc::default(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let (w, h) = sim.camera().resolution();
    let mut goal = Frame::new(w, h);
    sim.render_goal(&mut goal).unwrap();
    let tx_before_panic = Rc::new(Cell::new(None));
    let lp = ControlLoop::new(
        SpyCamera::new(
            sim.camera(),
            CameraTimeout {
                probe: probe.clone(),
                at: faults.camera_timeout.then_some(K),
            },
        ),
        TapBase {
            inner: base,
            probe: probe.clone(),
            stop_flag: stop.clone(),
            fault: faults.base,
            host,
            executes: 0,
            polls: 0,
            tx_before_panic: tx_before_panic.clone(),
        },
        clock,
        SpyExtractor::new(
            PatchExtractor::new(w, h),
            ExtractFaults {
                probe: probe.clone(),
                fault: faults.extract,
            },
        ),
        Expert(sim.clone()),
        cfg,
        stop,
    )
    .unwrap();
    Rig {
        lp,
        rec0,
        goal,
        probe,
        host,
        tx_before_panic,
    }
}

fn loop_cfg(overrun: OverrunPolicy) -> LoopConfig {
    LoopConfig {
        overrun,
        max_steps: 50,
        ..LoopConfig::default()
    }
}

/// One row of the reaction-time table.
#[derive(Clone, Debug)]
struct Row {
    fault: &'static str,
    error: String,
    exit: i32,
    det: Detection,
    /// Detection → zero-velocity frame complete on the wire, per axis (left, right).
    react: (Duration, Duration),
    /// Where in the episode the fault hit: the loop captures and runs perception only after
    /// a motion finished, drive faults and Ctrl-C land mid-motion.
    phase: &'static str,
    /// Whether the last setpoint on the wire before detection was non-zero, per axis.
    moving: (bool, bool),
    /// Non-zero setpoints queued before detection that completed after it (on the wire, or
    /// in the kernel's queue ahead of the stop).
    in_flight: usize,
}

/// Wire time of an 8-byte Set_Input_Vel at the bus's 500 kbit/s (47 + 64 bits, no stuffing).
const SETPOINT_WIRE_NS: u64 = 111 * 2_000;

/// A Set_Input_Vel the host put on the wire: (end-of-frame time, node, velocity).
type Setpoint = (Instant, u8, f32);

/// The host's Set_Input_Vel frames on the wire, in wire order (= the host's queue order).
fn host_setpoints(frames: &[drivers::CanFrame]) -> Vec<Setpoint> {
    let codec = Codec::new(ProtocolVersion::V0_6);
    frames
        .iter()
        .filter_map(|f| match codec.decode(f) {
            Ok((node, Msg::SetInputVel { vel_rev_s, .. })) => {
                Some((f.timestamp(), node.get(), vel_rev_s))
            }
            _ => None,
        })
        .collect()
}

/// Runs the episode to its fault, lets the bus run on, and checks the stop on the wire.
fn run_fault(
    fault: &'static str,
    faults: Faults,
    cfg: LoopConfig,
    expect: LoopError,
    exit: ExitKind,
) -> Row {
    let Rig {
        mut lp,
        rec0,
        goal,
        probe,
        host,
        ..
    } = rig(faults, cfg);
    let err = lp.run_episode(&goal, &mut NeverArrive).unwrap_err();
    assert_eq!(err, expect, "{fault}");
    let kind = ExitKind::of_loop_error(&err);
    assert_eq!(kind, exit, "{fault}: {err}");
    assert_eq!(kind.code(), exit as i32);
    let det = probe.det.get().expect("fault detection time recorded");
    assert!(det.bus != PENDING, "{fault}: injected but never detected");
    let disc_after = probe
        .disc_after_stop
        .get()
        .expect("a stop followed the detection");
    assert!(disc_after >= det.disc);

    // Let the wire and the nodes run on for 200 ms after the fault (nothing else talks to
    // the nodes: after a fault kprl-run ends the run).
    let end = lp.clock.now().max(lp.base.inner.drive.now()) + Duration::from_millis(200);
    lp.base.inner.drive.advance_to(end);
    let wire = probe.host_wire(host);
    // The host's frames leave in queue order; those queued before detection are the first
    // (enqueued since recording) minus (discarded since recording, all by the reaction's
    // first stop or earlier: the reaction's stop empties the queue of older frames).
    let queued_before = (det.tx - rec0.tx_frames) - (disc_after - rec0.tx_discarded);
    let queued_before = queued_before as usize;
    assert!(queued_before <= wire.len(), "{fault}");
    let (pre, post) = wire.split_at(queued_before);
    // Frames queued before detection stay in the kernel's queue (SocketCAN: nothing below
    // the socket is recalled but by a link flush, which only bus-off gets) and leave
    // back-to-back at wire speed ahead of the stop: all of them are out within their own
    // wire time after detection.
    let late: Vec<&drivers::CanFrame> = pre.iter().filter(|f| f.timestamp() > det.bus).collect();
    let drained_by = det.bus + Duration::from_nanos(SETPOINT_WIRE_NS * late.len() as u64);
    for f in &late {
        assert!(
            f.timestamp() <= drained_by,
            "{fault}: a frame queued before detection left {:?} after it, later than the \
             queue's {} frames take on the wire",
            f.timestamp().saturating_since(det.bus),
            late.len()
        );
    }
    let (pre, post) = (host_setpoints(pre), host_setpoints(post));

    let period = OdriveConfig::default().command_period;
    let mut react = [Duration::ZERO; 2];
    let mut moving = [false; 2];
    let mut in_flight = 0;
    for (i, node) in [0u8, 1].into_iter().enumerate() {
        // The setpoint in force when the fault was detected (possibly still on the wire).
        let last_pre = pre
            .iter()
            .rfind(|s| s.1 == node)
            .unwrap_or_else(|| panic!("{fault}: node {node} never got a setpoint"));
        moving[i] = last_pre.2 != 0.0;
        // Setpoints queued before detection that left after it (bounded above).
        in_flight += pre
            .iter()
            .filter(|s| s.1 == node && s.0 > det.bus && s.2 != 0.0)
            .count();
        let mine: Vec<&Setpoint> = post.iter().filter(|s| s.1 == node).collect();
        let stop = mine
            .first()
            .unwrap_or_else(|| panic!("{fault}: no setpoint reached node {node} after the fault"));
        assert_eq!(
            stop.2, 0.0,
            "{fault}: the first setpoint sent to node {node} after detection must be the stop"
        );
        let dt = stop.0.saturating_since(det.bus);
        assert!(
            dt <= period,
            "{fault}: stop reached node {node} {dt:?} after detection (> {period:?})"
        );
        assert!(
            mine.iter().all(|s| s.2 == 0.0),
            "{fault}: non-zero setpoint to node {node} after the stop: {mine:?}"
        );
        react[i] = dt;
    }
    // The stop took effect: both simulated wheels have a zero setpoint and stand still,
    // except a wheel whose drive disarmed itself (its own error), which coasts down.
    let pair = &lp.base.inner.drive.pair;
    for n in [&pair.left, &pair.right] {
        assert_eq!(n.input_vel(), 0.0, "{fault}");
        if n.axis_state() == axis_state::CLOSED_LOOP_CONTROL {
            assert_eq!(n.vel_rev_s(), 0.0, "{fault}");
        } else {
            assert!(
                n.vel_rev_s().abs() < 1.0,
                "{fault}: coasting at {}",
                n.vel_rev_s()
            );
        }
    }
    let row = Row {
        fault,
        error: err.to_string(),
        exit: kind.code(),
        det,
        react: (react[0], react[1]),
        phase: if faults.base.is_some() {
            "mid-motion"
        } else {
            "between motions"
        },
        moving: (moving[0], moving[1]),
        in_flight,
    };
    print_table(std::slice::from_ref(&row));
    row
}

fn ms(d: Duration) -> String {
    format!("{:.3} ms", d.as_secs_f64() * 1e3)
}

fn print_table(rows: &[Row]) {
    let mut s = String::from(
        "\nfault                | exit | detected (bus / loop clock) | when            | in flight | det→stop left | det→stop right | error\n",
    );
    s.push_str(&"-".repeat(130));
    s.push('\n');
    for r in rows {
        let inj = r
            .det
            .injected_bus
            .map(|t| {
                format!(
                    " (injected {}, inject→detect {})",
                    t,
                    ms(r.det.bus.saturating_since(t))
                )
            })
            .unwrap_or_default();
        s.push_str(&format!(
            "{:<20} | {:>4} | {} / {} | {:<15} | {:>9} | {:>13} | {:>14} | {}{}\n",
            r.fault,
            r.exit,
            r.det.bus,
            r.det.loop_clock,
            r.phase,
            r.in_flight,
            ms(r.react.0),
            ms(r.react.1),
            r.error,
            inj
        ));
    }
    eprint!("{s}");
}

fn camera_timeout() -> Row {
    run_fault(
        "camera timeout",
        Faults {
            camera_timeout: true,
            ..Faults::default()
        },
        loop_cfg(OverrunPolicy::Skip),
        LoopError::Camera(HalError::Timeout {
            what: "camera frame",
        }),
        ExitKind::Hardware,
    )
}

fn model_error() -> Row {
    run_fault(
        "model error",
        Faults {
            extract: Some(ExtractFault::Error),
            ..Faults::default()
        },
        loop_cfg(OverrunPolicy::Skip),
        LoopError::Perception(PerceptionError::Inference("injected model fault")),
        ExitKind::FaultStop,
    )
}

fn deadline_overrun() -> Row {
    let cfg = loop_cfg(OverrunPolicy::Stop);
    // Step K's extraction alone takes L + 5 ms.
    let slow = cfg.latency + Duration::from_millis(5);
    run_fault(
        "deadline overrun",
        Faults {
            extract: Some(ExtractFault::Slow(slow)),
            ..Faults::default()
        },
        cfg,
        LoopError::Overrun {
            step: K as u32 - 1,
            late_ns: 5_000_000,
        },
        ExitKind::FaultStop,
    )
}

fn heartbeat_error_bits() -> Row {
    run_fault(
        "heartbeat error bits",
        Faults {
            base: Some(BaseFault::HeartbeatBits(AXIS_ERROR_BITS)),
            ..Faults::default()
        },
        loop_cfg(OverrunPolicy::Skip),
        LoopError::Base(HalError::DriveFault {
            what: "right axis",
            bits: AXIS_ERROR_BITS,
        }),
        ExitKind::Hardware,
    )
}

fn stop_request() -> Row {
    run_fault(
        "stop request",
        Faults {
            base: Some(BaseFault::StopRequest),
            ..Faults::default()
        },
        loop_cfg(OverrunPolicy::Skip),
        LoopError::Interrupted,
        ExitKind::Interrupted,
    )
}

#[test]
fn camera_timeout_stops_both_axes_within_one_period_exit_3() {
    camera_timeout();
}

#[test]
fn model_error_stops_both_axes_within_one_period_exit_4() {
    model_error();
}

#[test]
fn deadline_overrun_under_stop_stops_both_axes_within_one_period_exit_4() {
    deadline_overrun();
}

#[test]
fn heartbeat_error_bits_stop_both_axes_within_one_period_exit_3() {
    let row = heartbeat_error_bits();
    // Mid-motion: both wheels were driving when the drive reported the fault.
    assert!(row.moving.0 && row.moving.1, "{row:?}");
    // The bits show up in the next heartbeat (100 ms period) and the next poll (5 ms).
    let inj = row.det.injected_bus.expect("injection time");
    let lag = row.det.bus.saturating_since(inj);
    assert!(lag <= Duration::from_millis(110), "inject → detect {lag:?}");
}

#[test]
fn stop_request_mid_motion_stops_both_axes_within_one_period_exit_130() {
    let row = stop_request();
    assert!(
        row.moving.0 && row.moving.1,
        "Ctrl-C must land mid-motion: {row:?}"
    );
}

/// (6) Panic in the loop's caller, mid-motion, caught with `catch_unwind`.
///
/// `OdriveBase`'s `Drop` is the drop guard: if the base was started it sends zero velocity to
/// both axes, then Set_Axis_State(IDLE) to both. The guard runs during unwinding; the host
/// port is closed in the same unwind, but (as a kernel CAN queue) a closed in-process port
/// still transmits what it had queued, so the test runs the wire on (`drain_wire`) and checks
/// that, per axis, the first setpoint that started after the panic is zero, within one
/// command period, followed by IDLE, and nothing non-zero after it. The process-level run of
/// the same fault (exit code 101) is in tests/faults_process.rs.
#[test]
fn panic_mid_motion_drop_guard_stop_and_idle_reach_the_wire() {
    let Rig {
        lp,
        goal,
        probe,
        host,
        tx_before_panic,
        ..
    } = rig(
        Faults {
            base: Some(BaseFault::Panic),
            ..Faults::default()
        },
        loop_cfg(OverrunPolicy::Skip),
    );
    let stats_before = probe.bus.stats(host);
    let r = catch_unwind(AssertUnwindSafe(move || {
        let mut lp = lp;
        lp.run_episode(&goal, &mut NeverArrive)
    }));
    assert!(r.is_err(), "the injected panic must unwind out of the loop");
    let (before, panic_at) = tx_before_panic
        .get()
        .expect("panic was injected mid-motion");
    let after = probe.bus.stats(host);
    assert!(before > stats_before.tx_frames, "the loop sent setpoints");
    // The drop guard brakes: Set_Input_Vel(0) to both axes (again every command period
    // while the wheels slow down), then Set_Axis_State(IDLE) to each; all accepted (the
    // frames themselves are checked on the wire below).
    assert!(
        after.tx_frames - before >= 4,
        "drop guard frames handed to the port: {}",
        after.tx_frames - before
    );
    assert_eq!(after.tx_would_block, stats_before.tx_would_block);
    // The panic happened at the bus clock's now then (the poll had just brought it there;
    // the braking drop guard has moved the simulated clock on since).
    probe.bus.drain_wire();
    assert_eq!(probe.bus.pending_tx(host), 0, "everything queued went out");

    let codec = Codec::new(ProtocolVersion::V0_6);
    let period = OdriveConfig::default().command_period;
    let log = probe.bus.take_log();
    let host_msgs: Vec<(Instant, u8, Msg)> = log
        .iter()
        .filter(|(p, _)| *p == host)
        .filter_map(|(_, f)| {
            codec
                .decode(f)
                .ok()
                .map(|(n, m)| (f.timestamp(), n.get(), m))
        })
        .collect();
    for node in [0u8, 1] {
        let mine: Vec<&(Instant, u8, Msg)> =
            host_msgs.iter().filter(|(_, n, _)| *n == node).collect();
        let started_after = |t: Instant| Instant(t.0 - SETPOINT_WIRE_NS) >= panic_at;
        let last_before = mine
            .iter()
            .rfind(|(t, _, m)| matches!(m, Msg::SetInputVel { .. }) && !started_after(*t))
            .expect("setpoints before the panic");
        assert!(
            matches!(last_before.2, Msg::SetInputVel { vel_rev_s, .. } if vel_rev_s != 0.0),
            "node {node}: the panic hit mid-motion: {last_before:?}"
        );
        let after: Vec<&&(Instant, u8, Msg)> = mine
            .iter()
            .filter(|(t, _, m)| matches!(m, Msg::SetInputVel { .. }) && started_after(*t))
            .collect();
        let first = after.first().expect("a setpoint after the panic");
        assert!(
            after.iter().all(
                |(_, _, m)| matches!(m, Msg::SetInputVel { vel_rev_s, .. } if *vel_rev_s == 0.0)
            ),
            "node {node}: only zero setpoints after the panic: {after:?}"
        );
        let dt = first.0.saturating_since(panic_at);
        assert!(dt <= period, "node {node}: stop {dt:?} after the panic");
        let last = mine.last().expect("frames");
        assert_eq!(
            last.2,
            Msg::SetAxisState {
                state: axis_state::IDLE as u32
            },
            "node {node}: IDLE last"
        );
        eprintln!("panic: node {node}: stop on the wire {dt:?} after the panic, then IDLE");
    }
}

/// All faults in one table (runs each scenario again, sequentially, for the report).
/// A loop that is alive but late on every step (extraction L + 5 ms, `overrun_policy =
/// skip`) issues no command for 40 steps (1 s of bus time, four times the drives' 250 ms
/// watchdog): it keeps the drives fed at rest (`DriveBase::keep_alive`), so the episode
/// ends at its step limit with both axes in closed loop and no watchdog error, every step
/// skipped and only zero setpoints on the wire. Without the keep-alive the drives' watchdog
/// expired after about 12 skipped steps (`kprl-bench loop` on a machine loaded 4x: "drive
/// fault on left axis: error bits 0x01000000").
#[test]
fn a_loop_late_on_every_step_keeps_the_drives_fed_and_never_moves() {
    let cfg = LoopConfig {
        max_steps: 40,
        ..loop_cfg(OverrunPolicy::Skip)
    };
    let slow = cfg.latency + Duration::from_millis(5);
    let Rig {
        mut lp,
        goal,
        probe,
        host,
        ..
    } = rig(
        Faults {
            extract: Some(ExtractFault::SlowEvery(slow)),
            ..Faults::default()
        },
        cfg,
    );
    let t0 = probe.bus.now();
    let report = lp
        .run_episode(&goal, &mut NeverArrive)
        .expect("a late loop is not a fault");
    assert_eq!(report.skipped, 40, "{report:?}");
    assert_eq!(lp.stats.commands, 0);
    // The nodes run on to the loop's time (the rig moves the bus only when the base is
    // called): a gap in what the host sent shows up as a watchdog error here.
    let end = lp.clock.now();
    lp.base.inner.drive.advance_to(end);
    let span = probe.bus.now().saturating_since(t0);
    assert!(
        span >= Duration::from_millis(900),
        "bus time covered {span:?}"
    );
    let pair = &lp.base.inner.drive.pair;
    for (name, node) in [("left", &pair.left), ("right", &pair.right)] {
        assert_eq!(node.axis_error(), 0, "{name} axis error bits");
        assert_eq!(
            node.axis_state(),
            axis_state::CLOSED_LOOP_CONTROL,
            "{name} axis left closed loop"
        );
        assert!(node.watchdog().is_some(), "{name}: drive watchdog not on");
    }
    let wire = probe.host_wire(host);
    let sp = host_setpoints(&wire);
    assert!(sp.len() >= 2 * 30, "only {} keep-alive setpoints", sp.len());
    assert!(
        sp.iter().all(|&(_, _, v)| v == 0.0),
        "a non-zero setpoint: {sp:?}"
    );
}

#[test]
fn reaction_time_table() {
    let rows = vec![
        camera_timeout(),
        model_error(),
        deadline_overrun(),
        heartbeat_error_bits(),
        stop_request(),
    ];
    eprintln!("\n=== fault → detection-to-stop (bus clock; command period 10 ms) ===");
    print_table(&rows);
    eprintln!(
        "panic (drop guard): see panic_mid_motion_drop_guard_stop_and_idle_reach_the_wire and \
         tests/faults_process.rs"
    );
}
