//! `kprl-run --check`: is the robot ready to run? Checks, without moving a wheel, in order:
//! the configuration (already loaded), the model files (readable ONNX, finite weights,
//! hashed), the goal image (robot), the camera delivering a frame (robot), both CAN nodes
//! answering, and (v0.6) their firmware version and the drive watchdog written and read
//! back; the axes are never armed (no closed-loop request is sent). Every check prints one
//! line; the run exits 0 only when all passed, else 2 if a configuration / file check failed
//! and 3 if only hardware did, naming each failure.

use anyhow::anyhow;
use core::time::Duration;
use drivers::odrive::{DriveWatchdogSetup, OdriveBase};
use drivers::CanBus;
use kprl::exit::{ExitKind, Failure};
use kprl::robot_io::{drive_watchdog_setup, odrive_config, Drives};
use runtime::clock::MonotonicClock;
use runtime::config::Config;
use runtime::hal::Clock;

/// The checks' results, printed as they come.
#[derive(Default)]
struct Report {
    config_failures: Vec<String>,
    hardware_failures: Vec<String>,
}

impl Report {
    fn ok(&self, what: &str, detail: impl std::fmt::Display) {
        println!("check {what:<10} ok    {detail}");
    }
    fn fail(&mut self, what: &str, kind: ExitKind, e: impl std::fmt::Display) {
        println!("check {what:<10} FAIL  {e:#}");
        let line = format!("{what}: {e:#}");
        if kind == ExitKind::Config {
            self.config_failures.push(line);
        } else {
            self.hardware_failures.push(line);
        }
    }
    fn finish(self) -> Result<(), Failure> {
        let n = self.config_failures.len() + self.hardware_failures.len();
        if n == 0 {
            println!("preflight: ready (nothing was armed; no wheel moved)");
            return Ok(());
        }
        let all: Vec<String> = self
            .config_failures
            .iter()
            .chain(&self.hardware_failures)
            .cloned()
            .collect();
        let kind = if self.config_failures.is_empty() {
            ExitKind::Hardware
        } else {
            ExitKind::Config
        };
        Err(Failure::new(
            kind,
            anyhow!("preflight: {n} check(s) failed: {}", all.join("; ")),
        ))
    }
}

