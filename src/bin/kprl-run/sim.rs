//! `--backend sim`: the simulated robot driven through the same control loop as a real one.
//!
//! Fault injection (`--sim-fault`) wraps the simulator's camera, the extractor and (with
//! `--via-can`) the simulated drive (`kprl::via_can`); the loop itself is the production
//! loop. `--can-log` writes the in-process bus in candump log format.

use crate::{faulted, summary_for, Args};
use anyhow::Context as _;
use drivers::inproc::InProcBus;
use kprl::exit::Failure;
use kprl::record::{RecordingSummary, RunDescription};
use kprl::robot_io::{drive_watchdog_setup, odrive_config, Drives};
use kprl::summary::{EpisodeResult, RunSummary};
use kprl::trace::TracedArrival;
use kprl::via_can::{FaultCamera, FaultExtractor, FaultPlan, ViaCanBase};
use kprl::wiring;
use recorder::{CanRecord, EpisodeStart, Pose2, Recorder};
use runtime::clock::{FastForwardClock, MonotonicClock, SimClock};
use runtime::config::Config;
use runtime::control::{
    ArrivalCheck, ControlLoop, LoopConfig, SelfArrival, StepObserver, StepRecord, StepView,
};
use runtime::hal::{Clock, DriveBase};
use runtime::msg::Frame;
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::scene::DEFAULT_SCENE_SEED;
use sim_backend::{Episode, EpisodeSet, Scene, SimBackend, SimConfig};
use std::io::Write;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

/// Arrival judged by the simulator's ground truth (evaluation only: a robot has no oracle).
struct SimOracle<'a>(&'a SimBackend);

impl ArrivalCheck for SimOracle<'_> {
    fn arrived(&mut self, _: &StepRecord) -> bool {
        self.0.is_success()
    }
}

fn episodes(args: &Args) -> anyhow::Result<(Vec<Episode>, String)> {
    match &args.episode_file {
        Some(path) => {
            let set = EpisodeSet::load(path)?;
            if set.episodes.is_empty() {
                anyhow::bail!("{}: the episode file has no episodes", path.display());
            }
            let eps: Vec<Episode> = set.episodes.into_iter().take(args.episodes).collect();
            Ok((eps, format!("episodes from {}", path.display())))
        }
        None => {
            let scene = Scene::default_scene();
            let eps = sample_episodes_in_scene(&scene, args.episodes, args.seed, 0)
                .context("sampling episodes in the embedded default scene")?;
            Ok((
                eps,
                format!(
                    "embedded default scene {DEFAULT_SCENE_SEED}, seed {}",
                    args.seed
                ),
            ))
        }
    }
}

fn scene_for(seed: u64) -> Scene {
    if seed == DEFAULT_SCENE_SEED {
        Scene::default_scene()
    } else {
        Scene::generate(seed)
    }
}

pub fn run(
    args: &Args,
    cfg: &Config,
    loop_cfg: LoopConfig,
    stop: Arc<AtomicBool>,
) -> Result<(RunSummary, Option<Failure>), Failure> {
    if args.can_socket.is_some() {
        if args.sim_clock {
            return Err(Failure::config(anyhow::anyhow!(
                "--can-socket: the drives in the other process run on real time; drop --sim-clock"
            )));
        }
        // Drives in another process, on the wall clock: the loop must be on it too.
        run_with(args, cfg, loop_cfg, stop, MonotonicClock::new())
    } else if args.sim_clock {
        // Lockstep: work takes no time, waits advance simulated time; deterministic.
        run_with(args, cfg, loop_cfg, stop, SimClock::new())
    } else if args.via_can {
        // Motions over CAN take simulated wheel time; skip the waits, keep work real-time.
        run_with(args, cfg, loop_cfg, stop, FastForwardClock::new())
    } else {
        // Real time: the per-stage latencies are what this machine spends. Motions complete
        // at once (motion_duration 0), so a run is as fast as perception, policy and L allow.
        run_with(args, cfg, loop_cfg, stop, MonotonicClock::new())
    }
}

