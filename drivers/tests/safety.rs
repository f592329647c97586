//! Safety behaviour of `OdriveBase` against the simulated ODrives, on simulated time:
//!
//! - the drive-side watchdog written over RxSdo and read back before arming (v0.6), and
//!   start-up refused when the ids or the firmware version do not fit;
//! - stops that brake: zero velocity on the drive's ramp, IDLE only once the encoder
//!   estimates say the wheel stopped, against IDLE at once, which coasts;
//! - one axis losing torque silently (its heartbeat still up to a period away): the
//!   contradiction between its estimates and its setpoint stops both axes.

use kprl_drivers::inproc::InProcConfig;
use kprl_drivers::odrive::protocol::{axis_state, Codec, Msg, ProtocolVersion};
use kprl_drivers::odrive::{
    DriveWatchdogSetup, OdriveConfig, SimCanDrive, SimFirmware, SimNodeConfig, WatchdogEndpoints,
};
use runtime::hal::{DriveBase, HalError};
use runtime::msg::{Action, Instant};
use std::time::Duration;

const MS: Duration = Duration::from_millis(1);

fn sim_ids() -> WatchdogEndpoints {
    SimFirmware::S1_0_6_10.endpoints()
}

/// RxSdo frames (command 0x004) in the bus log since it was last taken.
fn sdo_writes(d: &mut SimCanDrive) -> usize {
    d.bus()
        .take_log()
        .iter()
        .filter(|(_, f)| f.id() & 0x1F == 0x004)
        .count()
}

/// Start-up was refused: the base is not ready, neither axis armed, and a command fails.
fn assert_nothing_armed(d: &mut SimCanDrive, what: &str) {
    assert!(!d.base.is_ready(), "{what}");
    for n in [&d.pair.left, &d.pair.right] {
        assert_eq!(n.axis_state(), axis_state::IDLE, "{what}: never armed");
    }
    assert!(d.base.execute(Action::Forward).is_err(), "{what}");
}

/// Fresh drives (watchdog off) and a base that configures it with `endpoints`.
fn fresh(endpoints: WatchdogEndpoints) -> SimCanDrive {
    let cfg = OdriveConfig {
        drive_watchdog: DriveWatchdogSetup::Configure {
            timeout: Duration::from_millis(250),
            endpoints,
        },
        ..OdriveConfig::default()
    };
    let d = SimCanDrive::with(cfg, InProcConfig::default(), |n| SimNodeConfig {
        watchdog_timeout: None,
        ..SimNodeConfig::new(n)
    })
    .unwrap();
    d.bus().record();
    d
}

#[test]
fn watchdog_is_written_and_read_back_before_the_axes_arm() {
    let mut d = fresh(sim_ids());
    assert_eq!(d.pair.left.watchdog(), None, "fresh drives: watchdog off");
    let t = d.start_and_wait(Instant::ZERO).expect("start-up");
    assert_eq!(d.base.verified_watchdog(), Some(Duration::from_millis(250)));
    for n in [&d.pair.left, &d.pair.right] {
        assert_eq!(n.watchdog(), Some(Duration::from_secs_f32(0.25)));
        assert_eq!(n.sdo_writes(), 2);
        assert_eq!(n.axis_state(), axis_state::CLOSED_LOOP_CONTROL);
    }
    assert_eq!(
        d.base.firmware_versions(),
        (Some([0, 6, 10]), Some([0, 6, 10]))
    );
    // On the wire, per axis: the closed-loop request comes after the TxSdo read-backs.
    let c = Codec::new(ProtocolVersion::V0_6);
    let log = d.bus().take_log();
    for node in [0u8, 1] {
        let msgs: Vec<Msg> = log
            .iter()
            .filter_map(|(_, f)| c.decode(f).ok())
            .filter(|(n, _)| n.get() == node)
            .map(|(_, m)| m)
            .collect();
        let last_rb = msgs
            .iter()
            .rposition(|m| matches!(m, Msg::TxSdo { .. }))
            .expect("read-backs");
        let arm = msgs
            .iter()
            .position(|m| *m == Msg::SetAxisState { state: 8 })
            .expect("armed");
        assert!(last_rb < arm, "node {node}: armed before the read-back");
    }
    // And it works: a silent host now trips the drives 250 ms after its last frame.
    let mut t2 = t;
    for _ in 0..400 {
        t2 = t2 + MS;
        d.advance_to(t2);
    }
    assert_ne!(d.pair.left.axis_error() & 0x0100_0000, 0);
}

