//! [`SimCanDrive`]: an [`OdriveBase`] on an in-process bus with two simulated ODrive nodes,
//! packaged as a [`DriveBase`] for the simulator's `--via-can` path and for tests.
//!
//! The bus runs on its own simulated clock, which follows the `now` values the caller passes:
//! `poll_motion(now)` first steps the nodes up to `now` in `substep` increments (so a coarse
//! loop period still gets wire timing and a sampled watchdog), then lets the base read and
//! send. The body motion the wheels produced is accumulated for
//! [`SimCanDrive::take_body_motion`], which a simulator applies to its robot.
//!
//! ```
//! use kprl_drivers::odrive::rig::SimCanDrive;
//! use kprl_drivers::odrive::OdriveConfig;
//! use runtime::hal::DriveBase;
//! use runtime::msg::{Action, Instant};
//! use std::time::Duration;
//!
//! let mut d = SimCanDrive::new(OdriveConfig::default()).unwrap();
//! let mut now = d.start_and_wait(Instant::ZERO).unwrap();
//! d.execute(Action::Forward).unwrap();
//! let report = loop {
//!     now = now + Duration::from_millis(10);
//!     if let Some(r) = d.poll_motion(now).unwrap() {
//!         break r;
//!     }
//! };
//! assert!((report.distance_m - 0.25).abs() < 0.01);
//! let moved = d.take_body_motion();
//! assert!((moved.dx_m - 0.25).abs() < 0.01);
//! ```

use super::base::{ConfigError, OdriveBase, OdriveConfig};
use super::protocol::NodeId;
use super::sim::{BodyMotion, SimDrivePair, SimNodeConfig};
use crate::inproc::{InProcBus, InProcConfig, InProcPort};
use core::time::Duration;
use runtime::clock::SimClock;
use runtime::hal::{DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Instant, MotionReport};

/// Drive base + bus + simulated nodes, stepped together. See the module docs.
///
/// Dropping the rig (also while unwinding from a panic) runs a braking shutdown on the
/// simulated clock first ([`SimCanDrive::shutdown_braking`]): zero velocity, the nodes
/// stepped until the wheels stopped, then IDLE. Field order is drop order: the base goes
/// next (already off, its drop guard sends nothing more), and the bus delivers what was
/// queued after the ports close (see [`crate::inproc`]).
pub struct SimCanDrive {
    pub base: OdriveBase<InProcPort>,
    pub pair: SimDrivePair<InProcPort>,
    bus: InProcBus,
    clock: SimClock,
    substep: Duration,
    moved: BodyMotion,
}

impl SimCanDrive {
    /// Default bus (500 kbit/s, tx queue 10) and default nodes matching `cfg`.
    pub fn new(cfg: OdriveConfig) -> Result<Self, ConfigError> {
        Self::with(cfg, InProcConfig::default(), SimNodeConfig::new)
    }

    /// [`SimCanDrive::new`] with the bus clock (and the nodes) starting at `t0` rather than 0,
    /// so a rig made mid-run does not put frames on the wire at earlier times.
    pub fn new_at(cfg: OdriveConfig, t0: Instant) -> Result<Self, ConfigError> {
        Self::with_start(cfg, InProcConfig::default(), SimNodeConfig::new, t0)
    }

    /// Full control: `node_cfg` is called with each node id to make that node's settings
    /// (its protocol version is forced to the base's).
    pub fn with(
        cfg: OdriveConfig,
        bus_cfg: InProcConfig,
        node_cfg: impl Fn(NodeId) -> SimNodeConfig,
    ) -> Result<Self, ConfigError> {
        Self::with_start(cfg, bus_cfg, node_cfg, Instant::ZERO)
    }

    /// [`SimCanDrive::with`], starting the bus clock at `t0`.
    pub fn with_start(
        cfg: OdriveConfig,
        bus_cfg: InProcConfig,
        node_cfg: impl Fn(NodeId) -> SimNodeConfig,
        t0: Instant,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let clock = SimClock::new();
        clock.set(t0);
        let bus = InProcBus::new(bus_cfg, clock.clone());
        let mk = |n: u8| {
            let mut c = node_cfg(NodeId::new(n).expect("validated"));
            c.protocol = cfg.protocol;
            c
        };
        let pair = SimDrivePair::on_bus(&bus, mk(cfg.left_node), mk(cfg.right_node), cfg.geometry);
        let base = OdriveBase::new(bus.attach("host"), cfg)?;
        Ok(SimCanDrive {
            base,
            pair,
            bus,
            clock,
            substep: Duration::from_millis(1),
            moved: BodyMotion::default(),
        })
    }

