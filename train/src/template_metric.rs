//! Fits the goal template search's learned score ([`runtime::template::TemplateScore::Learned`]):
//! a KISSME metric (Köstinger et al., "Large Scale Metric Learning from Equivalence
//! Constraints", CVPR 2012) on tiny images of template windows, labelled by the renderer's
//! depth.
//!
//! Pairs come from episodes sampled in non-test scenes. The goal view and the start position
//! at 36 headings are rendered with depth. Where a heading sees at least
//! [`POSITIVE_COVISIBILITY`] of the goal view ([`sim_backend::render::Pinhole::covisible`]'s
//! test), the window
//! that best overlaps the box the visible goal points project into is a positive; where it
//! sees less than [`NEGATIVE_COVISIBILITY`], a few random windows are negatives. With
//! `x = window - goal` (tiny images), KISSME's Mahalanobis matrix is
//! `M = inv(S_pos) - inv(S_neg)` for the pairs' second moments `S` (plus a ridge), projected
//! onto its top eigenvectors: `|L x|^2` with `L` = the [`METRIC_DIM`] strongest
//! `sqrt(lambda) v^T`. Closed form, deterministic given the seed.

use nalgebra::{DMatrix, SymmetricEigen};
use runtime::msg::Frame;
use runtime::template::{GoalTemplate, TemplateScore, METRIC_DIM, TINY_LEN};

use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::motion::Pose;
use sim_backend::render::Renderer;
use sim_backend::rng::Rng;
use sim_backend::scene::Scene;

/// Share of the goal view a heading must see to give a positive.
pub const POSITIVE_COVISIBILITY: f64 = 0.3;
/// Below this share a heading's windows are negatives.
pub const NEGATIVE_COVISIBILITY: f64 = 0.05;
/// Smallest overlap of a positive window with the visible goal points' box.
const POSITIVE_IOU: f32 = 0.3;
/// Random negative windows per negative heading.
const NEGATIVES_PER_VIEW: usize = 4;
/// Headings rendered per start (10 degrees apart).
const HEADINGS: usize = 36;
/// Render size: the extractor's input, which is the frame the runtime searches.
const W: usize = 160;
const H: usize = 120;

/// Differences `window - goal` of labelled pairs.
#[derive(Default)]
pub struct MetricPairs {
    pub positive: Vec<[f32; TINY_LEN]>,
    pub negative: Vec<[f32; TINY_LEN]>,
}

/// One start's views, for [`validate`]: per heading the covisibility and every window's
/// tiny image.
struct StartViews {
    goal: [f32; TINY_LEN],
    views: Vec<(f64, Vec<[f32; TINY_LEN]>)>,
}

/// Renders `episodes_per_scene` episodes of each scene and calls `visit` with the goal's
/// tiny image and, per heading, the covisibility and `(tiny image, IoU)` of every window.
fn render_starts(
    seeds: &[u64],
    episodes_per_scene: usize,
    seed: u64,
    mut visit: impl FnMut([f32; TINY_LEN], f64, Vec<([f32; TINY_LEN], f32)>),
) -> Result<usize, sim_backend::SimError> {
    let renderer = Renderer::new(W as u32, H as u32);
    let cam = renderer.pinhole();
    let mut frame = Frame::new(W as u32, H as u32);
    let (mut goal_depth, mut depth) = (vec![0f32; W * H], vec![0f32; W * H]);
    let mut template = GoalTemplate::with_score(W as u32, H as u32, TemplateScore::Ncc);
    let mut n = 0;
    for &scene_seed in seeds {
        let scene = Scene::generate(scene_seed);
        for ep in sample_episodes_in_scene(&scene, episodes_per_scene, seed, 0)? {
            renderer.render_with_depth(&scene, ep.goal, &mut frame, &mut goal_depth);
            template.set_goal(&frame);
            let goal = *template.goal_tiny();
            for k in 0..HEADINGS {
                let yaw = (k as f64 * 360.0 / HEADINGS as f64).to_radians();
                let pose = Pose::new(ep.start.x, ep.start.y, yaw);
                renderer.render_with_depth(&scene, pose, &mut frame, &mut depth);
                let (cv, bbox) = cam.covisible_box(W, H, ep.goal, &goal_depth, pose, &depth);
                let mut windows = Vec::new();
                template.for_each_window(&frame, |s, o, tiny| {
                    windows.push((*tiny, window_iou(s, o, bbox)))
                });
                visit(goal, cv, windows);
            }
            n += 1;
        }
    }
    Ok(n)
}