/// `--capture-goal FILE` on the simulator: the first episode's start view, through the
/// loop's camera at the loop's frame size (what `--goal` would load back unchanged).
pub fn capture_goal(args: &Args, cfg: &Config, path: &std::path::Path) -> Result<(), Failure> {
    let extractor = wiring::build_extractor(cfg).map_err(Failure::config)?;
    let (width, height) = extractor.input_size();
    let (eps, world) = episodes(args).map_err(Failure::config)?;
    let sim_cfg = sim_config(args, width, height);
    let sim = SimBackend::with_clock(
        scene_for(eps[0].scene_seed),
        sim_cfg,
        Arc::new(MonotonicClock::new()),
    );
    sim.set_episode(&eps[0]).map_err(Failure::config)?;
    let mut cam = sim.camera();
    let mut frame = Frame::new(width, height);
    runtime::hal::Camera::capture(&mut cam, &mut frame)
        .map_err(|e| Failure::hardware(anyhow::anyhow!("--capture-goal: camera: {e}")))?;
    kprl::live::write_goal_png(path, &frame).map_err(Failure::config)?;
    eprintln!(
        "kprl-run: goal photo {width}x{height} ({world}, episode 0's start view) written to {}; \
         run with --goal {}",
        path.display(),
        path.display()
    );
    Ok(())
}

/// `--can-log`: one buffered file shared by the run's buses (a new scene makes a new bus).
/// Each bus flushes it when its last handle drops, which also happens while unwinding.
///
/// The file only ever receives whole lines, so a killed run leaves a log that candump readers
/// take as it is:
/// - A candump line arrives in several `write` calls. Pending bytes wait in `line` until
///   their newline; only whole lines go to the buffer, which is written out at least every
///   [`CAN_LOG_FLUSH`], so a SIGKILL loses at most that much of the log.
/// - Linux can cut one `write(2)` short when a fatal signal arrives: it checks for one
///   before copying each page of the file. So the buffer goes out in pieces that each stay
///   inside one page and end on a line ([`CanLogInner::write_out`]); a line that crosses a
///   page boundary goes out alone. Only a kill within the copy of that one line, between
///   its two pages, can still cut it. (A killed run that wrote 64 KiB at a time left a log
///   of exactly 163,840 bytes, 40 pages, ending in half a line.)
#[derive(Clone)]
struct CanLog(Arc<Mutex<CanLogInner>>);

struct CanLogInner {
    file: std::fs::File,
    /// Bytes written to `file` so far: where the next write lands in its page.
    written: u64,
    /// Whole lines not yet written.
    buf: Vec<u8>,
    /// Bytes of the line being written (no newline yet).
    line: Vec<u8>,
    flushed_at: std::time::Instant,
}

/// Longest time whole lines of `--can-log` wait in memory.
const CAN_LOG_FLUSH: std::time::Duration = std::time::Duration::from_millis(100);
/// Whole lines kept in memory before they are written out regardless of the time.
const CAN_LOG_BUFFER: usize = 1 << 16;
/// The granularity at which the kernel may cut a write short.
const PAGE: u64 = 4096;

impl CanLog {
    fn create(path: &std::path::Path) -> anyhow::Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("--can-log: creating {}", path.display()))?;
        Ok(CanLog(Arc::new(Mutex::new(CanLogInner {
            file,
            written: 0,
            buf: Vec::with_capacity(CAN_LOG_BUFFER + 256),
            line: Vec::with_capacity(128),
            flushed_at: std::time::Instant::now(),
        }))))
    }
    fn lock(&self) -> std::sync::MutexGuard<'_, CanLogInner> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl CanLogInner {
    fn write_out(&mut self) -> std::io::Result<()> {
        write_in_pages(&mut self.file, &mut self.written, &self.buf)?;
        self.buf.clear();
        self.flushed_at = std::time::Instant::now();
        Ok(())
    }
}

