//! `--backend sim --via-can`: the simulator's wheels behind simulated ODrive nodes on the
//! in-process CAN bus, so the real protocol code (`drivers::odrive::OdriveBase`) drives the
//! simulated robot. The loop talks to [`ViaCanBase`] exactly as it talks to a robot's base.
//!
//! Also the simulator's fault injection (`--sim-fault KIND@STEP`, [`SimFault`]): faults are
//! raised at the simulated hardware edge — the camera ([`FaultCamera`]), the model
//! ([`FaultExtractor`]), the simulated ODrive nodes and the operator ([`ViaCanBase`]) — never
//! inside the control loop, so the loop's own fault handling is what gets tested. Each
//! injection is announced once on stderr with the time it happened on the loop clock (which
//! is also the bus clock's time base):
//!
//! ```text
//! kprl-run: sim-fault camera-timeout@3: injected at t=1.885000 s (this capture returns a camera timeout)
//! ```

use core::fmt;
use core::time::Duration;
use drivers::can::{BusState, CanBus as _};
use drivers::inproc::{InProcBus, InProcConfig};
use drivers::odrive::{OdriveConfig, SimCanDrive, SimNodeConfig};
use runtime::features::Features;
use runtime::hal::{Camera, Clock, DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Frame, Instant, MotionReport};
use runtime::perception::{Extractor, PerceptionError};
use sim_backend::SimBackend;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;

/// What `--sim-fault` injects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimFaultKind {
    /// The camera's capture of step K times out (as a stalled or unplugged camera).
    CameraTimeout,
    /// The extractor fails on step K's frame (an inference error).
    ModelError,
    /// Step K's extraction takes the latency budget L plus 5 ms (a deadline overrun).
    Overrun,
    /// The right ODrive raises an axis error mid-motion during step K; the base sees it in
    /// the next heartbeat (needs `--via-can`).
    HeartbeatError,
    /// A panic mid-motion during step K (needs `--via-can`).
    Panic,
    /// The process sends itself SIGINT mid-motion during step K, as Ctrl-C (needs
    /// `--via-can`).
    Sigint,
    /// The loop stalls for 1 s mid-motion during step K (stuck inside a call, as in a hung
    /// driver or inference): the drive base is not called meanwhile (needs `--via-can`).
    Stall,
    /// The host's CAN controller goes bus-off mid-motion during step K and restarts 100 ms
    /// later (as `restart-ms 100`); frames it had queued stay queued (needs `--via-can`).
    BusOff,
    /// The right ODrive drops off the bus mid-motion during step K (power or cable lost: it
    /// goes silent and its wheel coasts) (needs `--via-can`).
    AxisLost,
    /// One CAN send of the host fails with an I/O error (`EIO`, as from a failing USB
    /// adapter) mid-motion during step K; the bus itself stays up (needs `--via-can`).
    CanError,
}

impl SimFaultKind {
    pub const ALL: [SimFaultKind; 10] = [
        SimFaultKind::CameraTimeout,
        SimFaultKind::ModelError,
        SimFaultKind::Overrun,
        SimFaultKind::HeartbeatError,
        SimFaultKind::Panic,
        SimFaultKind::Sigint,
        SimFaultKind::Stall,
        SimFaultKind::BusOff,
        SimFaultKind::AxisLost,
        SimFaultKind::CanError,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SimFaultKind::CameraTimeout => "camera-timeout",
            SimFaultKind::ModelError => "model-error",
            SimFaultKind::Overrun => "overrun",
            SimFaultKind::HeartbeatError => "heartbeat-error",
            SimFaultKind::Panic => "panic",
            SimFaultKind::Sigint => "sigint",
            SimFaultKind::Stall => "stall",
            SimFaultKind::BusOff => "bus-off",
            SimFaultKind::AxisLost => "axis-lost",
            SimFaultKind::CanError => "can-error",
        }
    }

    /// Raised in the simulated drive (mid-motion), so only with `--via-can`.
    pub fn needs_via_can(self) -> bool {
        matches!(
            self,
            SimFaultKind::HeartbeatError
                | SimFaultKind::Panic
                | SimFaultKind::Sigint
                | SimFaultKind::Stall
                | SimFaultKind::BusOff
                | SimFaultKind::AxisLost
                | SimFaultKind::CanError
        )
    }
}

/// `--sim-fault KIND@STEP`: one fault, injected once, at the run's control step `step`
/// (1-based, counted over the whole run by camera captures).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SimFault {
    pub kind: SimFaultKind,
    pub step: u32,
}

