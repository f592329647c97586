//! Keypoint features, matching and the paper's per-step quantities, in fixed-capacity storage.
//!
//! Everything here is computed every control step, so nothing allocates: keypoints live in
//! `heapless::Vec`s sized by [`MAX_KEYPOINTS`], descriptors in fixed arrays.
//!
//! - [`match_features`]: mutual nearest neighbour on L2 descriptor distance + Lowe ratio test.
//! - [`MatchSet`]: the paper's 8-d vector per match, `(u, v, du, dv, s, d0, d1, d2)`.
//! - [`fusion_weight`]: `w_global = (cos_dist(g_obs, g_goal) + (1 - n/n_max)) / 2`.
//! - [`self_supervised_reward`]: `w_match * Δn_match + 1[success] * r_success`.

use heapless::Vec as HVec;

/// Keypoints per image (the paper's n_keypoints = n_max).
pub const MAX_KEYPOINTS: usize = 48;
/// Largest local-descriptor size supported (XFeat: 64).
pub const MAX_DESC_DIM: usize = 64;
/// Largest global-descriptor size supported (e.g. VLAD K=64 x 64, or a PCA'd version).
pub const MAX_GLOBAL_DIM: usize = 4096;
/// Size of the per-match feature vector.
pub const MATCH_FEATURE_DIM: usize = 8;
/// Size of the compressed descriptor code in the per-match vector.
pub const DESC_CODE_DIM: usize = 3;
/// Lowe ratio used by the paper's setting.
pub const DEFAULT_RATIO: f32 = 0.8;

/// One detected keypoint with its L2-normalised descriptor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    /// Pixel coordinates in the extractor's input image.
    pub x: f32,
    pub y: f32,
    /// Detection score in [0, 1].
    pub score: f32,
    /// First `Features::desc_dim` entries are used.
    pub desc: [f32; MAX_DESC_DIM],
}

impl Default for Keypoint {
    fn default() -> Self {
        Keypoint {
            x: 0.0,
            y: 0.0,
            score: 0.0,
            desc: [0.0; MAX_DESC_DIM],
        }
    }
}

/// Local + global features of one image.
#[derive(Clone, Debug)]
pub struct Features {
    /// Image size the keypoint coordinates refer to.
    pub width: u32,
    pub height: u32,
    pub desc_dim: usize,
    pub keypoints: HVec<Keypoint, MAX_KEYPOINTS>,
    /// L2-normalised global descriptor.
    pub global: HVec<f32, MAX_GLOBAL_DIM>,
}

impl Features {
    /// Empty features for images of `width x height`. Heap-allocated once (the struct is
    /// ~30 KB), reused every step.
    pub fn boxed(width: u32, height: u32, desc_dim: usize) -> Box<Self> {
        Box::new(Features {
            width,
            height,
            desc_dim: desc_dim.min(MAX_DESC_DIM),
            keypoints: HVec::new(),
            global: HVec::new(),
        })
    }

    pub fn clear(&mut self) {
        self.keypoints.clear();
        self.global.clear();
    }

    /// Copies `other` into `self` without allocating.
    pub fn copy_from(&mut self, other: &Features) {
        self.width = other.width;
        self.height = other.height;
        self.desc_dim = other.desc_dim;
        self.keypoints.clear();
        for k in &other.keypoints {
            let _ = self.keypoints.push(*k);
        }
        self.global.clear();
        let _ = self.global.extend_from_slice(&other.global);
    }
}

/// Projection of a local descriptor to the 3-d code in the per-match vector. The paper
/// compresses descriptors "to a three dimensional vector"; we use a fixed linear map (a PCA
/// fitted by `models`, or the default orthonormal projection until one is fitted).
#[derive(Clone, Debug)]
pub struct DescriptorCode {
    pub rows: [[f32; MAX_DESC_DIM]; DESC_CODE_DIM],
}

