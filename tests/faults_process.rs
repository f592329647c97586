//! Fault injection at process level: the real `kprl-run --backend sim --via-can` binary, one
//! run per fault, each injected at the simulated hardware edge with `--sim-fault KIND@3`
//! (camera timeout, model error, deadline overrun under `--overrun-policy stop`, ODrive
//! heartbeat error bits, panic, SIGINT), with the in-process bus written to a candump log
//! (`--can-log`). From outside the process, each test asserts:
//!
//! - the documented exit code (3 hardware, 4 fault stop, 101 panic, 130 interrupted);
//! - on the wire, per axis: every Set_Input_Vel that started after the fault was detected is
//!   zero (no stale setpoint), the first of them completes within one command period
//!   (`can.command_rate_hz`, 50 Hz = 20 ms by default) of detection, and the last frame the
//!   host sent the axis is Set_Axis_State(IDLE) (the braking shutdown, also on panic), sent
//!   only once that wheel's own encoder estimates on the wire say it stopped (an axis in
//!   error excepted: it is idled at once);
//! - mid-motion faults (heartbeat error, panic, SIGINT) hit while both wheels had a non-zero
//!   setpoint.
//!
//! Detection time: the injection time `kprl-run` prints (`sim-fault ...: injected at t=`),
//! which is when the loop can first see the fault — except for the heartbeat error, which the
//! base can only see when the drive reports it: there detection is the first heartbeat of the
//! right axis on the wire with non-zero axis_error (so the reaction includes the base's poll
//! period). Times are bus timestamps; runs use `--sim-clock` (work takes no simulated time),
//! so every number here is deterministic and independent of machine load.
//!
//! `reaction_time_table` prints the table for the closing note (`--nocapture`), with every
//! fault run twice: on `--sim-clock` (the asserted, deterministic numbers) and on kprl-run's
//! default `--via-can` clock, where the loop's work between detection and stop takes the real
//! time it takes on this machine (reported; bounded only loosely, the machine is shared).

use std::path::PathBuf;
use std::process::Output;
// Every run pins the placeholder models (`support::FAST_MODELS`): fast, no generated files.
use support::{kprl_command, kprl_run};

mod support;

/// The control step every fault is injected at.
const STEP: u32 = 3;
/// Default node ids (`can.left_node_id`, `can.right_node_id`).
const NODES: [(u16, &str); 2] = [(0, "left"), (1, "right")];
/// One command period at the default `can.command_rate_hz = 50`.
const PERIOD_US: u64 = 20_000;
/// Wire time of an 8-byte data frame at the in-process bus's 500 kbit/s (111 bits).
const SETPOINT_WIRE_US: u64 = 222;

const CMD_HEARTBEAT: u16 = 0x001;
const CMD_SET_AXIS_STATE: u16 = 0x007;
const CMD_SET_INPUT_VEL: u16 = 0x00D;
const CMD_ENCODER: u16 = 0x009;

/// One line of a candump log.
#[derive(Debug, Clone)]
struct Wire {
    /// End of frame, microseconds on the bus clock.
    t_us: u64,
    id: u16,
    data: Vec<u8>,
}

impl Wire {
    fn node(&self) -> u16 {
        self.id >> 5
    }
    fn cmd(&self) -> u16 {
        self.id & 0x1F
    }
    fn f32_at(&self, i: usize) -> f32 {
        f32::from_le_bytes(self.data[i..i + 4].try_into().unwrap())
    }
    fn u32_at(&self, i: usize) -> u32 {
        u32::from_le_bytes(self.data[i..i + 4].try_into().unwrap())
    }
}

fn bad_line(line: &str) -> ! {
    panic!("not a candump log line: {line:?}")
}