#[test]
fn wrong_endpoint_ids_or_firmware_are_refused_and_nothing_arms() {
    for (what, ids) in [
        (
            "ids",
            WatchdogEndpoints {
                watchdog_timeout: 0x0099,
                enable_watchdog: 0x009A,
                ..sim_ids()
            },
        ),
        (
            "firmware",
            WatchdogEndpoints {
                firmware: [0, 6, 8],
                ..sim_ids()
            },
        ),
        (
            // The same firmware on an ODrive Micro numbers its properties otherwise.
            "board",
            WatchdogEndpoints {
                hardware: Some([6, 2, 0]),
                ..sim_ids()
            },
        ),
    ] {
        let mut d = fresh(ids);
        let err = d.start_and_wait(Instant::ZERO).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("refusing to drive"), "{what}: {text}");
        if what == "firmware" {
            assert!(text.contains("firmware version"), "{text}");
        }
        // A drive of another version or board is asked its version and nothing else: an
        // RxSdo at ids meant for another build would set some other property.
        let writes = sdo_writes(&mut d);
        if what == "ids" {
            assert!(
                writes > 0,
                "the version matched: the (wrong) ids were written"
            );
        } else {
            assert!(text.contains("nothing was written"), "{text}");
            assert_eq!(writes, 0, "{what}: RxSdo sent to a drive of another build");
        }
        assert_nothing_armed(&mut d, what);
    }
}

/// The version and the ids are right, but the right drive keeps another watchdog timeout
/// than the one written (its firmware clamps it): the read-back differs and nothing arms.
#[test]
fn a_watchdog_read_back_that_differs_from_the_write_is_refused_and_nothing_arms() {
    let cfg = OdriveConfig {
        drive_watchdog: DriveWatchdogSetup::Configure {
            timeout: Duration::from_millis(250),
            endpoints: sim_ids(),
        },
        ..OdriveConfig::default()
    };
    let right = cfg.right_node;
    let mut d = SimCanDrive::with(cfg, InProcConfig::default(), |n| SimNodeConfig {
        watchdog_timeout: None,
        watchdog_timeout_stored_s: (n.get() == right).then_some(1.0),
        ..SimNodeConfig::new(n)
    })
    .unwrap();
    d.bus().record();
    let err = d.start_and_wait(Instant::ZERO).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("read-back differs"), "{text}");
    assert!(text.contains("refusing to drive"), "{text}");
    // The write went out (to both), the read-back came, and neither axis armed.
    let sdo = d.bus().take_log();
    assert!(
        sdo.iter().any(|(_, f)| f.id() & 0x1F == 0x004),
        "RxSdo sent"
    );
    assert!(
        sdo.iter().any(|(_, f)| f.id() & 0x1F == 0x005),
        "TxSdo answered"
    );
    assert_eq!(d.pair.right.watchdog(), Some(Duration::from_secs(1)));
    assert_nothing_armed(&mut d, "read-back");
}

