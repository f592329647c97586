//! `--backend <can-interface>`: a real robot — ODrive axes on SocketCAN, a V4L2 camera.

use crate::{check_can_interface, faulted, summary_for, Args};
use anyhow::anyhow;
use kprl::exit::Failure;
use kprl::robot_io::{load_goal_image, odrive_config};
use kprl::summary::{EpisodeResult, RunSummary};
use kprl::wiring;
use runtime::clock::MonotonicClock;
use runtime::config::Config;
use runtime::control::{ControlLoop, LoopConfig, SelfArrival};
use runtime::hal::Clock;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

pub fn run(
    iface: &str,
    args: &Args,
    cfg: &Config,
    loop_cfg: LoopConfig,
    stop: Arc<AtomicBool>,
) -> Result<(RunSummary, Option<Failure>), Failure> {
    check_can_interface(iface)?;
    let goal_path = args.goal.as_ref().ok_or_else(|| {
        Failure::config(anyhow!(
            "--backend {iface} needs --goal <IMAGE>: a photo taken from where the robot should end up"
        ))
    })?;
    if args.sim_clock {
        return Err(Failure::config(anyhow!(
            "--sim-clock is for the simulator; a robot runs on real time"
        )));
    }
    if args.episode_file.is_some() {
        return Err(Failure::config(anyhow!(
            "--episode-file is for the simulator; a robot's episode is its --goal photo"
        )));
    }
    let (drive_wd, wd_note) =
        kprl::robot_io::drive_watchdog_setup(cfg, kprl::robot_io::Drives::Robot)
            .map_err(Failure::config)?;
    let extractor = wiring::build_extractor(cfg).map_err(Failure::config)?;
    let policy = wiring::build_policy(cfg, extractor.global_dim()).map_err(Failure::config)?;
    let (ext_name, pol_name) = (extractor.name().to_string(), policy.name().to_string());
    let (w, h) = extractor.input_size();
    let goal = load_goal_image(goal_path, w, h).map_err(Failure::config)?;
    let clock = MonotonicClock::new();

    // Camera first: if it is missing, nothing has been sent to the drives yet.
    let camera = open_camera(cfg, w, h, clock.clone())?;
    let bus = drivers::socketcan_bus::SocketCanBus::open(iface, clock.clone())
        .map_err(Failure::hardware)?;
    // The recording and its bus monitor start before the drives do, so the file has the
    // start-up sequence.
    let mut rec = match &args.record {
        Some(path) => {
            let meta = kprl::record::run_metadata(&kprl::record::RunDescription {
                backend: iface,
                world: "robot",
                seed: args.seed,
                extractor: &ext_name,
                policy: &pol_name,
                cfg,
            })
            .map_err(Failure::config)?;
            Some(
                kprl::record::open_recorder(
                    path,
                    w,
                    h,
                    false,
                    kprl::record::CanRecording::Monitor,
                    meta,
                    clock.now().0,
                )
                .map_err(Failure::config)?,
            )
        }
        None => None,
    };
    #[cfg(feature = "live")]
    let (mut live, live_server) = match args.live {
        Some(addr) => {
            let (r, server) = kprl::live::open_live(
                addr,
                w,
                h,
                false,
                kprl::record::CanRecording::Monitor,
                clock.now().0,
            )
            .map_err(Failure::config)?;
            (Some(r), Some(server))
        }
        None => (None, None),
    };
    #[cfg(not(feature = "live"))]
    let mut live: Option<recorder::Recorder> = None;
    // Raw CAN frames: a second socket on the interface sees the loop's frames and the drives'
    // (one per sink: each monitor feeds its own queue).
    let mut monitors = Vec::new();
    for sink in rec.iter().chain(live.iter()).filter_map(|r| r.can_sink()) {
        match drivers::socketcan_bus::SocketCanBus::open(iface, clock.clone()) {
            Ok(bus) => match kprl::record::CanMonitor::start(bus, sink, "monitor") {
                Ok(m) => monitors.push(m),
                Err(e) => {
                    eprintln!("kprl-run: warning: {iface}: not recording raw CAN frames: {e}")
                }
            },
            Err(e) => {
                eprintln!("kprl-run: warning: {iface}: not recording raw CAN frames: {e}");
            }
        }
    }
    let mut ocfg = odrive_config(cfg);
    ocfg.drive_watchdog = drive_wd;
    let mut base = drivers::odrive::OdriveBase::new(bus, ocfg).map_err(Failure::config)?;
    // The loop-stall guard stops the wheels from a thread of its own, on a second socket.
    let guard_bus = drivers::socketcan_bus::SocketCanBus::open(iface, clock.clone())
        .map_err(Failure::hardware)?;
    let nodes = [
        drivers::odrive::NodeId::new(ocfg.left_node).expect("validated"),
        drivers::odrive::NodeId::new(ocfg.right_node).expect("validated"),
    ];
    let (_guard, link) = drivers::stall_guard::StallGuard::spawn(
        guard_bus,
        clock.clone(),
        drivers::odrive::Codec::new(ocfg.protocol),
        nodes,
        std::time::Duration::from_millis(cfg.can.stall_guard_ms as u64),
    )
    .map_err(|e| Failure::hardware(anyhow!("starting the stall guard thread: {e}")))?;
    base.set_stall_guard(link);
    base.set_drop_clock(Box::new(clock.clone()));
    eprintln!("kprl-run: {wd_note}");
    if let Some(w) = kprl::robot_io::link_flush_warning(cfg, iface) {
        eprintln!("kprl-run: warning: {w}");
    }
    start_base(&mut base, &clock).map_err(|e| {
        let _ = base.shutdown();
        Failure::hardware(anyhow!("{iface}: drive start-up failed: {e}; check node ids {} and {}, power and bus termination", cfg.can.left_node_id, cfg.can.right_node_id))
    })?;
    #[cfg(feature = "live")]
    if let (Some(server), Some(secs)) = (&live_server, args.live_wait) {
        eprintln!("kprl-run: live: waiting up to {secs} s for a viewer to subscribe");
        if !server.wait_for_subscriptions(1, std::time::Duration::from_secs_f64(secs)) {
            eprintln!("kprl-run: live: no viewer after {secs} s; running anyway");
        }
    }
    eprintln!("kprl-run: running on {iface}; Ctrl-C stops the base and exits");
    let mut lp = ControlLoop::new(camera, base, clock, extractor, policy, loop_cfg, stop)
        .map_err(Failure::config)?;
    let mut results = Vec::new();
    let mut fault = None;
    for index in 0..args.episodes {
        let mut arrival = SelfArrival::from_config(cfg);
        let result = if rec.is_some() || live.is_some() {
            for r in rec.iter_mut().chain(live.iter_mut()) {
                r.begin_episode(recorder::EpisodeStart {
                    index: index as u32,
                    t_ns: lp.clock.now().0,
                    goal: goal.clone(),
                    info: serde_json::json!({ "goal_image": goal_path.display().to_string() }),
                });
            }
            let mut obs =
                kprl::record::RecordSteps::new(rec.iter_mut().chain(live.iter_mut()).collect());
            let res = lp.run_episode_observed(&goal, &mut arrival, &mut obs);
            let completed = obs.steps;
            let (steps, arrived, fault) = match &res {
                Ok(rep) => (rep.steps, rep.arrived, None),
                Err(e) => (completed, false, Some(e.to_string())),
            };
            let end = recorder::schema::EpisodeEndMsg {
                index: index as u32,
                steps,
                arrived,
                fault,
                ..Default::default()
            };
            for r in rec.iter_mut().chain(live.iter_mut()) {
                r.end_episode(lp.clock.now().0, end.clone());
            }
            res
        } else {
            lp.run_episode(&goal, &mut arrival)
        };
        match result {
            Ok(r) => results.push(EpisodeResult {
                index,
                steps: r.steps,
                arrived: r.arrived,
                path_length_m: r.path_length_m,
                collisions: r.collisions,
                ..Default::default()
            }),
            Err(e) => {
                results.push(faulted(index, &e));
                fault = Some(Failure::from(e));
                break;
            }
        }
    }
    // Leave the axes disarmed (IDLE) whatever happened, after they braked to a stop.
    if let Err(e) = lp.base.shutdown_with(&lp.clock) {
        eprintln!("kprl-run: warning: {iface}: shutting the drives down to IDLE failed: {e}");
    }
    let mut summary = summary_for(
        iface,
        "robot",
        &ext_name,
        &pol_name,
        lp.action_selection(),
        cfg,
        results,
        &lp.stats,
    );
    for m in monitors {
        m.stop();
    }
    if let (Some(r), Some(path)) = (rec, &args.record) {
        summary.recording = Some(kprl::record::RecordingSummary::from_result(
            path,
            r.finish(),
        ));
    }
    if let Some(r) = live {
        let path = std::path::PathBuf::from(r.path());
        summary.live = Some(kprl::record::RecordingSummary::from_result(
            &path,
            r.finish(),
        ));
    }
    Ok((summary, fault))
}

