//! Keypoint features, matching and the paper's per-step quantities, in fixed-capacity storage.
//!
//! Everything here is computed every control step, so nothing allocates: keypoints live in
//! `heapless::Vec`s sized by [`MAX_KEYPOINTS`], descriptors in fixed arrays.
//!
//! - [`match_features`]: mutual nearest neighbour under a [`MatchRule`] (default XFeat's own:
//!   cosine similarity > 0.82; or Lowe's ratio test).
//! - [`MatchSet`]: the paper's 8-d vector per match, `(u, v, du, dv, s, d0, d1, d2)`.
//! - [`fusion_weight`]: `w_global = (cos_dist(g_obs, g_goal) + (1 - n/n_max)) / 2`.
//! - [`self_supervised_reward`]: `w_match * Δn_match + 1[success] * r_success`.

use heapless::Vec as HVec;

/// Most keypoints per image (`models.keypoints`), and so most matches and policy match rows:
/// K keypoints are extracted and matched, the policy sees K rows, and n_max = K.
pub const MAX_KEYPOINTS: usize = 256;
/// The paper's keypoints per image (n_keypoints = n_max = 48, with SuperPoint on 256x256).
pub const PAPER_KEYPOINTS: usize = 48;
/// Keypoints per image by default (`models.keypoints`), chosen with `kprl-eval match-range`:
/// at 160x120 with the cosine rule, 256 keep >= 5 correct matches at 1.5 m from the goal
/// where 48 rarely do, and extract + match stays within the step budget (docs/matching.md).
pub const DEFAULT_KEYPOINTS: usize = 256;
/// Largest local-descriptor size supported (XFeat: 64).
pub const MAX_DESC_DIM: usize = 64;
/// Largest global-descriptor size supported (e.g. VLAD K=64 x 64, or a PCA'd version).
pub const MAX_GLOBAL_DIM: usize = 4096;
/// Size of the per-match feature vector.
pub const MATCH_FEATURE_DIM: usize = 8;
/// Size of the compressed descriptor code in the per-match vector.
pub const DESC_CODE_DIM: usize = 3;
/// XFeat's matching threshold (`min_cossim` of the official `XFeat.match`).
pub const DEFAULT_MIN_COSINE: f32 = 0.82;
/// Lowe ratio for [`MatchRule::Ratio`].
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
    pub obs: u16,
    pub goal: u16,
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