    pub fn bus(&self) -> &InProcBus {
        &self.bus
    }
    /// The bus clock's time (the last `now` the rig was advanced to).
    pub fn now(&self) -> Instant {
        use runtime::hal::Clock;
        self.clock.now()
    }
    pub fn set_substep(&mut self, d: Duration) {
        self.substep = d.max(Duration::from_micros(10));
    }

    /// Steps the nodes (and the wire) up to `now`; the base is not called.
    pub fn advance_to(&mut self, now: Instant) {
        use runtime::hal::Clock;
        while self.clock.now() < now {
            let t = (self.clock.now() + self.substep).min(now);
            self.clock.set(t);
            let m = self.pair.step(t);
            self.moved.dx_m += m.dx_m;
            self.moved.dyaw_rad += m.dyaw_rad;
        }
    }

    /// Body motion accumulated since the last call.
    pub fn take_body_motion(&mut self) -> BodyMotion {
        core::mem::take(&mut self.moved)
    }

    /// Braking shutdown on the simulated clock: zero velocity, step the nodes until each
    /// wheel's estimates say it stopped (or `stop_settle_timeout`), then IDLE. Returns the
    /// simulated time it took.
    pub fn shutdown_braking(&mut self) -> Result<Duration, HalError> {
        let t0 = self.now();
        self.base.begin_shutdown(t0)?;
        let bound = self.base.config().stop_settle_timeout * 2;
        let mut t = t0;
        loop {
            t = t + self.substep;
            self.advance_to(t);
            if self.base.poll_shutdown(t)? {
                // Let the IDLE frames reach the nodes (three frames' wire time and more).
                self.advance_to(t + Duration::from_millis(1));
                return Ok(t.saturating_since(t0));
            }
            if t.saturating_since(t0) > bound {
                return Err(HalError::Timeout {
                    what: "braking shutdown (IDLE not sent)",
                });
            }
        }
    }

    /// Starts the base at `now` and steps until it is ready (or the start-up times out).
    /// Returns the time it became ready.
    pub fn start_and_wait(&mut self, now: Instant) -> Result<Instant, HalError> {
        self.advance_to(now);
        self.base.start(now)?;
        let mut t = now;
        loop {
            t = t + self.substep;
            self.advance_to(t);
            self.base.service(t)?;
            if self.base.is_ready() {
                return Ok(t);
            }
        }
    }
}

impl Drop for SimCanDrive {
    fn drop(&mut self) {
        if self.base.is_started() {
            let _ = self.shutdown_braking();
            // The simulated world runs on until both wheels are at rest (a coasting wheel
            // takes a while), so the bus log shows where they stopped. Bounded: 3 s.
            let end = self.now() + Duration::from_secs(3);
            while self.now() < end
                && (self.pair.left.vel_rev_s() != 0.0 || self.pair.right.vel_rev_s() != 0.0)
            {
                let t = self.now() + Duration::from_millis(10);
                self.advance_to(t);
            }
            // One more heartbeat period (ten encoder periods): the estimates at rest and
            // each drive's heartbeat are on the wire too, so a post-mortem has the drive's
            // own report of a fault even when the base caught it first from the estimates.
            let t = self.now() + super::sim::HEARTBEAT_PERIOD;
            self.advance_to(t);
        }
    }
}

impl DriveBase for SimCanDrive {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        self.base.execute(action)
    }
    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        self.advance_to(now);
        self.base.poll_motion(now)
    }
    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        self.advance_to(now);
        self.base.keep_alive(now)
    }
    fn stop(&mut self) -> Result<(), HalError> {
        self.base.stop()
    }
    fn status(&mut self) -> BaseStatus {
        self.base.status()
    }
    fn motion_timeout(&self) -> Duration {
        self.base.motion_timeout()
    }
}
