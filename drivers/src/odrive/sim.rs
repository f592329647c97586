//! Simulated ODrive nodes on a [`CanBus`] (normally an [`InProcPort`]), stepped in simulated
//! time, so the real protocol code in [`super::OdriveBase`] runs in hardware-free tests.
//!
//! Each [`SimOdriveNode`] answers the CAN Simple frames kprl uses (start-up, velocity
//! setpoints, requests, Estop, Clear_Errors), sends cyclic heartbeats and encoder estimates,
//! ramps its wheel velocity towards the setpoint (`VEL_RAMP`) and integrates the encoder
//! position. Its watchdog is fed by any frame addressed to the node, as on the real drive:
//! when nothing arrives within the timeout while in closed loop, the axis disarms (velocity
//! zero, state IDLE) and the heartbeat carries WATCHDOG_TIMER_EXPIRED.
//!
//! Received frames are applied at their bus timestamps, so the motion does not depend on how
//! coarsely the caller steps.
//!
//! Braking and coasting: in closed loop the wheel follows the setpoint on the velocity ramp
//! (`vel_ramp_rate`, so a zero setpoint brakes at that rate); a disarmed wheel (IDLE after a
//! command, an error, the watchdog, power loss) gets no torque and coasts down at the
//! friction deceleration `coast_decel` (default 2 turns/s², i.e. 0.63 m/s² on a 5 cm wheel:
//! a stated assumption for a small wheeled base, ten times gentler than the default ramp).
//! So "zero velocity, then IDLE once stopped" and "IDLE at once" leave visibly different
//! wheel tracks.
//!
//! The drive-side watchdog is a *setting* of the node, as on a real ODrive: it starts as
//! [`SimNodeConfig::watchdog_timeout`] (`None`: off, as a fresh drive) and v0.6 nodes accept
//! RxSdo writes of `axis0.config.watchdog_timeout` / `enable_watchdog` only at the endpoint
//! ids of the firmware they emulate ([`SimFirmware`]), answering RxSdo reads with TxSdo and
//! Get_Version requests with that firmware's version. Writes at other ids are ignored and
//! reads at other ids go unanswered, so a host with the wrong id table never sees its
//! settings read back.
//!
//! [`SimDrivePair`] couples a left and a right node into a differential-drive body and reports
//! the body motion (`dx` forward, `dyaw` counter-clockwise) of each step, for a simulator to
//! move its robot with.

use super::protocol::{
    axis_state, cmd, control_mode, input_mode, Codec, Heartbeat, Msg, NodeId, ProtocolVersion,
};
use super::DriveGeometry;
use crate::can::CanBus;
use crate::inproc::{InProcBus, InProcPort};
use core::time::Duration;
use runtime::msg::Instant;

/// The firmware a simulated v0.6 node emulates: its version, its board and the endpoint ids
/// of the two watchdog properties.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimFirmware {
    /// `(major, minor, revision)` answered to Get_Version.
    pub version: [u8; 3],
    /// `(hw_major, hw_minor, hw_variant)` answered to Get_Version.
    pub hardware: [u8; 3],
    /// Endpoint id of `axis0.config.watchdog_timeout` (f32, seconds).
    pub watchdog_timeout_id: u16,
    /// Endpoint id of `axis0.config.enable_watchdog` (bool).
    pub enable_watchdog_id: u16,
}

impl SimFirmware {
    /// An ODrive S1 on firmware 0.6.10, with that build's endpoint ids
    /// ([`super::endpoints::KNOWN_FIRMWARE`]: 213 and 214).
    pub const S1_0_6_10: SimFirmware = SimFirmware::known(&super::endpoints::KNOWN_FIRMWARE[1]);

    /// A firmware build from the known table.
    pub const fn known(k: &super::endpoints::KnownFirmware) -> SimFirmware {
        SimFirmware {
            version: k.firmware,
            hardware: k.hardware,
            watchdog_timeout_id: k.watchdog_timeout,
            enable_watchdog_id: k.enable_watchdog,
        }
    }

    /// The watchdog set-up a host configures this build with (`can.drive_watchdog_*`).
    pub const fn endpoints(&self) -> super::WatchdogEndpoints {
        super::WatchdogEndpoints {
            firmware: self.version,
            hardware: Some(self.hardware),
            watchdog_timeout: self.watchdog_timeout_id,
            enable_watchdog: self.enable_watchdog_id,
        }
    }
}

