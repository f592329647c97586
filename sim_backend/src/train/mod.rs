//! Offline training of the KeypointRL policy in the simulator: recurrent PPO (GAE, clipped
//! policy and value losses, Adam, global gradient-norm clipping, linear LR decay, state reset
//! at episode boundaries) over environments stepped in parallel worker threads, each running
//! the same extractor the robot runs.
//!
//! Output: safetensors checkpoints (`models::policy` exports them to ONNX), a CSV log, and
//! `train_state.json` to resume from.

pub mod arrival;
pub mod env;
pub mod net;
pub mod open_space;
pub mod ppo;
pub mod probe;
pub mod template_metric;

pub use env::{EnvConfig, Obs, RewardKind, Teacher, Worker};
pub use net::{Net, SeqInput, SeqOutput};
pub use ppo::{TrainConfig, Trainer, UpdateStats};
