//! A differential-drive base on two ODrive axes over CAN Simple: [`OdriveBase`].
//!
//! Lifecycle: [`OdriveBase::new`] validates the config (no I/O); [`OdriveBase::start`] sends
//! Clear_Errors, Set_Axis_State(CLOSED_LOOP) and Set_Controller_Mode(VELOCITY, VEL_RAMP) to
//! both axes; the base becomes ready once both heartbeats report closed loop and encoder
//! estimates have arrived ([`OdriveBase::service`] or `poll_motion` process the bus).
//! [`OdriveBase::shutdown`] stops and puts both axes in IDLE; dropping the base does the same
//! on a best-effort basis (a drop guard for panics).
//!
//! A discrete action becomes a wheel-arc target (forward 0.25 m on both wheels; a 10° turn is
//! ±(b/2)·θ). `poll_motion(now)` streams Set_Input_Vel at `command_period`, with a speed that
//! decelerates into the target (`v = min(v_max, sqrt(2·a·remaining))`), and closes on the
//! drives' cyclic encoder estimates.
//!
//! Safety layers handled here, each tested:
//! - **fault → stop first**: on any fault (axis error bits, lost heartbeat, stale encoders,
//!   bus-off) the base drops its own unsent frames and sends zero velocity to both axes before
//!   anything else; if that cannot be sent (bus-off, queue full), the stop stays pending and
//!   is the first thing sent when the bus takes frames again;
//! - **host command watchdog** ([`CommandWatchdog`]): if `poll_motion` is not called for
//!   `command_timeout` during a motion, the next call stops instead of resuming the motion;
//! - the **drive-side watchdog** lives in the ODrive (`enable_watchdog`,
//!   `watchdog_timeout`: written over RxSdo and read back at start-up on v0.6,
//!   [`DriveWatchdogSetup::Configure`]; configured over USB on v0.5, whose CAN Simple cannot
//!   set it): it stops the wheels when the loop stalls entirely. Only the control loop talks to the nodes through this type, so a
//!   stalled loop really does go silent.
//!
//! No allocation and no strings on the hot path (`execute`, `poll_motion`, `stop`): errors are
//! `HalError` values with static text.

use super::protocol::{
    axis_state, control_mode, input_mode, sdo, Codec, Heartbeat, Msg, NodeId, ProtocolVersion,
};
use super::DriveGeometry;
use crate::can::{BusState, CanBus, CanError};
use crate::stall_guard::GuardLink;
use crate::watchdog::{CommandWatchdog, WatchdogState};
use core::time::Duration;
use runtime::hal::{Clock, DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Instant, MotionReport};

/// Configuration of an [`OdriveBase`].
///
/// # Config
/// - `left_node`, `right_node`: CAN Simple node ids (0..=63), must differ.
/// - `geometry`: wheel radius, track width, which side is mounted mirrored.
/// - `max_wheel_speed_mps`: cap on each wheel's commanded ground speed.
/// - `decel_mps2`: deceleration of the host profile into the target.
/// - `min_wheel_speed_mps`: floor while outside the tolerance, so the end is not a crawl.
/// - `arrive_tolerance_m`: a wheel within this of its target arc is done.
/// - `settle_speed_mps`: a motion finishes once both wheels are slower than this.
/// - `protocol`: firmware generation (v0.6 default).
/// - `command_period`: Set_Input_Vel streaming period (also the idle keep-alive period).
/// - `heartbeat_timeout`: no heartbeat from an axis for this long is a fault.
/// - `encoder_timeout`: during a motion, encoder estimates older than this are a fault.
/// - `command_timeout`: host command watchdog (no `poll_motion` for this long mid-motion).
/// - `startup_timeout`: with [`DriveWatchdogSetup::Configure`], both drives' version answers
///   and watchdog read-backs must arrive within this after `start`; then both axes must
///   reach closed loop within this.
/// - `motion_timeout`: what `DriveBase::motion_timeout` reports to the loop.
/// - `drive_watchdog`: whether `start` writes the drives' own watchdog over RxSdo and reads
///   it back before arming ([`DriveWatchdogSetup`]).
/// - `stop_settle_timeout`: the bounded wait of a braking shutdown: IDLE (which disarms, so
///   the wheel would coast) follows the zero-velocity stop once the encoder estimates say the
///   wheel stopped, and at the latest after this.
/// - `stopped_speed_mps`: a wheel slower than this counts as stopped.
/// - `flush_link_on_bus_off`: on bus-off, take the link down and up ([`CanBus::flush_link`])
///   before the stop, so frames queued before the fault (in the kernel, where
///   `discard_pending_tx` cannot reach) are dropped and the stop is the first thing on the
///   wire. Refused (no `CAP_NET_ADMIN`): counted, and the stop waits for the kernel's
///   `restart-ms` behind whatever the kernel still holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdriveConfig {
    pub left_node: u8,
    pub right_node: u8,
    pub geometry: DriveGeometry,
    pub max_wheel_speed_mps: f64,
    pub decel_mps2: f64,
    pub min_wheel_speed_mps: f64,
    pub arrive_tolerance_m: f64,
    pub settle_speed_mps: f64,
    pub protocol: ProtocolVersion,
    pub command_period: Duration,
    pub heartbeat_timeout: Duration,
    pub encoder_timeout: Duration,
    pub command_timeout: Duration,
    pub startup_timeout: Duration,
    pub motion_timeout: Duration,
    pub drive_watchdog: DriveWatchdogSetup,
    pub stop_settle_timeout: Duration,
    pub stopped_speed_mps: f64,
    pub flush_link_on_bus_off: bool,
}

/// Endpoint ids of the two watchdog properties, with the firmware version (and board) they
/// belong to: ids differ between firmware versions and boards (take them from that
/// version's `flat_endpoints.json`, or [`super::endpoints::KNOWN_FIRMWARE`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WatchdogEndpoints {
    /// `(major, minor, revision)`; start-up refuses a drive reporting another version.
    pub firmware: [u8; 3],
    /// Get_Version's `(hw_major, hw_minor, hw_variant)` the ids belong to; start-up refuses
    /// a drive reporting another board. `None`: not checked (ids given without a board).
    pub hardware: Option<[u8; 3]>,
    /// `axis0.config.watchdog_timeout` (f32 seconds).
    pub watchdog_timeout: u16,
    /// `axis0.config.enable_watchdog` (bool).
    pub enable_watchdog: u16,
}