impl DescriptorCode {
    /// Deterministic projection onto three fixed orthonormal directions (Hadamard-like sign
    /// patterns). Used until a PCA is fitted on real descriptors.
    pub fn default_for(desc_dim: usize) -> Self {
        let mut rows = [[0.0f32; MAX_DESC_DIM]; DESC_CODE_DIM];
        let n = desc_dim.clamp(1, MAX_DESC_DIM);
        let scale = 1.0 / (n as f32).sqrt();
        for (r, row) in rows.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().take(n).enumerate() {
                // Walsh functions 1, 2, 3: mutually orthogonal for n a multiple of 4.
                let bit = ((j >> r) & 1) as i32;
                *v = if bit == 0 { scale } else { -scale };
            }
        }
        DescriptorCode { rows }
    }

    #[inline]
    pub fn apply(&self, desc: &[f32; MAX_DESC_DIM], dim: usize) -> [f32; DESC_CODE_DIM] {
        let mut out = [0.0; DESC_CODE_DIM];
        for (o, row) in out.iter_mut().zip(&self.rows) {
            *o = row[..dim]
                .iter()
                .zip(&desc[..dim])
                .map(|(a, b)| a * b)
                .sum();
        }
        out
    }
}

/// One match: indices into the observation's and the goal's keypoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MatchPair {
    pub obs: u8,
    pub goal: u8,
}

/// The matches of one step as the policy consumes them: up to [`MAX_KEYPOINTS`] rows of the
/// paper's 8-d vector, zero rows (mask 0) where there is no match.
#[derive(Clone, Debug)]
pub struct MatchSet {
    pub pairs: HVec<MatchPair, MAX_KEYPOINTS>,
    pub rows: [[f32; MATCH_FEATURE_DIM]; MAX_KEYPOINTS],
    pub mask: [f32; MAX_KEYPOINTS],
}

impl Default for MatchSet {
    fn default() -> Self {
        MatchSet {
            pairs: HVec::new(),
            rows: [[0.0; MATCH_FEATURE_DIM]; MAX_KEYPOINTS],
            mask: [0.0; MAX_KEYPOINTS],
        }
    }
}

impl MatchSet {
    pub fn n_match(&self) -> usize {
        self.pairs.len()
    }
}

#[inline]
fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Mutual nearest neighbour on L2 descriptor distance, with Lowe's ratio test applied in
/// both directions (best / second-best distance < `ratio`). Fills `out.pairs` only.
pub fn mutual_nn_matches(obs: &Features, goal: &Features, ratio: f32, out: &mut MatchSet) {
    out.pairs.clear();
    let d = obs.desc_dim.min(goal.desc_dim);
    let no = obs.keypoints.len();
    let ng = goal.keypoints.len();
    if no == 0 || ng == 0 {
        return;
    }
    // Distance matrix on the stack: 48 x 48 f32 = 9 KB.
    let mut dist = [[0.0f32; MAX_KEYPOINTS]; MAX_KEYPOINTS];
    for (i, ko) in obs.keypoints.iter().enumerate() {
        for (j, kg) in goal.keypoints.iter().enumerate() {
            dist[i][j] = sq_dist(&ko.desc[..d], &kg.desc[..d]);
        }
    }
    let r2 = ratio * ratio; // distances are squared
    let mut best_goal_for_obs = [u8::MAX; MAX_KEYPOINTS];
    for (i, best) in best_goal_for_obs.iter_mut().enumerate().take(no) {
        let (b, b1, b2) = best_two(dist[i][..ng].iter().copied());
        if ng == 1 || b1 < r2 * b2 {
            *best = b as u8;
        }
    }
    for j in 0..ng {
        let (b, b1, b2) = best_two(dist[..no].iter().map(|row| row[j]));
        let passes = no == 1 || b1 < r2 * b2;
        if passes && best_goal_for_obs[b] as usize == j {
            let _ = out.pairs.push(MatchPair {
                obs: b as u8,
                goal: j as u8,
            });
        }
    }
    // Order by observation index so the rows are deterministic.
    out.pairs.sort_unstable_by_key(|p| p.obs);
}

