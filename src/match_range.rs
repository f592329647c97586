//! `kprl-eval match-range`: how far from the goal the keypoint matches hold, per keypoint
//! budget K, matching rule and detection scale, with the extract and match time each costs.
//!
//! For every goal of an episode file the robot is put straight behind the goal pose, facing
//! the goal heading, at each distance. A match counts as correct when the goal keypoint,
//! back-projected with the goal view's rendered depth and projected into the view, lands
//! within `tolerance_px` of the matched view keypoint. This is exact geometry from the
//! renderer, not a second estimate: it measures the matcher and extractor alone. A goal
//! counts at a distance only when the robot fits all the way back to it (goal views often
//! face near walls with little room behind), so the number of views falls with distance.

use std::path::Path;

use anyhow::{Context as _, Result};
use runtime::features::{match_features, DescriptorCode, Features, MatchRule, MatchSet};
use runtime::msg::Frame;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use sim_backend::{Episode, Pose, Renderer, Scene};

/// What to measure.
#[derive(Clone, Debug)]
pub struct MatchRangeSpec {
    /// Distances behind the goal, metres.
    pub distances_m: Vec<f64>,
    /// Keypoint budgets K (extracted and matched).
    pub keypoints: Vec<usize>,
    pub rules: Vec<MatchRule>,
    /// Correct when the reprojection error is at most this, pixels.
    pub tolerance_px: f64,
    /// The share column counts goals with at least this many correct matches.
    pub min_correct: usize,
    /// Camera frame size.
    pub width: u32,
    pub height: u32,
}

impl Default for MatchRangeSpec {
    fn default() -> Self {
        MatchRangeSpec {
            distances_m: vec![0.5, 1.0, 1.5, 2.0, 3.0],
            keypoints: vec![48, 128, 256],
            rules: vec![
                MatchRule::Ratio { ratio: 0.8 },
                MatchRule::Cosine {
                    min_similarity: 0.82,
                },
            ],
            tolerance_px: 3.0,
            min_correct: 5,
            width: 160,
            height: 120,
        }
    }
}

/// One distance of one row.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RangeCell {
    pub distance_m: f64,
    /// Goals whose backed-off pose is free (the others are skipped).
    pub views: usize,
    pub mean_raw: f64,
    pub mean_correct: f64,
    /// Share of those goals with at least `min_correct` correct matches.
    pub share_min_correct: f64,
}

/// One (detection scale, K, rule).
#[derive(Clone, Debug, serde::Serialize)]
pub struct RangeRow {
    pub upsample: usize,
    pub keypoints: usize,
    pub rule: String,
    /// Median extract time per frame, ms of the thread's CPU time (robust to a busy
    /// machine; one thread).
    pub extract_ms_p50: f64,
    /// Median match time per pair, ms of CPU time.
    pub match_ms_p50: f64,
    pub cells: Vec<RangeCell>,
    /// The same at each episode's start pose (1.5-5 m from the goal, heading 30-90 degrees
    /// away): the floor the policy's count starts from.
    pub start: RangeCell,
    /// At each start position, the best of [`SCAN_HEADINGS`] headings (most correct
    /// matches): what a robot that turns in place before it drives could see.
    pub start_scan: RangeCell,
}

/// Headings of the start scan, evenly spaced (10 degrees, the turn action).
pub const SCAN_HEADINGS: usize = 36;