/// What [`OdriveBase::start`] does about the drives' own watchdog.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveWatchdogSetup {
    /// Nothing: the caller vouches that it was configured beforehand (v0.5 firmware, whose
    /// CAN Simple cannot write settings, configured over USB), or a test does not need it.
    Unmanaged,
    /// v0.6: ask each drive's version (Get_Version); once both answer with the endpoints'
    /// firmware (and board), write `watchdog_timeout` and `enable_watchdog = true` over
    /// RxSdo, read both back over TxSdo, and arm only when both read-backs match. A drive
    /// answering another version gets no write; start-up fails (refuses to drive).
    Configure {
        timeout: Duration,
        endpoints: WatchdogEndpoints,
    },
}

impl Default for OdriveConfig {
    fn default() -> Self {
        OdriveConfig {
            left_node: 0,
            right_node: 1,
            geometry: DriveGeometry::default(),
            max_wheel_speed_mps: 0.3,
            decel_mps2: 0.5,
            min_wheel_speed_mps: 0.02,
            arrive_tolerance_m: 0.001,
            settle_speed_mps: 0.05,
            protocol: ProtocolVersion::V0_6,
            command_period: Duration::from_millis(10),
            // Three ODrive default heartbeat periods (100 ms) plus slack.
            heartbeat_timeout: Duration::from_millis(350),
            // Five ODrive default encoder message periods (10 ms).
            encoder_timeout: Duration::from_millis(50),
            // As ros2_control's diff_drive and LeRobot's mobile base.
            command_timeout: Duration::from_millis(500),
            startup_timeout: Duration::from_secs(1),
            motion_timeout: Duration::from_secs(5),
            drive_watchdog: DriveWatchdogSetup::Unmanaged,
            // Braking from the 0.5 m/s speed limit (1.6 turns/s on a 5 cm wheel) on the
            // drive's velocity ramp takes 80 ms at the simulator's 20 turns/s²; 500 ms still
            // covers a ramp as slow as 3.2 turns/s² plus an encoder message, and is as long
            // as the host command watchdog: longer would leave an armed drive waiting on a
            // wheel that something else holds.
            stop_settle_timeout: Duration::from_millis(500),
            stopped_speed_mps: 0.01,
            flush_link_on_bus_off: true,
        }
    }
}

/// A config value that cannot work. Set-up only.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("odrive config: {field} = {value} is out of range ({why})")]
    OutOfRange {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error(
        "odrive config: left_node and right_node are both {0}; each axis needs its own node id"
    )]
    SameNode(u8),
}