/// `fn $name(obs, goal, d, row, col)`: runs `$tiled` with tiles of 4 rows x 16 columns
/// under AVX2 (checked at run time; one 8-lane register per 8 columns), else 4 x 8 on
/// baseline SSE2.
macro_rules! tiled_dispatch {
    ($(#[$doc:meta])* $name:ident, $avx2:ident, $tiled:ident, $best:ty) => {
        $(#[$doc])*
        fn $name(
            obs: &Features,
            goal: &Features,
            d: usize,
            row: &mut [$best; MAX_KEYPOINTS],
            col: &mut [$best; MAX_KEYPOINTS],
        ) {
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2 (checked above).
                    unsafe { $avx2(obs, goal, d, row, col) };
                    return;
                }
            }
            $tiled::<4, 8>(obs, goal, d, row, col);
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx,avx2")]
        unsafe fn $avx2(
            obs: &Features,
            goal: &Features,
            d: usize,
            row: &mut [$best; MAX_KEYPOINTS],
            col: &mut [$best; MAX_KEYPOINTS],
        ) {
            $tiled::<4, 16>(obs, goal, d, row, col);
        }
    };
}

/// Row and column (argmin, min, second min) of the squared-distance matrix, as
/// [`push_best_two`] over all pairs in order would give, computed in tiles like
/// [`best_cosines`] (each distance summed over `k = 0..d` in order from 0.0: bit-identical).
type BestTwo = (u16, f32, f32);
tiled_dispatch!(
    best_two_sq_dists,
    best_two_sq_dists_avx2,
    best_two_sq_dists_tiled,
    BestTwo
);

/// [`push_best_two`] without branches, on one lane's (argmin, min, second min).
#[inline(always)]
fn select_best_two(b1: &mut f32, b2: &mut f32, ix: &mut u32, v: f32, i: u32) {
    let (lt1, lt2) = (v < *b1, v < *b2);
    let second = if lt2 { v } else { *b2 };
    *b2 = if lt1 { *b1 } else { second };
    *b1 = if lt1 { v } else { *b1 };
    *ix = if lt1 { i } else { *ix };
}

// Index loops on purpose: fixed-size tiles the compiler unrolls into vector registers.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn best_two_sq_dists_tiled<const R: usize, const C: usize>(
    obs: &Features,
    goal: &Features,
    d: usize,
    row: &mut [BestTwo; MAX_KEYPOINTS],
    col: &mut [BestTwo; MAX_KEYPOINTS],
) {
    let (no, ng) = (obs.keypoints.len(), goal.keypoints.len());
    let d = d.min(MAX_DESC_DIM);
    if no == 0 || ng == 0 {
        return;
    }
    let mut gt = [0.0f32; MAX_KEYPOINTS * MAX_DESC_DIM];
    goal_tiles::<C>(goal, d, &mut gt);
    let ng_tiles = ng.div_ceil(C) * C;
    let mut col_1 = [f32::INFINITY; MAX_KEYPOINTS];
    let mut col_2 = [f32::INFINITY; MAX_KEYPOINTS];
    let mut col_i = [0u32; MAX_KEYPOINTS];
    for i0 in (0..no).step_by(R) {
        let rows = obs_rows::<R>(obs, i0);
        let nr = R.min(no - i0);
        let mut row_1 = [[f32::INFINITY; C]; R];
        let mut row_2 = [[f32::INFINITY; C]; R];
        let mut row_i = [[0u32; C]; R];
        for j0 in (0..ng_tiles).step_by(C) {
            // Padding columns are never nearest nor second nearest.
            let acc = tile_sums::<R, C>(&rows, &gt, j0, ng, d, f32::INFINITY, |o, g| {
                let t = o - g;
                t * t
            });
            for r in 0..R {
                for c in 0..C {
                    let j = (j0 + c) as u32;
                    select_best_two(
                        &mut row_1[r][c],
                        &mut row_2[r][c],
                        &mut row_i[r][c],
                        acc[r][c],
                        j,
                    );
                }
            }
            for r in 0..nr {
                let i = (i0 + r) as u32;
                for c in 0..C {
                    let j = j0 + c;
                    select_best_two(&mut col_1[j], &mut col_2[j], &mut col_i[j], acc[r][c], i);
                }
            }
        }
        for r in 0..nr {
            // The two smallest over the lanes (each lane holds its own two smallest); on
            // equal minima the smallest column wins and the other is the second.
            let (mut b1, mut b2, mut bj) = (f32::INFINITY, f32::INFINITY, u32::MAX);
            for c in 0..C {
                let (c1, c2, cj) = (row_1[r][c], row_2[r][c], row_i[r][c]);
                if c1 < b1 || (c1 == b1 && cj < bj) {
                    b2 = if b1 < c2 { b1 } else { c2 };
                    (b1, bj) = (c1, cj);
                } else {
                    b2 = if c1 < b2 { c1 } else { b2 };
                }
            }
            row[i0 + r] = (if bj == u32::MAX { 0 } else { bj as u16 }, b1, b2);
        }
    }
    for j in 0..ng {
        col[j] = (col_i[j] as u16, col_1[j], col_2[j]);
    }
}

/// The goal's descriptors by tile of `C` columns, each tile `MAX_DESC_DIM x C` and
/// contiguous (a `d x n` layout with rows 1 KiB apart thrashed L1: every row of a tile fell
/// in the same few cache sets). Columns past the goal's keypoints stay zero.
#[inline(always)]
fn goal_tiles<const C: usize>(
    goal: &Features,
    d: usize,
    gt: &mut [f32; MAX_KEYPOINTS * MAX_DESC_DIM],
) {
    for (j, kg) in goal.keypoints.iter().enumerate() {
        let tile = &mut gt[(j / C) * MAX_DESC_DIM * C..][..MAX_DESC_DIM * C];
        for k in 0..d {
            tile[k * C + j % C] = kg.desc[k];
        }
    }
}

/// The `R` observation descriptors from row `i0`. The last tile repeats the last row where
/// the count is not a multiple of `R` (callers drop those results).
#[inline(always)]
fn obs_rows<const R: usize>(obs: &Features, i0: usize) -> [&[f32; MAX_DESC_DIM]; R] {
    let last = obs.keypoints.len() - 1;
    core::array::from_fn(|r| &obs.keypoints[(i0 + r).min(last)].desc)
}