/// Settings of one simulated node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimNodeConfig {
    pub node: NodeId,
    pub protocol: ProtocolVersion,
    /// ODrive default `heartbeat_msg_rate_ms` is 100.
    pub heartbeat_period: Duration,
    /// ODrive default `encoder_msg_rate_ms` is 10.
    pub encoder_period: Duration,
    /// Drive-side watchdog at power-up; `None`: off (`enable_watchdog = False`, a fresh
    /// drive). v0.6 hosts change it over RxSdo.
    pub watchdog_timeout: Option<Duration>,
    /// What a v0.6 node emulates (version, endpoint ids).
    pub firmware: SimFirmware,
    /// Friction deceleration of a disarmed (coasting) wheel, turns/s².
    pub coast_decel: f64,
    /// `vel_ramp_rate` in turns/s² (used in `VEL_RAMP` input mode).
    pub vel_ramp_rate: f64,
    /// `vel_limit` in turns/s: setpoints are clamped to it.
    pub vel_limit: f64,
    pub bus_voltage: f32,
    /// A v0.6 node stores this in `watchdog_timeout` whatever is written (a firmware that
    /// clamps the setting, or one locked by another tool), so the host's read-back differs;
    /// `None`: it stores what is written.
    pub watchdog_timeout_stored_s: Option<f32>,
}

/// ODrive's default `heartbeat_msg_rate_ms`: 100.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(100);

impl SimNodeConfig {
    pub fn new(node: NodeId) -> Self {
        SimNodeConfig {
            node,
            protocol: ProtocolVersion::V0_6,
            heartbeat_period: HEARTBEAT_PERIOD,
            encoder_period: Duration::from_millis(10),
            // Longer than the loop's longest gap between calls to the base (perception + policy),
            // or the drive trips between actions.
            watchdog_timeout: Some(Duration::from_millis(500)),
            firmware: SimFirmware::S1_0_6_10,
            coast_decel: 2.0,
            vel_ramp_rate: 20.0,
            vel_limit: 10.0,
            bus_voltage: 24.0,
            watchdog_timeout_stored_s: None,
        }
    }
}

/// One simulated ODrive axis.
pub struct SimOdriveNode<B: CanBus> {
    cfg: SimNodeConfig,
    codec: Codec,
    port: B,
    state: u8,
    axis_error: u32,
    control_mode: u32,
    input_mode: u32,
    input_vel: f64,
    vel: f64,
    pos: f64,
    last_t: Instant,
    last_feed: Instant,
    next_heartbeat: Instant,
    next_encoder: Instant,
    offline: bool,
    /// The watchdog setting in force (`enable_watchdog`, `watchdog_timeout` in seconds).
    wd_enabled: bool,
    wd_timeout_s: f32,
    sdo_writes: u64,
    frames_received: u64,
    setpoints_received: u64,
    tx_failed: u64,
}

impl<B: CanBus> SimOdriveNode<B> {
    /// A powered node in IDLE at position 0, first messages due at `now`.
    pub fn new(cfg: SimNodeConfig, port: B, now: Instant) -> Self {
        SimOdriveNode {
            cfg,
            codec: Codec::new(cfg.protocol),
            port,
            state: axis_state::IDLE,
            axis_error: 0,
            control_mode: control_mode::VELOCITY,
            input_mode: input_mode::PASSTHROUGH,
            input_vel: 0.0,
            vel: 0.0,
            pos: 0.0,
            last_t: now,
            last_feed: now,
            next_heartbeat: now,
            next_encoder: now,
            offline: false,
            wd_enabled: cfg.watchdog_timeout.is_some(),
            wd_timeout_s: cfg.watchdog_timeout.map(|d| d.as_secs_f32()).unwrap_or(0.0),
            sdo_writes: 0,
            frames_received: 0,
            setpoints_received: 0,
            tx_failed: 0,
        }
    }