impl OdriveConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |field: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::OutOfRange {
                    field,
                    value: v,
                    why: "must be finite and > 0",
                })
            }
        };
        for (field, n) in [
            ("left_node", self.left_node),
            ("right_node", self.right_node),
        ] {
            if NodeId::new(n).is_none() {
                return Err(ConfigError::OutOfRange {
                    field,
                    value: n as f64,
                    why: "CAN Simple node ids are 0..=63",
                });
            }
        }
        if self.left_node == self.right_node {
            return Err(ConfigError::SameNode(self.left_node));
        }
        pos("geometry.wheel_radius_m", self.geometry.wheel_radius_m)?;
        pos("geometry.track_width_m", self.geometry.track_width_m)?;
        pos("max_wheel_speed_mps", self.max_wheel_speed_mps)?;
        pos("decel_mps2", self.decel_mps2)?;
        pos("arrive_tolerance_m", self.arrive_tolerance_m)?;
        pos("settle_speed_mps", self.settle_speed_mps)?;
        if !(self.min_wheel_speed_mps.is_finite()
            && self.min_wheel_speed_mps >= 0.0
            && self.min_wheel_speed_mps <= self.max_wheel_speed_mps)
        {
            return Err(ConfigError::OutOfRange {
                field: "min_wheel_speed_mps",
                value: self.min_wheel_speed_mps,
                why: "must be in 0..=max_wheel_speed_mps",
            });
        }
        for (field, d) in [
            ("command_period", self.command_period),
            ("heartbeat_timeout", self.heartbeat_timeout),
            ("encoder_timeout", self.encoder_timeout),
            ("command_timeout", self.command_timeout),
            ("startup_timeout", self.startup_timeout),
            ("motion_timeout", self.motion_timeout),
        ] {
            if d.is_zero() {
                return Err(ConfigError::OutOfRange {
                    field,
                    value: 0.0,
                    why: "must be > 0",
                });
            }
        }
        if let DriveWatchdogSetup::Configure { timeout, .. } = self.drive_watchdog {
            if self.protocol == ProtocolVersion::V0_5 {
                return Err(ConfigError::OutOfRange {
                    field: "drive_watchdog",
                    value: timeout.as_secs_f64(),
                    why: "v0.5 CAN Simple has no RxSdo: configure the watchdog over USB and use Unmanaged",
                });
            }
            if timeout.is_zero() {
                return Err(ConfigError::OutOfRange {
                    field: "drive_watchdog.timeout",
                    value: 0.0,
                    why: "must be > 0",
                });
            }
        }
        if self.stop_settle_timeout.is_zero() {
            return Err(ConfigError::OutOfRange {
                field: "stop_settle_timeout",
                value: 0.0,
                why: "must be > 0",
            });
        }
        pos("stopped_speed_mps", self.stopped_speed_mps)?;
        if self.command_timeout <= self.command_period {
            return Err(ConfigError::OutOfRange {
                field: "command_timeout",
                value: self.command_timeout.as_secs_f64(),
                why: "must be longer than command_period",
            });
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
struct Axis {
    node: NodeId,
    /// Static names for HalError: these are what an operator reads in the fault message.
    name: &'static str,
    hb_name: &'static str,
    enc_name: &'static str,
    last_hb: Option<Instant>,
    hb: Heartbeat,
    contra_name: &'static str,
    last_enc: Option<Instant>,
    pos_rev: f64,
    vel_rev_s: f64,
    /// The velocity setpoint last sent, turns/s.
    setpoint: f64,
    /// Consecutive encoder estimates that contradict the setpoint (see `note_estimate`).
    against: u8,
    /// Configuring: firmware and board answered, watchdog read-backs (raw TxSdo values).
    fw: Option<[u8; 3]>,
    hw: Option<[u8; 3]>,
    rb_timeout: Option<u32>,
    rb_enable: Option<u32>,
    /// Shutdown: IDLE was sent to this axis.
    idle_sent: bool,
    /// Time of the first encoder estimate after the shutdown's stop.
    enc_since_stop: bool,
}

/// Estimates in a row that say the wheel moves *away* from its setpoint: under closed-loop
/// velocity control on a ramp the velocity only ever heads towards the setpoint, so a wheel
/// that does otherwise has lost torque (disarmed, unpowered, coasting) or is driven by
/// something else, while the drive's heartbeat may still be up to a period away. 3 x 10 ms.
const CONTRADICTIONS: u8 = 3;
/// How far from its setpoint the wheel must be, turns/s, to count.
const TRACK_TOL_REV_S: f64 = 0.02;
/// How much the wheel must move away between two estimates, turns/s (coasting at 2
/// turns/s² moves it 0.02 per 10 ms message).
const AWAY_REV_S: f64 = 0.005;

impl Axis {
    fn new(node: NodeId, left: bool) -> Self {
        Axis {
            node,
            name: if left { "left axis" } else { "right axis" },
            hb_name: if left {
                "left axis heartbeat"
            } else {
                "right axis heartbeat"
            },
            enc_name: if left {
                "left axis encoder estimates"
            } else {
                "right axis encoder estimates"
            },
            last_hb: None,
            hb: Heartbeat::default(),
            contra_name: if left {
                "left axis (encoder estimates contradict the setpoint: the wheel moves away from it)"
            } else {
                "right axis (encoder estimates contradict the setpoint: the wheel moves away from it)"
            },
            last_enc: None,
            pos_rev: 0.0,
            vel_rev_s: 0.0,
            setpoint: 0.0,
            against: 0,
            fw: None,
            hw: None,
            rb_timeout: None,
            rb_enable: None,
            idle_sent: false,
            enc_since_stop: false,
        }
    }

    /// A fresh estimate `v` (the previous one is still in `vel_rev_s`).
    fn note_estimate(&mut self, v: f64, moving: bool) {
        let err = self.setpoint - v;
        let dv = v - self.vel_rev_s;
        let away = err.abs() > TRACK_TOL_REV_S && dv * err.signum() < -AWAY_REV_S;
        if moving && self.setpoint != 0.0 && away {
            self.against = self.against.saturating_add(1);
        } else {
            self.against = 0;
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// `start` not called, or after `shutdown`.
    Off,
    /// v0.6 with [`DriveWatchdogSetup::Configure`]: version asked; once both drives answer
    /// the expected version the watchdog is written (`written`), then the read-backs are
    /// awaited before arming.
    Configuring {
        since: Instant,
        written: bool,
    },
    Starting {
        since: Instant,
    },
    Ready,
    /// Braking shutdown: zero velocity sent at `since`; IDLE per axis once stopped.
    Stopping {
        since: Instant,
    },
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    start_m: (f64, f64),
    target_m: (f64, f64),
    /// The first poll after `execute` arms the host watchdog (execute has no clock).
    armed: bool,
}

/// Counters for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BaseCounters {
    pub setpoints_sent: u64,
    pub stops_sent: u64,
    pub decode_errors: u64,
    pub faults: u64,
    pub watchdog_expirations: u64,
    pub would_block: u64,
    /// Bus-offs answered by taking the link down and up (stale queued frames dropped).
    pub link_flushes: u64,
    /// Link flushes the transport refused or failed (e.g. no `CAP_NET_ADMIN`).
    pub link_flush_failures: u64,
}

/// The CAN drive base. See the module docs.
pub struct OdriveBase<B: CanBus> {
    bus: B,
    cfg: OdriveConfig,
    codec: Codec,
    left: Axis,
    right: Axis,
    phase: Phase,
    motion: Option<Motion>,
    next_send: Instant,
    now: Instant,
    fault: Option<HalError>,
    stop_pending: bool,
    /// The last setpoint pair queued was zero (a finished motion must leave the wheels on 0).
    last_pair_zero: bool,
    /// Nothing was queued after the last stop (the drop guard then need not send another,
    /// which would discard this one from the queue).
    stop_is_last: bool,
    watchdog: CommandWatchdog,
    counters: BaseCounters,
    /// A link flush was tried since the last start (see `flush_link_after_bus_off`).
    link_flush_tried: bool,
    guard: Option<GuardLink>,
    /// The drive watchdog as read back from both drives (set once verified).
    verified_watchdog: Option<Duration>,
    /// A braking shutdown's wait runs on this clock when the base is dropped (panic).
    drop_clock: Option<Box<dyn Clock + Send>>,
    /// Preflight: configure and verify the drive watchdog, then stay off (never arm).
    preflight_only: bool,
}

/// Frames drained per call at most, so a flooded bus cannot stall the loop.
const MAX_RX_PER_POLL: usize = 256;

impl<B: CanBus> OdriveBase<B> {
    /// Validates `cfg` and wraps `bus`. Sends nothing: call [`OdriveBase::start`].
    pub fn new(bus: B, cfg: OdriveConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let l = NodeId::new(cfg.left_node).expect("validated");
        let r = NodeId::new(cfg.right_node).expect("validated");
        Ok(OdriveBase {
            bus,
            codec: Codec::new(cfg.protocol),
            left: Axis::new(l, true),
            right: Axis::new(r, false),
            phase: Phase::Off,
            motion: None,
            next_send: Instant::ZERO,
            now: Instant::ZERO,
            fault: None,
            stop_pending: false,
            last_pair_zero: true,
            stop_is_last: false,
            watchdog: CommandWatchdog::new(cfg.command_timeout),
            counters: BaseCounters::default(),
            link_flush_tried: false,
            guard: None,
            verified_watchdog: None,
            drop_clock: None,
            preflight_only: false,
            cfg,
        })
    }

    /// Connects the loop-stall guard ([`crate::stall_guard`]): every call from the loop
    /// feeds it, and a stop it had to send is reported as a fault at the next call.
    pub fn set_stall_guard(&mut self, link: GuardLink) {
        self.guard = Some(link);
    }

    /// With a clock, dropping a started base (e.g. while unwinding from a panic) brakes
    /// before IDLE ([`OdriveBase::shutdown_with`]) instead of sending IDLE at once.
    pub fn set_drop_clock(&mut self, clock: Box<dyn Clock + Send>) {
        self.drop_clock = Some(clock);
    }

    /// The drive-side watchdog timeout both drives read back at start-up, once verified.
    pub fn verified_watchdog(&self) -> Option<Duration> {
        self.verified_watchdog
    }

    /// Firmware versions (left, right) the drives reported at start-up (v0.6, when asked).
    pub fn firmware_versions(&self) -> (Option<[u8; 3]>, Option<[u8; 3]>) {
        (self.left.fw, self.right.fw)
    }

    /// Preflight (`kprl-run --check`): with [`DriveWatchdogSetup::Configure`], asks both
    /// drives' firmware version and writes and reads back their watchdog exactly as
    /// [`OdriveBase::start`] does, but never arms the axes: nothing can move. Poll
    /// [`OdriveBase::service`] until [`OdriveBase::preflight_done`] or an error. With
    /// [`DriveWatchdogSetup::Unmanaged`] it only listens (heartbeats).
    pub fn start_preflight(&mut self, now: Instant) -> Result<(), HalError> {
        self.preflight_only = true;
        if matches!(
            self.cfg.drive_watchdog,
            DriveWatchdogSetup::Configure { .. }
        ) {
            self.start(now)
        } else {
            self.now = now;
            Ok(())
        }
    }

    /// Preflight: whether both drives answered everything asked (heartbeats from both; with
    /// a managed watchdog also the version and both read-backs, verified).
    pub fn preflight_done(&self) -> bool {
        let hb = self.left.last_hb.is_some() && self.right.last_hb.is_some();
        match self.cfg.drive_watchdog {
            DriveWatchdogSetup::Unmanaged => hb,
            DriveWatchdogSetup::Configure { .. } => hb && self.verified_watchdog.is_some(),
        }
    }

    /// Latest heartbeats (left, right), `None` for an axis that sent none yet.
    pub fn heartbeats_seen(&self) -> (Option<Heartbeat>, Option<Heartbeat>) {
        (
            self.left.last_hb.map(|_| self.left.hb),
            self.right.last_hb.map(|_| self.right.hb),
        )
    }

    /// Latest encoder velocities (left, right), turns/s.
    pub fn encoder_velocities(&self) -> (f64, f64) {
        (self.left.vel_rev_s, self.right.vel_rev_s)
    }

    fn feed_guard(&mut self) -> Result<(), HalError> {
        if let Some(g) = &self.guard {
            g.feed(!self.last_pair_zero);
            if g.take_trip() {
                return Err(self.fault_now(HalError::Timeout {
                    what: "control loop (stalled: the stall guard thread sent the stop)",
                }));
            }
        }
        Ok(())
    }

    pub fn config(&self) -> &OdriveConfig {
        &self.cfg
    }
    pub fn bus(&self) -> &B {
        &self.bus
    }
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }
    pub fn counters(&self) -> BaseCounters {
        self.counters
    }
    /// Both axes in closed loop with encoder estimates, and no fault latched.
    pub fn is_ready(&self) -> bool {
        self.phase == Phase::Ready && self.fault.is_none()
    }
    /// `start` was called and the axes have not been shut down (IDLE) since.
    pub fn is_started(&self) -> bool {
        self.phase != Phase::Off
    }
    /// The latched fault, if any (cleared by [`OdriveBase::recover`]).
    pub fn fault(&self) -> Option<HalError> {
        self.fault
    }
    /// Latest encoder positions (left, right) in turns.
    pub fn encoder_turns(&self) -> (f64, f64) {
        (self.left.pos_rev, self.right.pos_rev)
    }
    /// Latest heartbeats (left, right).
    pub fn heartbeats(&self) -> (Heartbeat, Heartbeat) {
        (self.left.hb, self.right.hb)
    }

    fn send(&mut self, node: NodeId, msg: Msg) -> Result<(), CanError> {
        let f = self.codec.encode(node, &msg);
        let r = self.bus.try_send(&f);
        if r == Err(CanError::WouldBlock) {
            self.counters.would_block += 1;
        }
        r
    }

    fn send_both(&mut self, f: impl Fn(&Self) -> (Msg, Msg)) -> Result<(), CanError> {
        let (ml, mr) = f(self);
        let (l, r) = (self.left.node, self.right.node);
        self.send(l, ml)?;
        self.send(r, mr)
    }

    /// Sends the start-up sequence to both axes. Ready once both report closed loop. With
    /// [`DriveWatchdogSetup::Configure`] the drives' watchdog is written and read back first,
    /// and the axes are armed only after both read-backs match.
    pub fn start(&mut self, now: Instant) -> Result<(), HalError> {
        self.now = now;
        self.flush_pending_stop()?;
        self.link_flush_tried = false;
        self.left.idle_sent = false;
        self.right.idle_sent = false;
        if let DriveWatchdogSetup::Configure { .. } = self.cfg.drive_watchdog {
            // Verified at every start, a `recover` or a start after a shutdown included: a
            // drive that rebooted (a brown-out) has lost a watchdog written over RxSdo and
            // not saved.
            self.verified_watchdog = None;
            for a in [&mut self.left, &mut self.right] {
                a.fw = None;
                a.hw = None;
                a.rb_timeout = None;
                a.rb_enable = None;
            }
            // Only the version request now: the writes wait for both answers
            // (`check_health`), so a drive of another version or board is never written.
            for node in [self.left.node, self.right.node] {
                self.send(
                    node,
                    Msg::Request {
                        cmd: super::protocol::cmd::GET_VERSION,
                    },
                )?;
            }
            self.phase = Phase::Configuring {
                since: now,
                written: false,
            };
            self.next_send = now + self.cfg.command_period;
            return Ok(());
        }
        self.send_start(now)
    }

    /// Writes the watchdog to both drives over RxSdo and asks both values back.
    fn send_watchdog(
        &mut self,
        timeout: Duration,
        endpoints: WatchdogEndpoints,
    ) -> Result<(), CanError> {
        let t = timeout.as_secs_f32().to_bits();
        for node in [self.left.node, self.right.node] {
            for (endpoint, value) in [
                (endpoints.watchdog_timeout, t),
                (endpoints.enable_watchdog, 1),
            ] {
                self.send(
                    node,
                    Msg::RxSdo {
                        opcode: sdo::WRITE,
                        endpoint,
                        value,
                    },
                )?;
            }
            for endpoint in [endpoints.watchdog_timeout, endpoints.enable_watchdog] {
                self.send(
                    node,
                    Msg::RxSdo {
                        opcode: sdo::READ,
                        endpoint,
                        value: 0,
                    },
                )?;
            }
        }
        Ok(())
    }

    fn send_start(&mut self, now: Instant) -> Result<(), HalError> {
        for node in [self.left.node, self.right.node] {
            self.send(node, Msg::ClearErrors { identify: false })?;
            self.send(
                node,
                Msg::SetAxisState {
                    state: axis_state::CLOSED_LOOP_CONTROL as u32,
                },
            )?;
            self.send(
                node,
                Msg::SetControllerMode {
                    control_mode: control_mode::VELOCITY,
                    input_mode: input_mode::VEL_RAMP,
                },
            )?;
        }
        // Old heartbeats (e.g. with a cleared error) must not count towards readiness.
        self.left.last_hb = None;
        self.right.last_hb = None;
        self.phase = Phase::Starting { since: now };
        self.next_send = now + self.cfg.command_period;
        Ok(())
    }

    /// Clears a latched fault and runs the start-up sequence again (the axes re-arm once
    /// the cause is gone). Refused while the bus is bus-off.
    pub fn recover(&mut self, now: Instant) -> Result<(), HalError> {
        if self.bus.state() == BusState::BusOff {
            return Err(CanError::BusOff.into());
        }
        self.fault = None;
        self.motion = None;
        self.watchdog.disarm();
        self.start(now)
    }

    /// Braking shutdown, first half: zero velocity to both axes now. IDLE follows per axis
    /// in [`OdriveBase::poll_shutdown`] once that wheel has stopped (IDLE disarms: a moving
    /// wheel would coast instead of braking on the drive's velocity ramp); an axis in error
    /// or out of closed loop gets IDLE at once.
    pub fn begin_shutdown(&mut self, now: Instant) -> Result<(), HalError> {
        self.now = self.now.max(now);
        if self.phase == Phase::Off {
            return Ok(());
        }
        self.motion = None;
        self.watchdog.disarm();
        for a in [&mut self.left, &mut self.right] {
            a.idle_sent = false;
            a.enc_since_stop = false;
        }
        self.phase = Phase::Stopping { since: self.now };
        self.next_send = self.now + self.cfg.command_period;
        let r = self.send_stop();
        let _ = self.poll_shutdown(self.now);
        r.map_err(HalError::from)
    }

    /// Braking shutdown, second half: services the bus at `now`, keeps zero velocity on the
    /// axes still braking (every command period), and sends IDLE to each axis whose wheel
    /// is below `stopped_speed_mps` on an estimate received after the stop, that is in error
    /// or out of closed loop, or when `stop_settle_timeout` has passed. `Ok(true)` once both
    /// axes got IDLE (the base is then off).
    pub fn poll_shutdown(&mut self, now: Instant) -> Result<bool, HalError> {
        self.now = self.now.max(now);
        let Phase::Stopping { since } = self.phase else {
            return Ok(self.phase == Phase::Off);
        };
        let _ = self.drain();
        if self.stop_pending && self.bus.state() != BusState::BusOff {
            let _ = self.send_stop();
        }
        let late = self.now.saturating_since(since) >= self.cfg.stop_settle_timeout;
        let g = self.cfg.geometry;
        let stopped_rev_s = g.left_mps_to_turns(self.cfg.stopped_speed_mps).abs();
        let mut result = Ok(());
        for left in [true, false] {
            let a = if left { self.left } else { self.right };
            if a.idle_sent {
                continue;
            }
            let in_error =
                a.hb.axis_error != 0 || a.hb.axis_state != axis_state::CLOSED_LOOP_CONTROL;
            let stopped = a.enc_since_stop && a.vel_rev_s.abs() < stopped_rev_s;
            if in_error || stopped || late {
                let idle = Msg::SetAxisState {
                    state: axis_state::IDLE as u32,
                };
                match self.send(a.node, idle) {
                    Ok(()) => {
                        if left {
                            self.left.idle_sent = true;
                        } else {
                            self.right.idle_sent = true;
                        }
                    }
                    Err(e) => result = Err(HalError::from(e)),
                }
            }
        }
        if self.left.idle_sent && self.right.idle_sent {
            self.phase = Phase::Off;
            self.stop_is_last = true;
            result?;
            return Ok(true);
        }
        if self.now >= self.next_send {
            // Keep the braking axes on zero (and their watchdog fed while they brake).
            self.next_send = self.now + self.cfg.command_period;
            let zero = Msg::SetInputVel {
                vel_rev_s: 0.0,
                torque_ff_nm: 0.0,
            };
            for a in [self.left, self.right] {
                if !a.idle_sent {
                    let _ = self.send(a.node, zero);
                }
            }
        }
        result.map(|_| false)
    }

    /// A braking shutdown on `clock`: [`OdriveBase::begin_shutdown`], then
    /// [`OdriveBase::poll_shutdown`] every 2 ms until both axes are IDLE (bounded by
    /// `stop_settle_timeout` plus one command period). Returns how long it took.
    pub fn shutdown_with(&mut self, clock: &dyn Clock) -> Result<Duration, HalError> {
        let t0 = clock.now();
        self.begin_shutdown(t0)?;
        let bound = self.cfg.stop_settle_timeout + self.cfg.command_period * 2;
        loop {
            let now = clock.now();
            if self.poll_shutdown(now)? {
                return Ok(now.saturating_since(t0));
            }
            if now.saturating_since(t0) > bound {
                // IDLE could not be sent (queue full, bus-off): leave it to the drive watchdog.
                self.phase = Phase::Off;
                return Err(HalError::Timeout {
                    what: "braking shutdown (IDLE not sent within stop_settle_timeout)",
                });
            }
            clock.sleep_until(now + Duration::from_millis(2), Duration::ZERO);
        }
    }

    /// Stops and puts both axes in IDLE at once (no braking wait: a wheel still turning
    /// coasts). Prefer [`OdriveBase::shutdown_with`].
    pub fn shutdown(&mut self) -> Result<(), HalError> {
        let stop = self.stop();
        let idle = self.send_both(|_| {
            let m = Msg::SetAxisState {
                state: axis_state::IDLE as u32,
            };
            (m, m)
        });
        self.phase = Phase::Off;
        stop?;
        idle.map_err(HalError::from)
    }

    /// Sends zero velocity to both axes, after dropping our own unsent frames so nothing
    /// stale goes out after it. Leaves `stop_pending` set if it could not be sent.
    fn send_stop(&mut self) -> Result<(), CanError> {
        self.stop_pending = true;
        self.bus.discard_pending_tx();
        if self.bus.state() == BusState::BusOff {
            self.flush_link_after_bus_off();
        }
        let zero = Msg::SetInputVel {
            vel_rev_s: 0.0,
            torque_ff_nm: 0.0,
        };
        self.send_both(|_| (zero, zero))?;
        self.stop_pending = false;
        self.last_pair_zero = true;
        self.left.setpoint = 0.0;
        self.right.setpoint = 0.0;
        self.left.against = 0;
        self.right.against = 0;
        self.stop_is_last = true;
        self.counters.stops_sent += 1;
        Ok(())
    }

    /// On bus-off, once per start and if configured: link down and up, so the stop that
    /// follows is the first frame on the wire. Once is enough: after it only stops are queued.
    fn flush_link_after_bus_off(&mut self) {
        if !self.cfg.flush_link_on_bus_off || self.link_flush_tried {
            return;
        }
        self.link_flush_tried = true;
        match self.bus.flush_link() {
            Ok(_) => self.counters.link_flushes += 1,
            Err(_) => self.counters.link_flush_failures += 1,
        }
    }

    fn flush_pending_stop(&mut self) -> Result<(), HalError> {
        if self.stop_pending {
            self.send_stop()?;
        }
        Ok(())
    }

    /// Latches `err`, cancels the motion and sends the stop (or leaves it pending).
    fn fault_now(&mut self, err: HalError) -> HalError {
        if self.fault.is_none() {
            self.fault = Some(err);
            self.counters.faults += 1;
        }
        self.motion = None;
        self.watchdog.disarm();
        let _ = self.send_stop();
        self.fault.unwrap_or(err)
    }

    fn handle_frame(&mut self, f: &crate::can::CanFrame) {
        let (node, msg) = match self.codec.decode(f) {
            Ok(x) => x,
            Err(_) => {
                // Other devices' traffic on the bus is normal; only count it.
                self.counters.decode_errors += 1;
                return;
            }
        };
        let now = self.now;
        let axis = if node == self.left.node {
            &mut self.left
        } else if node == self.right.node {
            &mut self.right
        } else {
            return;
        };
        let moving = self.motion.is_some();
        let stopping = matches!(self.phase, Phase::Stopping { .. });
        match msg {
            Msg::Heartbeat(h) => {
                axis.hb = h;
                axis.last_hb = Some(now);
            }
            Msg::EncoderEstimates { pos_rev, vel_rev_s } => {
                if pos_rev.is_finite() && vel_rev_s.is_finite() {
                    axis.note_estimate(vel_rev_s as f64, moving);
                    axis.pos_rev = pos_rev as f64;
                    axis.vel_rev_s = vel_rev_s as f64;
                    axis.last_enc = Some(now);
                    if stopping {
                        axis.enc_since_stop = true;
                    }
                } else {
                    self.counters.decode_errors += 1;
                }
            }
            Msg::TxSdo { endpoint, value } => {
                if let DriveWatchdogSetup::Configure { endpoints, .. } = self.cfg.drive_watchdog {
                    if endpoint == endpoints.watchdog_timeout {
                        axis.rb_timeout = Some(value);
                    } else if endpoint == endpoints.enable_watchdog {
                        axis.rb_enable = Some(value);
                    }
                }
            }
            Msg::Version(v) => {
                axis.fw = Some(v.firmware());
                axis.hw = Some(v.hardware());
            }
            _ => {}
        }
    }

    /// Processes received frames and checks health at `now`: heartbeats, axis errors, bus
    /// state, start-up progress. Sends the pending stop first if one is owed, and a
    /// zero-velocity keep-alive when ready and idle. Returns the latched fault, if any.
    pub fn service(&mut self, now: Instant) -> Result<(), HalError> {
        self.now = self.now.max(now);
        if matches!(self.phase, Phase::Stopping { .. }) {
            self.poll_shutdown(now)?;
            return Ok(());
        }
        if self.fault.is_none() {
            self.feed_guard()?;
        }
        if let Some(f) = self.fault {
            // Still drain the bus so heartbeats stay current for `status`, and keep trying
            // to deliver an owed stop.
            let _ = self.drain();
            if self.stop_pending && self.bus.state() != BusState::BusOff {
                let _ = self.send_stop();
            }
            return Err(f);
        }
        if let Err(e) = self.flush_pending_stop() {
            return Err(self.fault_now(e));
        }
        if let Err(e) = self.drain() {
            return Err(self.fault_now(e.into()));
        }
        if self.bus.state() == BusState::BusOff {
            return Err(self.fault_now(CanError::BusOff.into()));
        }
        self.check_health()
    }

    fn drain(&mut self) -> Result<(), CanError> {
        for _ in 0..MAX_RX_PER_POLL {
            match self.bus.recv_timeout(Duration::ZERO)? {
                Some(f) => self.handle_frame(&f),
                None => break,
            }
        }
        Ok(())
    }

    fn check_health(&mut self) -> Result<(), HalError> {
        let now = self.now;
        match self.phase {
            Phase::Off | Phase::Stopping { .. } => Ok(()),
            Phase::Configuring { since, written } => {
                let DriveWatchdogSetup::Configure { timeout, endpoints } = self.cfg.drive_watchdog
                else {
                    return Ok(());
                };
                let want_t = timeout.as_secs_f32().to_bits();
                for a in [self.left, self.right] {
                    if a.fw.is_some_and(|v| v != endpoints.firmware) {
                        return Err(self.fault_now(HalError::Protocol(
                            "ODrive firmware version differs from can.firmware_version (the endpoint ids belong to another version; nothing was written); refusing to drive",
                        )));
                    }
                    if a.hw.is_some() && endpoints.hardware.is_some() && a.hw != endpoints.hardware
                    {
                        return Err(self.fault_now(HalError::Protocol(
                            "ODrive board (Get_Version hw_version) differs from can.hardware_version (the endpoint ids belong to another board; nothing was written); refusing to drive",
                        )));
                    }
                    if a.rb_timeout.is_some_and(|v| v != want_t)
                        || a.rb_enable.is_some_and(|v| v & 1 != 1)
                    {
                        return Err(self.fault_now(HalError::Protocol(
                            "ODrive watchdog read-back differs from what was written (wrong endpoint ids for this firmware?); refusing to drive",
                        )));
                    }
                }
                if !written {
                    if self.left.fw.is_some() && self.right.fw.is_some() {
                        // A full transmit queue part-way leaves nothing latched: the next
                        // call writes both drives again (writes are idempotent).
                        self.send_watchdog(timeout, endpoints)?;
                        // One timeout for the whole stage (version answers and read-backs), as
                        // `--check` waits for it.
                        self.phase = Phase::Configuring {
                            since,
                            written: true,
                        };
                    } else if now.saturating_since(since) > self.cfg.startup_timeout {
                        return Err(self.fault_now(HalError::Timeout {
                            what: "ODrive firmware version (no Get_Version answer: firmware before v0.6, or a drive missing); refusing to drive",
                        }));
                    }
                    return Ok(());
                }
                let done =
                    |a: &Axis| a.fw.is_some() && a.rb_timeout.is_some() && a.rb_enable.is_some();
                if done(&self.left) && done(&self.right) {
                    self.verified_watchdog = Some(timeout);
                    if self.preflight_only {
                        self.phase = Phase::Off;
                        return Ok(());
                    }
                    self.send_start(now)?;
                    Ok(())
                } else if now.saturating_since(since) > self.cfg.startup_timeout {
                    Err(self.fault_now(HalError::Timeout {
                        what: "ODrive watchdog read-back (no answer: wrong endpoint ids for this firmware, or firmware without RxSdo); refusing to drive",
                    }))
                } else {
                    Ok(())
                }
            }
            Phase::Starting { since } => {
                let closed = |a: &Axis| {
                    a.last_hb.is_some()
                        && a.hb.axis_state == axis_state::CLOSED_LOOP_CONTROL
                        && a.hb.axis_error == 0
                        && a.last_enc.is_some()
                };
                if closed(&self.left) && closed(&self.right) {
                    self.phase = Phase::Ready;
                    Ok(())
                } else if now.saturating_since(since) > self.cfg.startup_timeout {
                    let bits = self.left.hb.axis_error | self.right.hb.axis_error;
                    Err(self.fault_now(if bits != 0 {
                        HalError::DriveFault {
                            what: "ODrive start-up (axis error)",
                            bits,
                        }
                    } else {
                        HalError::Timeout {
                            what: "ODrive start-up (axes not in closed loop)",
                        }
                    }))
                } else {
                    Ok(())
                }
            }
            Phase::Ready => {
                for a in [self.left, self.right] {
                    let age = a.last_hb.map(|t| now.saturating_since(t));
                    if age.is_none_or(|d| d > self.cfg.heartbeat_timeout) {
                        return Err(self.fault_now(HalError::Timeout { what: a.hb_name }));
                    }
                    if a.hb.axis_error != 0 {
                        return Err(self.fault_now(HalError::DriveFault {
                            what: a.name,
                            bits: a.hb.axis_error,
                        }));
                    }
                    if a.hb.axis_state != axis_state::CLOSED_LOOP_CONTROL {
                        return Err(self.fault_now(HalError::DriveFault {
                            what: "axis left closed-loop control",
                            bits: 0,
                        }));
                    }
                    if self.motion.is_some() {
                        let enc_age = a.last_enc.map(|t| now.saturating_since(t));
                        if enc_age.is_none_or(|d| d > self.cfg.encoder_timeout) {
                            return Err(self.fault_now(HalError::Timeout { what: a.enc_name }));
                        }
                        if a.against >= CONTRADICTIONS {
                            return Err(self.fault_now(HalError::DriveFault {
                                what: a.contra_name,
                                bits: a.hb.axis_error,
                            }));
                        }
                    }
                }
                if self.motion.is_none() && now >= self.next_send {
                    // Keep-alive: zero velocity while idle keeps the drive watchdog fed only
                    // as long as the loop itself keeps calling us.
                    self.next_send = now + self.cfg.command_period;
                    let zero = Msg::SetInputVel {
                        vel_rev_s: 0.0,
                        torque_ff_nm: 0.0,
                    };
                    self.send_both(|_| (zero, zero))?;
                    self.last_pair_zero = true;
                    self.stop_is_last = false;
                }
                Ok(())
            }
        }
    }

    fn travel_m(&self) -> (f64, f64) {
        let g = &self.cfg.geometry;
        (
            g.turns_to_left_m(self.left.pos_rev),
            g.turns_to_right_m(self.right.pos_rev),
        )
    }

    fn wheel_speed(&self, remaining: f64) -> f64 {
        if remaining.abs() <= self.cfg.arrive_tolerance_m {
            return 0.0;
        }
        let v = (2.0 * self.cfg.decel_mps2 * remaining.abs())
            .sqrt()
            .clamp(self.cfg.min_wheel_speed_mps, self.cfg.max_wheel_speed_mps);
        v.copysign(remaining)
    }

    fn send_setpoints(&mut self, vl: f64, vr: f64) -> Result<(), HalError> {
        let g = self.cfg.geometry;
        let tl = g.left_mps_to_turns(vl) as f32;
        let tr = g.right_mps_to_turns(vr) as f32;
        self.send_both(|_| {
            (
                Msg::SetInputVel {
                    vel_rev_s: tl,
                    torque_ff_nm: 0.0,
                },
                Msg::SetInputVel {
                    vel_rev_s: tr,
                    torque_ff_nm: 0.0,
                },
            )
        })?;
        self.last_pair_zero = vl == 0.0 && vr == 0.0;
        self.left.setpoint = tl as f64;
        self.right.setpoint = tr as f64;
        self.stop_is_last = false;
        self.counters.setpoints_sent += 1;
        Ok(())
    }

    /// Streams the current motion's setpoints (a new pair is due every command period).
    fn stream(&mut self, force: bool) -> Result<Option<MotionReport>, HalError> {
        let Some(m) = self.motion else {
            return Ok(None);
        };
        let (l, r) = self.travel_m();
        let rem = (m.target_m.0 - l, m.target_m.1 - r);
        let g = self.cfg.geometry;
        let speeds = (
            g.turns_to_left_m(self.left.vel_rev_s).abs(),
            g.turns_to_right_m(self.right.vel_rev_s).abs(),
        );
        let tol = self.cfg.arrive_tolerance_m;
        if rem.0.abs() <= tol && rem.1.abs() <= tol {
            if force || self.now >= self.next_send {
                self.next_send = self.now + self.cfg.command_period;
                self.send_setpoints(0.0, 0.0)?;
            }
            if speeds.0 < self.cfg.settle_speed_mps && speeds.1 < self.cfg.settle_speed_mps {
                if !self.last_pair_zero {
                    // Settled between two command periods: the drives still hold the last
                    // (slow) setpoint, and the loop will not poll us while it perceives.
                    self.next_send = self.now + self.cfg.command_period;
                    self.send_setpoints(0.0, 0.0)?;
                }
                self.motion = None;
                self.watchdog.disarm();
                let dl = l - m.start_m.0;
                let dr = r - m.start_m.1;
                return Ok(Some(MotionReport {
                    distance_m: (0.5 * (dl + dr)).abs(),
                    yaw_rad: (dr - dl) / g.track_width_m,
                    collided: false,
                }));
            }
            return Ok(None);
        }
        if force || self.now >= self.next_send {
            self.next_send = self.now + self.cfg.command_period;
            let (vl, vr) = (self.wheel_speed(rem.0), self.wheel_speed(rem.1));
            self.send_setpoints(vl, vr)?;
        }
        Ok(None)
    }
}

impl<B: CanBus> DriveBase for OdriveBase<B> {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        if let Some(f) = self.fault {
            return Err(f);
        }
        self.feed_guard()?;
        self.flush_pending_stop()?;
        if self.phase != Phase::Ready {
            return Err(HalError::Protocol(
                "ODrive base not ready: call start() and wait until both axes are in closed loop",
            ));
        }
        let (fwd, yaw) = action.nominal_motion();
        let (al, ar) = self.cfg.geometry.wheel_arcs(fwd, yaw);
        let start = self.travel_m();
        self.motion = Some(Motion {
            start_m: start,
            target_m: (start.0 + al, start.1 + ar),
            armed: false,
        });
        self.watchdog.disarm();
        // Issue the first setpoints now ("returns once the command has been issued").
        let r = self.stream(true);
        if let Some(g) = &self.guard {
            g.feed(!self.last_pair_zero);
        }
        match r {
            Ok(_) => Ok(()),
            Err(e) => {
                self.motion = None;
                Err(e)
            }
        }
    }

    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        self.service(now)?;
        let Some(m) = self.motion.as_mut() else {
            return Ok(None);
        };
        if !m.armed {
            m.armed = true;
            self.watchdog.feed(now);
        }
        if let WatchdogState::Expired { .. } = self.watchdog.check(now) {
            // The loop came back late: stop rather than resume a motion planned long ago.
            self.counters.watchdog_expirations += 1;
            self.motion = None;
            self.send_stop()?;
            return Err(HalError::Timeout {
                what: "control loop (host command watchdog: no poll within command_timeout)",
            });
        }
        self.watchdog.feed(now);
        let r = self.stream(false);
        if let Some(g) = &self.guard {
            g.feed(!self.last_pair_zero);
        }
        r
    }

    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        if self.motion.is_some() {
            // Mid-motion (not how the loop calls it): the motion's own stream feeds.
            return self.poll_motion(now).map(|_| ());
        }
        self.service(now)?;
        if self.is_ready() && self.now >= self.next_send {
            // At rest: zero velocity at the command period, which feeds the drive watchdog.
            self.next_send = self.now + self.cfg.command_period;
            self.send_setpoints(0.0, 0.0)?;
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), HalError> {
        self.motion = None;
        self.watchdog.disarm();
        let r = self.send_stop().map_err(HalError::from);
        if let Some(g) = &self.guard {
            g.feed(false);
        }
        r
    }

    fn status(&mut self) -> BaseStatus {
        BaseStatus {
            healthy: self.is_ready(),
            moving: self.motion.is_some(),
            collided: false,
            error_bits: self.left.hb.axis_error | self.right.hb.axis_error,
        }
    }

    fn motion_timeout(&self) -> Duration {
        self.cfg.motion_timeout
    }
}

