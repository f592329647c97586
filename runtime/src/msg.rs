//! Messages shared by the loop, the drivers and the simulator. They live here so that
//! `drivers` and `sim_backend` share them without depending on each other.

use core::fmt;
use core::ops::{Add, Sub};
use core::time::Duration;

/// A point in time on a [`crate::hal::Clock`], in nanoseconds since that clock's origin.
///
/// Real clocks count from process start; the simulated clock counts simulated time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Instant(pub u64);

impl Instant {
    pub const ZERO: Instant = Instant(0);

    pub fn from_nanos(ns: u64) -> Self {
        Instant(ns)
    }
    pub fn as_nanos(self) -> u64 {
        self.0
    }
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }
    /// `self - earlier`, or zero if `earlier` is later.
    pub fn saturating_since(self, earlier: Instant) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }
    /// Signed `self - other` in nanoseconds.
    pub fn signed_nanos_since(self, other: Instant) -> i64 {
        self.0 as i64 - other.0 as i64
    }
}

impl Add<Duration> for Instant {
    type Output = Instant;
    fn add(self, d: Duration) -> Instant {
        Instant(self.0.saturating_add(d.as_nanos() as u64))
    }
}

impl Sub<Duration> for Instant {
    type Output = Instant;
    fn sub(self, d: Duration) -> Instant {
        Instant(self.0.saturating_sub(d.as_nanos() as u64))
    }
}

impl fmt::Display for Instant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:.6} s", self.as_secs_f64())
    }
}

/// The method's three discrete actions (no learned STOP, as in the paper).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Action {
    /// Move forward 0.25 m.
    Forward,
    /// Turn left (counter-clockwise seen from above) 10 degrees.
    TurnLeft,
    /// Turn right (clockwise) 10 degrees.
    TurnRight,
}

impl Action {
    pub const ALL: [Action; 3] = [Action::Forward, Action::TurnLeft, Action::TurnRight];
    pub const COUNT: usize = 3;
    /// Nominal forward step in metres.
    pub const FORWARD_M: f64 = 0.25;
    /// Nominal turn step in degrees.
    pub const TURN_DEG: f64 = 10.0;

    /// Index into the policy's logits: 0 forward, 1 left, 2 right.
    pub fn index(self) -> usize {
        match self {
            Action::Forward => 0,
            Action::TurnLeft => 1,
            Action::TurnRight => 2,
        }
    }

    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }

    /// Nominal motion as (forward metres, counter-clockwise yaw radians).
    pub fn nominal_motion(self) -> (f64, f64) {
        let turn = Self::TURN_DEG.to_radians();
        match self {
            Action::Forward => (Self::FORWARD_M, 0.0),
            Action::TurnLeft => (0.0, turn),
            Action::TurnRight => (0.0, -turn),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Action::Forward => "forward",
            Action::TurnLeft => "left",
            Action::TurnRight => "right",
        }
    }
}

/// One RGB8 camera frame in a buffer allocated once and reused for every capture.
#[derive(Clone, Debug)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// Row-major RGB8, `width * height * 3` bytes. Never resized after construction.
    pub rgb: Vec<u8>,
    /// When the image was exposed, on the backend's clock (V4L timestamp on a robot).
    pub t_capture: Instant,
    /// Capture sequence number from the camera (gaps mean dropped frames).
    pub seq: u64,
}

impl Frame {
    /// Allocates a black frame. Call once per buffer, outside the hot loop.
    pub fn new(width: u32, height: u32) -> Self {
        Frame {
            width,
            height,
            rgb: vec![0; width as usize * height as usize * 3],
            t_capture: Instant::ZERO,
            seq: 0,
        }
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Copies `other` into this frame's buffer without allocating (sizes must match).
    pub fn copy_from(&mut self, other: &Frame) -> bool {
        if self.width != other.width || self.height != other.height {
            return false;
        }
        self.rgb.copy_from_slice(&other.rgb);
        self.t_capture = other.t_capture;
        self.seq = other.seq;
        true
    }

    /// Luma (BT.601) of pixel (x, y) in 0..=255.
    #[inline]
    pub fn luma(&self, x: usize, y: usize) -> f32 {
        let i = (y * self.width as usize + x) * 3;
        0.299 * self.rgb[i] as f32 + 0.587 * self.rgb[i + 1] as f32 + 0.114 * self.rgb[i + 2] as f32
    }
}

/// What the drive base reports about itself.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BaseStatus {
    /// False when the base has a fault that prevents motion (drive error, lost heartbeat).
    pub healthy: bool,
    /// True while a commanded motion is still being executed.
    pub moving: bool,
    /// The last motion was shortened by an obstacle (simulator; bumpers on a robot).
    pub collided: bool,
    /// Raw drive error bits, if the drive reports them (0 = none).
    pub error_bits: u32,
}

/// What one motion actually did, as measured by the base (odometry / simulator).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MotionReport {
    /// Distance travelled in metres (path length, for SPL).
    pub distance_m: f64,
    /// Signed yaw change, radians, counter-clockwise positive.
    pub yaw_rad: f64,
    pub collided: bool,
}