/// Writes `lines` (whole lines) to `out`, whose next byte lands at offset `written`, in
/// pieces that each stay inside one [`PAGE`] and end on a line, except a single line that
/// crosses a page boundary, which goes out alone.
fn write_in_pages(out: &mut impl Write, written: &mut u64, lines: &[u8]) -> std::io::Result<()> {
    let mut start = 0;
    while start < lines.len() {
        let rest = &lines[start..];
        let room = (PAGE - *written % PAGE) as usize;
        let take = if rest.len() <= room {
            rest.len()
        } else {
            match rest[..room].iter().rposition(|&b| b == b'\n') {
                Some(end) => end + 1,
                None => rest
                    .iter()
                    .position(|&b| b == b'\n')
                    .map_or(rest.len(), |end| end + 1),
            }
        };
        out.write_all(&rest[..take])?;
        *written += take as u64;
        start += take;
    }
    Ok(())
}

impl Write for CanLog {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let mut g = self.lock();
        let g = &mut *g;
        g.line.extend_from_slice(buf);
        if let Some(end) = g.line.iter().rposition(|&b| b == b'\n') {
            g.buf.extend_from_slice(&g.line[..=end]);
            g.line.drain(..=end);
            if g.buf.len() >= CAN_LOG_BUFFER || g.flushed_at.elapsed() >= CAN_LOG_FLUSH {
                g.write_out()?;
            }
        }
        Ok(buf.len())
    }
    /// Writes out the whole lines (a partial line stays pending until its newline).
    fn flush(&mut self) -> std::io::Result<()> {
        self.lock().write_out()
    }
}

/// The drive base for one simulator: direct, or through the CAN stack (then with its bus,
/// so `--record` can log the raw frames). The candump log and the bus's frame log (for
/// `--record`, when `record_can`) are attached before the drives' start-up sequence, so
/// both have it.
fn make_base<K: Clock + Clone + Send + Sync + 'static>(
    args: &Args,
    cfg: &Config,
    sim: &SimBackend,
    clock: &K,
    plan: &FaultPlan,
    can_log: Option<&CanLog>,
    record_can: bool,
) -> Result<(Box<dyn DriveBase>, Option<InProcBus>), Failure> {
    if let Some(socket) = &args.can_socket {
        let mut ocfg = odrive_config(cfg);
        let (wd, note) = drive_watchdog_setup(cfg, Drives::Simulated).map_err(Failure::config)?;
        ocfg.drive_watchdog = wd;
        eprintln!("kprl-run: {note}");
        let mut base = kprl::via_can::RemoteCanBase::start(
            sim.clone(),
            ocfg,
            socket,
            std::time::Duration::from_millis(cfg.can.stall_guard_ms as u64),
            MonotonicClock::new(),
        )
        .map_err(Failure::hardware)?;
        base.inject(plan.clone());
        let _ = clock;
        return Ok((Box::new(base), None));
    }
    if args.via_can {
        // The simulated drives start with their watchdog off, as fresh ODrives; the base's
        // start-up writes can.drive_watchdog_ms over RxSdo and reads it back, as on a robot.
        let mut ocfg = odrive_config(cfg);
        let (wd, _note) = drive_watchdog_setup(cfg, Drives::Simulated).map_err(Failure::config)?;
        ocfg.drive_watchdog = wd;
        let mut base = ViaCanBase::start_fresh_drives(sim.clone(), ocfg, clock.now(), |bus| {
            if record_can {
                bus.record();
            }
            if let Some(log) = can_log {
                bus.log_to("can0", Box::new(log.clone()));
            }
        })
        .map_err(Failure::hardware)?;
        base.follow(clock.clone());
        base.inject(plan.clone());
        let bus = base.drive.bus().clone();
        // The start-up sequence on disk now: a run killed later still has it.
        let _ = bus.flush_log();
        Ok((Box::new(base), Some(bus)))
    } else {
        Ok((Box::new(sim.base()), None))
    }
}