/// Parses `(seconds.micros) IFACE ID#HEX` lines (can-utils `candump -l`), independently of
/// the writer in drivers.
fn parse_candump(text: &str) -> Vec<Wire> {
    text.lines()
        .map(|line| {
            let rest = line.strip_prefix('(').unwrap_or_else(|| bad_line(line));
            let (ts, rest) = rest.split_once(") ").unwrap_or_else(|| bad_line(line));
            let (s, us) = ts.split_once('.').unwrap_or_else(|| bad_line(line));
            assert_eq!(us.len(), 6, "{line}");
            let t_us = s.parse::<u64>().unwrap() * 1_000_000 + us.parse::<u64>().unwrap();
            let (iface, frame) = rest.split_once(' ').unwrap_or_else(|| bad_line(line));
            assert_eq!(iface, "can0", "{line}");
            let (id, data) = frame.split_once('#').unwrap_or_else(|| bad_line(line));
            assert_eq!(id.len(), 3, "standard 11-bit id: {line}");
            let id = u16::from_str_radix(id, 16).unwrap();
            let data = if data.starts_with('R') {
                Vec::new()
            } else {
                assert!(data.len() % 2 == 0 && data.len() <= 16, "{line}");
                (0..data.len() / 2)
                    .map(|i| u8::from_str_radix(&data[2 * i..2 * i + 2], 16).unwrap())
                    .collect()
            };
            Wire { t_us, id, data }
        })
        .collect()
}