/// Labelled pairs from `episodes_per_scene` episodes of each scene in `seeds`.
pub fn collect(
    seeds: &[u64],
    episodes_per_scene: usize,
    seed: u64,
) -> Result<MetricPairs, sim_backend::SimError> {
    let mut rng = Rng::new(seed);
    let mut pairs = MetricPairs::default();
    let diff = |w: &[f32; TINY_LEN], g: &[f32; TINY_LEN]| -> [f32; TINY_LEN] {
        std::array::from_fn(|i| w[i] - g[i])
    };
    render_starts(seeds, episodes_per_scene, seed, |goal, cv, windows| {
        if cv >= POSITIVE_COVISIBILITY {
            let best = windows
                .iter()
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .filter(|w| w.1 >= POSITIVE_IOU);
            if let Some((w, _)) = best {
                pairs.positive.push(diff(w, &goal));
            }
        } else if cv < NEGATIVE_COVISIBILITY && !windows.is_empty() {
            for _ in 0..NEGATIVES_PER_VIEW {
                let (w, _) = &windows[rng.index(windows.len())];
                pairs.negative.push(diff(w, &goal));
            }
        }
    })?;
    Ok(pairs)
}

/// The fitted projection and reference distance, in the layout
/// [`runtime::template`] embeds (`template_metric.bin`).
pub struct FittedMetric {
    pub proj: Vec<[f32; TINY_LEN]>,
    pub d_ref: f32,
}

impl FittedMetric {
    /// `b"KPTM"`, version 1, rows, cols (u32), `d_ref` (f32), the row-major projection.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = b"KPTM".to_vec();
        for v in [1u32, self.proj.len() as u32, TINY_LEN as u32] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&self.d_ref.to_le_bytes());
        for row in &self.proj {
            for v in row {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b
    }

    /// `|L x|^2`.
    pub fn distance(&self, x: &[f32; TINY_LEN]) -> f32 {
        self.proj
            .iter()
            .map(|r| r.iter().zip(x).map(|(a, b)| a * b).sum::<f32>().powi(2))
            .sum()
    }
}

/// KISSME on `pairs` with `ridge` added to both second moments; [`METRIC_DIM`] rows.
pub fn fit(pairs: &MetricPairs, ridge: f64) -> Result<FittedMetric, String> {
    if pairs.positive.len() < TINY_LEN || pairs.negative.len() < TINY_LEN {
        return Err(format!(
            "{} positive and {} negative pairs: need at least {TINY_LEN} of each (sample more episodes)",
            pairs.positive.len(),
            pairs.negative.len()
        ));
    }
    let moment = |xs: &[[f32; TINY_LEN]]| {
        let mut s = DMatrix::<f64>::zeros(TINY_LEN, TINY_LEN);
        for x in xs {
            let v = nalgebra::DVector::from_iterator(TINY_LEN, x.iter().map(|&a| a as f64));
            s.ger(1.0, &v, &v, 1.0);
        }
        s /= xs.len() as f64;
        s + DMatrix::identity(TINY_LEN, TINY_LEN) * ridge
    };
    let inv = |m: DMatrix<f64>| {
        m.cholesky().map(|c| c.inverse()).ok_or_else(|| {
            "a pair moment matrix is not positive definite (raise --ridge)".to_string()
        })
    };
    let m = inv(moment(&pairs.positive))? - inv(moment(&pairs.negative))?;
    let eig = SymmetricEigen::new((&m + m.transpose()) * 0.5);
    let mut order: Vec<usize> = (0..TINY_LEN).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let proj: Vec<[f32; TINY_LEN]> = order[..METRIC_DIM]
        .iter()
        .map(|&k| {
            let s = eig.eigenvalues[k].max(0.0).sqrt();
            std::array::from_fn(|i| (s * eig.eigenvectors[(i, k)]) as f32)
        })
        .collect();
    let mut fitted = FittedMetric { proj, d_ref: 1.0 };
    let mut d: Vec<f32> = pairs.negative.iter().map(|x| fitted.distance(x)).collect();
    d.sort_by(f32::total_cmp);
    fitted.d_ref = d[d.len() / 2].max(1e-6);
    Ok(fitted)
}

/// How well a score recognises the goal on held-out starts.
#[derive(Clone, Copy, Debug, Default)]
pub struct Recognition {
    /// Starts where some heading sees >= [`POSITIVE_COVISIBILITY`] of the goal view.
    pub starts_in_view: usize,
    /// Of those, the share where the best-scoring heading sees >= 10 % of it.
    pub best_heading_sees: f64,
    /// Per heading (best window), AUC of "sees >= 30 %" against "sees < 5 %".
    pub auc: f64,
}