/// `--record` and `--live`: copies each step (and the simulator's ground truth) into each
/// sink (the file's recorder, the live server's feed).
struct SimRecording<'a> {
    recs: Vec<&'a mut Recorder>,
    sim: &'a SimBackend,
    /// Pose when the current step's frame was captured (= after the previous motion).
    pose: Pose2,
    bus: Option<&'a InProcBus>,
    /// Steps completed in this episode (recorded or dropped).
    steps: u32,
    /// This step's frames from the bus log, for every sink (capacity fixed: no allocation).
    can: Vec<CanRecord>,
}

/// Frames one step can carry into the sinks (the rest are counted as overflow).
const CAN_PER_STEP: usize = 4096;

/// A frame of the in-process bus's log as the recorder stores it.
fn can_record(sender: &'static str, f: &drivers::CanFrame) -> CanRecord {
    let mut data = [0; 8];
    data[..f.data().len()].copy_from_slice(f.data());
    CanRecord {
        t_ns: f.timestamp().as_nanos(),
        id: f.id(),
        rtr: f.is_remote(),
        len: f.data().len() as u8,
        data,
        sender,
    }
}

/// The frames the bus has logged since the last call (outside the steps: may allocate).
fn can_records(bus: &InProcBus) -> Vec<CanRecord> {
    let mut out = Vec::new();
    bus.drain_log(|sender, f| out.push(can_record(sender, f)));
    out
}

/// Records what is still on `bus` when nobody will send more (a drive base was dropped:
/// its drop guard's stop and IDLE) as `when`.
fn record_rest(recs: Sinks<'_>, bus: &InProcBus, when: &'static str, step: Option<u32>) {
    // The frames queued last complete on the wire only as the bus clock moves on; run the
    // wire to the end (timestamps are when each would complete).
    bus.drain_wire();
    can_to_sinks(recs, when, step, can_records(bus));
}

/// The run's sinks: the `--record` file and the `--live` feed, whichever are on.
type Sinks<'a> = Vec<&'a mut Recorder>;

fn sinks<'a>(rec: &'a mut Option<Recorder>, live: &'a mut Option<Recorder>) -> Sinks<'a> {
    rec.iter_mut().chain(live.iter_mut()).collect()
}

/// Frames outside the steps, to every sink.
fn can_to_sinks(recs: Sinks<'_>, when: &'static str, step: Option<u32>, frames: Vec<CanRecord>) {
    for r in recs {
        r.record_can(when, step, frames.clone());
    }
}

fn pose2(p: sim_backend::Pose) -> Pose2 {
    Pose2 {
        x: p.x,
        y: p.y,
        yaw: p.yaw,
    }
}

impl StepObserver for SimRecording<'_> {
    fn after_step(&mut self, view: &StepView<'_>) {
        // Into preallocated buffers (this scratch list, then each slot's); the bus keeps its
        // log's capacity, so none of it allocates once warmed up.
        let mut overflow = 0;
        self.can.clear();
        if let Some(bus) = self.bus {
            let can = &mut self.can;
            bus.drain_log(|sender, f| {
                if can.len() < can.capacity() {
                    can.push(can_record(sender, f));
                } else {
                    overflow += 1;
                }
            });
        }
        for rec in self.recs.iter_mut() {
            rec.record_step(view, Some(self.pose), |slot| {
                slot.push_can(self.can.iter().copied());
                slot.can_overflow += overflow;
            });
        }
        self.pose = pose2(self.sim.pose());
        self.steps += 1;
    }
}