/// The drives are not the same build: the right one is an ODrive Micro on the same firmware
/// (its ids name other properties), or it is silent. Neither drive gets an RxSdo: the
/// writes wait for both version answers, and both must be the ids' own build.
#[test]
fn a_drive_of_another_build_or_a_silent_one_means_no_write_to_either() {
    let micro = kprl_drivers::odrive::endpoints::lookup([6, 2, 0], [0, 6, 10]).unwrap();
    for case in ["micro", "silent"] {
        let cfg = OdriveConfig {
            drive_watchdog: DriveWatchdogSetup::Configure {
                timeout: Duration::from_millis(250),
                endpoints: sim_ids(),
            },
            ..OdriveConfig::default()
        };
        let mut d = SimCanDrive::with(cfg, InProcConfig::default(), |n| SimNodeConfig {
            watchdog_timeout: None,
            firmware: if case == "micro" && n.get() == 1 {
                SimFirmware::known(micro)
            } else {
                SimFirmware::S1_0_6_10
            },
            ..SimNodeConfig::new(n)
        })
        .unwrap();
        if case == "silent" {
            d.pair.right.set_offline(true);
        }
        d.bus().record();
        let err = d.start_and_wait(Instant::ZERO).unwrap_err().to_string();
        assert!(err.contains("refusing to drive"), "{case}: {err}");
        if case == "micro" {
            assert!(
                err.contains("board") && err.contains("nothing was written"),
                "{err}"
            );
        } else {
            assert!(err.contains("no Get_Version answer"), "{err}");
        }
        let writes = sdo_writes(&mut d);
        assert_eq!(writes, 0, "{case}: an RxSdo went out");
        for n in [&d.pair.left, &d.pair.right] {
            assert_eq!(n.axis_state(), axis_state::IDLE, "{case}: never armed");
            assert_eq!(n.watchdog(), None, "{case}: watchdog untouched");
        }
    }
}

#[test]
fn v05_cannot_be_configured_over_can() {
    let cfg = OdriveConfig {
        protocol: ProtocolVersion::V0_5,
        drive_watchdog: DriveWatchdogSetup::Configure {
            timeout: Duration::from_millis(250),
            endpoints: sim_ids(),
        },
        ..OdriveConfig::default()
    };
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("v0.5") && e.contains("USB"), "{e}");
}

/// Drives forward until both wheels are near full speed; returns the time.
fn drive_to_speed(d: &mut SimCanDrive, mut t: Instant) -> Instant {
    d.base.execute(Action::Forward).unwrap();
    for _ in 0..2000 {
        t = t + MS;
        d.poll_motion(t).unwrap();
        if d.pair.left.vel_rev_s() > 0.9 && d.pair.right.vel_rev_s().abs() > 0.9 {
            return t;
        }
    }
    panic!("never reached speed");
}

#[test]
fn braking_shutdown_idles_only_after_the_wheels_stopped_and_stops_sooner_than_coasting() {
    // Braking: zero velocity, IDLE once stopped.
    let mut d = SimCanDrive::new(OdriveConfig::default()).unwrap();
    let t = d.start_and_wait(Instant::ZERO).unwrap();
    let t = drive_to_speed(&mut d, t);
    let (v0, p0) = (d.pair.left.vel_rev_s(), d.pair.left.pos_rev());
    let took = d.shutdown_braking().unwrap();
    assert_eq!(d.pair.left.axis_state(), axis_state::IDLE);
    let braked = d.pair.left.pos_rev() - p0;
    // Step on to be sure nothing moves after IDLE.
    let t2 = d.now() + Duration::from_millis(500);
    d.advance_to(t2);
    assert_eq!(d.pair.left.vel_rev_s(), 0.0);
    let braked_total = d.pair.left.pos_rev() - p0;
    assert!(
        (braked_total - braked).abs() < 1e-3,
        "the wheel was still turning at IDLE: {braked} then {braked_total}"
    );
    // v²/2a on the 20 turns/s² ramp, plus up to one encoder period at speed.
    let ramp = v0 * v0 / (2.0 * 20.0);
    assert!(
        braked_total <= ramp + v0 * 0.012,
        "{braked_total} vs {ramp}"
    );
    assert!(took <= Duration::from_millis(150), "{took:?}");
    eprintln!(
        "braking: {v0:.3} turns/s -> 0 in {took:?}, {braked_total:.4} turns (ramp {ramp:.4})"
    );
    let _ = t;

    // IDLE at once: the wheel coasts (2 turns/s² friction) much further.
    let mut d = SimCanDrive::new(OdriveConfig::default()).unwrap();
    let t = d.start_and_wait(Instant::ZERO).unwrap();
    let t = drive_to_speed(&mut d, t);
    let (v1, p1) = (d.pair.left.vel_rev_s(), d.pair.left.pos_rev());
    d.base.shutdown().unwrap();
    d.advance_to(t + Duration::from_secs(2));
    let coasted = d.pair.left.pos_rev() - p1;
    let coast = v1 * v1 / (2.0 * 2.0);
    assert!((coasted - coast).abs() < 0.05, "{coasted} vs {coast}");
    assert!(
        coasted > 5.0 * braked_total,
        "coast {coasted} vs brake {braked_total}"
    );
    eprintln!("IDLE at once: {v1:.3} turns/s coasts {coasted:.4} turns");
}