impl fmt::Display for SimFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@{}", self.kind.name(), self.step)
    }
}

impl std::str::FromStr for SimFault {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let kinds = || {
            SimFaultKind::ALL
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let (kind, step) = s
            .split_once('@')
            .ok_or_else(|| format!("{s:?}: expected KIND@STEP, e.g. camera-timeout@3"))?;
        let kind = SimFaultKind::ALL
            .into_iter()
            .find(|k| k.name() == kind)
            .ok_or_else(|| format!("unknown fault kind {kind:?}; one of: {}", kinds()))?;
        let step: u32 = step
            .parse()
            .map_err(|_| format!("{s:?}: STEP must be a whole number >= 1"))?;
        if step == 0 {
            return Err(format!("{s:?}: steps count from 1"));
        }
        Ok(SimFault { kind, step })
    }
}

/// Shared by the fault wrappers of one run: counts control steps and fires each fault once
/// (`--sim-fault` may be given several times, e.g. an overrun that is skipped and a later
/// heartbeat error).
#[derive(Clone)]
pub struct FaultPlan {
    faults: Arc<[(SimFault, AtomicBool)]>,
    clock: Arc<dyn Clock + Send + Sync>,
    captures: Arc<AtomicU32>,
    /// The Ctrl-C flag: a `sigint` injection waits until the handler has set it.
    stop_flag: Arc<AtomicBool>,
    /// The extra time an `overrun` adds to the extraction (L + 5 ms).
    stall: Duration,
}

impl FaultPlan {
    /// `clock` is the loop's clock (injection times are read from it); `latency` is L.
    pub fn new(
        faults: impl IntoIterator<Item = SimFault>,
        clock: impl Clock + Send + Sync + 'static,
        stop_flag: Arc<AtomicBool>,
        latency: Duration,
    ) -> Self {
        FaultPlan {
            faults: faults
                .into_iter()
                .map(|f| (f, AtomicBool::new(false)))
                .collect(),
            clock: Arc::new(clock),
            captures: Arc::default(),
            stop_flag,
            stall: latency + Duration::from_millis(5),
        }
    }

    /// The faults to inject.
    pub fn faults(&self) -> impl Iterator<Item = SimFault> + '_ {
        self.faults.iter().map(|(f, _)| *f)
    }

    /// The first fault of `kind` due now (its step reached, not fired yet).
    fn due_one(&self, kind: SimFaultKind) -> Option<&(SimFault, AtomicBool)> {
        let captures = self.captures.load(Ordering::SeqCst);
        self.faults.iter().find(|(f, fired)| {
            f.kind == kind && captures >= f.step && !fired.load(Ordering::SeqCst)
        })
    }

    /// The faults that never fired.
    pub fn unfired(&self) -> impl Iterator<Item = SimFault> + '_ {
        self.faults
            .iter()
            .filter(|(_, fired)| !fired.load(Ordering::SeqCst))
            .map(|(f, _)| *f)
    }

    /// Control steps counted so far (camera captures).
    pub fn steps_seen(&self) -> u32 {
        self.captures.load(Ordering::SeqCst)
    }

    /// Whether a fault of `kind` is due now.
    fn due(&self, kind: SimFaultKind) -> bool {
        self.due_one(kind).is_some()
    }

    /// Marks the due fault of `kind` fired and announces it (nothing when none is due).
    fn fire(&self, kind: SimFaultKind, t: Instant, what: &str) {
        let Some((f, fired)) = self.due_one(kind) else {
            return;
        };
        fired.store(true, Ordering::SeqCst);
        let f = *f;
        let ns = t.as_nanos();
        eprintln!(
            "kprl-run: sim-fault {f}: injected at t={}.{:06} s ({what})",
            ns / 1_000_000_000,
            (ns % 1_000_000_000) / 1_000
        );
    }
}

/// The simulator's camera with `camera-timeout` injection; counts the run's steps.
pub struct FaultCamera<C> {
    pub inner: C,
    plan: FaultPlan,
}

impl<C> FaultCamera<C> {
    pub fn new(inner: C, plan: FaultPlan) -> Self {
        FaultCamera { inner, plan }
    }
}

