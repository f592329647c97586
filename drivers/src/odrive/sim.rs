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
//! coarsely the caller steps. A disarmed wheel stops at once (no coasting model).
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

/// Settings of one simulated node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimNodeConfig {
    pub node: NodeId,
    pub protocol: ProtocolVersion,
    /// ODrive default `heartbeat_msg_rate_ms` is 100.
    pub heartbeat_period: Duration,
    /// ODrive default `encoder_msg_rate_ms` is 10.
    pub encoder_period: Duration,
    /// Drive-side watchdog; `None` disables it (as `enable_watchdog = False`).
    pub watchdog_timeout: Option<Duration>,
    /// `vel_ramp_rate` in turns/s² (used in `VEL_RAMP` input mode).
    pub vel_ramp_rate: f64,
    /// `vel_limit` in turns/s: setpoints are clamped to it.
    pub vel_limit: f64,
    pub bus_voltage: f32,
}

impl SimNodeConfig {
    pub fn new(node: NodeId) -> Self {
        SimNodeConfig {
            node,
            protocol: ProtocolVersion::V0_6,
            heartbeat_period: Duration::from_millis(100),
            encoder_period: Duration::from_millis(10),
            // Longer than the loop's longest gap between calls to the base (perception + policy),
            // or the drive trips between actions.
            watchdog_timeout: Some(Duration::from_millis(500)),
            vel_ramp_rate: 20.0,
            vel_limit: 10.0,
            bus_voltage: 24.0,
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

    fn disarm(&mut self) {
        self.state = axis_state::IDLE;
        self.input_vel = 0.0;
        self.vel = 0.0;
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
            Msg::Request { cmd: c } => {
                let reply = match c {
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
                self.cfg.watchdog_timeout,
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
            self.vel = 0.0;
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
        send(
            &mut host,
            &c,
            Msg::SetInputVel {
                vel_rev_s: 2.0,
                torque_ff_nm: 0.0,
            },
        );
        run(&clock, &mut node, 50);
        assert_eq!(node.axis_state(), 8);
        // 20 turns/s² ramp: 2 turns/s reached after 0.1 s, so still ramping at 50 ms.
        assert!(
            (node.vel_rev_s() - 1.0).abs() < 0.05,
            "vel {}",
            node.vel_rev_s()
        );
        for _ in 0..5 {
            send(
                &mut host,
                &c,
                Msg::SetInputVel {
                    vel_rev_s: 2.0,
                    torque_ff_nm: 0.0,
                },
            );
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
        send(
            &mut host,
            &c,
            Msg::SetInputVel {
                vel_rev_s: 1.0,
                torque_ff_nm: 0.0,
            },
        );
        run(&clock, &mut node, 150);
        assert_eq!(node.axis_error(), 0);
        assert!(node.vel_rev_s() > 0.9);
        run(&clock, &mut node, 100); // 250 ms since the last frame > 200 ms
        assert_eq!(node.axis_error(), c.watchdog_expired_bit());
        assert_eq!(
            (node.axis_state(), node.vel_rev_s()),
            (axis_state::IDLE, 0.0)
        );
        // Position stopped growing at the trip (~200 ms after the last frame at ~0.2 ms).
        assert!(
            (node.pos_rev() - 0.2).abs() < 0.01,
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
    fn next_due_skips_missed_periods() {
        let p = Duration::from_millis(10);
        assert_eq!(next_due(Instant(0), p, Instant(3)), Instant(10_000_000));
        assert_eq!(
            next_due(Instant(0), p, Instant(35_000_000)),
            Instant(40_000_000)
        );
    }
}