/// One `R x C` tile from goal column `j0`: `acc[r][c] = sum over k in 0..d of term(obs_r[k],
/// goal_c[k])`, summed in order from 0.0 as the definition (bit-identical to plain loops),
/// with the whole tile in vector registers. Columns at or past `ng` are set to `pad`.
// Index loops on purpose: fixed-size tiles the compiler unrolls into vector registers.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn tile_sums<const R: usize, const C: usize>(
    rows: &[&[f32; MAX_DESC_DIM]; R],
    gt: &[f32; MAX_KEYPOINTS * MAX_DESC_DIM],
    j0: usize,
    ng: usize,
    d: usize,
    pad: f32,
    term: impl Fn(f32, f32) -> f32,
) -> [[f32; C]; R] {
    let mut acc = [[0.0f32; C]; R];
    let tile = &gt[j0 * MAX_DESC_DIM..][..MAX_DESC_DIM * C];
    for k in 0..d {
        let g: &[f32; C] = tile[k * C..k * C + C].try_into().expect("C columns");
        for r in 0..R {
            let o = rows[r][k];
            for c in 0..C {
                acc[r][c] += term(o, g[c]);
            }
        }
    }
    for a in acc.iter_mut() {
        for v in a[ng.min(j0 + C) - j0..].iter_mut() {
            *v = pad;
        }
    }
    acc
}

tiled_dispatch!(
    /// Best similarity (and its index, first maximum on ties) of every observation row and
    /// goal column of the `obs x goal` cosine matrix, without storing the matrix.
    ///
    /// The matcher's 256 x 256 x 64 product is most of its time. The goal's descriptors are
    /// transposed once into tiles of 8 or 16 columns (64 KiB on the stack), so a tile of 4 observation
    /// rows x 8 or 16 goal columns is a broadcast-multiply-add over `d` with the whole tile in
    /// vector registers and no horizontal sums. Each similarity is still summed over `k = 0..d`
    /// in order from 0.0, as the definition: the values are bit-identical to plain loops.
    best_cosines,
    best_cosines_avx2,
    best_cosines_tiled,
    (u16, f32)
);

/// [`best_cosines`] with tiles of `R` observation rows x `C` goal columns (`C` divides
/// [`MAX_KEYPOINTS`]). Inlined into each caller so it is compiled for its target features.
// Index loops on purpose: fixed-size tiles the compiler unrolls into vector registers.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn best_cosines_tiled<const R: usize, const C: usize>(
    obs: &Features,
    goal: &Features,
    d: usize,
    row: &mut [(u16, f32); MAX_KEYPOINTS],
    col: &mut [(u16, f32); MAX_KEYPOINTS],
) {
    let (no, ng) = (obs.keypoints.len(), goal.keypoints.len());
    let d = d.min(MAX_DESC_DIM);
    if no == 0 || ng == 0 {
        return;
    }
    let mut gt = [0.0f32; MAX_KEYPOINTS * MAX_DESC_DIM];
    goal_tiles::<C>(goal, d, &mut gt);
    let ng_tiles = ng.div_ceil(C) * C;
    // Column bests, updated with branch-free selects (vectorised).
    let mut col_v = [f32::NEG_INFINITY; MAX_KEYPOINTS];
    let mut col_i = [0u32; MAX_KEYPOINTS];
    for i0 in (0..no).step_by(R) {
        let rows = obs_rows::<R>(obs, i0);
        let nr = R.min(no - i0);
        // Per row and lane, the first maximum over the lane's columns; reduced at the end.
        let mut row_v = [[f32::NEG_INFINITY; C]; R];
        let mut row_i = [[0u32; C]; R];
        for j0 in (0..ng_tiles).step_by(C) {
            // Padding columns can never win.
            let acc = tile_sums::<R, C>(&rows, &gt, j0, ng, d, f32::NEG_INFINITY, |o, g| o * g);
            for r in 0..R {
                for c in 0..C {
                    let (v, better) = (acc[r][c], acc[r][c] > row_v[r][c]);
                    row_v[r][c] = if better { v } else { row_v[r][c] };
                    row_i[r][c] = if better { (j0 + c) as u32 } else { row_i[r][c] };
                }
            }
            for r in 0..nr {
                let i = (i0 + r) as u32;
                let (cv, ci) = (&mut col_v[j0..j0 + C], &mut col_i[j0..j0 + C]);
                for c in 0..C {
                    let (v, better) = (acc[r][c], acc[r][c] > cv[c]);
                    cv[c] = if better { v } else { cv[c] };
                    ci[c] = if better { i } else { ci[c] };
                }
            }
        }
        for r in 0..nr {
            // The largest value; on ties the smallest column (the first maximum).
            let (mut bv, mut bj) = (f32::NEG_INFINITY, u32::MAX);
            for c in 0..C {
                let (v, j) = (row_v[r][c], row_i[r][c]);
                if v > bv || (v == bv && j < bj) {
                    (bv, bj) = (v, j);
                }
            }
            row[i0 + r] = (bj as u16, bv);
        }
    }
    for j in 0..ng {
        col[j] = (col_i[j] as u16, col_v[j]);
    }
}

