//! kprl simulator backend: procedural indoor scenes, a fast 2.5-D renderer, the Active
//! Neural SLAM actuation noise, ImageNav episodes and metrics, and the HAL implementation
//! (`SimCamera`, `SimDriveBase`) that lets the control loop drive a simulated robot.
//!
//! Start with [`SimBackend::new`]; scenes come from [`Scene::generate`] /
//! [`Scene::default_scene`]; episodes from [`episode::sample_episodes`].

pub mod backend;
pub mod episode;
pub mod map;
pub mod motion;
pub mod nav;
pub mod render;
pub mod rng;
pub mod scene;
pub mod texture;

pub use backend::{SimBackend, SimCamera, SimConfig, SimDriveBase};
pub use episode::{Episode, EpisodeOutcome, EpisodeSet, MAX_STEPS};
pub use motion::Pose;
pub use render::Renderer;
pub use scene::{Scene, Split, TEST_SCENE_SEEDS, TRAIN_SCENE_SEEDS, VAL_SCENE_SEEDS};

/// Errors from setup-time simulator calls (never on the per-step hot path).
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown split {0:?}; expected \"train\", \"val\" or \"test\"")]
    BadSplit(String),
    #[error("episode is for scene {episode} but the simulator runs scene {scene}")]
    SceneMismatch { episode: u64, scene: u64 },
    #[error("pose ({x:.2}, {y:.2}) is not navigable in scene {scene} (inside a wall or furniture, or outside the map)")]
    NotNavigable { x: f64, y: f64, scene: u64 },
    #[error("goal ({x:.2}, {y:.2}) is not reachable in scene {scene}")]
    Unreachable { x: f64, y: f64, scene: u64 },
    #[error("episode index {index} out of range: the set has {len} episodes")]
    EpisodeIndex { index: usize, len: usize },
    #[error("could not sample {wanted} episodes in scene {scene} (got {got})")]
    Sampling {
        scene: u64,
        wanted: usize,
        got: usize,
    },
    #[error("frame is {got_w}x{got_h} but the simulator renders {want_w}x{want_h}")]
    FrameSize {
        want_w: u32,
        want_h: u32,
        got_w: u32,
        got_h: u32,
    },
    #[error("no episode is set; call SimBackend::set_episode first")]
    NoEpisode,
    // The cause is part of the message (not a `#[source]`), so `{:#}` chains in anyhow
    // don't print it twice.
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
    #[error("{path}: not a valid episode file: {error}")]
    Json {
        path: String,
        error: serde_json::Error,
    },
}