/// [`Recognition`] under plain NCC and under `metric`, on `episodes_per_scene` episodes of
/// each of `seeds`.
pub fn validate(
    seeds: &[u64],
    episodes_per_scene: usize,
    seed: u64,
    metric: &FittedMetric,
) -> Result<(Recognition, Recognition), sim_backend::SimError> {
    let mut starts: Vec<StartViews> = Vec::new();
    render_starts(seeds, episodes_per_scene, seed, |goal, cv, windows| {
        if starts.last().is_none_or(|s| s.views.len() == HEADINGS) {
            starts.push(StartViews {
                goal,
                views: Vec::new(),
            });
        }
        let tiny = windows.into_iter().map(|(t, _)| t).collect();
        starts
            .last_mut()
            .expect("pushed above")
            .views
            .push((cv, tiny));
    })?;
    let ncc = |g: &[f32; TINY_LEN], w: &[f32; TINY_LEN]| -> f32 {
        g.iter().zip(w).map(|(a, b)| a * b).sum()
    };
    let learned = |g: &[f32; TINY_LEN], w: &[f32; TINY_LEN]| -> f32 {
        -metric.distance(&std::array::from_fn(|i| w[i] - g[i]))
    };
    Ok((recognition(&starts, ncc), recognition(&starts, learned)))
}

fn recognition(
    starts: &[StartViews],
    score: impl Fn(&[f32; TINY_LEN], &[f32; TINY_LEN]) -> f32,
) -> Recognition {
    let (mut pos, mut neg) = (Vec::new(), Vec::new());
    let (mut in_view, mut hits) = (0usize, 0usize);
    for s in starts {
        let best: Vec<f32> = s
            .views
            .iter()
            .map(|(_, ws)| {
                ws.iter()
                    .map(|w| score(&s.goal, w))
                    .fold(f32::NEG_INFINITY, f32::max)
            })
            .collect();
        for ((cv, _), &b) in s.views.iter().zip(&best) {
            if *cv >= POSITIVE_COVISIBILITY {
                pos.push(b);
            } else if *cv < NEGATIVE_COVISIBILITY {
                neg.push(b);
            }
        }
        let top = (0..best.len()).max_by(|&a, &b| best[a].total_cmp(&best[b]));
        if s.views.iter().any(|v| v.0 >= POSITIVE_COVISIBILITY) {
            in_view += 1;
            if top.is_some_and(|k| s.views[k].0 >= 0.1) {
                hits += 1;
            }
        }
    }
    Recognition {
        starts_in_view: in_view,
        best_heading_sees: hits as f64 / in_view.max(1) as f64,
        auc: super::rank_auc(&pos, &mut neg),
    }
}

/// IoU of the template window (scale `s`, offset `o`, about the middle row) with the pixel
/// box `b = [u0, v0, u1, v1]` (0 for an empty box).
fn window_iou(s: f32, o: f32, b: [f32; 4]) -> f32 {
    if b[2] < b[0] {
        return 0.0;
    }
    let (ww, wh) = (W as f32 * s, H as f32 * s);
    let cx = W as f32 / 2.0 * (1.0 + o);
    let w = [
        cx - ww / 2.0,
        (H as f32 - wh) / 2.0,
        cx + ww / 2.0,
        (H as f32 + wh) / 2.0,
    ];
    let ix = (w[2].min(b[2]) - w[0].max(b[0])).max(0.0);
    let iy = (w[3].min(b[3]) - w[1].max(b[1])).max(0.0);
    let inter = ix * iy;
    inter / (ww * wh + (b[2] - b[0]) * (b[3] - b[1]) - inter).max(1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_iou_is_one_for_the_window_itself_and_zero_apart() {
        // The full-frame window (scale 1, offset 0) against the full frame.
        assert!((window_iou(1.0, 0.0, [0.0, 0.0, W as f32, H as f32]) - 1.0).abs() < 1e-6);
        // A half-size window on the right against a box on the left.
        assert_eq!(window_iou(0.5, 0.5, [0.0, 0.0, 30.0, H as f32]), 0.0);
        assert_eq!(window_iou(0.5, 0.0, [f32::MAX, 0.0, f32::MIN, 0.0]), 0.0);
    }

    /// Pairs that differ only along one direction for positives and everywhere for
    /// negatives: the metric must weigh the other directions, so a positive-like
    /// difference is short and a negative-like one long.
    #[test]
    fn kissme_discounts_what_positive_pairs_vary_in() {
        let mut rng = Rng::new(3);
        let mut g = || rng.range_f64(-1.0, 1.0) as f32;
        let mut pairs = MetricPairs::default();
        for _ in 0..2000 {
            let mut p = [0.0f32; TINY_LEN];
            p[0] = g();
            p.iter_mut().skip(1).for_each(|v| *v = 0.05 * g());
            pairs.positive.push(p);
            pairs.negative.push(std::array::from_fn(|_| g()));
        }
        let m = fit(&pairs, 1e-3).expect("enough pairs");
        let mut along = [0.0f32; TINY_LEN];
        along[0] = 1.0;
        let mut across = [0.0f32; TINY_LEN];
        across[1] = 1.0;
        assert!(
            m.distance(&along) * 10.0 < m.distance(&across),
            "{} vs {}",
            m.distance(&along),
            m.distance(&across)
        );
        assert_eq!(m.to_bytes().len(), 20 + 4 * METRIC_DIM * TINY_LEN);
        assert!(fit(&MetricPairs::default(), 1e-3).is_err());
    }
}