    pub fn config(&self) -> &SimNodeConfig {
        &self.cfg
    }
    /// Encoder position, turns.
    pub fn pos_rev(&self) -> f64 {
        self.pos
    }
    /// Actual wheel velocity, turns/s.
    pub fn vel_rev_s(&self) -> f64 {
        self.vel
    }
    /// The velocity setpoint in force, turns/s.
    pub fn input_vel(&self) -> f64 {
        self.input_vel
    }
    pub fn axis_state(&self) -> u8 {
        self.state
    }
    pub fn axis_error(&self) -> u32 {
        self.axis_error
    }
    pub fn input_mode(&self) -> u32 {
        self.input_mode
    }
    /// The drive-side watchdog in force: `Some(timeout)` when enabled.
    pub fn watchdog(&self) -> Option<Duration> {
        (self.wd_enabled && self.wd_timeout_s > 0.0)
            .then(|| Duration::from_secs_f32(self.wd_timeout_s))
    }
    /// When the last frame addressed to this node arrived (what feeds its watchdog).
    pub fn last_feed(&self) -> Instant {
        self.last_feed
    }
    /// RxSdo writes accepted (at a known endpoint id).
    pub fn sdo_writes(&self) -> u64 {
        self.sdo_writes
    }
    pub fn frames_received(&self) -> u64 {
        self.frames_received
    }
    pub fn setpoints_received(&self) -> u64 {
        self.setpoints_received
    }
    /// Frames this node could not send (its transmit queue was full).
    pub fn tx_failed(&self) -> u64 {
        self.tx_failed
    }
    pub fn port(&self) -> &B {
        &self.port
    }

    /// Raises axis error bits: the axis disarms (IDLE, velocity zero), as on a real fault.
    pub fn inject_error(&mut self, bits: u32) {
        self.axis_error |= bits;
        self.disarm();
    }

    /// Takes the node off the bus (power loss, unplugged cable): it stops sending and
    /// ignores frames, and its wheel stops. `false` brings it back, IDLE.
    pub fn set_offline(&mut self, offline: bool) {
        if offline {
            self.disarm();
        }
        self.offline = offline;
    }

    /// No torque from here on: the wheel coasts down at `coast_decel`.
    fn disarm(&mut self) {
        self.state = axis_state::IDLE;
        self.input_vel = 0.0;
    }

    fn heartbeat(&self) -> Msg {
        Msg::Heartbeat(Heartbeat {
            axis_error: self.axis_error,
            axis_state: self.state,
            procedure_result: 0,
            trajectory_done: true,
            sub_error_flags: 0,
        })
    }

    fn encoder(&self) -> Msg {
        Msg::EncoderEstimates {
            pos_rev: self.pos as f32,
            vel_rev_s: self.vel as f32,
        }
    }

    fn send(&mut self, msg: Msg) {
        let f = self.codec.encode(self.cfg.node, &msg);
        if self.port.try_send(&f).is_err() {
            self.tx_failed += 1;
        }
    }

    /// Advances the node to `now`: applies received frames at their timestamps, integrates
    /// the wheel, runs the watchdog, and sends the cyclic messages that are due.
    pub fn step(&mut self, now: Instant) {
        // Bounded: a flooded bus cannot make one step unbounded.
        for _ in 0..1024 {
            let f = match self.port.recv_timeout(Duration::ZERO) {
                Ok(Some(f)) => f,
                Ok(None) | Err(_) => break,
            };
            if self.offline {
                continue;
            }
            let Ok((node, msg)) = self.codec.decode(&f) else {
                continue;
            };
            if node != self.cfg.node {
                continue;
            }
            let t = f.timestamp().max(self.last_t).min(now);
            self.integrate_to(t);
            self.handle(t, msg);
        }
        self.integrate_to(now);
        if self.offline {
            return;
        }
        if now >= self.next_heartbeat {
            self.send(self.heartbeat());
            self.next_heartbeat = next_due(self.next_heartbeat, self.cfg.heartbeat_period, now);
        }
        if now >= self.next_encoder {
            self.send(self.encoder());
            self.next_encoder = next_due(self.next_encoder, self.cfg.encoder_period, now);
        }
    }