fn temp_path(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("kprl-faults-process-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Which clock the run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    /// `--sim-clock`: work takes no simulated time; deterministic (the asserted numbers).
    SimClock,
    /// kprl-run's default for `--via-can`: perception, policy and the fault handling take the
    /// real time they take on this machine, waits are skipped. Reported, and only loosely
    /// bounded (the machine is shared; a test must not depend on its load).
    RealTime,
}

fn run(kind: &str, extra: &[&str], mode: Mode) -> (Output, Vec<Wire>) {
    let log = temp_path(&format!("{kind}-{mode:?}.candump.log"));
    let fault = format!("{kind}@{STEP}");
    let clock: &[&str] = match mode {
        Mode::SimClock => &["--sim-clock"],
        Mode::RealTime => &[],
    };
    let out = kprl_command()
        .args(["--backend", "sim", "--via-can"])
        .args(clock)
        .args(["--episodes", "5", "--seed", "0"])
        .args(["--sim-fault", &fault, "--can-log", log.to_str().unwrap()])
        .args(extra)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("spawn kprl-run");
    let text = std::fs::read_to_string(&log)
        .unwrap_or_else(|e| panic!("{kind}: no candump log at {}: {e}", log.display()));
    (out, parse_candump(&text))
}

/// `t=S.UUUUUU` of the `sim-fault KIND@STEP: injected at` line, in microseconds.
fn injected_at_us(stderr: &str, kind: &str) -> u64 {
    let tag = format!("sim-fault {kind}@{STEP}: injected at t=");
    let line = stderr
        .lines()
        .find(|l| l.contains(&tag))
        .unwrap_or_else(|| panic!("{kind}: no injection line in stderr:\n{stderr}"));
    let t = line.split(&tag).nth(1).unwrap();
    let t = t.split(' ').next().unwrap();
    let (s, us) = t.split_once('.').unwrap();
    s.parse::<u64>().unwrap() * 1_000_000 + us.parse::<u64>().unwrap()
}

#[derive(Debug, Clone)]
struct Row {
    fault: &'static str,
    mode: Mode,
    exit: i32,
    injected_us: u64,
    detected_us: u64,
    detected_by: &'static str,
    /// Last setpoint (rev/s) each axis had on the wire before detection.
    before: [f32; 2],
    /// Detection → end of the first zero Set_Input_Vel, per axis (left, right).
    react_us: [u64; 2],
    /// Detection → end of Set_Axis_State(IDLE), per axis.
    idle_us: [u64; 2],
    /// Detection → the first of this axis's encoder estimates on the wire from which on it
    /// reports |vel| < 0.01 rev/s (the simulated wheel at rest), per axis.
    rest_us: [u64; 2],
}

/// Runs one fault and checks everything in the module docs; returns the table row.
fn check(
    fault: &'static str,
    kind: &'static str,
    extra: &[&str],
    exit: i32,
    stderr_says: &str,
    mode: Mode,
) -> Row {
    let (out, wire) = run(kind, extra, mode);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(exit), "{fault}: stderr:\n{stderr}");
    assert!(stderr.contains(stderr_says), "{fault}: stderr:\n{stderr}");
    if exit != 101 {
        assert!(!stderr.contains("panicked"), "{fault}: {stderr}");
    }
    let injected_us = injected_at_us(&stderr, kind);

    // The right drive's own fault (heartbeat error bits, or gone silent): the base sees it
    // from its next heartbeat or, sooner, from its encoder estimates (the disarmed wheel
    // coasts away from the setpoint, or the estimates stop), neither of which is a frame
    // of its own on the wire. Times count from the injection; setpoints in that window are
    // the motion still running, and the check is that nothing non-zero follows the stop.
    let in_window = matches!(kind, "heartbeat-error" | "axis-lost");
    let (detected_us, detected_by) = if kind == "heartbeat-error" {
        let hb = wire
            .iter()
            .find(|w| {
                w.t_us >= injected_us
                    && w.node() == 1
                    && w.cmd() == CMD_HEARTBEAT
                    && w.data.len() == 8
                    && w.u32_at(0) != 0
            })
            .unwrap_or_else(|| panic!("{fault}: no heartbeat with error bits on the wire"));
        assert_eq!(hb.u32_at(0), 0x20, "{fault}: the injected bits");
        (
            injected_us,
            "injection (the right drive's estimates or its heartbeat show it)",
        )
    } else if kind == "stall" {
        // Nothing calls the base while the loop is stuck (the in-process drives have no
        // stall guard beside them; see tests/faults_remote.rs for the guard thread): the
        // drives' own watchdog, written by kprl-run at start-up, disarms them.
        let hb = wire
            .iter()
            .find(|w| {
                w.t_us >= injected_us
                    && w.cmd() == CMD_HEARTBEAT
                    && w.data.len() == 8
                    && w.u32_at(0) & 0x0100_0000 != 0
            })
            .unwrap_or_else(|| panic!("{fault}: no heartbeat with the watchdog bit"));
        (hb.t_us, "drive watchdog heartbeat on the wire")
    } else {
        (injected_us, "injection (printed by kprl-run)")
    };

    let mut before = [0.0f32; 2];
    let mut react_us = [0u64; 2];
    let mut idle_us = [0u64; 2];
    let mut rest_us = [0u64; 2];
    for (i, (node, side)) in NODES.into_iter().enumerate() {
        let host: Vec<&Wire> = wire
            .iter()
            .filter(|w| {
                w.node() == node && matches!(w.cmd(), CMD_SET_INPUT_VEL | CMD_SET_AXIS_STATE)
            })
            .collect();
        let setpoints: Vec<&Wire> = host
            .iter()
            .copied()
            .filter(|w| w.cmd() == CMD_SET_INPUT_VEL)
            .collect();
        for w in &setpoints {
            assert_eq!(w.data.len(), 8, "{fault}: {w:?}");
        }
        // Started on the wire before detection (in flight or done) vs after.
        let started = |w: &Wire| w.t_us - SETPOINT_WIRE_US;
        let last_before = setpoints
            .iter()
            .rfind(|w| started(w) < detected_us)
            .unwrap_or_else(|| {
                panic!("{fault}: {side} axis never got a setpoint before the fault")
            });
        before[i] = last_before.f32_at(0);
        let after: Vec<&&Wire> = setpoints
            .iter()
            .filter(|w| started(w) >= detected_us)
            .collect();
        let after: Vec<&&Wire> = if in_window {
            let first_zero = after
                .iter()
                .position(|w| w.f32_at(0) == 0.0)
                .unwrap_or_else(|| panic!("{fault}: no stop reached the {side} axis"));
            after[first_zero..].to_vec()
        } else {
            after
        };
        let first = after.first().unwrap_or_else(|| {
            panic!("{fault}: no setpoint reached the {side} axis after the fault")
        });
        for w in &after {
            assert_eq!(
                w.f32_at(0),
                0.0,
                "{fault}: {side} axis got a non-zero (stale) setpoint after detection: {w:?}"
            );
        }
        react_us[i] = first.t_us - detected_us;
        let bound = match (mode, kind) {
            // The loop comes back after its 1 s stall; the watchdog tripped 250 ms in.
            (Mode::SimClock, "stall") => 750_000 + PERIOD_US,
            // Bus-off is answered by a link flush (down/up), then the stop: no wait for the
            // kernel's 100 ms restart, and nothing queued before it goes out.
            // Seen in the lost axis's estimates (3 contradicting ones, 10 ms apart) or
            // their absence (can.encoder timeout 50 ms), then one period.
            (Mode::SimClock, "axis-lost") => 50_000 + PERIOD_US,
            // The next heartbeat (100 ms period) at the latest, then one period.
            (Mode::SimClock, "heartbeat-error") => 100_000 + PERIOD_US,
            (Mode::SimClock, _) => PERIOD_US,
            // Only catches a stop that never came while the process ran (e.g. only at exit
            // after a long wait); the measured value is what the table reports.
            (Mode::RealTime, _) => 2_000_000,
        };
        assert!(
            react_us[i] <= bound,
            "{fault} ({mode:?}): stop reached the {side} axis {} us after detection (> {bound} us)",
            react_us[i]
        );
        // The drop guard's IDLE is the last thing the host sends the axis.
        let last = host.last().expect("frames to the axis");
        assert!(
            last.cmd() == CMD_SET_AXIS_STATE && last.u32_at(0) == 1,
            "{fault}: the last host frame to the {side} axis must be Set_Axis_State(IDLE): {last:?}"
        );
        assert!(last.t_us >= first.t_us, "{fault}: IDLE before the stop");
        idle_us[i] = last.t_us - detected_us;
        let est: Vec<&Wire> = wire
            .iter()
            .filter(|w| w.node() == node && w.cmd() == CMD_ENCODER && w.data.len() == 8)
            .collect();
        let moving_after = est
            .iter()
            .rposition(|w| w.f32_at(4).abs() >= 0.01)
            .unwrap_or(0);
        rest_us[i] = est
            .get(moving_after + 1)
            .map_or(0, |w| w.t_us.saturating_sub(detected_us));
        // Braking, not coasting: IDLE (which disarms) only once this wheel's own estimates
        // on the wire say it stopped — except the axis in error, which is idled at once.
        // (The watchdog trip disarms both; a lost axis sends no more estimates.)
        let axis_in_error = match kind {
            "heartbeat-error" | "axis-lost" => node == 1,
            "stall" => true,
            _ => false,
        };
        if !axis_in_error {
            let est = wire
                .iter()
                .rfind(|w| {
                    w.node() == node
                        && w.cmd() == CMD_ENCODER
                        && w.data.len() == 8
                        && w.t_us < last.t_us
                })
                .unwrap_or_else(|| panic!("{fault}: no {side} encoder estimate before IDLE"));
            assert!(
                est.f32_at(4).abs() < 0.05,
                "{fault}: {side} axis set IDLE while its wheel turned at {} rev/s: {est:?}",
                est.f32_at(4)
            );
        }
    }
    let row = Row {
        fault,
        mode,
        exit,
        injected_us,
        detected_us,
        detected_by,
        before,
        react_us,
        idle_us,
        rest_us,
    };
    eprintln!("{}", table(std::slice::from_ref(&row)));
    row
}