/// A goal and its views, rendered once and shared by every row.
struct GoalViews {
    goal: Frame,
    goal_pose: Pose,
    goal_depth: Vec<f32>,
    /// (distance index, pose, frame) of the free backed-off poses; distance index
    /// `distances_m.len()` is the episode's start pose.
    views: Vec<(usize, Pose, Frame)>,
    /// The start position at [`SCAN_HEADINGS`] headings.
    scan: Vec<(Pose, Frame)>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The pose `d` metres behind `goal` along its heading, facing the same way.
pub fn backed_off(goal: Pose, d: f64) -> Pose {
    Pose::new(
        goal.x - d * goal.yaw.cos(),
        goal.y - d * goal.yaw.sin(),
        goal.yaw,
    )
}

fn render_goals(episodes: &[Episode], spec: &MatchRangeSpec) -> Result<Vec<GoalViews>> {
    let (w, h) = (spec.width, spec.height);
    let renderer = Renderer::new(w, h);
    let mut scenes: Vec<(u64, Scene)> = Vec::new();
    let mut out = Vec::with_capacity(episodes.len());
    for ep in episodes {
        if !scenes.iter().any(|(s, _)| *s == ep.scene_seed) {
            scenes.push((ep.scene_seed, crate::eval::scene_for(ep.scene_seed)));
        }
        let scene = &scenes.iter().find(|(s, _)| *s == ep.scene_seed).unwrap().1;
        let mut goal = Frame::new(w, h);
        let mut goal_depth = vec![0.0f32; (w * h) as usize];
        anyhow::ensure!(
            renderer.render_with_depth(scene, ep.goal, &mut goal, &mut goal_depth),
            "rendering the goal of episode {}",
            ep.id
        );
        let mut views = Vec::new();
        for (di, &d) in spec.distances_m.iter().enumerate() {
            // The robot must fit all the way back: an obstacle on the way would also stand
            // between the view and what the goal shows.
            let steps = (d / 0.05).ceil() as usize;
            let blocked = (1..=steps).any(|i| {
                let p = backed_off(ep.goal, d * i as f64 / steps as f64);
                scene.disk_collides(p.x as f32, p.y as f32, sim_backend::scene::AGENT_RADIUS)
            });
            if blocked {
                continue;
            }
            let pose = backed_off(ep.goal, d);
            let mut f = Frame::new(w, h);
            renderer.render(scene, pose, &mut f);
            views.push((di, pose, f));
        }
        let mut f = Frame::new(w, h);
        renderer.render(scene, ep.start, &mut f);
        views.push((spec.distances_m.len(), ep.start, f));
        let scan = (0..SCAN_HEADINGS)
            .map(|i| {
                let yaw = ep.start.yaw + std::f64::consts::TAU * i as f64 / SCAN_HEADINGS as f64;
                let pose = Pose::new(ep.start.x, ep.start.y, yaw);
                let mut f = Frame::new(w, h);
                renderer.render(scene, pose, &mut f);
                (pose, f)
            })
            .collect();
        out.push(GoalViews {
            goal,
            goal_pose: ep.goal,
            goal_depth,
            views,
            scan,
        });
    }
    Ok(out)
}

/// Which matches of `m` (view = obs, goal = goal) are correct, by reprojecting the goal
/// keypoints.
fn correct_matches(
    m: &MatchSet,
    view: &Features,
    view_pose: Pose,
    goal: &Features,
    g: &GoalViews,
    renderer: &Renderer,
    tol: f64,
) -> Vec<bool> {
    let cam = renderer.pinhole();
    let (w, h) = renderer.resolution();
    m.pairs
        .iter()
        .map(|p| {
            let kg = &goal.keypoints[p.goal as usize];
            let ko = &view.keypoints[p.obs as usize];
            // Depth of the pixel holding the keypoint; back-projected at its continuous
            // position (pixel centres at +0.5, as the renderer samples).
            let c = (kg.x.round().max(0.0) as usize).min(w as usize - 1);
            let r = (kg.y.round().max(0.0) as usize).min(h as usize - 1);
            let z = g.goal_depth[r * w as usize + c] as f64;
            let world = cam.back_project(g.goal_pose, kg.x as f64 + 0.5, kg.y as f64 + 0.5, z);
            match cam.project(view_pose, world) {
                Some((u, v, _)) => (ko.x as f64 + 0.5 - u).hypot(ko.y as f64 + 0.5 - v) <= tol,
                None => false,
            }
        })
        .collect()
}

/// Measures every (upsample, K, rule) of `spec` on the goals of `episodes`. `extractor_file`
/// gives the XFeat file for a detection scale (1: 160x120 graph, 2: 320x240, ...).
pub fn match_range(
    episodes: &[Episode],
    spec: &MatchRangeSpec,
    upsamples: &[usize],
    extractor_file: &dyn Fn(usize) -> Result<std::path::PathBuf>,
    progress: &mut dyn FnMut(&RangeRow),
) -> Result<Vec<RangeRow>> {
    let goals = render_goals(episodes, spec)?;
    let renderer = Renderer::new(spec.width, spec.height);
    let nd = spec.distances_m.len();
    let mut rows = Vec::new();
    for &up in upsamples {
        let path = extractor_file(up)?;
        for &k in &spec.keypoints {
            let mut ex = load(&path, up, k)?;
            let d = ex.desc_dim();
            let code = DescriptorCode::default_for(d);
            let (w, h) = (spec.width, spec.height);
            let mut gf = Features::boxed(w, h, d);
            let mut vf = Features::boxed(w, h, d);
            let mut m = MatchSet::default();
            // Warm-up: the first run plans and allocates.
            ex.extract(&goals[0].goal, &mut gf)?;
            let mut extract_ms = Vec::new();
            let mut match_ms: Vec<Vec<f64>> = vec![Vec::new(); spec.rules.len()];
            // [rule][distance, then start, then start scan] -> counts
            let mut acc = vec![vec![Acc::default(); nd + 2]; spec.rules.len()];
            for g in &goals {
                let t = crate::bench::thread_cpu_ns();
                ex.extract(&g.goal, &mut gf)?;
                extract_ms.push((crate::bench::thread_cpu_ns() - t) as f64 * 1e-6);
                // (correct, raw) of the best scan heading, per rule.
                let mut best = vec![(0usize, 0usize); spec.rules.len()];
                let scan = g.scan.iter().map(|(p, f)| (nd + 1, p, f));
                for (di, pose, frame) in g.views.iter().map(|(d, p, f)| (*d, p, f)).chain(scan) {
                    let t = crate::bench::thread_cpu_ns();
                    ex.extract(frame, &mut vf)?;
                    extract_ms.push((crate::bench::thread_cpu_ns() - t) as f64 * 1e-6);
                    for (ri, &rule) in spec.rules.iter().enumerate() {
                        let t = crate::bench::thread_cpu_ns();
                        match_features(&vf, &gf, &code, rule, k, &mut m);
                        match_ms[ri].push((crate::bench::thread_cpu_ns() - t) as f64 * 1e-6);
                        let correct =
                            correct_matches(&m, &vf, *pose, &gf, g, &renderer, spec.tolerance_px);
                        let ok = correct.iter().filter(|&&c| c).count();
                        if di == nd + 1 {
                            if ok > best[ri].0 {
                                best[ri] = (ok, m.n_match());
                            }
                            continue;
                        }
                        let a = &mut acc[ri][di];
                        a.views += 1;
                        a.raw += m.n_match();
                        a.correct += ok;
                        a.enough += (ok >= spec.min_correct) as usize;
                    }
                }
                for (a, &(ok, raw)) in acc.iter_mut().map(|a| &mut a[nd + 1]).zip(&best) {
                    a.views += 1;
                    a.raw += raw;
                    a.correct += ok;
                    a.enough += (ok >= spec.min_correct) as usize;
                }
            }
            let extract_p50 = median(extract_ms);
            for (ri, rule) in spec.rules.iter().enumerate() {
                let cell = |distance_m: f64, a: &Acc| {
                    let per = |x: usize| {
                        if a.views == 0 {
                            f64::NAN
                        } else {
                            x as f64 / a.views as f64
                        }
                    };
                    RangeCell {
                        distance_m,
                        views: a.views,
                        mean_raw: per(a.raw),
                        mean_correct: per(a.correct),
                        share_min_correct: per(a.enough),
                    }
                };
                let cells = spec
                    .distances_m
                    .iter()
                    .zip(&acc[ri])
                    .map(|(&d, a)| cell(d, a))
                    .collect();
                let row = RangeRow {
                    upsample: up,
                    keypoints: k,
                    rule: rule.to_string(),
                    extract_ms_p50: extract_p50,
                    match_ms_p50: median(std::mem::take(&mut match_ms[ri])),
                    cells,
                    start: cell(f64::NAN, &acc[ri][nd]),
                    start_scan: cell(f64::NAN, &acc[ri][nd + 1]),
                };
                progress(&row);
                rows.push(row);
            }
        }
    }
    Ok(rows)
}

/// Counts of one (rule, distance) over its views.
#[derive(Clone, Copy, Debug, Default)]
struct Acc {
    views: usize,
    raw: usize,
    correct: usize,
    /// Views with at least `min_correct` correct matches.
    enough: usize,
}

fn load(path: &Path, upsample: usize, keypoints: usize) -> Result<OnnxExtractor> {
    let cfg = OnnxExtractorConfig {
        upsample,
        max_keypoints: keypoints,
        ..Default::default()
    };
    OnnxExtractor::load(path, &cfg).with_context(|| {
        format!(
            "loading {} at upsample {upsample}, {keypoints} keypoints",
            path.display()
        )
    })
}

/// The tables as Markdown: one row per (scale, K, rule); per distance "raw / correct /
/// share", then the episode start pose.
pub fn markdown(rows: &[RangeRow], spec: &MatchRangeSpec) -> String {
    let header = |s: &mut String, first: &str| {
        s.push_str(first);
        for d in &spec.distances_m {
            s.push_str(&format!(" {d} m |"));
        }
        s.push_str(" start | start, best heading |\n|---|---|---|---|---|");
        for _ in 0..spec.distances_m.len() + 2 {
            s.push_str("---|");
        }
        s.push('\n');
    };
    let mut s = String::new();
    header(&mut s, "| scale | K | rule | extract ms | match ms |");
    for r in rows {
        s.push_str(&format!(
            "| {}x | {} | {} | {:.2} | {:.3} |",
            r.upsample, r.keypoints, r.rule, r.extract_ms_p50, r.match_ms_p50
        ));
        for c in r.cells.iter().chain([&r.start, &r.start_scan]) {
            s.push_str(&format!(
                " {:.1} / {:.1} / {:.0} % |",
                c.mean_raw,
                c.mean_correct,
                100.0 * c.share_min_correct
            ));
        }
        s.push('\n');
    }
    let views = |r: &RangeRow| {
        r.cells
            .iter()
            .chain([&r.start, &r.start_scan])
            .map(|c| c.views.to_string())
            .collect::<Vec<_>>()
            .join(" / ")
    };
    s.push_str(&format!(
        "\nEach cell: mean raw matches / mean correct matches (reprojection <= {} px) / \
         share of views with >= {} correct; \"start\" is each episode's start pose; \"start, best \
         heading\" the best of {} headings 10 degrees apart at each start position (most correct \
         matches). Views: {}.\n",
        spec.tolerance_px,
        spec.min_correct,
        SCAN_HEADINGS,
        rows.first().map(views).unwrap_or_default()
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backed_off_poses_lie_behind_the_goal_facing_it() {
        let g = Pose::new(1.0, 2.0, std::f64::consts::FRAC_PI_2);
        let p = backed_off(g, 1.5);
        assert!(
            (p.x - 1.0).abs() < 1e-12 && (p.y - 0.5).abs() < 1e-12,
            "{p:?}"
        );
        assert_eq!(p.yaw, g.yaw);
    }
}
