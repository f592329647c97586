//! `OdriveBase` over the in-process bus against two simulated ODrive nodes.
//!
//! Time is simulated: every test passes explicit `now` values, nothing sleeps. Frames are read
//! back from the bus recording, so "what reached the axes, in which order" is asserted on the
//! wire itself.

use kprl_drivers::can::{CanBus, CanFrame};
use kprl_drivers::inproc::{InProcConfig, PortId};
use kprl_drivers::odrive::protocol::{Codec, Msg, ProtocolVersion};
use kprl_drivers::odrive::{OdriveConfig, SimCanDrive, SimNodeConfig};
use runtime::hal::{DriveBase, HalError};
use runtime::msg::{Action, Instant, MotionReport};
use std::time::Duration;

const MS: Duration = Duration::from_millis(1);
const TURN: f64 = 10.0 * std::f64::consts::PI / 180.0;

fn rig_with(cfg: OdriveConfig, bus: InProcConfig, node_wd: Duration) -> (SimCanDrive, Instant) {
    let mut d = SimCanDrive::with(cfg, bus, |n| SimNodeConfig {
        watchdog_timeout: Some(node_wd),
        ..SimNodeConfig::new(n)
    })
    .unwrap();
    d.bus().record();
    let t = d.start_and_wait(Instant::ZERO).expect("start-up");
    (d, t)
}

fn rig() -> (SimCanDrive, Instant) {
    rig_with(
        OdriveConfig::default(),
        InProcConfig::default(),
        Duration::from_millis(300),
    )
}

/// Polls every `step` until the motion reports (at most 10 s of simulated time).
fn run_to_end(d: &mut SimCanDrive, mut t: Instant, step: Duration) -> (MotionReport, Instant) {
    for _ in 0..(10_000 / step.as_millis().max(1)) {
        t = t + step;
        if let Some(r) = d.poll_motion(t).expect("motion") {
            return (r, t);
        }
    }
    panic!("motion did not finish");
}

fn host(d: &SimCanDrive) -> PortId {
    d.base.bus().id()
}

/// Host frames that completed on the wire after `after`, decoded.
fn host_frames_after(d: &SimCanDrive, after: Instant) -> Vec<(u8, Msg, Instant)> {
    let c = Codec::new(d.base.config().protocol);
    let me = host(d);
    d.bus()
        .take_log()
        .into_iter()
        .filter(|(p, f)| *p == me && f.timestamp() > after)
        // Only the junk frames a test injects itself fail to decode.
        .filter_map(|(_, f)| c.decode(&f).ok().map(|(n, m)| (n.get(), m, f.timestamp())))
        .collect()
}

/// 50 ms after `t` the host controller restarts (as `restart-ms`); the base is polled 10 ms
/// later and the wire runs 1 ms more. Returns the restart time and the poll time.
fn restart_and_poll(d: &mut SimCanDrive, t: Instant) -> (Instant, Instant) {
    let t = t + Duration::from_millis(50);
    d.advance_to(t);
    d.bus().restart(host(d));
    let _ = d.bus().take_log();
    let restarted = d.now();
    let t = t + Duration::from_millis(10);
    let _ = d.poll_motion(t);
    d.advance_to(t + MS);
    (restarted, t)
}

fn assert_both_wheels_at_zero(d: &SimCanDrive) {
    assert_eq!(
        (d.pair.left.vel_rev_s(), d.pair.right.vel_rev_s()),
        (0.0, 0.0)
    );
}

fn is_zero_vel(m: &Msg) -> bool {
    matches!(m, Msg::SetInputVel { vel_rev_s, .. } if *vel_rev_s == 0.0)
}