    fn handle(&mut self, t: Instant, msg: Msg) {
        self.frames_received += 1;
        // Any frame addressed to the node feeds the watchdog (ODrive behaviour).
        self.last_feed = t;
        match msg {
            Msg::SetInputVel { vel_rev_s, .. } => {
                self.setpoints_received += 1;
                let closed = self.state == axis_state::CLOSED_LOOP_CONTROL;
                if closed && self.control_mode == control_mode::VELOCITY && vel_rev_s.is_finite() {
                    self.input_vel =
                        (vel_rev_s as f64).clamp(-self.cfg.vel_limit, self.cfg.vel_limit);
                }
            }
            Msg::SetAxisState { state } => {
                if state == axis_state::IDLE as u32 {
                    self.disarm();
                } else if state == axis_state::CLOSED_LOOP_CONTROL as u32 && self.axis_error == 0 {
                    // A real drive refuses to arm with active errors.
                    self.state = axis_state::CLOSED_LOOP_CONTROL;
                    self.input_vel = 0.0;
                }
            }
            Msg::SetControllerMode {
                control_mode,
                input_mode,
            } => {
                self.control_mode = control_mode;
                self.input_mode = input_mode;
            }
            Msg::ClearErrors { .. } => self.axis_error = 0,
            Msg::Estop => {
                self.axis_error |= self.codec.estop_requested_bit();
                self.disarm();
            }
            Msg::RxSdo {
                opcode,
                endpoint,
                value,
            } if self.cfg.protocol == ProtocolVersion::V0_6 => {
                let fw = self.cfg.firmware;
                if opcode == super::protocol::sdo::WRITE {
                    if endpoint == fw.watchdog_timeout_id {
                        let t = f32::from_bits(value);
                        if t.is_finite() && t >= 0.0 {
                            self.wd_timeout_s = self.cfg.watchdog_timeout_stored_s.unwrap_or(t);
                            self.sdo_writes += 1;
                        }
                    } else if endpoint == fw.enable_watchdog_id {
                        self.wd_enabled = value & 1 != 0;
                        self.sdo_writes += 1;
                    }
                } else if opcode == super::protocol::sdo::READ {
                    let v = if endpoint == fw.watchdog_timeout_id {
                        Some(self.wd_timeout_s.to_bits())
                    } else if endpoint == fw.enable_watchdog_id {
                        Some(self.wd_enabled as u32)
                    } else {
                        None
                    };
                    if let Some(value) = v {
                        self.send(Msg::TxSdo { endpoint, value });
                    }
                }
            }
            Msg::Request { cmd: c } => {
                let reply = match c {
                    cmd::GET_VERSION if self.cfg.protocol == ProtocolVersion::V0_6 => {
                        let [major, minor, revision] = self.cfg.firmware.version;
                        let [hw_major, hw_minor, hw_variant] = self.cfg.firmware.hardware;
                        Some(Msg::Version(super::protocol::Version {
                            protocol: 2,
                            hw_major,
                            hw_minor,
                            hw_variant,
                            fw_major: major,
                            fw_minor: minor,
                            fw_revision: revision,
                            fw_unreleased: 0,
                        }))
                    }
                    cmd::HEARTBEAT => Some(self.heartbeat()),
                    cmd::GET_ENCODER_ESTIMATES => Some(self.encoder()),
                    cmd::GET_ERROR => Some(Msg::Error {
                        active_errors: self.axis_error,
                        disarm_reason: self.axis_error,
                    }),
                    cmd::GET_BUS_VOLTAGE_CURRENT => Some(Msg::BusVoltageCurrent {
                        volts: self.cfg.bus_voltage,
                        amps: 0.0,
                    }),
                    _ => None,
                };
                if let Some(r) = reply {
                    self.send(r);
                }
            }
            // Frames a drive sends (another node's heartbeat on our id would be a wiring
            // error): ignored.
            Msg::Heartbeat(_)
            | Msg::RxSdo { .. }
            | Msg::TxSdo { .. }
            | Msg::Version(_)
            | Msg::Error { .. }
            | Msg::EncoderEstimates { .. }
            | Msg::BusVoltageCurrent { .. } => {}
        }
    }