/// Where the drives are for the preflight.
pub enum Target<'a> {
    /// `--backend IFACE`: a robot.
    Robot { iface: &'a str },
    /// `--backend sim --can-socket PATH`: simulated drives in another process.
    Socket { path: &'a std::path::Path },
}

pub fn run(
    target: Target<'_>,
    goal: Option<&std::path::Path>,
    cfg: &Config,
    config_path: Option<&std::path::Path>,
) -> Result<(), Failure> {
    let mut r = Report::default();
    r.ok(
        "config",
        match config_path {
            Some(p) => format!("{} (validated)", p.display()),
            None => "built-in defaults (validated)".into(),
        },
    );
    match kprl::wiring::build_extractor(cfg)
        .and_then(|ex| kprl::wiring::build_policy(cfg, ex.global_dim()).map(|p| (ex, p)))
    {
        Ok((ex, pol)) => {
            let files = kprl::wiring::model_files(cfg).unwrap_or_default();
            let names: Vec<String> = files.iter().map(|f| f.to_string()).collect();
            r.ok(
                "models",
                format!(
                    "extractor {}, policy {}; {}",
                    ex.name(),
                    pol.name(),
                    if names.is_empty() {
                        "built-in placeholders, no files".into()
                    } else {
                        names.join(", ")
                    }
                ),
            );
        }
        Err(e) => r.fail("models", ExitKind::Config, e),
    }
    let is_robot = matches!(target, Target::Robot { .. });
    if is_robot {
        match goal {
            None => r.fail(
                "goal",
                ExitKind::Config,
                "--goal <IMAGE> is needed: a photo taken from where the robot should end up",
            ),
            Some(p) => {
                let (w, h) = (
                    cfg.models.input_width as u32,
                    cfg.models.input_height as u32,
                );
                match kprl::robot_io::load_goal_image(p, w, h) {
                    Ok(_) => r.ok(
                        "goal",
                        format!("{} ({w}x{h} after crop/resize)", p.display()),
                    ),
                    Err(e) => r.fail("goal", ExitKind::Config, e),
                }
            }
        }
        check_camera(&mut r, cfg);
    }
    let setup = match drive_watchdog_setup(
        cfg,
        if is_robot {
            Drives::Robot
        } else {
            Drives::Simulated
        },
    ) {
        Ok(s) => Some(s),
        Err(e) => {
            r.fail("watchdog", ExitKind::Config, e);
            None
        }
    };
    let clock = MonotonicClock::new();
    let mut ocfg = odrive_config(cfg);
    if let Some((wd, _)) = &setup {
        ocfg.drive_watchdog = *wd;
    }
    match target {
        Target::Robot { iface } => {
            match kprl::robot_io::link_flush_warning(cfg, iface) {
                Some(w) => r.fail("link flush", ExitKind::Config, w),
                None => r.ok(
                    "link flush",
                    if cfg.can.flush_link_on_bus_off {
                        "CAP_NET_ADMIN held: a bus-off is answered by link down/up, then the stop"
                    } else {
                        "off (can.flush_link_on_bus_off = false)"
                    },
                ),
            }
            match drivers::socketcan_bus::SocketCanBus::open(iface, clock.clone()) {
                Ok(bus) => check_drives(&mut r, bus, ocfg, setup.is_some(), &clock),
                Err(e) => r.fail("can", ExitKind::Hardware, e),
            }
        }
        Target::Socket { path } => match drivers::unix_bus::UnixCanBus::open(path, clock.clone()) {
            Ok(bus) => check_drives(&mut r, bus, ocfg, setup.is_some(), &clock),
            Err(e) => r.fail(
                "can",
                ExitKind::Hardware,
                format!("--can-socket {}: {e}", path.display()),
            ),
        },
    }
    r.finish()
}

#[cfg(all(target_os = "linux", feature = "v4l2"))]
fn check_camera(r: &mut Report, cfg: &Config) {
    use runtime::hal::Camera as _;
    let (w, h) = (
        cfg.models.input_width as u32,
        cfg.models.input_height as u32,
    );
    match crate::robot::open_camera(cfg, w, h, MonotonicClock::new()) {
        Ok(mut cam) => {
            let mut f = runtime::msg::Frame::new(w, h);
            match cam.capture(&mut f) {
                Ok(()) => r.ok("camera", format!("{} delivered a frame", cfg.camera.device)),
                Err(e) => r.fail(
                    "camera",
                    ExitKind::Hardware,
                    format!("{}: {e}", cfg.camera.device),
                ),
            }
        }
        Err(e) => r.fail("camera", ExitKind::Hardware, e.error),
    }
}

#[cfg(not(all(target_os = "linux", feature = "v4l2")))]
fn check_camera(r: &mut Report, cfg: &Config) {
    r.fail(
        "camera",
        ExitKind::Hardware,
        format!(
            "camera {}: this kprl-run was built without V4L2 support; rebuild with \
             `cargo build --release --features v4l2`",
            cfg.camera.device
        ),
    );
}

/// Both nodes answering; with a managed watchdog, firmware and watchdog verified. The
/// axes are never armed.
fn check_drives<B: CanBus>(
    r: &mut Report,
    bus: B,
    ocfg: drivers::odrive::OdriveConfig,
    setup_ok: bool,
    clock: &MonotonicClock,
) {
    let mut base = match OdriveBase::new(bus, ocfg) {
        Ok(b) => b,
        Err(e) => return r.fail("can", ExitKind::Config, e),
    };
    if let Err(e) = base.start_preflight(clock.now()) {
        return r.fail("can", ExitKind::Hardware, e);
    }
    let t0 = clock.now();
    // Heartbeats come every 100 ms by default; a managed watchdog's answers sooner.
    let limit = ocfg.startup_timeout.max(Duration::from_millis(500));
    let mut err = None;
    while !base.preflight_done() && clock.now().saturating_since(t0) < limit {
        clock.sleep_until(clock.now() + Duration::from_millis(5), Duration::ZERO);
        if let Err(e) = base.service(clock.now()) {
            err = Some(e);
            break;
        }
    }
    let (hl, hr) = base.heartbeats_seen();
    let node = |h: Option<drivers::odrive::protocol::Heartbeat>, id: u8| match h {
        Some(h) => format!(
            "node {id} answers (state {}, axis_error {:#010x})",
            h.axis_state, h.axis_error
        ),
        None => format!("node {id} silent"),
    };
    let nodes = format!(
        "{}; {}",
        node(hl, ocfg.left_node),
        node(hr, ocfg.right_node)
    );
    if hl.is_some() && hr.is_some() {
        r.ok("can", nodes);
    } else {
        r.fail(
            "can",
            ExitKind::Hardware,
            format!("{nodes} (check node ids, power, termination)"),
        );
    }
    if !setup_ok {
        return;
    }
    match ocfg.drive_watchdog {
        DriveWatchdogSetup::Unmanaged => r.ok(
            "watchdog",
            "v0.5: configured over USB beforehand (can.watchdog_preconfigured = true); cannot be read back over CAN",
        ),
        DriveWatchdogSetup::Configure { timeout, endpoints } => {
            let (fl, fr) = base.firmware_versions();
            let v = |f: Option<[u8; 3]>| f.map_or("?".to_string(), |[a, b, c]| format!("{a}.{b}.{c}"));
            if let Some(e) = err {
                r.fail("watchdog", ExitKind::Hardware, e);
            } else if let Some(t) = base.verified_watchdog() {
                r.ok(
                    "firmware",
                    format!("left {}, right {} (can.firmware_version)", v(fl), v(fr)),
                );
                r.ok(
                    "watchdog",
                    format!(
                        "{} ms written and read back on both drives (endpoint ids {} / {})",
                        t.as_millis(),
                        endpoints.watchdog_timeout,
                        endpoints.enable_watchdog
                    ),
                );
            } else {
                r.fail(
                    "watchdog",
                    ExitKind::Hardware,
                    format!(
                        "no read-back of the {} ms watchdog within {} ms (firmware left {}, right {})",
                        timeout.as_millis(),
                        limit.as_millis(),
                        v(fl),
                        v(fr)
                    ),
                );
            }
        }
    }
    if let Some(e) = err {
        if !matches!(ocfg.drive_watchdog, DriveWatchdogSetup::Configure { .. }) {
            r.fail("can", ExitKind::Hardware, e);
        }
    }
}