impl<C: Camera> Camera for FaultCamera<C> {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }
    fn capture(&mut self, out: &mut Frame) -> Result<(), HalError> {
        self.plan.captures.fetch_add(1, Ordering::SeqCst);
        if self.plan.due(SimFaultKind::CameraTimeout) {
            self.plan.fire(
                SimFaultKind::CameraTimeout,
                self.plan.clock.now(),
                "this capture returns a camera timeout",
            );
            return Err(HalError::Timeout {
                what: "camera frame (sim-fault camera-timeout)",
            });
        }
        self.inner.capture(out)
    }
}

/// The configured extractor with `model-error` and `overrun` injection (on the first
/// extraction after the fault's step was captured: that step's observation, never a goal).
pub struct FaultExtractor<E> {
    pub inner: E,
    plan: FaultPlan,
}

impl<E> FaultExtractor<E> {
    pub fn new(inner: E, plan: FaultPlan) -> Self {
        FaultExtractor { inner, plan }
    }
}

impl<E: Extractor> Extractor for FaultExtractor<E> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn input_size(&self) -> (u32, u32) {
        self.inner.input_size()
    }
    fn desc_dim(&self) -> usize {
        self.inner.desc_dim()
    }
    fn global_dim(&self) -> usize {
        self.inner.global_dim()
    }
    fn extract(&mut self, frame: &Frame, out: &mut Features) -> Result<(), PerceptionError> {
        if self.plan.due(SimFaultKind::ModelError) {
            self.plan.fire(
                SimFaultKind::ModelError,
                self.plan.clock.now(),
                "this extraction returns an error",
            );
            return Err(PerceptionError::Inference(
                "sim-fault model-error: injected inference failure",
            ));
        }
        if self.plan.due(SimFaultKind::Overrun) {
            let r = self.inner.extract(frame, out);
            // The extraction "takes" L + 5 ms on whichever clock the loop runs (a real sleep
            // on the monotonic clock, a jump on the simulated and fast-forward ones).
            let c = &self.plan.clock;
            c.sleep_until(c.now() + self.plan.stall, Duration::ZERO);
            self.plan.fire(
                SimFaultKind::Overrun,
                c.now(),
                "the stalled extraction ends here; the deadline t0 + L has passed",
            );
            return r;
        }
        self.inner.extract(frame, out)
    }
}

/// Motion polls after `execute` at which mid-motion faults are raised.
const FAULT_POLL: u32 = 3;

/// A drive base whose motions go over CAN to simulated ODrives; the body motion their
/// wheels produce moves the simulated robot (with the simulator's actuation noise on top).
pub struct ViaCanBase {
    sim: SimBackend,
    pub drive: SimCanDrive,
    action: Option<Action>,
    /// The loop's clock, when the bus should follow it on `stop` (see [`Self::follow`]).
    follow: Option<Arc<dyn Clock + Send + Sync>>,
    faults: Option<FaultPlan>,
    polls: u32,
    /// `bus-off`: when the host's controller restarts.
    bus_off_until: Option<Instant>,
}

/// The bus `--via-can` stands in for: SocketCAN's, whose transmit queue is the kernel's
/// (`discard_pending_tx` cannot reach it; only a link flush empties it), with the
/// `txqueuelen` that deploy/can-up.sh sets.
fn socketcan_like() -> InProcConfig {
    InProcConfig {
        tx_queue_len: 1000,
        kernel_tx_queue: true,
        ..InProcConfig::default()
    }
}

impl ViaCanBase {
    /// Builds the bus and the two simulated nodes and runs the drive start-up sequence
    /// (Clear_Errors, closed loop, velocity mode) over the bus at `now`.
    pub fn start(sim: SimBackend, cfg: OdriveConfig, now: Instant) -> anyhow::Result<Self> {
        let drive = SimCanDrive::with_start(cfg, socketcan_like(), SimNodeConfig::new, now)?;
        Self::started(sim, drive, now)
    }

    /// [`Self::start`] with simulated ODrives whose own watchdog is off at power-up, as a
    /// fresh drive's: the base's start-up writes it over RxSdo and reads it back
    /// (`cfg.drive_watchdog`, from `can.drive_watchdog_ms` in kprl-run), as on a robot.
    /// `on_bus` gets the new bus before the start-up sequence goes out, so a candump log or
    /// a recording attached there has it (the watchdog writes and read-backs included).
    pub fn start_fresh_drives(
        sim: SimBackend,
        cfg: OdriveConfig,
        now: Instant,
        on_bus: impl FnOnce(&InProcBus),
    ) -> anyhow::Result<Self> {
        let node = |n| SimNodeConfig {
            watchdog_timeout: None,
            ..SimNodeConfig::new(n)
        };
        let drive = SimCanDrive::with_start(cfg, socketcan_like(), node, now)?;
        on_bus(drive.bus());
        Self::started(sim, drive, now)
    }