/// How [`mutual_nn_matches`] decides which mutual nearest neighbours are matches.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "rule", rename_all = "lowercase")]
pub enum MatchRule {
    /// XFeat's own rule (`XFeat.match`, `min_cossim = 0.82`): the nearest neighbour by
    /// cosine similarity in both directions, kept when the similarity is above the
    /// threshold. The default: with XFeat at 160x120 it keeps about 7x more correct matches
    /// at 1 m than the ratio test (`kprl-eval match-range`).
    Cosine { min_similarity: f32 },
    /// Lowe's ratio test on squared L2 distance, in both directions (best / second best <
    /// `ratio`). Kept for comparison and for policies trained with it.
    Ratio { ratio: f32 },
}

impl Default for MatchRule {
    fn default() -> Self {
        MatchRule::Cosine {
            min_similarity: DEFAULT_MIN_COSINE,
        }
    }
}

impl MatchRule {
    /// `"cosine"` or `"ratio"`, as in `control.match_rule` and the policy metadata.
    pub fn kind(&self) -> &'static str {
        match self {
            MatchRule::Cosine { .. } => "cosine",
            MatchRule::Ratio { .. } => "ratio",
        }
    }

    /// The rule's threshold: the minimum cosine similarity, or the ratio.
    pub fn threshold(&self) -> f32 {
        match *self {
            MatchRule::Cosine { min_similarity } => min_similarity,
            MatchRule::Ratio { ratio } => ratio,
        }
    }

    /// `kind` plus `threshold`; `None` for an unknown kind.
    pub fn from_parts(kind: &str, threshold: f32) -> Option<MatchRule> {
        match kind {
            "cosine" => Some(MatchRule::Cosine {
                min_similarity: threshold,
            }),
            "ratio" => Some(MatchRule::Ratio { ratio: threshold }),
            _ => None,
        }
    }
}

impl core::fmt::Display for MatchRule {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            MatchRule::Cosine { min_similarity } => write!(f, "cosine >= {min_similarity}"),
            MatchRule::Ratio { ratio } => write!(f, "ratio {ratio}"),
        }
    }
}

