//! Fits the free-distance estimate the scan memory's gate uses ([`runtime::open_space`]):
//! ridge regression of `ln(free)` on the view's [`runtime::open_space::features`].
//!
//! Views come from episodes sampled in non-test scenes: the start and the goal position at
//! [`HEADINGS`] headings each. The label is how far the agent's disk
//! ([`sim_backend::scene::AGENT_RADIUS`]) can move straight ahead through the scene's map before
//! it touches a wall or a box, marched in [`MARCH_M`] steps up to
//! [`runtime::open_space::MAX_FREE_M`]: exactly what a forward step's collision test
//! sees. Closed form, deterministic given the seed.

use nalgebra::{DMatrix, DVector};
use runtime::msg::Frame;
use runtime::open_space::{features, OpenSpace, FEATURES, MAX_FREE_M, MIN_FREE_M};

use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::motion::Pose;
use sim_backend::render::Renderer;
use sim_backend::scene::{Scene, AGENT_RADIUS};

/// Headings rendered per position (10 degrees apart).
pub const HEADINGS: usize = 36;
/// March step of the label, metres.
pub const MARCH_M: f64 = 0.02;
/// Render size: the extractor's input, which is the frame the runtime estimates on.
const W: u32 = 160;
const H: u32 = 120;

/// Labelled views: features and the true free distance ahead (metres), in groups of
/// [`HEADINGS`] views of one position.
#[derive(Default)]
pub struct Views {
    pub features: Vec<[f32; FEATURES]>,
    pub free_m: Vec<f32>,
}

/// How far the agent's disk moves from `pose` along its heading before it collides.
pub fn free_ahead(scene: &Scene, pose: Pose) -> f64 {
    let (c, s) = (pose.yaw.cos(), pose.yaw.sin());
    let mut d = 0.0;
    while d < MAX_FREE_M as f64 {
        let next = d + MARCH_M;
        let (x, y) = (pose.x + c * next, pose.y + s * next);
        if scene.disk_collides(x as f32, y as f32, AGENT_RADIUS) {
            break;
        }
        d = next;
    }
    d
}

/// Views at the start and goal of `episodes_per_scene` episodes in each of `seeds`.
pub fn collect(
    seeds: &[u64],
    episodes_per_scene: usize,
    seed: u64,
) -> Result<Views, sim_backend::SimError> {
    let renderer = Renderer::new(W, H);
    let mut frame = Frame::new(W, H);
    let mut views = Views::default();
    for &scene_seed in seeds {
        let scene = Scene::generate(scene_seed);
        for ep in sample_episodes_in_scene(&scene, episodes_per_scene, seed, 0)? {
            for at in [ep.start, ep.goal] {
                for k in 0..HEADINGS {
                    let yaw = ((k as f64 + 0.5) * 360.0 / HEADINGS as f64).to_radians();
                    let pose = Pose::new(at.x, at.y, yaw);
                    renderer.render(&scene, pose, &mut frame);
                    let mut f = [0f32; FEATURES];
                    features(&frame, &mut f);
                    views.features.push(f);
                    views.free_m.push(free_ahead(&scene, pose) as f32);
                }
            }
        }
    }
    Ok(views)
}

/// Ridge regression of `ln(clamp(free))` on the features plus a bias: `ridge` is added to
/// the normal equations' diagonal except the bias's.
pub fn fit(views: &Views, ridge: f64) -> Result<OpenSpace, String> {
    let n = views.features.len();
    if n < 4 * FEATURES {
        return Err(format!(
            "{n} views: need at least {} (sample more episodes)",
            4 * FEATURES
        ));
    }
    let d = FEATURES + 1;
    let mut a = DMatrix::<f64>::zeros(d, d);
    let mut b = DVector::<f64>::zeros(d);
    let mut x = DVector::<f64>::zeros(d);
    for (f, &free) in views.features.iter().zip(&views.free_m) {
        for (xi, &v) in x.iter_mut().zip(f.iter()) {
            *xi = v as f64;
        }
        x[FEATURES] = 1.0;
        let y = (free.clamp(MIN_FREE_M, MAX_FREE_M) as f64).ln();
        a.ger(1.0, &x, &x, 1.0);
        b.axpy(y, &x, 1.0);
    }
    for i in 0..FEATURES {
        a[(i, i)] += ridge;
    }
    let w = a
        .cholesky()
        .ok_or_else(|| {
            "the normal equations are not positive definite (raise --ridge)".to_string()
        })?
        .solve(&b);
    Ok(OpenSpace::from_weights(
        std::array::from_fn(|i| w[i] as f32),
        w[FEATURES] as f32,
    ))
}

