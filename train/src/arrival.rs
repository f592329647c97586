//! Learned arrival detector: fits `runtime::control::LogisticArrival` (and the match-count
//! threshold) on training-scene views around goals.
//!
//! A robot has no success signal, so it must decide from what it sees that it has arrived.
//! How many matches mean "arrived" depends on the matcher: with the ratio test at 48
//! keypoints a view far from the goal has almost none, with the cosine rule at 256 it has
//! 15–26. This module samples views at random poses around goals of the training scenes —
//! half of them near (within 1.5 m and 40 degrees of the goal pose, where the success
//! boundary is), half anywhere within 4 m — labels each with the simulator's success test,
//! and fits `P(success) = sigmoid(bias + w_match * min(n, S) / S + w_cos * cos_dist)` by
//! Newton's method, S the match scale (K). Thresholds are chosen for a false-positive rate on
//! these (hard, nearby) negatives, because a single false stop ends an episode as a failure.

use std::sync::Arc;

use runtime::control::LogisticArrival;
use runtime::features::{
    cosine_distance, match_features, DescriptorCode, Features, MatchRule, MatchSet,
};
use runtime::msg::Frame;
use runtime::perception::Extractor;

use sim_backend::episode::{is_success, sample_episode};
use sim_backend::motion::{wrap_angle, Pose};
use sim_backend::rng::{mix_seed, Rng};
use sim_backend::{Scene, SimBackend, SimConfig};

/// One labelled view.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
pub struct ArrivalSample {
    pub n_match: u32,
    pub cos_dist: f32,
    pub success: bool,
    pub geodesic_m: f32,
    /// |yaw - goal yaw|, degrees.
    pub yaw_err_deg: f32,
}

/// Renders and labels `goals_per_scene * views_per_goal` views per scene through
/// `extractor` and the runtime's matcher (`rule`, at most `keypoints` matches). Deterministic given `seed`.
pub fn collect<E: Extractor + ?Sized>(
    extractor: &mut E,
    scenes: &[Arc<Scene>],
    goals_per_scene: usize,
    views_per_goal: usize,
    rule: MatchRule,
    keypoints: usize,
    seed: u64,
) -> Result<Vec<ArrivalSample>, String> {
    let (w, h) = extractor.input_size();
    let d = extractor.desc_dim();
    let cfg = SimConfig {
        width: w,
        height: h,
        noise: false,
        seed,
        ..SimConfig::default()
    };
    let mut frame = Frame::new(w, h);
    let mut goal = Features::boxed(w, h, d);
    let mut obs = Features::boxed(w, h, d);
    let mut matches = MatchSet::default();
    let code = DescriptorCode::default_for(d);
    let mut rng = Rng::new(mix_seed(seed, 0x0a44_17a1));
    let mut out = Vec::with_capacity(scenes.len() * goals_per_scene * views_per_goal);
    let mut id = seed.wrapping_mul(7_919);
    for scene in scenes {
        let sim = SimBackend::from_shared_scene(scene.clone(), cfg.clone());
        for _ in 0..goals_per_scene {
            let ep = loop {
                id += 1;
                if let Some(ep) = sample_episode(scene, &mut rng, id) {
                    break ep;
                }
            };
            sim.set_episode(&ep).map_err(|e| e.to_string())?;
            sim.render_goal(&mut frame).map_err(|e| e.to_string())?;
            extractor
                .extract(&frame, &mut goal)
                .map_err(|e| e.to_string())?;
            let mut taken = 0;
            let mut tries = 0;
            while taken < views_per_goal && tries < views_per_goal * 20 {
                tries += 1;
                let near = taken % 2 == 0;
                let (r_max, yaw_max) = if near { (1.5, 40.0f64) } else { (4.0, 180.0) };
                let r = r_max * rng.f64().sqrt();
                let th = rng.range_f64(-std::f64::consts::PI, std::f64::consts::PI);
                let yaw = wrap_angle(ep.goal.yaw + rng.range_f64(-yaw_max, yaw_max).to_radians());
                let pose = Pose::new(ep.goal.x + r * th.cos(), ep.goal.y + r * th.sin(), yaw);
                if sim.set_pose(pose).is_err() {
                    continue;
                }
                let geo = sim.geodesic_to_goal();
                if !geo.is_finite() {
                    continue;
                }
                sim.render_at(pose, &mut frame).map_err(|e| e.to_string())?;
                extractor
                    .extract(&frame, &mut obs)
                    .map_err(|e| e.to_string())?;
                match_features(&obs, &goal, &code, rule, keypoints, &mut matches);
                out.push(ArrivalSample {
                    n_match: matches.n_match() as u32,
                    cos_dist: cosine_distance(&obs.global, &goal.global),
                    success: is_success(geo, yaw, ep.goal.yaw),
                    geodesic_m: geo as f32,
                    yaw_err_deg: wrap_angle(yaw - ep.goal.yaw).abs().to_degrees() as f32,
                });
                taken += 1;
            }
        }
    }
    Ok(out)
}