/// `--capture-goal FILE` on a robot: the camera's freshest frame at the loop's frame size
/// (the capture thread's conversion and crop-resize, as in the loop) as PNG. Only the camera
/// is opened: nothing is sent on the CAN bus.
pub fn capture_goal(_iface: &str, cfg: &Config, path: &std::path::Path) -> Result<(), Failure> {
    use runtime::hal::Camera as _;
    let extractor = wiring::build_extractor(cfg).map_err(Failure::config)?;
    let (w, h) = extractor.input_size();
    let clock = MonotonicClock::new();
    let mut camera = open_camera(cfg, w, h, clock.clone())?;
    let mut frame = runtime::msg::Frame::new(w, h);
    // The first frames after start-up can be dark (auto-exposure): take the freshest one
    // half a second in, retrying while the capture thread has none yet.
    std::thread::sleep(std::time::Duration::from_millis(500));
    let mut last = None;
    for _ in 0..20 {
        match camera.capture(&mut frame) {
            Ok(()) => {
                last = None;
                break;
            }
            Err(e) => {
                last = Some(e);
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        }
    }
    if let Some(e) = last {
        return Err(Failure::hardware(anyhow!(
            "--capture-goal: camera {}: no frame: {e}",
            cfg.camera.device
        )));
    }
    kprl::live::write_goal_png(path, &frame).map_err(Failure::config)?;
    eprintln!(
        "kprl-run: goal photo {w}x{h} from {} written to {}; run with --goal {}",
        cfg.camera.device,
        path.display(),
        path.display()
    );
    Ok(())
}

/// Sends the start-up sequence and services the bus until both axes are in closed loop.
fn start_base<B: drivers::CanBus>(
    base: &mut drivers::odrive::OdriveBase<B>,
    clock: &MonotonicClock,
) -> Result<(), runtime::HalError> {
    base.start(clock.now())?;
    let period = base.config().command_period;
    loop {
        clock.sleep_until(clock.now() + period, core::time::Duration::ZERO);
        base.service(clock.now())?;
        if base.is_ready() {
            return Ok(());
        }
    }
}

#[cfg(all(target_os = "linux", feature = "v4l2"))]
pub(crate) fn open_camera(
    cfg: &Config,
    w: u32,
    h: u32,
    clock: MonotonicClock,
) -> Result<impl runtime::hal::Camera, Failure> {
    use drivers::camera::convert::PixelFormat;
    use drivers::camera::{v4l_source::V4lSource, CameraConfig, ThreadedCamera};
    let c = &cfg.camera;
    let src = V4lSource::open(
        &c.device,
        c.width as u32,
        c.height as u32,
        PixelFormat::Mjpeg,
        4,
        clock,
    )
    .map_err(Failure::hardware)?;
    ThreadedCamera::start(
        src,
        CameraConfig {
            width: w,
            height: h,
            frame_timeout: core::time::Duration::from_millis(c.timeout_ms as u64),
        },
    )
    .map_err(|e| Failure::hardware(anyhow!("{}: starting the capture thread: {e}", c.device)))
}

#[cfg(not(all(target_os = "linux", feature = "v4l2")))]
fn open_camera(
    cfg: &Config,
    _w: u32,
    _h: u32,
    _clock: MonotonicClock,
) -> Result<drivers::camera::ThreadedCamera, Failure> {
    Err(Failure::hardware(anyhow!(
        "camera {}: this kprl-run was built without V4L2 support; rebuild with \
         `cargo build --release --features v4l2` (needs libclang-14-dev for bindgen)",
        cfg.camera.device
    )))
}