    fn integrate_to(&mut self, to: Instant) {
        while to > self.last_t {
            let mut seg_end = to;
            let mut trip = false;
            if let (Some(wd), true) = (
                self.watchdog(),
                self.state == axis_state::CLOSED_LOOP_CONTROL,
            ) {
                let deadline = self.last_feed + wd;
                if deadline < to {
                    seg_end = deadline.max(self.last_t);
                    trip = true;
                }
            }
            let dt = seg_end.saturating_since(self.last_t).as_secs_f64();
            self.integrate_wheel(dt);
            self.last_t = seg_end;
            if trip {
                self.axis_error |= self.codec.watchdog_expired_bit();
                self.disarm();
            }
        }
    }

    fn integrate_wheel(&mut self, dt: f64) {
        if dt <= 0.0 {
            return;
        }
        if self.state != axis_state::CLOSED_LOOP_CONTROL {
            // Coasting: friction decelerates the free wheel to rest.
            let a = self.cfg.coast_decel.max(0.0);
            let t_stop = if a > 0.0 {
                self.vel.abs() / a
            } else {
                f64::INFINITY
            };
            if t_stop >= dt {
                let a = -a * self.vel.signum();
                self.pos += self.vel * dt + 0.5 * a * dt * dt;
                self.vel += a * dt;
            } else {
                self.pos += 0.5 * self.vel * t_stop;
                self.vel = 0.0;
            }
            return;
        }
        let target = self.input_vel;
        if self.input_mode != input_mode::VEL_RAMP || self.cfg.vel_ramp_rate <= 0.0 {
            self.vel = target;
            self.pos += target * dt;
            return;
        }
        // Exact integration of a rate-limited ramp followed by constant velocity.
        let diff = target - self.vel;
        let a = self.cfg.vel_ramp_rate * diff.signum();
        let t_ramp = diff.abs() / self.cfg.vel_ramp_rate;
        if t_ramp >= dt {
            self.pos += self.vel * dt + 0.5 * a * dt * dt;
            self.vel += a * dt;
        } else {
            self.pos += self.vel * t_ramp + 0.5 * a * t_ramp * t_ramp + target * (dt - t_ramp);
            self.vel = target;
        }
    }
}

/// The next time a periodic message is due after sending at `now`; skips missed periods
/// rather than bursting to catch up (a coarse step sends one message, like a late drive).
fn next_due(prev: Instant, period: Duration, now: Instant) -> Instant {
    let mut next = prev + period;
    if next <= now {
        let p = period.as_nanos().max(1) as u64;
        let behind = now.as_nanos() - next.as_nanos();
        next = next + Duration::from_nanos((behind / p + 1) * p);
    }
    next
}

/// Body motion over one step: forward distance and counter-clockwise yaw change.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BodyMotion {
    pub dx_m: f64,
    pub dyaw_rad: f64,
}

/// Two simulated nodes driving the left and right wheels of a differential-drive body.
pub struct SimDrivePair<B: CanBus> {
    pub left: SimOdriveNode<B>,
    pub right: SimOdriveNode<B>,
    geom: DriveGeometry,
    last_wheels_m: (f64, f64),
}

impl SimDrivePair<InProcPort> {
    /// Attaches two nodes to `bus` (ports named "odrive-left" / "odrive-right").
    pub fn on_bus(
        bus: &InProcBus,
        left: SimNodeConfig,
        right: SimNodeConfig,
        geom: DriveGeometry,
    ) -> Self {
        let now = bus.now();
        SimDrivePair::new(
            SimOdriveNode::new(left, bus.attach("odrive-left"), now),
            SimOdriveNode::new(right, bus.attach("odrive-right"), now),
            geom,
        )
    }
}

impl<B: CanBus> SimDrivePair<B> {
    pub fn new(left: SimOdriveNode<B>, right: SimOdriveNode<B>, geom: DriveGeometry) -> Self {
        let mut p = SimDrivePair {
            left,
            right,
            geom,
            last_wheels_m: (0.0, 0.0),
        };
        p.last_wheels_m = p.wheel_travel_m();
        p
    }

    pub fn geometry(&self) -> &DriveGeometry {
        &self.geom
    }

    /// Signed ground travel of each wheel since start, metres (forward positive).
    pub fn wheel_travel_m(&self) -> (f64, f64) {
        (
            self.geom.turns_to_left_m(self.left.pos_rev()),
            self.geom.turns_to_right_m(self.right.pos_rev()),
        )
    }