/// (argmin, min, second min) of a sequence.
#[inline]
fn best_two(it: impl Iterator<Item = f32>) -> (usize, f32, f32) {
    let (mut bi, mut b1, mut b2) = (0, f32::INFINITY, f32::INFINITY);
    for (i, v) in it.enumerate() {
        if v < b1 {
            b2 = b1;
            b1 = v;
            bi = i;
        } else if v < b2 {
            b2 = v;
        }
    }
    (bi, b1, b2)
}

/// Matches `obs` against `goal` and fills the paper's 8-d rows:
/// `u, v` = observation keypoint in [0, 1] image coordinates, `du, dv` = displacement to the
/// matched goal keypoint (goal - obs, same units), `s` = the observation keypoint's score,
/// `d0..d2` = 3-d code of the observation descriptor. Unmatched rows are zero with mask 0.
pub fn match_features(
    obs: &Features,
    goal: &Features,
    code: &DescriptorCode,
    ratio: f32,
    out: &mut MatchSet,
) {
    mutual_nn_matches(obs, goal, ratio, out);
    out.rows = [[0.0; MATCH_FEATURE_DIM]; MAX_KEYPOINTS];
    out.mask = [0.0; MAX_KEYPOINTS];
    let (w, h) = (obs.width.max(1) as f32, obs.height.max(1) as f32);
    for (r, p) in out.pairs.iter().enumerate() {
        let ko = &obs.keypoints[p.obs as usize];
        let kg = &goal.keypoints[p.goal as usize];
        let c = code.apply(&ko.desc, obs.desc_dim);
        out.rows[r] = [
            ko.x / w,
            ko.y / h,
            (kg.x - ko.x) / w,
            (kg.y - ko.y) / h,
            ko.score,
            c[0],
            c[1],
            c[2],
        ];
        out.mask[r] = 1.0;
    }
}