/// Geodesic-distance bins (metres) of [`signal_by_distance`]; episodes start 1.5-5 m away.
pub const SIGNAL_DIST_BINS: [(f32, f32); 7] = [
    (0.0, 0.5),
    (0.5, 1.0),
    (1.0, 1.5),
    (1.5, 2.0),
    (2.0, 3.0),
    (3.0, 5.0),
    (5.0, f32::INFINITY),
];
/// Heading-error bins (degrees) of [`signal_by_distance`].
pub const SIGNAL_YAW_BINS: [(f32, f32); 3] = [(0.0, 20.0), (20.0, 60.0), (60.0, 180.1)];

/// How much goal-relative signal the views carry, by distance and heading error from the
/// goal: a Markdown table of mean n_match and median cos_dist(g_obs, g_goal) per cell
/// (count in brackets). Where both stop changing with distance, no policy that sees only
/// these two can tell nearer from farther.
pub fn signal_by_distance(samples: &[ArrivalSample]) -> String {
    let mut t = String::from("| geodesic to goal |");
    for (a, b) in SIGNAL_YAW_BINS {
        t += &format!(
            " yaw err {a:.0}-{:.0} deg: mean n_match, median cos_dist |",
            b.min(180.0)
        );
    }
    t += "\n|---|";
    t += &"---|".repeat(SIGNAL_YAW_BINS.len());
    for (lo, hi) in SIGNAL_DIST_BINS {
        t += &if hi.is_finite() {
            format!("\n| {lo:.1}-{hi:.1} m |")
        } else {
            format!("\n| >= {lo:.1} m |")
        };
        for (a, b) in SIGNAL_YAW_BINS {
            let cell: Vec<&ArrivalSample> = samples
                .iter()
                .filter(|s| (lo..hi).contains(&s.geodesic_m) && (a..b).contains(&s.yaw_err_deg))
                .collect();
            if cell.is_empty() {
                t += " - |";
                continue;
            }
            let mean_n = cell.iter().map(|s| s.n_match as f64).sum::<f64>() / cell.len() as f64;
            let mut cos: Vec<f32> = cell.iter().map(|s| s.cos_dist).collect();
            cos.sort_by(f32::total_cmp);
            let med = if cos.len() % 2 == 1 {
                cos[cos.len() / 2]
            } else {
                (cos[cos.len() / 2 - 1] + cos[cos.len() / 2]) / 2.0
            };
            t += &format!(" {mean_n:.2}, {med:.3} ({}) |", cell.len());
        }
    }
    t
}

/// Detector quality on a sample set.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct ArrivalQuality {
    pub positives: usize,
    pub negatives: usize,
    pub precision: f64,
    pub recall: f64,
    pub false_positive_rate: f64,
}

/// How `fires` does on `samples`.
pub fn quality(
    samples: &[ArrivalSample],
    fires: impl Fn(&ArrivalSample) -> bool,
) -> ArrivalQuality {
    let (mut tp, mut fp, mut fneg, mut tn) = (0usize, 0usize, 0usize, 0usize);
    for s in samples {
        match (fires(s), s.success) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
            (false, false) => tn += 1,
        }
    }
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    ArrivalQuality {
        positives: tp + fneg,
        negatives: fp + tn,
        precision: ratio(tp, tp + fp),
        recall: ratio(tp, tp + fneg),
        false_positive_rate: ratio(fp, fp + tn),
    }
}