fn ms(us: u64) -> String {
    format!("{:.3}", us as f64 / 1e3)
}

fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| fault | clock | exit | injected (s) | detected (s) | detected by | setpoint before, L / R (rev/s) | stop on wire, L / R (ms after detection) | wheels at rest, L / R (ms) | IDLE, L / R (ms) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.6} | {:.6} | {} | {:.3} / {:.3} | {} / {} | {} / {} | {} / {} |\n",
            r.fault,
            match r.mode {
                Mode::SimClock => "sim",
                Mode::RealTime => "real",
            },
            r.exit,
            r.injected_us as f64 / 1e6,
            r.detected_us as f64 / 1e6,
            r.detected_by,
            r.before[0],
            r.before[1],
            ms(r.react_us[0]),
            ms(r.react_us[1]),
            ms(r.rest_us[0]),
            ms(r.rest_us[1]),
            ms(r.idle_us[0]),
            ms(r.idle_us[1]),
        ));
    }
    s
}

fn camera_timeout(mode: Mode) -> Row {
    check(
        "camera timeout",
        "camera-timeout",
        &[],
        3,
        "base stopped: camera: timeout",
        mode,
    )
}

fn model_error(mode: Mode) -> Row {
    check(
        "model error",
        "model-error",
        &[],
        4,
        "base stopped: extractor inference failed",
        mode,
    )
}