fn run_with<K: Clock + Clone + Send + Sync + 'static>(
    args: &Args,
    cfg: &Config,
    loop_cfg: LoopConfig,
    stop: Arc<AtomicBool>,
    clock: K,
) -> Result<(RunSummary, Option<Failure>), Failure> {
    if args.goal.is_some() {
        return Err(Failure::config(anyhow::anyhow!(
            "--goal is for robot backends; the simulator renders each episode's goal image \
             (choose episodes with --episode-file or --seed)"
        )));
    }
    let via_can = args.via_can || args.can_socket.is_some();
    for &f in &args.sim_fault {
        let limit = args.episodes as u64 * loop_cfg.max_steps as u64;
        if f.step as u64 > limit {
            return Err(Failure::config(anyhow::anyhow!(
                "--sim-fault {f}: the run has at most {limit} steps ({} episode(s) x max_steps {}), \
                 so step {} is never reached; nothing was injected",
                args.episodes,
                loop_cfg.max_steps,
                f.step
            )));
        }
        if args.can_socket.is_some()
            && matches!(f.kind, kprl::via_can::SimFaultKind::HeartbeatError)
        {
            return Err(Failure::config(anyhow::anyhow!(
                "--sim-fault {f}: raised inside the in-process simulated drives; with \
                 --can-socket the drives are in another process (use --via-can)"
            )));
        }
        if f.kind.needs_via_can() && !via_can {
            return Err(Failure::config(anyhow::anyhow!(
                "--sim-fault {f}: this fault is raised in the simulated ODrive drive mid-motion; \
                 add --via-can"
            )));
        }
    }
    if args.can_log.is_some() && !args.via_can {
        // (--can-socket: the drive process writes the bus log, `kprl-sim-odrive --log`.)
        return Err(Failure::config(anyhow::anyhow!(
            "--can-log logs the in-process CAN bus of --via-can; add --via-can"
        )));
    }
    let can_log = match &args.can_log {
        Some(p) => Some(CanLog::create(p).map_err(Failure::config)?),
        None => None,
    };
    let plan = FaultPlan::new(
        args.sim_fault.iter().copied(),
        clock.clone(),
        stop.clone(),
        loop_cfg.latency,
    );
    let extractor = wiring::build_extractor(cfg).map_err(Failure::config)?;
    let policy = wiring::build_policy(cfg, extractor.global_dim()).map_err(Failure::config)?;
    let (ext_name, pol_name) = (extractor.name().to_string(), policy.name().to_string());
    let (width, height) = extractor.input_size();
    let (eps, world) = episodes(args).map_err(Failure::config)?;

    let sim_cfg = sim_config(args, width, height);
    let mut sim = SimBackend::with_clock(
        scene_for(eps[0].scene_seed),
        sim_cfg.clone(),
        Arc::new(clock.clone()),
    );
    let record_can = args.record.is_some() || args.live.is_some();
    let (base, mut bus) = make_base(args, cfg, &sim, &clock, &plan, can_log.as_ref(), record_can)?;
    let mut lp = ControlLoop::new(
        FaultCamera::new(sim.camera(), plan.clone()),
        base,
        clock.clone(),
        FaultExtractor::new(extractor, plan.clone()),
        policy,
        loop_cfg,
        stop,
    )
    .context("building the control loop")
    .map_err(Failure::config)?;
    let mut rec = match &args.record {
        Some(path) => {
            let meta = kprl::record::run_metadata(&RunDescription {
                backend: if args.via_can { "sim --via-can" } else { "sim" },
                world: &world,
                seed: args.seed,
                extractor: &ext_name,
                policy: &pol_name,
                cfg,
            })
            .map_err(Failure::config)?;
            let r = kprl::record::open_recorder(
                path,
                width,
                height,
                true,
                if args.via_can {
                    kprl::record::CanRecording::PerStep
                } else {
                    kprl::record::CanRecording::None
                },
                meta,
                lp.clock.now().as_nanos(),
            )
            .map_err(Failure::config)?;
            Some(r)
        }
        None => None,
    };
    #[cfg(feature = "live")]
    let mut live = match args.live {
        Some(addr) => {
            let (r, server) = kprl::live::open_live(
                addr,
                width,
                height,
                true,
                if args.via_can {
                    kprl::record::CanRecording::PerStep
                } else {
                    kprl::record::CanRecording::None
                },
                lp.clock.now().as_nanos(),
            )
            .map_err(Failure::config)?;
            if let Some(secs) = args.live_wait {
                eprintln!("kprl-run: live: waiting up to {secs} s for a viewer to subscribe");
                if !server.wait_for_subscriptions(1, std::time::Duration::from_secs_f64(secs)) {
                    eprintln!("kprl-run: live: no viewer after {secs} s; running anyway");
                }
            }
            Some(r)
        }
        None => None,
    };
    #[cfg(not(feature = "live"))]
    let mut live: Option<Recorder> = None;
    eprintln!(
        "kprl-run: running {} episode(s) on the simulator ({world}); Ctrl-C stops the base and exits",
        eps.len()
    );
    if let Some(b) = &bus {
        can_to_sinks(sinks(&mut rec, &mut live), "start-up", None, can_records(b));
    }
    let mut goal = Frame::new(width, height);
    let mut results = Vec::new();
    let mut fault = None;
    for (index, ep) in eps.iter().enumerate() {
        if ep.scene_seed != sim.scene().seed {
            sim = SimBackend::with_clock(
                scene_for(ep.scene_seed),
                sim_cfg.clone(),
                Arc::new(clock.clone()),
            );
            lp.camera = FaultCamera::new(sim.camera(), plan.clone());
            // The old drive goes first (its drop guard and the rest of its bus reach the log
            // before the new bus starts).
            lp.base = Box::new(sim.base());
            if let Some(b) = &bus {
                record_rest(sinks(&mut rec, &mut live), b, "shutdown", None);
            }
            drop(bus.take());
            let (base, new_bus) = make_base(
                args,
                cfg,
                &sim,
                &lp.clock,
                &plan,
                can_log.as_ref(),
                record_can,
            )?;
            lp.base = base;
            bus = new_bus;
            if let Some(b) = &bus {
                can_to_sinks(sinks(&mut rec, &mut live), "start-up", None, can_records(b));
            }
        }
        sim.set_episode(ep).map_err(Failure::config)?;
        sim.render_goal(&mut goal).map_err(Failure::config)?;
        for r in sinks(&mut rec, &mut live) {
            r.begin_episode(EpisodeStart {
                index: index as u32,
                t_ns: lp.clock.now().as_nanos(),
                goal: goal.clone(),
                info: serde_json::json!({ "sim_episode": ep }),
            });
        }
        let mut arrival_match = SelfArrival::from_config(cfg);
        let mut oracle = SimOracle(&sim);
        let arrival: &mut dyn ArrivalCheck = if args.self_stop {
            &mut arrival_match
        } else {
            &mut oracle
        };
        let mut traced = TracedArrival::new(arrival, loop_cfg.max_steps as usize);
        let mut completed = 0;
        let recording = rec.is_some() || live.is_some();
        let result = if recording {
            let mut obs = SimRecording {
                recs: sinks(&mut rec, &mut live),
                sim: &sim,
                pose: pose2(sim.pose()),
                bus: bus.as_ref(),
                steps: 0,
                can: Vec::with_capacity(if bus.is_some() { CAN_PER_STEP } else { 0 }),
            };
            let res = lp.run_episode_observed(&goal, &mut traced, &mut obs);
            completed = obs.steps;
            res
        } else {
            lp.run_episode(&goal, &mut traced)
        };
        if recording {
            let (steps, arrived, fault) = match &result {
                Ok(rep) => (rep.steps, rep.arrived, None),
                Err(e) => (completed, false, Some(e.to_string())),
            };
            // After the last completed step: a faulting step's frames (with the heartbeat
            // that reported the fault) and the episode's stop.
            if let Some(b) = &bus {
                let step = fault.is_some().then_some(completed);
                record_rest(sinks(&mut rec, &mut live), b, "episode-end", step);
            }
            let outcome = sim.outcome().ok();
            let end = recorder::schema::EpisodeEndMsg {
                index: index as u32,
                steps,
                arrived,
                success: outcome.as_ref().map(|o| o.success),
                spl: outcome.as_ref().map(|o| o.spl()),
                fault,
            };
            for r in sinks(&mut rec, &mut live) {
                r.end_episode(lp.clock.now().as_nanos(), end.clone());
            }
        }
        match result {
            Ok(report) => {
                let outcome = sim.outcome().map_err(Failure::config)?;
                results.push(EpisodeResult {
                    index,
                    steps: report.steps,
                    arrived: report.arrived,
                    success: Some(outcome.success),
                    spl: Some(outcome.spl()),
                    path_length_m: report.path_length_m,
                    collisions: report.collisions,
                    fault: None,
                    trace_digest: Some(traced.digest_hex()),
                    steps_with_matches: Some(traced.steps_with_matches),
                    max_n_match: Some(traced.max_n_match),
                    actions: Some(traced.actions),
                });
            }
            Err(e) => {
                results.push(faulted(index, &e));
                fault = Some(Failure::from(e));
                break;
            }
        }
    }
    if fault.is_none() {
        for f in plan.unfired() {
            eprintln!(
                "kprl-run: warning: --sim-fault {f} never fired: the run ended after {} step(s) \
                 (an episode arrived or ended before step {}); nothing was injected",
                plan.steps_seen(),
                f.step
            );
        }
    }
    let backend = if args.can_socket.is_some() {
        "sim via CAN (drives in another process over a Unix-socket bus hub)"
    } else if args.via_can {
        "sim via CAN (in-process bus, simulated ODrive nodes)"
    } else {
        "sim"
    };
    let mut summary = summary_for(
        backend,
        &world,
        &ext_name,
        &pol_name,
        lp.action_selection(),
        cfg,
        results,
        &lp.stats,
    );
    if let Some(b) = &bus {
        if rec.is_some() || live.is_some() {
            // The drive base's drop guard (stop if needed, IDLE) runs now, so the recording
            // ends with the frames a robot's drives would see last.
            lp.base = Box::new(sim.base());
            record_rest(sinks(&mut rec, &mut live), b, "shutdown", None);
        }
    }
    if let (Some(r), Some(path)) = (rec, &args.record) {
        summary.recording = Some(RecordingSummary::from_result(path, r.finish()));
    }
    if let Some(r) = live {
        let path = std::path::PathBuf::from(r.path());
        summary.live = Some(RecordingSummary::from_result(&path, r.finish()));
    }
    Ok((summary, fault))
}