/// Logistic regression by Newton's method (a small ridge keeps it finite on separable
/// data), then `p_min` = the lowest probability whose false-positive rate on `samples`
/// stays at or below `max_fpr`.
pub fn fit(
    samples: &[ArrivalSample],
    max_fpr: f64,
    match_scale: u32,
) -> Result<LogisticArrival, String> {
    let pos = samples.iter().filter(|s| s.success).count();
    if pos == 0 || pos == samples.len() {
        return Err(format!(
            "arrival fit needs both outcomes: {pos} of {} views are successes",
            samples.len()
        ));
    }
    let x = |s: &ArrivalSample| {
        [
            1.0f64,
            LogisticArrival::match_feature(match_scale, s.n_match as usize) as f64,
            s.cos_dist as f64,
        ]
    };
    let mut beta = [0.0f64; 3];
    for _ in 0..50 {
        let mut g = [0.0f64; 3];
        let mut hm = [[0.0f64; 3]; 3];
        for (a, row) in hm.iter_mut().enumerate() {
            row[a] = 1e-4;
        }
        for s in samples {
            let xi = x(s);
            let z: f64 = (0..3).map(|k| beta[k] * xi[k]).sum();
            let p = 1.0 / (1.0 + (-z).exp());
            let y = if s.success { 1.0 } else { 0.0 };
            for a in 0..3 {
                g[a] += (p - y) * xi[a];
                for b in 0..3 {
                    hm[a][b] += p * (1.0 - p) * xi[a] * xi[b];
                }
            }
        }
        for (a, ga) in g.iter_mut().enumerate() {
            *ga += 1e-4 * beta[a];
        }
        let step = solve3(&hm, &g).ok_or("arrival fit: singular Hessian")?;
        for k in 0..3 {
            beta[k] -= step[k];
        }
        if step.iter().map(|v| v * v).sum::<f64>() < 1e-18 {
            break;
        }
    }
    let model = LogisticArrival {
        bias: beta[0] as f32,
        w_match: beta[1] as f32,
        w_cos: beta[2] as f32,
        match_scale,
        p_min: 1.0,
    };
    // Negatives' probabilities, highest first: the threshold sits just above the
    // (max_fpr * negatives)-th of them.
    let mut neg: Vec<f32> = samples
        .iter()
        .filter(|s| !s.success)
        .map(|s| model.probability(s.n_match as usize, s.cos_dist))
        .collect();
    neg.sort_by(|a, b| b.total_cmp(a));
    let allowed = (max_fpr * neg.len() as f64).floor() as usize;
    let p_min = if allowed >= neg.len() {
        0.0
    } else {
        (neg[allowed] + f32::EPSILON).min(1.0)
    };
    Ok(LogisticArrival { p_min, ..model })
}

/// The match-count rule's threshold (`control.arrival_min_matches`): the smallest count
/// whose false-positive rate on `samples` stays at or below `max_fpr`.
pub fn fit_count(samples: &[ArrivalSample], max_fpr: f64) -> usize {
    let negatives = samples.iter().filter(|s| !s.success).count();
    let allowed = (max_fpr * negatives as f64).floor() as usize;
    let mut counts: Vec<usize> = samples
        .iter()
        .filter(|s| !s.success)
        .map(|s| s.n_match as usize)
        .collect();
    counts.sort_unstable_by(|a, b| b.cmp(a));
    // `n_match >= t` fires on the negatives with counts >= t: above the allowed-th highest.
    counts.get(allowed).map_or(1, |&c| c + 1)
}