fn overrun(mode: Mode) -> Row {
    check(
        "deadline overrun (policy stop)",
        "overrun",
        &["--overrun-policy", "stop"],
        4,
        // Counted from 1 as --sim-fault counts; STEP falls in the first episode.
        &format!("base stopped: deadline overrun at step {STEP} of the episode (counted from 1)"),
        mode,
    )
}

fn heartbeat_error(mode: Mode) -> Row {
    let row = check(
        "ODrive heartbeat error bits",
        "heartbeat-error",
        &[],
        3,
        "base stopped: drive base: drive fault on right axis",
        mode,
    );
    // Caught before the drive's next heartbeat (100 ms period) would report the bits: its
    // disarmed wheel's estimates give it away (three 10 ms estimates), then one poll.
    if mode == Mode::SimClock {
        for us in row.react_us {
            assert!(
                us <= 60_000,
                "{}: stop {us} us after the injection",
                row.fault
            );
        }
    }
    row
}

fn panic_mid_motion(mode: Mode) -> Row {
    check("panic", "panic", &[], 101, "drop guard", mode)
}

fn sigint(mode: Mode) -> Row {
    check(
        "Ctrl-C (SIGINT)",
        "sigint",
        &[],
        130,
        "base stopped: stop requested",
        mode,
    )
}

fn stall(mode: Mode) -> Row {
    check(
        "stalled loop (1 s, no stall guard in-process)",
        "stall",
        &[],
        3,
        "error bits 0x01000000",
        mode,
    )
}

fn bus_off(mode: Mode) -> Row {
    check(
        "host CAN controller bus-off (link flushed, then the stop)",
        "bus-off",
        &[],
        3,
        "base stopped: drive base: CAN",
        mode,
    )
}

fn can_error(mode: Mode) -> Row {
    check(
        "CAN send error (EIO once, bus up)",
        "can-error",
        &[],
        3,
        "base stopped: drive base: CAN send: os error 5",
        mode,
    )
}

fn axis_lost(mode: Mode) -> Row {
    check(
        "one axis lost (right ODrive silent)",
        "axis-lost",
        &[],
        3,
        "base stopped: drive base:",
        mode,
    )
}

fn assert_mid_motion(row: &Row) {
    assert!(
        row.before[0] != 0.0 && row.before[1] != 0.0,
        "{}: must land while both wheels are driven: {row:?}",
        row.fault
    );
}

#[test]
fn camera_timeout_exit_3_stop_on_both_axes_within_one_period() {
    camera_timeout(Mode::SimClock);
}

#[test]
fn model_error_exit_4_stop_on_both_axes_within_one_period() {
    model_error(Mode::SimClock);
}

#[test]
fn overrun_with_stop_policy_exit_4_stop_on_both_axes_within_one_period() {
    overrun(Mode::SimClock);
}

#[test]
fn heartbeat_error_exit_3_stop_on_both_axes_within_one_period() {
    assert_mid_motion(&heartbeat_error(Mode::SimClock));
}

#[test]
fn panic_exit_101_drop_guard_stop_on_both_axes_within_one_period() {
    assert_mid_motion(&panic_mid_motion(Mode::SimClock));
}

#[test]
fn sigint_exit_130_stop_on_both_axes_within_one_period() {
    assert_mid_motion(&sigint(Mode::SimClock));
}