    /// Steps both nodes to `now` and returns the body motion since the previous step.
    pub fn step(&mut self, now: Instant) -> BodyMotion {
        self.left.step(now);
        self.right.step(now);
        let (l, r) = self.wheel_travel_m();
        let (dl, dr) = (l - self.last_wheels_m.0, r - self.last_wheels_m.1);
        self.last_wheels_m = (l, r);
        BodyMotion {
            dx_m: 0.5 * (dl + dr),
            dyaw_rad: (dr - dl) / self.geom.track_width_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inproc::InProcConfig;
    use runtime::clock::SimClock;
    use runtime::hal::Clock;

    fn setup() -> (
        SimClock,
        InProcBus,
        InProcPort,
        SimOdriveNode<InProcPort>,
        Codec,
    ) {
        let clock = SimClock::new();
        let bus = InProcBus::new(InProcConfig::default(), clock.clone());
        let host = bus.attach("host");
        let cfg = SimNodeConfig {
            watchdog_timeout: Some(Duration::from_millis(200)),
            ..SimNodeConfig::new(NodeId::new(1).unwrap())
        };
        let node = SimOdriveNode::new(cfg, bus.attach("n1"), clock.now());
        (clock, bus, host, node, Codec::default())
    }

    fn send(host: &mut InProcPort, c: &Codec, m: Msg) {
        host.try_send(&c.encode(NodeId::new(1).unwrap(), &m))
            .unwrap();
    }

    /// An RxSdo: `opcode` 1 writes `value` (raw bits) to `endpoint`, 0 reads it.
    fn send_sdo(host: &mut InProcPort, c: &Codec, opcode: u8, endpoint: u16, value: u32) {
        send(
            host,
            c,
            Msg::RxSdo {
                opcode,
                endpoint,
                value,
            },
        );
    }

    /// Commands `vel_rev_s` with no torque feed-forward.
    fn send_vel(host: &mut InProcPort, c: &Codec, vel_rev_s: f32) {
        send(
            host,
            c,
            Msg::SetInputVel {
                vel_rev_s,
                torque_ff_nm: 0.0,
            },
        );
    }

    fn run(clock: &SimClock, node: &mut SimOdriveNode<InProcPort>, ms: u64) {
        for _ in 0..ms {
            clock.advance(Duration::from_millis(1));
            node.step(clock.now());
        }
    }

    #[test]
    fn ramps_to_setpoint_and_integrates_position() {
        let (clock, _bus, mut host, mut node, c) = setup();
        send(&mut host, &c, Msg::SetAxisState { state: 8 });
        send(
            &mut host,
            &c,
            Msg::SetControllerMode {
                control_mode: 2,
                input_mode: 2,
            },
        );
        send_vel(&mut host, &c, 2.0);
        run(&clock, &mut node, 50);
        assert_eq!(node.axis_state(), 8);
        // 20 turns/s² ramp: 2 turns/s reached after 0.1 s, so still ramping at 50 ms.
        assert!(
            (node.vel_rev_s() - 1.0).abs() < 0.05,
            "vel {}",
            node.vel_rev_s()
        );
        for _ in 0..5 {
            send_vel(&mut host, &c, 2.0);
            run(&clock, &mut node, 50);
        }
        assert!((node.vel_rev_s() - 2.0).abs() < 1e-9);
        // 0.3 s total: ramp 0.1 s (0.1 turns) + 0.2 s at 2 turns/s = 0.5 turns.
        assert!(
            (node.pos_rev() - 0.5).abs() < 0.01,
            "pos {}",
            node.pos_rev()
        );
    }

    #[test]
    fn watchdog_trips_when_host_goes_silent() {
        let (clock, _bus, mut host, mut node, c) = setup();
        send(&mut host, &c, Msg::SetAxisState { state: 8 });
        send_vel(&mut host, &c, 1.0);
        run(&clock, &mut node, 150);
        assert_eq!(node.axis_error(), 0);
        assert!(node.vel_rev_s() > 0.9);
        run(&clock, &mut node, 100); // 250 ms since the last frame > 200 ms
        assert_eq!(node.axis_error(), c.watchdog_expired_bit());
        assert_eq!(node.axis_state(), axis_state::IDLE);
        // Disarmed at ~200 ms, then coasting at 2 turns/s²: 1 turn/s falls by 0.1 in 50 ms.
        assert!(
            (node.vel_rev_s() - 0.9).abs() < 0.01,
            "vel {}",
            node.vel_rev_s()
        );
        run(&clock, &mut node, 500);
        assert_eq!(node.vel_rev_s(), 0.0, "coasted to rest");
        // 0.2 turns driven until the trip, then v²/2a = 0.25 turns of coasting.
        assert!(
            (node.pos_rev() - 0.45).abs() < 0.01,
            "pos {}",
            node.pos_rev()
        );
        // Arming refused until the error is cleared.
        send(&mut host, &c, Msg::SetAxisState { state: 8 });
        run(&clock, &mut node, 2);
        assert_eq!(node.axis_state(), axis_state::IDLE);
        send(&mut host, &c, Msg::ClearErrors { identify: false });
        send(&mut host, &c, Msg::SetAxisState { state: 8 });
        run(&clock, &mut node, 2);
        assert_eq!((node.axis_state(), node.axis_error()), (8, 0));
    }

    #[test]
    fn cyclic_messages_and_requests_are_answered() {
        let (clock, bus, mut host, mut node, c) = setup();
        bus.record();
        run(&clock, &mut node, 1000);
        let log = bus.take_log();
        let count = |cmd_id: u8| {
            log.iter()
                .filter(|(_, f)| f.id() == (1 << 5 | cmd_id as u16))
                .count()
        };
        assert_eq!(count(cmd::HEARTBEAT), 10, "100 ms heartbeat over 1 s");
        assert_eq!(
            count(cmd::GET_ENCODER_ESTIMATES),
            100,
            "10 ms encoder over 1 s"
        );
        while host.recv_timeout(Duration::ZERO).unwrap().is_some() {}
        send(
            &mut host,
            &c,
            Msg::Request {
                cmd: cmd::GET_BUS_VOLTAGE_CURRENT,
            },
        );
        run(&clock, &mut node, 1);
        run(&clock, &mut node, 1);
        let mut got = None;
        while let Some(f) = host.recv_timeout(Duration::ZERO).unwrap() {
            if let Ok((_, m @ Msg::BusVoltageCurrent { .. })) = c.decode(&f) {
                got = Some(m);
            }
        }
        assert_eq!(
            got,
            Some(Msg::BusVoltageCurrent {
                volts: 24.0,
                amps: 0.0
            })
        );
    }

    #[test]
    fn watchdog_is_set_over_rxsdo_only_at_the_emulated_ids_and_read_back() {
        let (clock, _bus, mut host, mut node, c) = setup();
        let fw = node.config().firmware;
        // A wrong id: ignored, and a read there is never answered.
        send_sdo(&mut host, &c, 1, 0x77, 0);
        send_sdo(&mut host, &c, 0, 0x77, 0);
        send_sdo(&mut host, &c, 1, fw.watchdog_timeout_id, 0.05f32.to_bits());
        send_sdo(&mut host, &c, 1, fw.enable_watchdog_id, 1);
        send_sdo(&mut host, &c, 0, fw.watchdog_timeout_id, 0);
        run(&clock, &mut node, 3);
        assert_eq!(node.watchdog(), Some(Duration::from_secs_f32(0.05)));
        assert_eq!(node.sdo_writes(), 2);
        let mut replies = Vec::new();
        while let Some(f) = host.recv_timeout(Duration::ZERO).unwrap() {
            if let Ok((_, m @ Msg::TxSdo { .. })) = c.decode(&f) {
                replies.push(m);
            }
        }
        assert_eq!(
            replies,
            vec![Msg::TxSdo {
                endpoint: fw.watchdog_timeout_id,
                value: 0.05f32.to_bits()
            }]
        );
        // Now 50 ms of silence in closed loop trips it.
        send(&mut host, &c, Msg::SetAxisState { state: 8 });
        run(&clock, &mut node, 60);
        assert_eq!(node.axis_error(), c.watchdog_expired_bit());
    }

    #[test]
    fn next_due_skips_missed_periods() {
        let p = Duration::from_millis(10);
        assert_eq!(next_due(Instant(0), p, Instant(3)), Instant(10_000_000));
        assert_eq!(
            next_due(Instant(0), p, Instant(35_000_000)),
            Instant(40_000_000)
        );
    }
}