/// How well an estimate tells open from blocked on labelled views.
#[derive(Clone, Copy, Debug, Default)]
pub struct OpenQuality {
    pub views: usize,
    /// Correlation of the log estimate with the log label.
    pub log_corr: f64,
    /// AUC of "at least `open_m` free" against less.
    pub auc: f64,
    /// Share of views at least `open_m` free.
    pub open_rate: f64,
    /// Per position, the share where the heading with the highest estimate is at least
    /// `open_m` free (against `open_rate` for a random heading).
    pub top_heading_open: f64,
}

/// [`OpenQuality`] of `model` on `views`, with "open" meaning at least `open_m` free.
pub fn quality(model: &OpenSpace, views: &Views, open_m: f32) -> OpenQuality {
    let est: Vec<f32> = views
        .features
        .iter()
        .map(|f| model.estimate_features(f))
        .collect();
    let n = est.len().max(1) as f64;
    let (lx, ly): (Vec<f64>, Vec<f64>) = est
        .iter()
        .zip(&views.free_m)
        .map(|(&e, &t)| {
            (
                (e as f64).ln(),
                (t.clamp(MIN_FREE_M, MAX_FREE_M) as f64).ln(),
            )
        })
        .unzip();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n;
    let (mx, my) = (mean(&lx), mean(&ly));
    let cov: f64 = lx.iter().zip(&ly).map(|(a, b)| (a - mx) * (b - my)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|a| (a - m).powi(2)).sum::<f64>();
    let log_corr = cov / (var(&lx, mx) * var(&ly, my)).sqrt().max(1e-12);
    let open: Vec<bool> = views.free_m.iter().map(|&t| t >= open_m).collect();
    let (mut pos, mut neg): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
    for (&e, &o) in est.iter().zip(&open) {
        if o {
            pos.push(e)
        } else {
            neg.push(e)
        }
    }
    let auc = super::rank_auc(&pos, &mut neg);
    let groups = est.len() / HEADINGS;
    let top_open = (0..groups)
        .filter(|g| {
            let r = g * HEADINGS..(g + 1) * HEADINGS;
            let top = r
                .clone()
                .max_by(|&a, &b| est[a].total_cmp(&est[b]))
                .expect("HEADINGS > 0");
            open[top]
        })
        .count();
    OpenQuality {
        views: est.len(),
        log_corr,
        auc,
        open_rate: pos.len() as f64 / n,
        top_heading_open: top_open as f64 / groups.max(1) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The label: in the open the march runs to the cap, and facing a wall from next to
    /// it, it stops at once.
    #[test]
    fn free_ahead_stops_at_walls() {
        let scene = Scene::generate(101);
        let mut best = 0.0f64;
        let mut worst = f64::MAX;
        let ep = &sample_episodes_in_scene(&scene, 1, 1, 0).expect("an episode")[0];
        for k in 0..HEADINGS {
            let yaw = (k as f64 * 10.0).to_radians();
            let f = free_ahead(&scene, Pose::new(ep.start.x, ep.start.y, yaw));
            assert!((0.0..=MAX_FREE_M as f64 + MARCH_M).contains(&f));
            best = best.max(f);
            worst = worst.min(f);
        }
        assert!(best > worst + 0.5, "headings differ: {worst} .. {best}");
    }

    /// A fit on views whose label is a known function of one feature recovers it, and
    /// too few views are refused.
    #[test]
    fn ridge_fit_recovers_a_linear_log_distance() {
        let mut rng = sim_backend::rng::Rng::new(5);
        let mut views = Views::default();
        for _ in 0..4 * FEATURES + 100 {
            let f: [f32; FEATURES] = std::array::from_fn(|_| rng.range_f64(0.0, 1.0) as f32);
            views.free_m.push((0.2 + 2.0 * f[7]).exp() * 0.1);
            views.features.push(f);
        }
        let m = fit(&views, 1e-6).expect("enough views");
        let q = quality(&m, &views, 0.3);
        assert!(q.log_corr > 0.99, "{q:?}");
        assert!(fit(&Views::default(), 1e-3).is_err());
    }

    /// The embedded model (`runtime/data/open_space.bin`) on renders of held-out scenes it
    /// was not fitted on: it ranks open views above blocked ones and its freest heading
    /// is open far more often than a random one.
    #[test]
    fn embedded_model_tells_open_from_blocked_on_held_out_renders() {
        let views = collect(&[3049, 3050, 3051], 4, 77).expect("views");
        let q = quality(&OpenSpace::embedded(), &views, 1.1);
        assert_eq!(q.views, 3 * 4 * 2 * HEADINGS);
        assert!(q.auc > 0.8, "{q:?}");
        assert!(q.top_heading_open > q.open_rate + 0.25, "{q:?}");
    }
}