/// `m x = b` for a 3x3 `m` by Cramer's rule (`None` if singular).
fn solve3(m: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(m);
    if d.abs() < 1e-300 || !d.is_finite() {
        return None;
    }
    let mut x = [0.0; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut mk = *m;
        for r in 0..3 {
            mk[r][k] = b[r];
        }
        *xk = det(&mk) / d;
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(n: u32, cos: f32, success: bool) -> ArrivalSample {
        ArrivalSample {
            n_match: n,
            cos_dist: cos,
            success,
            geodesic_m: 0.0,
            yaw_err_deg: 0.0,
        }
    }

    #[test]
    fn collected_views_are_labelled_by_the_success_test_and_reproducible() {
        use runtime::placeholder::PatchExtractor;
        let scenes: Vec<Arc<Scene>> = sim_backend::TRAIN_SCENE_SEEDS[..2]
            .iter()
            .map(|&s| Arc::new(Scene::generate(s)))
            .collect();
        let run = || {
            let mut ex = PatchExtractor::new(160, 120);
            collect(
                &mut ex,
                &scenes,
                4,
                10,
                MatchRule::default(),
                runtime::features::PAPER_KEYPOINTS,
                9,
            )
            .unwrap()
        };
        let a = run();
        assert_eq!(a.len(), 2 * 4 * 10);
        for s in &a {
            let want = (s.geodesic_m as f64) < sim_backend::episode::SUCCESS_DISTANCE_M
                && (s.yaw_err_deg as f64) < sim_backend::episode::SUCCESS_YAW_DEG;
            assert_eq!(s.success, want, "{s:?}");
            assert!(s.geodesic_m.is_finite() && s.cos_dist.is_finite());
        }
        let pos = a.iter().filter(|s| s.success).count();
        assert!(pos > 0 && pos < a.len(), "{pos} successes of {}", a.len());
        let b = run();
        assert!(a.iter().zip(&b).all(|(x, y)| x.n_match == y.n_match
            && x.cos_dist == y.cos_dist
            && x.success == y.success));
    }

    #[test]
    fn signal_table_bins_by_distance_and_heading() {
        let mk = |n: u32, cos: f32, geo: f32, yaw: f32| ArrivalSample {
            n_match: n,
            cos_dist: cos,
            success: false,
            geodesic_m: geo,
            yaw_err_deg: yaw,
        };
        let samples = [
            mk(10, 0.3, 0.2, 5.0),
            mk(20, 0.5, 0.4, 10.0),
            mk(0, 0.7, 4.0, 100.0),
            mk(1, 0.9, 9.0, 30.0),
        ];
        let t = signal_by_distance(&samples);
        let rows: Vec<&str> = t.lines().collect();
        assert_eq!(rows.len(), 2 + SIGNAL_DIST_BINS.len(), "{t}");
        assert!(
            rows[2].starts_with("| 0.0-0.5 m | 15.00, 0.400 (2) | - | - |"),
            "{t}"
        );
        assert!(
            rows[7].starts_with("| 3.0-5.0 m | - | - | 0.00, 0.700 (1) |"),
            "{t}"
        );
        assert!(
            rows[8].starts_with("| >= 5.0 m | - | 1.00, 0.900 (1) | - |"),
            "{t}"
        );
    }

    #[test]
    fn solve3_inverts_a_known_system() {
        let m = [[2.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 4.0]];
        let x = solve3(&m, &[3.0, 5.0, 5.0]).unwrap();
        for (a, b) in x.iter().zip([1.0, 1.0, 1.0]) {
            assert!((a - b).abs() < 1e-12, "{x:?}");
        }
        assert!(solve3(
            &[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]],
            &[1.0; 3]
        )
        .is_none());
    }

    #[test]
    fn fit_learns_that_small_global_distance_means_arrived_and_respects_the_fpr() {
        // Successes: cos 0.1-0.3; failures: cos 0.2-1.0 (overlapping), n_match uninformative.
        let mut rng = Rng::new(5);
        let mut s = Vec::new();
        for _ in 0..400 {
            s.push(sample(rng.index(6) as u32, rng.range_f32(0.1, 0.3), true));
            for _ in 0..4 {
                s.push(sample(rng.index(6) as u32, rng.range_f32(0.2, 1.0), false));
            }
        }
        let m = fit(&s, 0.01, 48).unwrap();
        assert!(m.w_cos < -5.0, "{m:?}");
        let q = quality(&s, |x| {
            m.probability(x.n_match as usize, x.cos_dist) >= m.p_min
        });
        assert!(q.false_positive_rate <= 0.01 + 1e-9, "{q:?}");
        assert!(q.recall > 0.2, "{q:?}");
        // A looser FPR budget admits more.
        let loose = fit(&s, 0.1, 48).unwrap();
        assert!(loose.p_min < m.p_min);
        assert!(fit(&s[..1], 0.01, 48).is_err());
    }

    #[test]
    fn count_threshold_is_the_smallest_within_the_false_positive_budget() {
        // Negatives at 10, 20, ..., 100 matches; positives at 150.
        let mut s: Vec<ArrivalSample> = (1..=10).map(|k| sample(10 * k, 0.5, false)).collect();
        s.push(sample(150, 0.1, true));
        // No false positive allowed: above the highest negative.
        assert_eq!(fit_count(&s, 0.0), 101);
        // One of ten allowed: the highest negative may fire, the second may not.
        assert_eq!(fit_count(&s, 0.1), 91);
        let q = quality(&s, |x| x.n_match as usize >= fit_count(&s, 0.1));
        assert!(q.false_positive_rate <= 0.1 && q.recall == 1.0);
        // Everything allowed: every view fires.
        assert_eq!(fit_count(&s, 1.0), 1);
    }
}
