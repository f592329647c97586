//! Self-decided arrival rules: what a robot, which has no success signal, reads from the
//! step it has just computed to decide it is at the goal. The loop applies them through
//! `control::ArrivalCheck`; `control.arrival` in the config picks one.

use crate::features::{MatchRule, PAPER_KEYPOINTS};

/// Self-decided arrival: stop when at least `min_matches` keypoints match the goal image
/// (the published deployed variant of the method uses 15).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct MatchCountArrival {
    pub min_matches: usize,
}

impl MatchCountArrival {
    /// The published deployed variant's count, kept for the ratio matcher at 48 keypoints.
    pub const RATIO_MIN_MATCHES: usize = 15;
    /// The smallest count whose false-positive rate on the `kprl-train arrival` views stays
    /// at or below 0.01 with the default matcher (cosine 0.82, 256 keypoints): precision
    /// 0.807, recall 0.302 on those views.
    pub const COSINE_MIN_MATCHES: usize = 121;

    /// The count used when `control.arrival_min_matches` is unset.
    pub fn default_for(rule: MatchRule) -> usize {
        match rule {
            MatchRule::Cosine { .. } => Self::COSINE_MIN_MATCHES,
            MatchRule::Ratio { .. } => Self::RATIO_MIN_MATCHES,
        }
    }
}

/// Learned arrival: a logistic model of P(success | n_match, cos_dist(g_obs, g_goal)) fitted
/// offline on training-scene views around goals (`kprl-train arrival`), firing when the
/// probability reaches `p_min`. Both inputs are what the loop already computes for the
/// fusion weight, so it costs nothing and allocates nothing.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogisticArrival {
    pub bias: f32,
    /// Weight of `min(n_match, match_scale) / match_scale`.
    pub w_match: f32,
    /// The match count's scale (the fit's keypoint count K): above it the feature saturates.
    /// Files written before the key existed were fitted at 48.
    #[serde(default = "LogisticArrival::paper_scale")]
    pub match_scale: u32,
    /// Weight of the global descriptors' cosine distance (0 = same direction, 2 = opposite).
    pub w_cos: f32,
    /// Fire at this probability or above.
    pub p_min: f32,
}

impl LogisticArrival {
    /// Fitted by `kprl-train arrival` (defaults: 100 goals x 24 views in each of the 8
    /// training scenes, `--max-fpr 0.01`, seed 1) for the default extractor (XFeat f32,
    /// 160x120, 1x) and the default matcher (cosine 0.82, 256 keypoints): precision
    /// 0.805, recall 0.309 on those views. See `docs/arrival.md`.
    pub const COSINE_K256: LogisticArrival = LogisticArrival {
        bias: -3.689_056_2,
        w_match: 9.818_205,
        match_scale: 256,
        w_cos: -1.558_520_3,
        p_min: 0.589_178_8,
    };

    /// The same fit for the ratio matcher (0.8) at 48 keypoints: precision 0.773, recall
    /// 0.256 on those views.
    pub const RATIO_K48: LogisticArrival = LogisticArrival {
        bias: 1.836_030_1,
        w_match: 8.385_293,
        match_scale: PAPER_KEYPOINTS as u32,
        w_cos: -7.621_910_6,
        p_min: 0.613_152_1,
    };

    /// The detector used when `control.arrival_logistic` is unset: the fit for the
    /// matcher's rule. Another extractor or K needs its own fit (`kprl-train arrival`).
    pub fn default_for(rule: MatchRule) -> LogisticArrival {
        match rule {
            MatchRule::Cosine { .. } => Self::COSINE_K256,
            MatchRule::Ratio { .. } => Self::RATIO_K48,
        }
    }

    fn paper_scale() -> u32 {
        PAPER_KEYPOINTS as u32
    }

    /// The match feature: `min(n_match, match_scale) / match_scale`.
    pub fn match_feature(match_scale: u32, n_match: usize) -> f32 {
        let scale = match_scale.max(1) as usize;
        n_match.min(scale) as f32 / scale as f32
    }

    /// P(arrived) for one step's matches and global distance.
    pub fn probability(&self, n_match: usize, cos_dist: f32) -> f32 {
        let z = self.bias
            + self.w_match * Self::match_feature(self.match_scale, n_match)
            + self.w_cos * cos_dist;
        1.0 / (1.0 + (-z).exp())
    }
}