    fn started(sim: SimBackend, mut drive: SimCanDrive, now: Instant) -> anyhow::Result<Self> {
        drive
            .start_and_wait(now)
            .map_err(|e| anyhow::anyhow!("simulated ODrive start-up over CAN failed: {e}"))?;
        Ok(ViaCanBase {
            sim,
            drive,
            action: None,
            follow: None,
            faults: None,
            polls: 0,
            bus_off_until: None,
        })
    }

    /// Makes `stop` first bring the bus and the nodes to `clock`'s now, so a stop sent after
    /// work between polls (perception, a stalled camera) is timestamped when it was sent,
    /// not at the last poll. Without it the bus clock moves only in `poll_motion`.
    pub fn follow(&mut self, clock: impl Clock + Send + Sync + 'static) {
        self.follow = Some(Arc::new(clock));
    }

    /// Raises `heartbeat-error`, `panic` and `sigint` faults of `plan` mid-motion.
    pub fn inject(&mut self, plan: FaultPlan) {
        self.faults = Some(plan);
    }

    /// Points the base at another simulator (a new scene) without restarting the drives.
    pub fn set_sim(&mut self, sim: SimBackend) {
        self.sim = sim;
    }

    /// `bus-off`: the controller comes back once restart-ms has passed.
    fn restart_after_bus_off(&mut self, now: Instant) {
        if self.drive.base.bus().state() != BusState::BusOff {
            // The base flushed the link (down/up), which restarted the controller.
            self.bus_off_until = None;
        }
        if let Some(until) = self.bus_off_until {
            if now >= until {
                self.drive.advance_to(until);
                let host = self.drive.base.bus().id();
                self.drive.bus().restart(host);
                self.bus_off_until = None;
            }
        }
    }

    /// After a poll that left the motion running: the mid-motion faults.
    fn inject_mid_motion(&mut self) {
        let Some(plan) = self.faults.clone() else {
            return;
        };
        if self.polls != FAULT_POLL {
            return;
        }
        let t = self.drive.now();
        if plan.due(SimFaultKind::Stall) {
            stall(&plan, t);
        } else if plan.due(SimFaultKind::BusOff) {
            let host = self.drive.base.bus().id();
            self.drive.bus().inject_bus_off(host);
            self.bus_off_until = Some(t + Duration::from_millis(100));
            plan.fire(
                SimFaultKind::BusOff,
                t,
                "the host's CAN controller goes bus-off mid-motion (the kernel would restart it in 100 ms)",
            );
        } else if plan.due(SimFaultKind::CanError) {
            let host = self.drive.base.bus().id();
            self.drive.bus().fail_next_send(host, libc::EIO);
            plan.fire(
                SimFaultKind::CanError,
                t,
                "the host's next CAN send fails with EIO mid-motion (the bus stays up)",
            );
        } else if plan.due(SimFaultKind::AxisLost) {
            self.drive.pair.right.set_offline(true);
            plan.fire(
                SimFaultKind::AxisLost,
                t,
                "the right ODrive drops off the bus mid-motion (silent; its wheel coasts)",
            );
        } else if plan.due(SimFaultKind::HeartbeatError) {
            let bits = 0x0000_0020;
            self.drive.pair.right.inject_error(bits);
            plan.fire(
                SimFaultKind::HeartbeatError,
                t,
                "the right ODrive raises axis error 0x00000020 mid-motion; it shows in its next heartbeat",
            );
        } else if plan.due(SimFaultKind::Panic) {
            plan.fire(SimFaultKind::Panic, t, "panicking mid-motion");
            panic!("sim-fault panic: injected panic mid-motion");
        } else if plan.due(SimFaultKind::Sigint) {
            sigint_and_wait(&plan);
        }
    }
}

/// `sigint`: signals this process and waits (bounded) until the Ctrl-C handler thread has
/// set the stop flag, so the injection time is when the loop could first react.
fn sigint_and_wait(plan: &FaultPlan) {
    send_sigint();
    let wall = std::time::Instant::now();
    while !plan.stop_flag.load(Ordering::SeqCst) && wall.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_micros(100));
    }
    plan.fire(
        SimFaultKind::Sigint,
        plan.clock.now(),
        "SIGINT sent to this process mid-motion; the Ctrl-C handler has set the stop flag",
    );
}