/// The first two host frames completing after `fault_t` are zero velocity, one to each
/// axis. The only exception allowed is one frame that was already on the wire at `fault_t`
/// (it completes within one frame time, 222 us at 500 kbit/s): nothing can recall it.
fn assert_stop_first(frames: &[(u8, Msg, Instant)], cfg: &OdriveConfig, fault_t: Instant) {
    let on_wire = fault_t + Duration::from_micros(230);
    let skip = usize::from(
        frames
            .first()
            .is_some_and(|f| !is_zero_vel(&f.1) && f.2 <= on_wire),
    );
    let frames = &frames[skip..];
    assert!(frames.len() >= 2, "no stop frames: {frames:?}");
    let mut nodes = [frames[0].0, frames[1].0];
    nodes.sort();
    assert_eq!(nodes, [cfg.left_node, cfg.right_node], "{frames:?}");
    assert!(
        is_zero_vel(&frames[0].1) && is_zero_vel(&frames[1].1),
        "{frames:?}"
    );
}

#[test]
fn forward_moves_both_wheels_a_quarter_metre_streaming_at_a_fixed_rate() {
    let (mut d, t0) = rig();
    let _ = d.take_body_motion();
    let (l0, r0) = d.pair.wheel_travel_m();
    d.execute(Action::Forward).unwrap();
    assert!(d.status().moving);
    // Poll faster than the command period: setpoints must still come every 10 ms.
    let (rep, t1) = run_to_end(&mut d, t0, Duration::from_millis(2));
    let (l1, r1) = d.pair.wheel_travel_m();
    assert!((l1 - l0 - 0.25).abs() < 0.004, "left travel {}", l1 - l0);
    assert!((r1 - r0 - 0.25).abs() < 0.004, "right travel {}", r1 - r0);
    assert!((rep.distance_m - 0.25).abs() < 0.004, "{rep:?}");
    assert!(rep.yaw_rad.abs() < 0.01, "{rep:?}");
    let body = d.take_body_motion();
    assert!(
        (body.dx_m - 0.25).abs() < 0.004 && body.dyaw_rad.abs() < 0.01,
        "{body:?}"
    );
    // 0.25 m at <= 0.3 m/s takes > 0.8 s.
    assert!(t1.saturating_since(t0) > Duration::from_millis(800));
    let sets: Vec<Instant> = host_frames_after(&d, t0)
        .into_iter()
        .filter(|(n, m, _)| *n == 0 && matches!(m, Msg::SetInputVel { .. }))
        .map(|(_, _, t)| t)
        .collect();
    assert!(sets.len() > 60, "{} setpoints", sets.len());
    for w in sets.windows(2) {
        let gap = w[1].saturating_since(w[0]);
        assert!(
            gap >= Duration::from_millis(9) && gap <= Duration::from_millis(11),
            "gap {gap:?}"
        );
    }
    assert!(!d.status().moving && d.status().healthy);
}

#[test]
fn turns_rotate_ten_degrees_with_opposite_wheel_arcs() {
    let (mut d, mut t) = rig();
    let arc = 0.5 * d.base.config().geometry.track_width_m * TURN;
    for (action, sign) in [(Action::TurnLeft, 1.0), (Action::TurnRight, -1.0)] {
        let _ = d.take_body_motion();
        let (l0, r0) = d.pair.wheel_travel_m();
        d.execute(action).unwrap();
        let (rep, t1) = run_to_end(&mut d, t, Duration::from_millis(10));
        t = t1;
        let (l1, r1) = d.pair.wheel_travel_m();
        assert!(
            (l1 - l0 + sign * arc).abs() < 0.003,
            "{action:?} left {}",
            l1 - l0
        );
        assert!(
            (r1 - r0 - sign * arc).abs() < 0.003,
            "{action:?} right {}",
            r1 - r0
        );
        assert!(
            (rep.yaw_rad - sign * TURN).abs() < 0.3f64.to_radians() * 5.0,
            "{rep:?}"
        );
        assert!(rep.distance_m < 0.003, "{rep:?}");
        let body = d.take_body_motion();
        assert!((body.dyaw_rad - sign * TURN).abs() < 0.02, "{body:?}");
        assert!(body.dx_m.abs() < 0.003, "{body:?}");
    }
}

