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
pub mod plot;
pub mod ppo;
pub mod probe;
pub mod recipe;
pub mod template_metric;

pub use env::{EnvConfig, Obs, RewardKind, Teacher, Worker};

/// Rank AUC: the probability that a positive scores above a negative, ties counting half
/// (0 when either side is empty). Sorts `neg`.
pub fn rank_auc(pos: &[f32], neg: &mut [f32]) -> f64 {
    neg.sort_by(f32::total_cmp);
    let mut wins = 0.0f64;
    for p in pos {
        let below = neg.partition_point(|n| n < p);
        let ties = neg[below..].partition_point(|n| n <= p);
        wins += below as f64 + 0.5 * ties as f64;
    }
    wins / (pos.len() * neg.len()).max(1) as f64
}
pub use net::{Net, SeqInput, SeqOutput};
pub use ppo::{TrainConfig, Trainer, UpdateStats};

#[cfg(test)]
mod tests {
    #[test]
    fn rank_auc_counts_wins_and_half_ties() {
        // Pairs (2,1) win, (2,2) tie, (3,1) and (3,2) win: 3.5 of 4.
        assert_eq!(super::rank_auc(&[2.0, 3.0], &mut [2.0, 1.0]), 0.875);
        assert_eq!(super::rank_auc(&[], &mut [1.0]), 0.0);
    }
}