/// Cosine distance `1 - cos(a, b)`, in [0, 2]; 1 when either vector is zero.
pub fn cosine_distance(a: &[f32], b: &[f32]) -> f32 {
    let (mut ab, mut aa, mut bb) = (0.0f32, 0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(b) {
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    if aa <= 0.0 || bb <= 0.0 {
        return 1.0;
    }
    1.0 - ab / (aa.sqrt() * bb.sqrt())
}

/// The paper's fusion weight `w_global = (cos_dist(g_obs, g_goal) + (1 - n/n_max)) / 2`,
/// clamped to [0, 1] so the combination stays convex (cosine distance can exceed 1 for
/// descriptors with negative entries). `w_local = 1 - w_global`.
pub fn fusion_weight(g_obs: &[f32], g_goal: &[f32], n_match: usize, n_max: usize) -> f32 {
    fusion_weight_from_cos_dist(cosine_distance(g_obs, g_goal), n_match, n_max)
}

/// [`fusion_weight`] from an already computed `cos_dist(g_obs, g_goal)` (the control loop
/// also needs the distance itself, for the arrival check).
pub fn fusion_weight_from_cos_dist(cos_dist: f32, n_match: usize, n_max: usize) -> f32 {
    let frac = if n_max == 0 {
        0.0
    } else {
        (n_match.min(n_max) as f32) / n_max as f32
    };
    ((cos_dist + (1.0 - frac)) * 0.5).clamp(0.0, 1.0)
}

/// Constants of the paper's self-supervised reward (the paper does not publish them).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardConfig {
    pub w_match: f32,
    pub r_success: f32,
}

/// `w_match * (n_now - n_prev) + 1[success] * r_success`. No distance to the goal is used.
pub fn self_supervised_reward(
    cfg: &RewardConfig,
    n_prev: usize,
    n_now: usize,
    success: bool,
) -> f32 {
    let dn = n_now as f32 - n_prev as f32;
    cfg.w_match * dn + if success { cfg.r_success } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feats(points: &[(f32, f32, [f32; 4])]) -> Box<Features> {
        let mut f = Features::boxed(100, 100, 4);
        for &(x, y, d) in points {
            let mut k = Keypoint {
                x,
                y,
                score: 0.5,
                ..Default::default()
            };
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            for (i, v) in d.iter().enumerate() {
                k.desc[i] = v / n;
            }
            f.keypoints.push(k).unwrap();
        }
        f
    }

    #[test]
    fn mutual_nn_finds_true_pairs_and_rejects_ambiguous() {
        let obs = feats(&[
            (10.0, 10.0, [1.0, 0.0, 0.0, 0.0]),
            (20.0, 20.0, [0.0, 1.0, 0.0, 0.0]),
            (30.0, 30.0, [0.0, 0.0, 1.0, 0.0]),
        ]);
        // Goal: first two distinct, the third's descriptor is ambiguous between two goal points.
        let goal = feats(&[
            (12.0, 11.0, [1.0, 0.05, 0.0, 0.0]),
            (25.0, 20.0, [0.0, 1.0, 0.05, 0.0]),
            (40.0, 40.0, [0.0, 0.0, 1.0, 0.01]),
            (50.0, 50.0, [0.0, 0.0, 1.0, -0.01]),
        ]);
        let mut m = MatchSet::default();
        let code = DescriptorCode::default_for(4);
        match_features(&obs, &goal, &code, DEFAULT_RATIO, &mut m);
        assert_eq!(m.n_match(), 2, "{:?}", m.pairs);
        assert_eq!(m.pairs[0], MatchPair { obs: 0, goal: 0 });
        assert_eq!(m.pairs[1], MatchPair { obs: 1, goal: 1 });
        // Row layout: u, v, du, dv, s, code...
        assert!((m.rows[0][0] - 0.10).abs() < 1e-6);
        assert!((m.rows[0][2] - 0.02).abs() < 1e-6);
        assert!((m.rows[0][3] - 0.01).abs() < 1e-6);
        assert_eq!(m.rows[0][4], 0.5);
        assert_eq!(m.mask[..3], [1.0, 1.0, 0.0]);
        assert_eq!(m.rows[2], [0.0; 8]);
    }

    #[test]
    fn fusion_weight_follows_the_paper() {
        let g = [1.0, 0.0];
        // Same image, all matched: rely fully on local features.
        assert_eq!(fusion_weight(&g, &g, 48, 48), 0.0);
        // Orthogonal globals, nothing matched: rely fully on the global branch.
        assert_eq!(fusion_weight(&g, &[0.0, 1.0], 0, 48), 1.0);
        // Half way.
        assert!((fusion_weight(&g, &g, 24, 48) - 0.25).abs() < 1e-6);
        // Opposite globals would exceed 1: clamped.
        assert_eq!(fusion_weight(&g, &[-1.0, 0.0], 0, 48), 1.0);
    }

    #[test]
    fn reward_has_no_distance_term() {
        let cfg = RewardConfig {
            w_match: 0.1,
            r_success: 10.0,
        };
        assert!((self_supervised_reward(&cfg, 10, 15, false) - 0.5).abs() < 1e-6);
        assert!((self_supervised_reward(&cfg, 15, 10, false) + 0.5).abs() < 1e-6);
        assert!((self_supervised_reward(&cfg, 15, 15, true) - 10.0).abs() < 1e-6);
    }

    #[test]
    fn default_code_rows_are_orthonormal() {
        let c = DescriptorCode::default_for(64);
        for a in 0..3 {
            for b in 0..3 {
                let dot: f32 = (0..64).map(|j| c.rows[a][j] * c.rows[b][j]).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-5, "{a}{b}: {dot}");
            }
        }
    }
}
