//! Hardware-abstraction layer: what a robot backend must provide.
//!
//! A backend is a [`Camera`] + a [`DriveBase`] + a [`Clock`]. `drivers` implements them for a
//! real robot (V4L2 camera, CAN drive base, monotonic clock); `sim_backend` implements them
//! for the simulator (rendered camera, simulated base, simulated clock).
//!
//! Hot-path methods (`capture`, `execute`, `poll_motion`) are called once per control step and
//! must not allocate; errors are a small enum with no owned strings.

use crate::msg::{Action, BaseStatus, Frame, Instant, MotionReport};
use core::time::Duration;

/// Errors a hardware backend reports on the hot path. No `String`s: these are built every
/// step in the worst case, and must not allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum HalError {
    /// The device did not answer in time (`what` names it, e.g. "camera frame").
    #[error("timeout waiting for {what}")]
    Timeout { what: &'static str },
    /// The device went away (unplugged camera, CAN interface down).
    #[error("{what} disconnected")]
    Disconnected { what: &'static str },
    /// An OS error code from a device call.
    #[error("{what}: os error {code}")]
    Io { what: &'static str, code: i32 },
    /// The device answered with something that breaks the protocol.
    #[error("protocol error: {0}")]
    Protocol(&'static str),
    /// The drive reported a fault (error bits as the drive reports them).
    #[error("drive fault on {what}: error bits {bits:#010x}")]
    DriveFault { what: &'static str, bits: u32 },
    /// A transmit queue is full; the caller must not busy-retry inside the loop.
    #[error("{what}: transmit queue full")]
    WouldBlock { what: &'static str },
    /// A frame of the wrong size was supplied or produced.
    #[error("frame size mismatch: expected {expected_w}x{expected_h}, got {got_w}x{got_h}")]
    FrameSize {
        expected_w: u32,
        expected_h: u32,
        got_w: u32,
        got_h: u32,
    },
}

/// Time source for the loop. Real robots use a monotonic clock; the simulator supplies a
/// clock that only moves when simulated time is advanced (sleeping advances it).
pub trait Clock {
    fn now(&self) -> Instant;
    /// Blocks (or advances simulated time) until `now() >= t`.
    ///
    /// Real clocks sleep coarsely and then spin for the last `spin` so the wake-up lands on
    /// the deadline; simulated clocks jump straight to `t`.
    fn sleep_until(&self, t: Instant, spin: Duration);
}

/// A camera that delivers the freshest frame it has.
pub trait Camera {
    /// Size of the frames `capture` writes.
    fn resolution(&self) -> (u32, u32);
    /// Writes the newest available frame into `out` (allocated by the caller with
    /// [`Frame::new`] at `resolution()`), with its capture timestamp. Must not allocate.
    fn capture(&mut self, out: &mut Frame) -> Result<(), HalError>;
}

/// A differential-drive base that executes the method's discrete actions.
pub trait DriveBase {
    /// Starts executing `action`; returns once the command has been issued (not completed).
    fn execute(&mut self, action: Action) -> Result<(), HalError>;
    /// Polls the motion started by the last `execute`: `Ok(None)` while it is still running,
    /// `Ok(Some(report))` once finished. `now` is the loop clock's time.
    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError>;
    /// Called on a step that issues no command (an overrun under `overrun_policy = skip`):
    /// keeps the drives fed at rest and reports faults, so a loop that is alive but late
    /// does not trip the drives' own watchdog the way a dead one would. Must not move the
    /// wheels. Default: nothing to feed.
    fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
        let _ = now;
        Ok(())
    }
    /// Stops the wheels now (zero velocity; the base may stay enabled). Must be safe to call
    /// at any time, repeatedly, including after errors.
    fn stop(&mut self) -> Result<(), HalError>;
    /// Health and motion state.
    fn status(&mut self) -> BaseStatus;
    /// Longest time one action may take before the loop treats it as a fault.
    fn motion_timeout(&self) -> Duration {
        Duration::from_secs(5)
    }
}

impl<T: Clock + ?Sized> Clock for &T {
    fn now(&self) -> Instant {
        (**self).now()
    }
    fn sleep_until(&self, t: Instant, spin: Duration) {
        (**self).sleep_until(t, spin)
    }
}

/// A borrowed or boxed camera or drive base is the device: every call goes to the one
/// behind it.
macro_rules! forward_devices {
    ($($ty:ty),+) => {$(
        impl<T: Camera + ?Sized> Camera for $ty {
            fn resolution(&self) -> (u32, u32) {
                (**self).resolution()
            }
            fn capture(&mut self, out: &mut Frame) -> Result<(), HalError> {
                (**self).capture(out)
            }
        }

        impl<T: DriveBase + ?Sized> DriveBase for $ty {
            fn execute(&mut self, action: Action) -> Result<(), HalError> {
                (**self).execute(action)
            }
            fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
                (**self).poll_motion(now)
            }
            fn keep_alive(&mut self, now: Instant) -> Result<(), HalError> {
                (**self).keep_alive(now)
            }
            fn stop(&mut self) -> Result<(), HalError> {
                (**self).stop()
            }
            fn status(&mut self) -> BaseStatus {
                (**self).status()
            }
            fn motion_timeout(&self) -> Duration {
                (**self).motion_timeout()
            }
        }
    )+};
}
forward_devices!(&mut T, Box<T>);