/// `stall`: the loop is stuck for 1 s without calling the base (a real sleep on a real
/// clock, a jump on the simulated and fast-forward ones).
fn stall(plan: &FaultPlan, t: Instant) {
    plan.fire(
        SimFaultKind::Stall,
        t,
        "the loop stalls for 1 s mid-motion without calling the drive base",
    );
    let c = &plan.clock;
    c.sleep_until(c.now() + Duration::from_secs(1), Duration::ZERO);
}

#[cfg(target_os = "linux")]
fn send_sigint() {
    // SAFETY: kill(2) on our own pid with a valid signal number has no memory effects.
    unsafe {
        libc::kill(libc::getpid(), libc::SIGINT);
    }
}

#[cfg(not(target_os = "linux"))]
fn send_sigint() {
    eprintln!("kprl-run: sim-fault sigint: signals are not available on this OS");
}

impl DriveBase for ViaCanBase {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        self.drive.take_body_motion();
        self.drive.execute(action)?;
        self.action = Some(action);
        self.polls = 0;
        Ok(())
    }

    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        self.polls += 1;
        self.restart_after_bus_off(now);
        match self.drive.poll_motion(now)? {
            None => {
                self.inject_mid_motion();
                Ok(None)
            }
            Some(_wheels) => {
                let moved = self.drive.take_body_motion();
                let action = self
                    .action
                    .take()
                    .ok_or(HalError::Protocol("motion finished without a command"))?;
                Ok(Some(self.sim.step_measured(
                    action,
                    moved.dx_m,
                    moved.dyaw_rad,
                )))
            }
        }
    }

    fn stop(&mut self) -> Result<(), HalError> {
        self.action = None;
        if let Some(c) = &self.follow {
            let now = c.now();
            self.drive.advance_to(now);
        }
        let r = self.drive.stop();
        self.restart_after_bus_off(self.drive.now());
        if let (Some(until), Some(c)) = (self.bus_off_until, &self.follow) {
            // The stop is owed while bus-off; the controller restarts after restart-ms and
            // the base's next call sends it first.
            let c = c.clone();
            c.sleep_until(until, Duration::ZERO);
            let now = c.now();
            self.drive.advance_to(now);
            self.restart_after_bus_off(now);
            let _ = self.drive.base.service(now);
            return self.drive.stop();
        }
        r
    }

    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        self.restart_after_bus_off(now);
        self.drive.keep_alive(now)
    }

    fn status(&mut self) -> BaseStatus {
        self.drive.status()
    }

    fn motion_timeout(&self) -> core::time::Duration {
        self.drive.motion_timeout()
    }
}

/// `--can-socket`: the simulator's robot on ODrives that live in another process
/// (`kprl-sim-odrive`, reached through a [`drivers::unix_bus::UnixCanHub`]), on real time.
/// The base is the real [`OdriveBase`]; the simulated robot moves by the wheels' encoder
/// odometry that the base reports when a motion finishes. A loop-stall guard thread
/// ([`drivers::stall_guard`]) watches the loop on a second hub client.
#[cfg(target_os = "linux")]
pub struct RemoteCanBase {
    sim: SimBackend,
    pub base:
        drivers::odrive::OdriveBase<drivers::unix_bus::UnixCanBus<runtime::clock::MonotonicClock>>,
    clock: runtime::clock::MonotonicClock,
    action: Option<Action>,
    faults: Option<FaultPlan>,
    polls: u32,
    guard: Option<drivers::stall_guard::StallGuard>,
}