/// The simulator at the extractor's frame size, with the actuation noise and `--seed`.
fn sim_config(args: &Args, width: u32, height: u32) -> SimConfig {
    SimConfig {
        width,
        height,
        noise: true,
        seed: args.seed,
        ..SimConfig::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every write either stays inside one page and ends on a line, or is one line alone;
    /// together they are the input, in order.
    #[test]
    fn can_log_writes_stay_inside_pages_or_are_one_line() {
        struct Writes(Vec<(u64, Vec<u8>)>, u64);
        impl Write for Writes {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0.push((self.1, b.to_vec()));
                self.1 += b.len() as u64;
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let mut text = Vec::new();
        for i in 0..3000u32 {
            text.extend_from_slice(
                format!("({i}.000000) can0 00D#{}\n", "AB".repeat((i % 9) as usize)).as_bytes(),
            );
        }
        let mut w = Writes(Vec::new(), 0);
        let mut written = 0;
        // In three calls of whole lines, as successive flushes would.
        let cuts = [0, 17_001, 40_003, text.len()].map(|c| {
            if c == 0 || c == text.len() {
                c
            } else {
                c + text[c..].iter().position(|&b| b == b'\n').unwrap() + 1
            }
        });
        for pair in cuts.windows(2) {
            write_in_pages(&mut w, &mut written, &text[pair[0]..pair[1]]).unwrap();
        }
        assert_eq!(written, text.len() as u64);
        let joined: Vec<u8> = w.0.iter().flat_map(|(_, b)| b.clone()).collect();
        assert_eq!(joined, text);
        let mut crossing = 0;
        for (at, b) in &w.0 {
            assert_eq!(b.last(), Some(&b'\n'), "a write ends on a line");
            let same_page = at / PAGE == (at + b.len() as u64 - 1) / PAGE;
            let one_line = b.iter().filter(|&&c| c == b'\n').count() == 1;
            assert!(
                same_page || one_line,
                "a {}-byte write at {at} crosses a page",
                b.len()
            );
            crossing += !same_page as usize;
        }
        assert!(
            crossing > 10,
            "the lines do cross page boundaries: {crossing}"
        );
    }
}