/// Mutual nearest neighbours of the observation's and the goal's keypoints under `rule`.
/// Fills `out.pairs` only, ordered by observation index; at most `max_matches` pairs (capped
/// at [`MAX_KEYPOINTS`]): when more pass, the most distinctive are kept (highest cosine
/// similarity, or lowest best / second-best ratio).
pub fn mutual_nn_matches(
    obs: &Features,
    goal: &Features,
    rule: MatchRule,
    max_matches: usize,
    out: &mut MatchSet,
) {
    out.pairs.clear();
    let d = obs.desc_dim.min(goal.desc_dim);
    let no = obs.keypoints.len();
    let ng = goal.keypoints.len();
    if no == 0 || ng == 0 {
        return;
    }
    let max_matches = max_matches.min(MAX_KEYPOINTS);
    // (quality: lower is better, obs, goal) of every accepted pair.
    let mut found: HVec<(f32, u16, u16), MAX_KEYPOINTS> = HVec::new();
    match rule {
        MatchRule::Cosine { min_similarity } => {
            // One pass keeps the best similarity of every row and column: O(n) memory
            // instead of the n x n matrix. First maximum wins ties, as torch's argmax.
            let mut row = [(0u16, f32::NEG_INFINITY); MAX_KEYPOINTS];
            let mut col = [(0u16, f32::NEG_INFINITY); MAX_KEYPOINTS];
            best_cosines(obs, goal, d, &mut row, &mut col);
            for (i, &(j, sim)) in row.iter().enumerate().take(no) {
                if col[j as usize].0 as usize == i && sim > min_similarity {
                    let _ = found.push((-sim, i as u16, j));
                }
            }
        }
        MatchRule::Ratio { ratio } => {
            // The two best distances of every row and column.
            let mut row = [(0u16, f32::INFINITY, f32::INFINITY); MAX_KEYPOINTS];
            let mut col = [(0u16, f32::INFINITY, f32::INFINITY); MAX_KEYPOINTS];
            best_two_sq_dists(obs, goal, d, &mut row, &mut col);
            // Distances are squared, so the ratio is too.
            let r2 = ratio * ratio;
            for (j, &(b, b1, b2)) in col.iter().enumerate().take(ng) {
                let col_passes = no == 1 || b1 < r2 * b2;
                let (rb, rb1, rb2) = row[b as usize];
                let row_passes = ng == 1 || rb1 < r2 * rb2;
                if col_passes && row_passes && rb as usize == j {
                    let q = if b2 > 0.0 { b1 / b2 } else { 0.0 };
                    let _ = found.push((q, b, j as u16));
                }
            }
        }
    }
    if found.len() > max_matches {
        // Most distinctive first; the goal index breaks ties so the result is deterministic.
        found.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.2.cmp(&b.2)));
        found.truncate(max_matches);
    }
    for &(_, o, g) in &found {
        let _ = out.pairs.push(MatchPair { obs: o, goal: g });
    }
    // Order by observation index so the rows are deterministic.
    out.pairs.sort_unstable_by_key(|p| p.obs);
}

/// Folds distance `v` of index `i` into a running (argmin, min, second min), first
/// minimum winning ties.
#[cfg(test)]
fn push_best_two(acc: &mut (u16, f32, f32), i: u16, v: f32) {
    if v < acc.1 {
        acc.2 = acc.1;
        acc.1 = v;
        acc.0 = i;
    } else if v < acc.2 {
        acc.2 = v;
    }
}