#[test]
fn mirrored_motor_and_v0_5_firmware_still_drive_forward() {
    let mut cfg = OdriveConfig {
        protocol: ProtocolVersion::V0_5,
        left_node: 3,
        right_node: 7,
        ..Default::default()
    };
    cfg.geometry.invert_right = true;
    let (mut d, t0) = rig_with(cfg, InProcConfig::default(), Duration::from_millis(300));
    d.execute(Action::Forward).unwrap();
    let (rep, _) = run_to_end(&mut d, t0, Duration::from_millis(10));
    assert!((rep.distance_m - 0.25).abs() < 0.004, "{rep:?}");
    // The mirrored axis turned backwards.
    assert!(d.pair.right.pos_rev() < -0.7 && d.pair.left.pos_rev() > 0.7);
    let body = d.take_body_motion();
    assert!((body.dx_m - 0.25).abs() < 0.004, "{body:?}");
}

#[test]
fn stop_reaches_both_axes_before_any_queued_setpoint() {
    let (mut d, t0) = rig();
    d.execute(Action::Forward).unwrap();
    let mut t = t0;
    for _ in 0..30 {
        t = t + Duration::from_millis(10);
        d.poll_motion(t).unwrap();
    }
    // The last poll queued a setpoint pair that is not on the wire yet; stop must beat it.
    assert!(d.bus().pending_tx(host(&d)) > 0);
    let _ = d.bus().take_log();
    d.stop().unwrap();
    assert!(d.base.bus().stats().tx_discarded > 0);
    d.advance_to(t + Duration::from_millis(1));
    let frames = host_frames_after(&d, t);
    assert_stop_first(&frames, d.base.config(), t);
    let zeros = frames.iter().filter(|f| is_zero_vel(&f.1)).count();
    assert_eq!(zeros, 2, "{frames:?}");
    assert!(frames.len() <= 3, "nothing else after the stop: {frames:?}");
    // Both wheels come to rest under the drive's ramp.
    d.advance_to(t + Duration::from_millis(100));
    assert_eq!(
        (d.pair.left.input_vel(), d.pair.right.input_vel()),
        (0.0, 0.0)
    );
    assert_both_wheels_at_zero(&d);
    assert!(!d.status().moving);
    // stop() is safe to repeat.
    d.stop().unwrap();
    d.stop().unwrap();
}

#[test]
fn heartbeat_error_bits_are_a_drive_fault_and_stop_first() {
    let (mut d, t0) = rig();
    d.execute(Action::Forward).unwrap();
    let mut t = t0;
    for _ in 0..20 {
        t = t + Duration::from_millis(10);
        d.poll_motion(t).unwrap();
    }
    const MOTOR_FAULT: u32 = 0x0000_0100;
    d.pair.left.inject_error(MOTOR_FAULT);
    let injected = t;
    let _ = d.bus().take_log();
    let err = loop {
        t = t + Duration::from_millis(10);
        match d.poll_motion(t) {
            Ok(None) => assert!(t.saturating_since(injected) < Duration::from_millis(500)),
            Ok(Some(r)) => panic!("motion finished despite the fault: {r:?}"),
            Err(e) => break e,
        }
    };
    // The fault disarms the left drive, so its wheel coasts: either its next heartbeat
    // (error bits) or, usually sooner, its encoder estimates moving away from the setpoint
    // (see drivers/tests/safety.rs) give it away; both name the left axis.
    match err {
        HalError::DriveFault { what, bits } => {
            assert!(what.starts_with("left axis"), "{what}");
            assert!(
                bits == MOTOR_FAULT || what.contains("contradict"),
                "{err:?}"
            );
        }
        other => panic!("expected a drive fault, got {other:?}"),
    }
    // Seen within one heartbeat period (100 ms) plus one poll.
    assert!(t.saturating_since(injected) <= Duration::from_millis(110));
    d.advance_to(t + MS);
    assert_stop_first(&host_frames_after(&d, t), d.base.config(), t);
    // The drive's own report arrives with its next heartbeat.
    for _ in 0..110 {
        t = t + MS;
        d.advance_to(t);
        let _ = d.base.service(t);
    }
    let s = d.status();
    assert!(!s.healthy && !s.moving);
    assert_eq!(s.error_bits, MOTOR_FAULT);
    // Latched: no new motion until recovered.
    assert_eq!(d.execute(Action::Forward), Err(err));
    assert_eq!(d.poll_motion(t + MS * 2), Err(err));
    // recover() clears the drive's errors and re-arms; motion works again.
    t = t + MS * 3;
    d.base.recover(t).unwrap();
    for _ in 0..300 {
        t = t + MS;
        d.advance_to(t);
        let _ = d.base.service(t);
        if d.base.is_ready() {
            break;
        }
    }
    assert!(d.base.is_ready());
    d.execute(Action::TurnLeft).unwrap();
    let (rep, _) = run_to_end(&mut d, t, Duration::from_millis(10));
    assert!((rep.yaw_rad - TURN).abs() < 0.03);
}