impl<B: CanBus> Drop for OdriveBase<B> {
    /// Drop guard (also runs on panic unwinding): zero velocity and IDLE, best effort.
    fn drop(&mut self) {
        if let Some(g) = &self.guard {
            g.feed(false);
        }
        if self.phase != Phase::Off {
            if let Some(clock) = self.drop_clock.take() {
                if self.shutdown_with(clock.as_ref()).is_ok() {
                    return;
                }
                if self.phase == Phase::Off {
                    return;
                }
            }
            if self.stop_pending || !self.stop_is_last {
                let _ = self.send_stop();
            }
            let idle = Msg::SetAxisState {
                state: axis_state::IDLE as u32,
            };
            let _ = self.send_both(|_| (idle, idle));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation_names_the_field() {
        assert!(OdriveConfig::default().validate().is_ok());
        let bad = OdriveConfig {
            right_node: 0,
            ..Default::default()
        };
        assert_eq!(bad.validate(), Err(ConfigError::SameNode(0)));
        let bad = OdriveConfig {
            left_node: 64,
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("left_node"));
        let mut bad = OdriveConfig::default();
        bad.geometry.track_width_m = f64::NAN;
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("track_width_m"));
    }

    #[test]
    fn turn_arcs_are_half_track_times_angle() {
        let g = DriveGeometry::default();
        let (l, r) = g.wheel_arcs(0.0, 10f64.to_radians());
        assert!((r - 0.15 * 0.174_532_9).abs() < 1e-6);
        assert!((l + r).abs() < 1e-12);
        let (l, r) = g.wheel_arcs(0.25, 0.0);
        assert_eq!((l, r), (0.25, 0.25));
    }
}