/// Matches `obs` against `goal` and fills the paper's 8-d rows:
/// `u, v` = observation keypoint in [0, 1] image coordinates, `du, dv` = displacement to the
/// matched goal keypoint (goal - obs, same units), `s` = the observation keypoint's score,
/// `d0..d2` = 3-d code of the observation descriptor. Unmatched rows are zero with mask 0.
pub fn match_features(
    obs: &Features,
    goal: &Features,
    code: &DescriptorCode,
    rule: MatchRule,
    max_matches: usize,
    out: &mut MatchSet,
) {
    mutual_nn_matches(obs, goal, rule, max_matches, out);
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

/// Bins of [`colour_histogram_into`]: 8 levels per RGB channel.
pub const COLOUR_BINS: usize = 512;

/// Joint RGB histogram of `rgb` (8 levels per channel, 512 bins), square-rooted (the
/// Hellinger kernel: cosine similarity of two such vectors is the Bhattacharyya coefficient
/// of the colour distributions) and scaled to norm `norm`. Added to the global descriptor
/// with `models.colour_histogram`: in our scenes XFeat-VLAD's distance to the goal stops
/// growing beyond ~2 m, the colour histogram's keeps growing to 6 m (`research/`: `cargo run
/// --release --example global_signal`), so the global branch can tell nearer from farther there.
/// Never allocates; `rgb` is RGB8, any length divisible by 3.
pub fn colour_histogram_into(rgb: &[u8], norm: f32, out: &mut [f32; COLOUR_BINS]) {
    let mut counts = [0u32; COLOUR_BINS];
    for p in rgb.chunks_exact(3) {
        let bin = ((p[0] >> 5) as usize) << 6 | ((p[1] >> 5) as usize) << 3 | (p[2] >> 5) as usize;
        counts[bin] += 1;
    }
    // sum(sqrt(c)^2) = pixel count, so the norm is known without a second pass.
    let pixels = (rgb.len() / 3).max(1) as f32;
    let scale = norm / pixels.sqrt();
    for (o, &c) in out.iter_mut().zip(&counts) {
        *o = (c as f32).sqrt() * scale;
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

/// Two feature sets of random unit `dim`-d descriptors (`dim <= MAX_DESC_DIM`) for the
/// matcher's benchmark and tests: the first `shared` of the goal's `n_goal` are noisy
/// copies of the observation's (so they match), the rest unrelated. Deterministic given
/// `seed`.
pub fn synthetic_pair(
    n_obs: usize,
    n_goal: usize,
    shared: usize,
    dim: usize,
    seed: u64,
) -> (Box<Features>, Box<Features>) {
    let dim = dim.min(MAX_DESC_DIM);
    let mut s = seed;
    let mut rnd = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32) / (1u64 << 24) as f32 - 0.5
    };
    let mut make = |n: usize, src: Option<&Features>| {
        let mut f = Features::boxed(160, 120, dim);
        for i in 0..n.min(MAX_KEYPOINTS) {
            let mut k = Keypoint {
                x: (i % 160) as f32,
                y: (i / 160) as f32,
                score: 0.5,
                ..Default::default()
            };
            for v in k.desc[..dim].iter_mut() {
                *v = rnd();
            }
            if let Some(src) = src.filter(|s| i < shared && i < s.keypoints.len()) {
                for (v, o) in k.desc[..dim].iter_mut().zip(&src.keypoints[i].desc[..dim]) {
                    *v = o + 0.05 * *v;
                }
            }
            let norm = k.desc[..dim].iter().map(|v| v * v).sum::<f32>().sqrt();
            k.desc[..dim].iter_mut().for_each(|v| *v /= norm);
            let _ = f.keypoints.push(k);
        }
        f
    };
    let obs = make(n_obs, None);
    let goal = make(n_goal, Some(&obs));
    (obs, goal)
}

#[cfg(test)]
mod tests {
    #[test]
    fn colour_histogram_is_a_unit_hellinger_vector() {
        use super::{colour_histogram_into, cosine_distance, COLOUR_BINS};
        // 3 red pixels, 1 blue one.
        let rgb = [255, 0, 0, 250, 10, 0, 230, 31, 20, 0, 0, 255];
        let mut h = [0.0f32; COLOUR_BINS];
        colour_histogram_into(&rgb, 1.0, &mut h);
        let red = 7 << 6;
        let blue = 7;
        assert!((h[red] - (3.0f32 / 4.0).sqrt()).abs() < 1e-6, "{}", h[red]);
        assert!((h[blue] - 0.5).abs() < 1e-6);
        assert_eq!(h.iter().filter(|&&v| v > 0.0).count(), 2);
        let n: f32 = h.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-6);
        // Same colours in another arrangement: identical; other colours: orthogonal.
        let mut h2 = [0.0f32; COLOUR_BINS];
        colour_histogram_into(&[0, 0, 255, 255, 0, 0, 255, 0, 0, 255, 0, 0], 1.0, &mut h2);
        assert!(cosine_distance(&h, &h2) < 1e-6);
        colour_histogram_into(&[0, 255, 0, 0, 255, 0], 0.5, &mut h2);
        assert!((cosine_distance(&h, &h2) - 1.0).abs() < 1e-6);
        assert!((h2.iter().map(|v| v * v).sum::<f32>() - 0.25).abs() < 1e-6);
    }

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

    /// The matcher from its definition, independent of the one-pass code: the full
    /// similarity (or squared distance) matrix, then for every observation keypoint a plain
    /// scan for its nearest goal keypoint and back. First extremum wins ties.
    // Index loops on purpose: the reference spells out the definition over all pairs.
    #[allow(clippy::needless_range_loop)]
    fn reference_matches(obs: &Features, goal: &Features, rule: MatchRule) -> Vec<MatchPair> {
        let d = obs.desc_dim.min(goal.desc_dim);
        let (no, ng) = (obs.keypoints.len(), goal.keypoints.len());
        let mut m = vec![vec![0.0f64; ng]; no];
        for i in 0..no {
            for j in 0..ng {
                let (a, b) = (&obs.keypoints[i].desc, &goal.keypoints[j].desc);
                let mut acc = 0.0f32;
                for k in 0..d {
                    acc += match rule {
                        MatchRule::Cosine { .. } => a[k] * b[k],
                        MatchRule::Ratio { .. } => (a[k] - b[k]) * (a[k] - b[k]),
                    };
                }
                // Cosine: larger is nearer; distances are negated so larger is nearer too.
                m[i][j] = match rule {
                    MatchRule::Cosine { .. } => acc as f64,
                    MatchRule::Ratio { .. } => -(acc as f64),
                };
            }
        }
        // Index of the first maximum, and the largest value at another index.
        let argmax = |v: &[f64]| {
            let mut best = 0;
            for (k, &x) in v.iter().enumerate() {
                if x > v[best] {
                    best = k;
                }
            }
            let second = (0..v.len())
                .filter(|&k| k != best)
                .map(|k| v[k])
                .fold(f64::NEG_INFINITY, f64::max);
            (best, v[best], second)
        };
        let mut out = Vec::new();
        for i in 0..no {
            let (j, best, second) = argmax(&m[i]);
            let column: Vec<f64> = (0..no).map(|r| m[r][j]).collect();
            let (back, _, col_second) = argmax(&column);
            if back != i {
                continue;
            }
            let keep = match rule {
                MatchRule::Cosine { min_similarity } => best > min_similarity as f64,
                // -best / -second are the squared distances; ratio on distances, not squares.
                MatchRule::Ratio { ratio } => {
                    let passes = |b: f64, s: f64| {
                        s.is_infinite() || (-b).sqrt() < ratio as f64 * (-s).sqrt()
                    };
                    passes(best, second) && passes(best, col_second)
                }
            };
            if keep {
                out.push(MatchPair {
                    obs: i as u16,
                    goal: j as u16,
                });
            }
        }
        out
    }

    /// 16-d random unit descriptors; `shared` of the goal's are noisy copies.
    fn random_pair(
        n_obs: usize,
        n_goal: usize,
        shared: usize,
        seed: u64,
    ) -> (Box<Features>, Box<Features>) {
        synthetic_pair(n_obs, n_goal, shared, 16, seed)
    }

    const RULES: [MatchRule; 5] = [
        MatchRule::Cosine {
            min_similarity: DEFAULT_MIN_COSINE,
        },
        MatchRule::Cosine {
            min_similarity: 0.5,
        },
        MatchRule::Ratio { ratio: 0.8 },
        MatchRule::Ratio { ratio: 0.95 },
        MatchRule::Ratio { ratio: 1.0 },
    ];

    #[test]
    fn one_pass_matcher_equals_the_full_matrix_reference() {
        let mut checked = 0;
        for (seed, (no, ng, shared)) in [
            (1, 48, 30),
            (30, 48, 20),
            (48, 12, 12),
            (1, 1, 1),
            (5, 7, 0),
            (128, 128, 90),
            (MAX_KEYPOINTS, MAX_KEYPOINTS, 200),
            (MAX_KEYPOINTS, 17, 17),
        ]
        .into_iter()
        .enumerate()
        {
            let (obs, goal) = random_pair(no, ng, shared, seed as u64 + 1);
            for rule in RULES {
                let mut m = MatchSet::default();
                mutual_nn_matches(&obs, &goal, rule, MAX_KEYPOINTS, &mut m);
                let want = reference_matches(&obs, &goal, rule);
                assert_eq!(m.pairs.as_slice(), want.as_slice(), "{no}x{ng} {rule}");
                checked += want.len();
            }
        }
        // The cases must contain matches, or the comparison proves nothing.
        assert!(checked > 1000, "{checked} matches compared");
    }

    /// The baseline (SSE2) tiling gives the same row and column bests as the one this
    /// machine dispatches to (AVX2 where present), on sizes that are not tile multiples.
    #[test]
    fn matcher_tilings_agree() {
        for (seed, (no, ng)) in [(1, 1), (5, 7), (33, 250), (MAX_KEYPOINTS, MAX_KEYPOINTS)]
            .into_iter()
            .enumerate()
        {
            let (obs, goal) = random_pair(no, ng, no.min(ng) / 2, seed as u64 + 40);
            let mut a = (
                [(0u16, f32::NEG_INFINITY); MAX_KEYPOINTS],
                [(0u16, f32::NEG_INFINITY); MAX_KEYPOINTS],
            );
            let mut b = a;
            best_cosines(&obs, &goal, 16, &mut a.0, &mut a.1);
            best_cosines_tiled::<4, 8>(&obs, &goal, 16, &mut b.0, &mut b.1);
            assert_eq!(a, b, "{no}x{ng}");
            // The squared distances' two best: both tilings, and pair by pair in order.
            let inf = (0u16, f32::INFINITY, f32::INFINITY);
            let mut a = ([inf; MAX_KEYPOINTS], [inf; MAX_KEYPOINTS]);
            let (mut b, mut c) = (a, a);
            best_two_sq_dists(&obs, &goal, 16, &mut a.0, &mut a.1);
            best_two_sq_dists_tiled::<4, 8>(&obs, &goal, 16, &mut b.0, &mut b.1);
            for (i, ko) in obs.keypoints.iter().enumerate() {
                for (j, kg) in goal.keypoints.iter().enumerate() {
                    let mut v = 0.0f32;
                    for k in 0..16 {
                        v += (ko.desc[k] - kg.desc[k]) * (ko.desc[k] - kg.desc[k]);
                    }
                    push_best_two(&mut c.0[i], j as u16, v);
                    push_best_two(&mut c.1[j], i as u16, v);
                }
            }
            assert_eq!(a, b, "{no}x{ng} ratio tilings");
            assert_eq!(a, c, "{no}x{ng} ratio vs pair by pair");
        }
    }

    /// The cosine rule keeps a noisy copy (similarity ~0.99) and drops unrelated keypoints
    /// (similarity of random 16-d unit vectors: below 0.82).
    #[test]
    fn cosine_rule_keeps_true_pairs_and_drops_unrelated_ones() {
        let (obs, goal) = random_pair(MAX_KEYPOINTS, MAX_KEYPOINTS, 100, 3);
        let mut m = MatchSet::default();
        mutual_nn_matches(&obs, &goal, MatchRule::default(), MAX_KEYPOINTS, &mut m);
        let true_pairs = m
            .pairs
            .iter()
            .filter(|p| p.obs == p.goal && p.obs < 100)
            .count();
        assert_eq!(true_pairs, 100, "{:?}", m.pairs);
        assert_eq!(
            m.n_match(),
            100,
            "unrelated keypoints matched: {:?}",
            m.pairs
        );
    }

    /// When more pairs pass than `max_matches`, the kept ones are the most distinctive
    /// (cosine: highest similarity; ratio: lowest best / second-best ratio), in observation
    /// order.
    #[test]
    fn more_matches_than_rows_keep_the_most_distinctive() {
        let (obs, goal) = random_pair(MAX_KEYPOINTS, MAX_KEYPOINTS, 200, 7);
        let sim = |p: &MatchPair| {
            let (a, b) = (
                &obs.keypoints[p.obs as usize].desc,
                &goal.keypoints[p.goal as usize].desc,
            );
            (0..16).map(|k| a[k] * b[k]).sum::<f32>()
        };
        let ratio_of = |p: &MatchPair| {
            let g = &goal.keypoints[p.goal as usize].desc;
            let mut d: Vec<f32> = obs
                .keypoints
                .iter()
                .map(|k| (0..16).map(|i| (k.desc[i] - g[i]).powi(2)).sum())
                .collect();
            d.sort_by(f32::total_cmp);
            d[0] / d[1]
        };
        for (rule, quality) in [
            (MatchRule::default(), &sim as &dyn Fn(&MatchPair) -> f32),
            (
                MatchRule::Ratio {
                    ratio: DEFAULT_RATIO,
                },
                &|p: &MatchPair| -ratio_of(p),
            ),
        ] {
            let all = reference_matches(&obs, &goal, rule);
            assert!(all.len() > PAPER_KEYPOINTS, "{rule}: {} matches", all.len());
            let mut m = MatchSet::default();
            let code = DescriptorCode::default_for(16);
            match_features(&obs, &goal, &code, rule, PAPER_KEYPOINTS, &mut m);
            assert_eq!(m.n_match(), PAPER_KEYPOINTS);
            assert!(m.pairs.windows(2).all(|w| w[0].obs < w[1].obs));
            assert!(m.pairs.iter().all(|p| all.contains(p)));
            let worst_kept = m.pairs.iter().map(quality).fold(f32::INFINITY, f32::min);
            let best_dropped = all
                .iter()
                .filter(|p| !m.pairs.contains(p))
                .map(quality)
                .fold(f32::NEG_INFINITY, f32::max);
            assert!(
                worst_kept >= best_dropped,
                "{rule}: {worst_kept} < {best_dropped}"
            );
            assert!(m.mask[..PAPER_KEYPOINTS].iter().all(|&v| v == 1.0));
            assert!(m.mask[PAPER_KEYPOINTS..].iter().all(|&v| v == 0.0));
        }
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
        let rule = MatchRule::Ratio {
            ratio: DEFAULT_RATIO,
        };
        match_features(&obs, &goal, &code, rule, MAX_KEYPOINTS, &mut m);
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