#[test]
fn lost_heartbeat_is_a_fault_idle_and_lost_encoders_are_a_fault_moving() {
    // Idle: only heartbeats are watched.
    let (mut d, mut t) = rig();
    d.pair.right.set_offline(true);
    let gone = t;
    let err = loop {
        t = t + Duration::from_millis(10);
        d.advance_to(t);
        if let Err(e) = d.base.service(t) {
            break e;
        }
        assert!(t.saturating_since(gone) < Duration::from_secs(1));
    };
    assert_eq!(
        err,
        HalError::Timeout {
            what: "right axis heartbeat"
        }
    );
    let cfg = *d.base.config();
    assert!(t.saturating_since(gone) <= cfg.heartbeat_timeout + Duration::from_millis(110));
    assert!(!d.status().healthy);

    // Moving: encoder estimates stop first (10 ms cyclic), well before the heartbeat timeout.
    let (mut d, mut t) = rig();
    d.execute(Action::Forward).unwrap();
    t = t + Duration::from_millis(100);
    d.poll_motion(t).unwrap();
    d.pair.left.set_offline(true);
    let gone = t;
    let err = loop {
        t = t + Duration::from_millis(10);
        if let Err(e) = d.poll_motion(t) {
            break e;
        }
    };
    assert_eq!(
        err,
        HalError::Timeout {
            what: "left axis encoder estimates"
        }
    );
    assert!(t.saturating_since(gone) <= cfg.encoder_timeout + Duration::from_millis(20));
    d.advance_to(t + MS);
    assert_stop_first(&host_frames_after(&d, t), &cfg, t);
    assert_eq!(
        d.pair.right.input_vel(),
        0.0,
        "the healthy axis got the stop"
    );
}

#[test]
fn drive_watchdog_trips_when_the_host_goes_silent() {
    let wd = Duration::from_millis(300);
    let (mut d, t0) = rig_with(OdriveConfig::default(), InProcConfig::default(), wd);
    d.execute(Action::Forward).unwrap();
    let mut t = t0;
    for _ in 0..10 {
        t = t + Duration::from_millis(10);
        d.poll_motion(t).unwrap();
    }
    let last_cmd = t;
    let (l_before, _) = d.pair.wheel_travel_m();
    // The control loop stalls: the host sends nothing while the drives keep running.
    d.advance_to(last_cmd + Duration::from_millis(290));
    assert_eq!(d.pair.left.axis_error(), 0, "not before the timeout");
    assert!(d.pair.left.vel_rev_s() > 0.0);
    d.advance_to(last_cmd + Duration::from_millis(320));
    let wd_bit = Codec::default().watchdog_expired_bit();
    for node in [&d.pair.left, &d.pair.right] {
        assert_eq!(node.axis_error() & wd_bit, wd_bit);
        // Disarmed: no torque, the wheel coasts down (friction, 2 turns/s²).
        assert_eq!(node.axis_state(), 1, "IDLE");
        assert_eq!(node.input_vel(), 0.0);
        assert!(node.vel_rev_s().abs() < 0.96, "{}", node.vel_rev_s());
    }
    let (l_after, _) = d.pair.wheel_travel_m();
    // The wheel ran at most the watchdog timeout at <= 0.3 m/s.
    assert!(
        l_after - l_before < 0.3 * 0.32,
        "ran {} m while silent",
        l_after - l_before
    );
    // When the loop comes back, the heartbeat carries the bit: a drive fault, stop first.
    t = last_cmd + Duration::from_millis(400);
    let _ = d.bus().take_log();
    let err = d.poll_motion(t).unwrap_err();
    match err {
        HalError::DriveFault { bits, .. } => assert_eq!(bits & wd_bit, wd_bit),
        other => panic!("expected a drive fault, got {other:?}"),
    }
    d.advance_to(t + MS);
    assert_stop_first(&host_frames_after(&d, t), d.base.config(), t);
}