#[test]
fn an_axis_in_error_goes_idle_at_once_the_other_brakes_first() {
    let mut d = SimCanDrive::new(OdriveConfig::default()).unwrap();
    let t = d.start_and_wait(Instant::ZERO).unwrap();
    let mut t = drive_to_speed(&mut d, t);
    d.pair.right.inject_error(0x20);
    // Let the error heartbeat arrive (100 ms period).
    for _ in 0..120 {
        t = t + MS;
        d.advance_to(t);
        let _ = d.base.service(t);
    }
    d.bus().record();
    d.base.begin_shutdown(t).unwrap();
    // The right axis (in error) got IDLE in the same call; the left still brakes.
    let c = Codec::new(ProtocolVersion::V0_6);
    d.advance_to(t + MS);
    let log = d.bus().take_log();
    let idle_to = |node: u8| {
        log.iter().any(|(_, f)| {
            f.timestamp() > t
                && c.decode(f).ok()
                    == Some((
                        kprl_drivers::odrive::NodeId::new(node).unwrap(),
                        Msg::SetAxisState { state: 1 },
                    ))
        })
    };
    assert!(idle_to(1), "the axis in error is idled at once");
    assert!(!idle_to(0), "the healthy axis brakes first");
}

#[test]
fn one_axis_losing_torque_stops_both_before_its_next_heartbeat() {
    // Heartbeats once a second: whatever stops the base here, it is not a heartbeat.
    let cfg = OdriveConfig {
        heartbeat_timeout: Duration::from_secs(3),
        startup_timeout: Duration::from_secs(3),
        ..OdriveConfig::default()
    };
    let mut d = SimCanDrive::with(cfg, InProcConfig::default(), |n| SimNodeConfig {
        heartbeat_period: Duration::from_secs(1),
        ..SimNodeConfig::new(n)
    })
    .unwrap();
    let t = d.start_and_wait(Instant::ZERO).unwrap();
    let mut t = drive_to_speed(&mut d, t);
    // The right drive disarms without a word until its next heartbeat.
    let hb_due = t + Duration::from_millis(1000);
    d.pair.right.inject_error(0x20);
    let injected = t;
    let err = loop {
        t = t + Duration::from_millis(5);
        match d.poll_motion(t) {
            Ok(None) => assert!(t < hb_due + Duration::from_millis(200), "never detected"),
            Ok(Some(_)) => panic!("the motion finished on one wheel"),
            Err(e) => break e,
        }
    };
    let dt = t.saturating_since(injected);
    eprintln!("one axis lost torque: detected {dt:?} after, as {err}");
    match err {
        HalError::DriveFault { what, .. } => {
            assert!(
                what.contains("right axis") && what.contains("contradict"),
                "{what}"
            )
        }
        other => panic!("{other:?}"),
    }
    // Detected from the estimates (a little over 3 x 10 ms), long before the heartbeat.
    assert!(dt <= Duration::from_millis(60), "{dt:?}");
    // Both axes got zero velocity.
    d.advance_to(t + MS);
    assert_eq!(d.pair.left.input_vel(), 0.0);
}