#[test]
fn stalled_loop_exit_3_drive_watchdog_disarms_both_axes() {
    assert_mid_motion(&stall(Mode::SimClock));
}

#[test]
fn bus_off_exit_3_the_link_is_flushed_and_the_stop_goes_out_first_at_once() {
    assert_mid_motion(&bus_off(Mode::SimClock));
}

#[test]
fn a_failed_can_send_exit_3_stops_both_axes_within_one_period() {
    assert_mid_motion(&can_error(Mode::SimClock));
}

#[test]
fn one_axis_lost_exit_3_stops_both_within_the_encoder_timeout() {
    let row = axis_lost(Mode::SimClock);
    assert_mid_motion(&row);
}

/// Without a fault the same flags run to the end: exit 0, and the log still ends with the
/// stop and IDLE to both axes (the episode-end stop and the drop guard).
#[test]
fn no_fault_run_exits_0_and_ends_with_stop_and_idle() {
    let log = temp_path("none.candump.log");
    let out = kprl_command()
        .args([
            "--backend",
            "sim",
            "--via-can",
            "--sim-clock",
            "--max-steps",
            "6",
        ])
        .args(["--can-log", log.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let wire = parse_candump(&std::fs::read_to_string(&log).unwrap());
    for (node, side) in NODES {
        let host: Vec<&Wire> = wire
            .iter()
            .filter(|w| {
                w.node() == node && matches!(w.cmd(), CMD_SET_INPUT_VEL | CMD_SET_AXIS_STATE)
            })
            .collect();
        assert!(
            host.iter()
                .any(|w| w.cmd() == CMD_SET_INPUT_VEL && w.f32_at(0) != 0.0),
            "{side}: the run drove the wheel"
        );
        let n = host.len();
        assert!(n >= 2);
        assert_eq!(host[n - 1].cmd(), CMD_SET_AXIS_STATE, "{side}");
        assert_eq!(host[n - 1].u32_at(0), 1, "{side}: IDLE");
        assert_eq!(host[n - 2].cmd(), CMD_SET_INPUT_VEL, "{side}");
        assert_eq!(host[n - 2].f32_at(0), 0.0, "{side}: zero before IDLE");
    }
}

/// The flags are refused where they cannot work, naming the fix (exit 2, nothing moved).
#[test]
fn sim_fault_and_can_log_flags_are_validated() {
    let o = kprl_run(&["--backend", "sim", "--sim-fault", "panic@3"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("add --via-can"));
    let o = kprl_run(&["--backend", "sim", "--sim-fault", "gremlins@3"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown fault kind \"gremlins\""));
    let o = kprl_run(&["--backend", "sim", "--can-log", "/tmp/x.log"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("add --via-can"));
    let o = kprl_run(&["--backend", "can7", "--sim-fault", "camera-timeout@1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("candump -l can7"));
    let o = kprl_run(&[
        "--backend",
        "sim",
        "--via-can",
        "--can-log",
        "/nonexistent/dir/x.log",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/dir/x.log"));
}

/// Every fault again, printed as one table for the closing note (`--nocapture`).
#[test]
fn reaction_time_table() {
    let mut rows = Vec::new();
    for mode in [Mode::SimClock, Mode::RealTime] {
        rows.push(camera_timeout(mode));
        rows.push(model_error(mode));
        rows.push(overrun(mode));
        rows.push(heartbeat_error(mode));
        rows.push(panic_mid_motion(mode));
        rows.push(sigint(mode));
        rows.push(stall(mode));
        rows.push(bus_off(mode));
        rows.push(axis_lost(mode));
        rows.push(can_error(mode));
    }
    for r in &rows {
        // One line per fault for scripts/fault_table.sh (docs/safety.md).
        eprintln!(
            "FAULT-TABLE-ROW | {} | {} | {} / {} | {} / {} | {} / {} | {} | {} |",
            r.fault,
            r.exit,
            ms(r.react_us[0]),
            ms(r.react_us[1]),
            ms(r.rest_us[0]),
            ms(r.rest_us[1]),
            ms(r.idle_us[0]),
            ms(r.idle_us[1]),
            r.detected_by,
            match r.mode {
                Mode::SimClock => "in-process drives, --sim-clock",
                Mode::RealTime => "in-process drives, real work time",
            }
        );
    }
    eprintln!(
        "\n=== kprl-run --backend sim --via-can [--sim-clock] --sim-fault KIND@{STEP}: fault -> stop on the wire (bus clock; command period {} ms; sim = --sim-clock, asserted <= 1 period; real = work in real time, reported) ===\n{}",
        ms(PERIOD_US),
        table(&rows)
    );
}

/// `can.drive_watchdog_ms` shorter than what the loop needs is refused at load (exit 2,
/// naming both keys), and a loop that stalls mid-motion for 1 s (`--sim-fault stall@3`)
/// meets the drives' own watchdog: the simulated ODrives start with it off, kprl-run writes
/// 250 ms over RxSdo at start-up (on the wire below), they disarm with
/// WATCHDOG_TIMER_EXPIRED, and kprl-run stops with exit 3. On the wire after the trip:
/// every host setpoint is zero and the last host frame to each axis is IDLE.
#[test]
fn configured_drive_watchdog_trips_when_the_loop_stalls_and_the_wire_stays_stopped() {
    let cfg = temp_path("short-watchdog.toml");
    std::fs::write(&cfg, "[can]\ndrive_watchdog_ms = 20\n").unwrap();
    let o = kprl_command()
        .args([
            "--backend",
            "sim",
            "--via-can",
            "--sim-clock",
            "--latency-ms",
            "50",
        ])
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("can.drive_watchdog_ms = 20") && err.contains("can.command_rate_hz = 50"),
        "{err}"
    );
    // A command-line latency the default 250 ms watchdog cannot cover: refused, both named.
    let o = kprl_command()
        .args([
            "--backend",
            "sim",
            "--via-can",
            "--sim-clock",
            "--latency-ms",
            "240",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("control.latency_ms = 240") && err.contains("can.drive_watchdog_ms = 250"),
        "{err}"
    );

    let (o, wire) = run("stall", &[], Mode::SimClock);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains("error bits 0x01000000"), "{err}");
    const CMD_RX_SDO: u16 = 0x004;
    for (node, side) in NODES {
        // Start-up wrote the watchdog: 0.25 s (f32 0x3E800000) and enable = 1.
        let writes: Vec<&Wire> = wire
            .iter()
            .filter(|w| w.node() == node && w.cmd() == CMD_RX_SDO && w.data[0] == 1)
            .collect();
        assert!(
            writes.iter().any(|w| w.u32_at(4) == 0.25f32.to_bits())
                && writes.iter().any(|w| w.u32_at(4) == 1),
            "{side}: no RxSdo watchdog writes: {writes:?}"
        );
        let trip = wire
            .iter()
            .find(|w| {
                w.node() == node
                    && w.cmd() == CMD_HEARTBEAT
                    && w.data.len() == 8
                    && w.u32_at(0) & 0x0100_0000 != 0
            })
            .unwrap_or_else(|| panic!("{side}: no heartbeat with the watchdog bit"));
        assert_eq!(trip.data[4], 1, "{side}: IDLE after the trip");
        let host: Vec<&Wire> = wire
            .iter()
            .filter(|w| {
                w.node() == node
                    && w.t_us > trip.t_us
                    && matches!(w.cmd(), CMD_SET_INPUT_VEL | CMD_SET_AXIS_STATE)
            })
            .collect();
        assert!(!host.is_empty(), "{side}: nothing sent after the trip");
        for w in &host {
            if w.cmd() == CMD_SET_INPUT_VEL {
                assert_eq!(w.f32_at(0), 0.0, "{side}: a setpoint after the trip: {w:?}");
            } else {
                assert_eq!(w.u32_at(0), 1, "{side}: only IDLE after the trip: {w:?}");
            }
        }
        let last = host.last().unwrap();
        assert!(
            last.cmd() == CMD_SET_AXIS_STATE && last.u32_at(0) == 1,
            "{side}: IDLE last: {last:?}"
        );
    }
}