#[test]
fn host_watchdog_stops_instead_of_resuming_a_stale_motion() {
    // A drive watchdog longer than the host's, so the host layer is the one that acts.
    let (mut d, t0) = rig_with(
        OdriveConfig::default(),
        InProcConfig::default(),
        Duration::from_secs(2),
    );
    d.execute(Action::Forward).unwrap();
    let mut t = t0;
    for _ in 0..10 {
        t = t + Duration::from_millis(10);
        d.poll_motion(t).unwrap();
    }
    let stalled = t;
    let timeout = d.base.config().command_timeout;
    // The loop is away for longer than command_timeout (the simulated drives keep going).
    t = stalled + timeout + Duration::from_millis(100);
    d.advance_to(t);
    let _ = d.bus().take_log();
    let err = d.poll_motion(t).unwrap_err();
    assert!(
        matches!(err, HalError::Timeout { what } if what.contains("host command watchdog")),
        "{err:?}"
    );
    d.advance_to(t + MS);
    assert_stop_first(&host_frames_after(&d, t), d.base.config(), t);
    assert_eq!(d.base.counters().watchdog_expirations, 1);
    // Not a latched fault: the drives are fine, and the next action runs.
    assert!(d.status().healthy && !d.status().moving);
    d.execute(Action::TurnRight).unwrap();
    let (rep, _) = run_to_end(&mut d, t + MS, Duration::from_millis(10));
    assert!((rep.yaw_rad + TURN).abs() < 0.03, "{rep:?}");
}

#[test]
fn bus_off_is_an_error_and_the_first_frames_after_restart_are_stops() {
    // Our own queue is reachable here (discard_pending_tx), and no link flush is asked for:
    // the stop waits for the controller's restart.
    let cfg = OdriveConfig {
        flush_link_on_bus_off: false,
        ..OdriveConfig::default()
    };
    let (mut d, t0) = rig_with(cfg, InProcConfig::default(), Duration::from_secs(2));
    d.execute(Action::Forward).unwrap();
    let mut t = t0;
    for _ in 0..20 {
        t = t + Duration::from_millis(10);
        d.poll_motion(t).unwrap();
    }
    // Setpoints are queued, then the host controller goes bus-off.
    assert!(d.bus().pending_tx(host(&d)) > 0);
    d.bus().inject_bus_off(host(&d));
    let err = d.poll_motion(t).unwrap_err();
    assert_eq!(
        err,
        HalError::Disconnected {
            what: "CAN bus (controller bus-off)"
        }
    );
    assert!(
        d.base.bus().stats().tx_discarded > 0,
        "stale setpoints dropped"
    );
    assert_eq!(d.stop(), Err(err), "stop cannot go out while bus-off");
    assert!(!d.status().healthy);
    // 50 ms later the controller restarts (restart-ms); still faulted, but the owed stop
    // goes out first.
    let (restarted, t) = restart_and_poll(&mut d, t);
    let frames = host_frames_after(&d, restarted);
    assert_stop_first(&frames, d.base.config(), restarted);
    assert!(
        frames.iter().all(|(_, m, _)| is_zero_vel(m)),
        "no stale setpoints: {frames:?}"
    );
    d.advance_to(t + Duration::from_millis(100));
    assert_both_wheels_at_zero(&d);
    // Recoverable once the bus is back.
    d.base.recover(t + Duration::from_millis(100)).unwrap();
}

