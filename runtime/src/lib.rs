//! kprl runtime: the part of kprl that runs on the robot.
//!
//! - [`hal`]: the hardware-abstraction traits ([`hal::Camera`], [`hal::DriveBase`],
//!   [`hal::Clock`]) that `drivers` (real hardware) and `sim_backend` (simulator) implement.
//! - [`msg`]: the message types they exchange ([`msg::Frame`], [`msg::Action`], ...).
//! - [`features`]: fixed-capacity keypoint features, mutual-nearest-neighbour matching, the
//!   paper's 8-d per-match vectors, fusion weight and self-supervised reward.
//! - [`perception`] / [`policy`]: the extractor and policy interfaces the loop calls.
//! - [`template`]: where, and how small, the goal image appears in the current view.
//! - [`scan_memory`]: the turns commanded since the last forward step and the best heading.
//! - [`open_space`]: the free distance ahead, estimated from the view.
//! - [`control`]: the fixed-latency control loop.
//! - [`config`]: the robot TOML configuration, validated.
//! - [`stats`]: per-stage latency histograms and the run summary.
//! - [`alloc_scope`]: marks tract's inference for allocation counters.
//!
//! This crate never names a driver or the simulator; binaries wire a backend into the loop.

pub mod alloc_scope;
pub mod arrival;
pub mod clock;
pub mod config;
pub mod control;
pub mod features;
pub mod hal;
pub mod msg;
pub mod onnx_extractor;
pub mod onnx_policy;
pub mod open_space;
pub mod perception;
pub mod placeholder;
pub mod policy;
pub mod policy_arch;
pub mod scan_memory;
pub mod simd;
pub mod stats;
pub mod template;

pub use hal::{Camera, Clock, DriveBase, HalError};
pub use msg::{Action, Frame, Instant};