#[cfg(target_os = "linux")]
impl RemoteCanBase {
    /// Connects to the hub at `socket`, starts the stall guard (`stall_guard`) and runs the
    /// start-up (watchdog written and read back, closed loop) within `cfg.startup_timeout`.
    pub fn start(
        sim: SimBackend,
        cfg: OdriveConfig,
        socket: &std::path::Path,
        stall_guard: Duration,
        clock: runtime::clock::MonotonicClock,
    ) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        use drivers::odrive::{Codec, NodeId};
        let open = || {
            drivers::unix_bus::UnixCanBus::open(socket, clock.clone()).with_context(|| {
                format!(
                    "--can-socket {}: connecting to the bus hub",
                    socket.display()
                )
            })
        };
        let mut base = drivers::odrive::OdriveBase::new(open()?, cfg)?;
        let nodes = [
            NodeId::new(cfg.left_node).expect("validated"),
            NodeId::new(cfg.right_node).expect("validated"),
        ];
        let (guard, link) = drivers::stall_guard::StallGuard::spawn(
            open()?,
            clock.clone(),
            Codec::new(cfg.protocol),
            nodes,
            stall_guard,
        )?;
        base.set_stall_guard(link);
        base.set_drop_clock(Box::new(clock.clone()));
        base.start(clock.now())
            .map_err(|e| anyhow::anyhow!("drive start-up over {}: {e}", socket.display()))?;
        loop {
            clock.sleep_until(clock.now() + Duration::from_millis(2), Duration::ZERO);
            base.service(clock.now())
                .map_err(|e| anyhow::anyhow!("drive start-up over {}: {e}", socket.display()))?;
            if base.is_ready() {
                break;
            }
        }
        Ok(RemoteCanBase {
            sim,
            base,
            clock,
            action: None,
            faults: None,
            polls: 0,
            guard: Some(guard),
        })
    }

    /// Raises `stall` and `sigint` faults of `plan` mid-motion.
    pub fn inject(&mut self, plan: FaultPlan) {
        self.faults = Some(plan);
    }

    /// Points the base at another simulator (a new scene) without restarting the drives.
    pub fn set_sim(&mut self, sim: SimBackend) {
        self.sim = sim;
    }

    /// Stops the stall guard has sent.
    pub fn guard_trips(&self) -> u64 {
        self.guard.as_ref().map_or(0, |g| g.trips())
    }

    fn inject_mid_motion(&mut self) {
        let Some(plan) = self.faults.clone() else {
            return;
        };
        if self.polls != FAULT_POLL {
            return;
        }
        if plan.due(SimFaultKind::Stall) {
            stall(&plan, self.clock.now());
        } else if plan.due(SimFaultKind::Sigint) {
            sigint_and_wait(&plan);
        } else if plan.due(SimFaultKind::Panic) {
            plan.fire(
                SimFaultKind::Panic,
                plan.clock.now(),
                "panicking mid-motion",
            );
            panic!("sim-fault panic: injected panic mid-motion");
        }
    }
}

#[cfg(target_os = "linux")]
impl DriveBase for RemoteCanBase {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        self.base.execute(action)?;
        self.action = Some(action);
        self.polls = 0;
        Ok(())
    }

    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        self.polls += 1;
        match self.base.poll_motion(now)? {
            None => {
                self.inject_mid_motion();
                Ok(None)
            }
            Some(wheels) => {
                let action = self
                    .action
                    .take()
                    .ok_or(HalError::Protocol("motion finished without a command"))?;
                let dx = if action == Action::Forward {
                    wheels.distance_m
                } else {
                    0.0
                };
                Ok(Some(self.sim.step_measured(action, dx, wheels.yaw_rad)))
            }
        }
    }

    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        self.base.keep_alive(now)
    }

    fn stop(&mut self) -> Result<(), HalError> {
        self.action = None;
        self.base.stop()
    }

    fn status(&mut self) -> BaseStatus {
        self.base.status()
    }

    fn motion_timeout(&self) -> core::time::Duration {
        self.base.motion_timeout()
    }
}

#[cfg(target_os = "linux")]
impl Drop for RemoteCanBase {
    /// Braking shutdown (zero velocity, IDLE once the wheels stopped), also on panic.
    fn drop(&mut self) {
        if self.base.is_started() {
            let _ = self.base.shutdown_with(&self.clock);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_fault_parses_and_names_what_is_wrong() {
        for k in SimFaultKind::ALL {
            let f: SimFault = format!("{}@7", k.name()).parse().unwrap();
            assert_eq!(f, SimFault { kind: k, step: 7 });
            assert_eq!(f.to_string(), format!("{}@7", k.name()));
        }
        let e = "camera-timeout".parse::<SimFault>().unwrap_err();
        assert!(e.contains("KIND@STEP"), "{e}");
        let e = "gremlins@3".parse::<SimFault>().unwrap_err();
        assert!(
            e.contains("gremlins") && e.contains("heartbeat-error"),
            "{e}"
        );
        let e = "panic@0".parse::<SimFault>().unwrap_err();
        assert!(e.contains("from 1"), "{e}");
        let e = "panic@x".parse::<SimFault>().unwrap_err();
        assert!(e.contains("whole number"), "{e}");
    }
}