/// Forward motion with setpoints waiting in a kernel-owned queue, then bus-off on the host
/// controller. Returns the error and the time of the fault.
fn bus_off_with_a_kernel_queue(d: &mut SimCanDrive, t0: Instant) -> (HalError, Instant) {
    d.execute(Action::Forward).unwrap();
    let mut t = t0;
    for _ in 0..20 {
        t = t + Duration::from_millis(10);
        d.poll_motion(t).unwrap();
    }
    assert!(
        d.bus().pending_tx(host(d)) > 0,
        "setpoints wait in the queue"
    );
    assert_eq!(d.base.bus_mut().discard_pending_tx(), 0, "out of our reach");
    d.bus().inject_bus_off(host(d));
    let err = d.poll_motion(t).unwrap_err();
    assert_eq!(
        err,
        HalError::Disconnected {
            what: "CAN bus (controller bus-off)"
        }
    );
    (err, t)
}

/// The rig on a kernel-owned transmit queue, with or without `CAP_NET_ADMIN`.
fn kernel_queue_rig(link_flush_permitted: bool) -> (SimCanDrive, Instant) {
    let bus = InProcConfig {
        kernel_tx_queue: true,
        link_flush_permitted,
        ..Default::default()
    };
    rig_with(OdriveConfig::default(), bus, Duration::from_secs(2))
}

#[test]
fn with_a_kernel_queue_bus_off_flushes_the_link_so_the_stop_is_the_first_frame() {
    let (mut d, t0) = kernel_queue_rig(true);
    let (_, t) = bus_off_with_a_kernel_queue(&mut d, t0);
    let c = d.base.counters();
    assert_eq!((c.link_flushes, c.link_flush_failures), (1, 0));
    assert!(
        d.base.bus().stats().tx_discarded > 0,
        "the flush dropped them"
    );
    d.advance_to(t + MS);
    let frames = host_frames_after(&d, t);
    assert_stop_first(&frames, d.base.config(), t);
    assert!(
        frames.iter().skip(1).all(|(_, m, _)| is_zero_vel(m)),
        "no stale setpoint after the stop: {frames:?}"
    );
    d.advance_to(t + Duration::from_millis(100));
    assert_both_wheels_at_zero(&d);
}

#[test]
fn without_the_capability_stale_setpoints_go_out_after_restart_and_the_stop_follows() {
    // What the flush prevents, shown on the same queue: no CAP_NET_ADMIN.
    let (mut d, t0) = kernel_queue_rig(false);
    let (err, t) = bus_off_with_a_kernel_queue(&mut d, t0);
    assert_eq!(d.base.counters().link_flush_failures, 1);
    assert_eq!(d.stop(), Err(err), "stop cannot go out while bus-off");
    let (restarted, t) = restart_and_poll(&mut d, t);
    let frames = host_frames_after(&d, restarted);
    let first_zero = frames
        .iter()
        .position(|(_, m, _)| is_zero_vel(m))
        .expect("the stop goes out");
    assert!(
        frames[..first_zero]
            .iter()
            .any(|(_, m, _)| matches!(m, Msg::SetInputVel { vel_rev_s, .. } if *vel_rev_s != 0.0)),
        "the kernel's stale setpoints precede the stop: {frames:?}"
    );
    d.advance_to(t + Duration::from_millis(100));
    assert_both_wheels_at_zero(&d);
}

#[test]
fn full_tx_queue_is_would_block_without_retrying() {
    let bus = InProcConfig {
        tx_queue_len: 8,
        ..Default::default()
    };
    let (mut d, t0) = rig_with(OdriveConfig::default(), bus, Duration::from_secs(2));
    d.execute(Action::Forward).unwrap();
    let mut t = t0 + Duration::from_millis(10);
    d.poll_motion(t).unwrap();
    // Something floods our queue at one instant (a burst), leaving no room.
    let junk = CanFrame::new(0x7F0, &[0; 8]).unwrap();
    while d.base.bus_mut().try_send(&junk).is_ok() {}
    let before = d.base.bus().stats().tx_would_block;
    // A setpoint is due (base time moves on) but the wire has not drained (bus time frozen).
    t = t + Duration::from_millis(10);
    let err = d.base.poll_motion(t).unwrap_err();
    assert_eq!(
        err,
        HalError::WouldBlock {
            what: "CAN transmit queue"
        }
    );
    assert_eq!(
        d.base.bus().stats().tx_would_block - before,
        1,
        "one attempt, no retry loop"
    );
    // Still healthy: a full queue is not a drive fault; once it drains, streaming resumes.
    assert!(d.status().healthy && d.status().moving);
    t = t + Duration::from_millis(20);
    assert!(d.poll_motion(t).is_ok());
    // stop() on a full queue makes room by dropping our own unsent frames, then stops.
    while d.base.bus_mut().try_send(&junk).is_ok() {}
    let discarded = d.base.bus().stats().tx_discarded;
    d.stop().unwrap();
    assert!(
        d.base.bus().stats().tx_discarded >= discarded + 7,
        "the burst was dropped"
    );
    d.advance_to(t + Duration::from_millis(5));
    let frames = host_frames_after(&d, t);
    assert_stop_first(&frames, d.base.config(), t);
}

#[test]
fn start_up_sequence_is_clear_errors_closed_loop_velocity_mode() {
    let mut d = SimCanDrive::new(OdriveConfig::default()).unwrap();
    d.bus().record();
    let t = d.start_and_wait(Instant::ZERO).unwrap();
    let frames = host_frames_after(&d, Instant::ZERO);
    let for_node = |n: u8| -> Vec<Msg> {
        frames
            .iter()
            .filter(|f| f.0 == n)
            .map(|f| f.1)
            .take(3)
            .collect()
    };
    for n in [0u8, 1] {
        assert_eq!(
            for_node(n),
            vec![
                Msg::ClearErrors { identify: false },
                Msg::SetAxisState { state: 8 },
                Msg::SetControllerMode {
                    control_mode: 2,
                    input_mode: 2
                }
            ]
        );
    }
    assert_eq!(d.pair.left.axis_state(), 8);
    assert!(
        t < Instant::ZERO + Duration::from_millis(200),
        "ready after {t}"
    );
    // Shutdown leaves both axes IDLE.
    d.base.shutdown().unwrap();
    d.advance_to(t + Duration::from_millis(5));
    assert_eq!(
        (d.pair.left.axis_state(), d.pair.right.axis_state()),
        (1, 1)
    );
}

/// A motion that settles between two command periods still ends with zero velocity on the
/// wire to both axes: the loop does not poll the base while it perceives, so a last slow
/// setpoint would keep the wheels creeping until the next command.
#[test]
fn a_finished_motion_leaves_zero_setpoints_on_both_axes() {
    let mut checked = 0;
    for action in [Action::Forward, Action::TurnLeft, Action::TurnRight] {
        for poll_ms in [1u32, 3, 5, 7, 13] {
            let (mut d, t) = rig();
            d.execute(action).unwrap();
            let (_, t_end) = run_to_end(&mut d, t, poll_ms * MS);
            // Let everything queued reach the wire (no further polls: the loop is perceiving).
            d.advance_to(t_end + 5 * MS);
            let frames = host_frames_after(&d, t);
            for node in [0u8, 1] {
                let last = frames
                    .iter()
                    .rfind(|(n, m, _)| *n == node && matches!(m, Msg::SetInputVel { .. }))
                    .expect("setpoints");
                assert!(
                    is_zero_vel(&last.1),
                    "{action:?}, poll {poll_ms} ms: node {node} left on {last:?}"
                );
                assert!(
                    d.pair.left.input_vel() == 0.0 && d.pair.right.input_vel() == 0.0,
                    "{action:?}, poll {poll_ms} ms: the drives hold a non-zero setpoint"
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 30);
}
