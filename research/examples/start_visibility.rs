//! Research: from an episode's start position, is the goal view recognisable at all?
//!
//! For each held-out episode (`models/eval/test_episodes.json`), renders the start position
//! at 36 headings (10 degree steps), matches each view against the goal view (the runtime's
//! extractor and matcher) and notes the best n_match and the best global similarity's
//! heading error to the direction of the goal. Also the geodesic / straight-line distance
//! ratio (1 = the goal is straight ahead once the robot faces it). A policy that "turns
//! until it sees the goal, then drives" can only work where some heading matches.
//!
//! It also runs the goal template search ([`runtime::template`]) at each heading: of the
//! starts where the goal is in view, how often does the best-scoring heading see it?
//!
//! `cargo run --release --example start_visibility [--colour-histogram] [--keypoints N]
//! [--extractor FILE] [--obs-zoom Z]... [--json FILE] [--ncc]` (~1 min; the render size is the
//! extractor's input size). `--json` writes one row per episode (id, the best heading's
//! covisibility, the best-template heading's, that heading's error to the goal's bearing),
//! to join with `kprl-eval --json` results: did a failed episode have the goal in view?
use std::sync::Arc;

use runtime::features::{
    cosine_distance, match_features, DescriptorCode, Features, MatchRule, MatchSet, MAX_KEYPOINTS,
};

const RATIO: MatchRule = MatchRule::Ratio { ratio: 0.8 };
use runtime::msg::Frame;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use runtime::template::{GoalTemplate, SCALES, TINY_H, TINY_W};
use sim_backend::motion::{wrap_angle, Pose};
use sim_backend::render::Renderer;
use sim_backend::{EpisodeSet, Scene, SimBackend, SimConfig};

fn main() -> anyhow::Result<()> {
    let root = kprl::xfeat_files::repo_root();
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let path = match value("--extractor") {
        Some(p) => std::path::PathBuf::from(p),
        None => kprl::xfeat_files::ensure_xfeat(&root)?.0,
    };
    let colour = args.iter().any(|a| a == "--colour-histogram");
    let max_keypoints = value("--keypoints").map_or(Ok(48), |k| k.parse())?;
    let mut ex = OnnxExtractor::load(
        &path,
        &OnnxExtractorConfig {
            colour_histogram: colour,
            max_keypoints,
            ..OnnxExtractorConfig::default()
        },
    )?;
    let (w, h) = ex.input_size();
    let d = ex.desc_dim();
    let set = EpisodeSet::load(&root.join("models/eval/test_episodes.json"))?;
    let cfg = SimConfig {
        width: w,
        height: h,
        noise: false,
        seed: 1,
        ..SimConfig::default()
    };
    let mut frame = Frame::new(w, h);
    let mut goal = Features::boxed(w, h, d);
    let mut obs = Features::boxed(w, h, d);
    let mut m = MatchSet::default();
    let code = DescriptorCode::default_for(d);
    // Observation zooms (`--obs-zoom Z`, repeatable): also match the centre 1/Z of each view,
    // scaled up, against the goal — the goal's surfaces look Z times smaller from farther.
    let zooms: Vec<f32> = args
        .windows(2)
        .filter(|p| p[0] == "--obs-zoom")
        .map(|p| p[1].parse())
        .collect::<Result<_, _>>()?;
    let mut zoomed = Frame::new(w, h);
    let mut best_n = Vec::new();
    let mut glob_err = Vec::new();
    let mut ratio = Vec::new();
    let mut scene_cache: Option<(u64, Arc<Scene>)> = None;
    let renderer = Renderer::new(w, h);
    let cam = renderer.pinhole();
    let (wu, hu) = (w as usize, h as usize);
    let (mut goal_depth, mut depth) = (vec![0f32; wu * hu], vec![0f32; wu * hu]);
    let mut covis = Vec::new();
    // `--ncc`: the plain cross-correlation template score.
    let score = if args.iter().any(|a| a == "--ncc") {
        runtime::template::TemplateScore::Ncc
    } else {
        runtime::template::TemplateScore::Learned
    };
    let mut template = GoalTemplate::with_score(w, h, score);
    // Per view: (template score, covisibility, global similarity); per episode: best-template heading's covisibility.
    let mut views: Vec<(f32, f64, f32)> = Vec::new();
    let mut tmpl_hit = Vec::new();
    let mut tmpl_err = Vec::new();
    let mut rows = Vec::new();
    for ep in &set.episodes {
        let scene = match &scene_cache {
            Some((s, sc)) if *s == ep.scene_seed => sc.clone(),
            _ => {
                let sc = Arc::new(Scene::generate(ep.scene_seed));
                scene_cache = Some((ep.scene_seed, sc.clone()));
                sc
            }
        };
        let sim = SimBackend::from_shared_scene(scene.clone(), cfg.clone());
        sim.set_episode(ep)?;
        renderer.render_with_depth(&scene, ep.goal, &mut frame, &mut goal_depth);
        let mut best_covis = 0.0f64;
        ex.extract(&frame, &mut goal)?;
        template.set_goal(&frame);
        let (mut bt, mut bt_cov, mut bt_yaw) = (f32::NEG_INFINITY, 0.0f64, 0.0f64);
        let mut g_cov = 0.0f64;
        let bearing = (ep.goal.y - ep.start.y).atan2(ep.goal.x - ep.start.x);
        let (mut bn, mut bsim, mut byaw) = (0usize, f32::NEG_INFINITY, 0.0f64);
        for k in 0..36 {
            let yaw = (k as f64 * 10.0).to_radians();
            let pose = Pose::new(ep.start.x, ep.start.y, yaw);
            renderer.render_with_depth(&scene, pose, &mut frame, &mut depth);
            let cv = cam.covisible(wu, hu, ep.goal, &goal_depth, pose, &depth);
            best_covis = best_covis.max(cv);
            let ts = template.search(&frame).score;
            if ts > bt {
                (bt, bt_cov, bt_yaw) = (ts, cv, yaw);
            }
            ex.extract(&frame, &mut obs)?;
            match_features(&obs, &goal, &code, RATIO, MAX_KEYPOINTS, &mut m);
            bn = bn.max(m.n_match());
            for &z in &zooms {
                zoom_centre(&frame, z, &mut zoomed);
                let mut zf = Features::boxed(w, h, d);
                ex.extract(&zoomed, &mut zf)?;
                match_features(&zf, &goal, &code, RATIO, MAX_KEYPOINTS, &mut m);
                bn = bn.max(m.n_match());
            }
            let s = 1.0 - cosine_distance(&obs.global, &goal.global);
            views.push((ts, cv, s));
            if s > bsim {
                (bsim, byaw, g_cov) = (s, yaw, cv);
            }
        }
        best_n.push(bn);
        tmpl_hit.push((best_covis, bt_cov, g_cov));
        rows.push(serde_json::json!({
            "id": ep.id,
            "best_covisibility": best_covis,
            "template_heading_covisibility": bt_cov,
            "template_heading_error_deg": wrap_angle(bt_yaw - bearing).abs().to_degrees(),
        }));
        tmpl_err.push(wrap_angle(bt_yaw - bearing).abs().to_degrees());
        covis.push(best_covis);
        glob_err.push(wrap_angle(byaw - bearing).abs().to_degrees());
        let euclid = (ep.goal.x - ep.start.x).hypot(ep.goal.y - ep.start.y);
        ratio.push(ep.geodesic_m / euclid.max(1e-6));
    }
    let n = best_n.len() as f64;
    let frac = |f: &dyn Fn(usize) -> bool| (0..best_n.len()).filter(|&i| f(i)).count() as f64 / n;
    println!(
        "{} episodes ({}, {w}x{h}, {max_keypoints} keypoints, observation zooms {zooms:?}): best n_match over 36 start headings >= 3: {:.3}, >= 5: {:.3}, >= 10: {:.3}, >= 15: {:.3}",
        best_n.len(),
        if colour { "VLAD + colour" } else { "VLAD" },
        frac(&|i| best_n[i] >= 3),
        frac(&|i| best_n[i] >= 5),
        frac(&|i| best_n[i] >= 10),
        frac(&|i| best_n[i] >= 15)
    );
    let cf = |t: f64| covis.iter().filter(|&&c| c >= t).count() as f64 / n;
    println!(
        "goal view's surfaces visible from the start at the best heading (renderer depth): >= 10 %: {:.3}, >= 30 %: {:.3}, >= 50 %: {:.3}",
        cf(0.1),
        cf(0.3),
        cf(0.5)
    );
    println!(
        "most similar global heading within 30 deg of the goal's direction: {:.3} (chance 0.167)",
        frac(&|i| glob_err[i] <= 30.0)
    );
    let vis: Vec<_> = tmpl_hit.iter().filter(|t| t.0 >= 0.3).collect();
    println!(
        "template search (runtime::template, {score:?} score, {TINY_W}x{TINY_H}, scales {SCALES:?}): of {} starts with the goal in view (>= 30 %), best-template heading sees >= 10 % of it: {:.3}, >= 30 %: {:.3}; its heading within 30 deg of the goal's direction (all starts): {:.3}",
        vis.len(),
        vis.iter().filter(|t| t.1 >= 0.1).count() as f64 / vis.len().max(1) as f64,
        vis.iter().filter(|t| t.1 >= 0.3).count() as f64 / vis.len().max(1) as f64,
        tmpl_err.iter().filter(|&&e| e <= 30.0).count() as f64 / n
    );
    let auc = |key: &dyn Fn(&(f32, f64, f32)) -> f32| {
        let pos: Vec<f32> = views.iter().filter(|v| v.1 >= 0.3).map(key).collect();
        let neg: Vec<f32> = views.iter().filter(|v| v.1 < 0.05).map(key).collect();
        let mut wins = 0.0f64;
        for p in &pos {
            for q in &neg {
                wins += if p > q {
                    1.0
                } else if p == q {
                    0.5
                } else {
                    0.0
                };
            }
        }
        wins / (pos.len() * neg.len()).max(1) as f64
    };
    println!(
        "per view, AUC goal in view (>= 30 %) vs not (< 5 %): template {:.3}, global similarity {:.3}",
        auc(&|v| v.0),
        auc(&|v| v.2)
    );
    let inview: Vec<_> = views
        .chunks(36)
        .zip(&tmpl_hit)
        .filter(|(_, t)| t.0 >= 0.3)
        .collect();
    let chance = inview
        .iter()
        .map(|(c, _)| c.iter().filter(|v| v.1 >= 0.3).count())
        .sum::<usize>() as f64
        / (36 * inview.len().max(1)) as f64;
    println!("chance (a random heading of those starts sees >= 30 %): {chance:.3}");
    println!(
        "same for the best global-similarity heading: sees >= 10 %: {:.3}, >= 30 %: {:.3}",
        vis.iter().filter(|t| t.2 >= 0.1).count() as f64 / vis.len().max(1) as f64,
        vis.iter().filter(|t| t.2 >= 0.3).count() as f64 / vis.len().max(1) as f64,
    );
    println!(
        "geodesic / straight-line <= 1.05 (straight path once facing it): {:.3}; <= 1.2: {:.3}",
        frac(&|i| ratio[i] <= 1.05),
        frac(&|i| ratio[i] <= 1.2)
    );
    if let Some(p) = value("--json") {
        std::fs::write(&p, serde_json::to_string_pretty(&rows)?)?;
        println!("wrote {p}");
    }
    Ok(())
}

/// `dst` = the centre `1/zoom` of `src` scaled up to the full frame (bilinear): what a camera
/// `zoom` times nearer to a fronto-parallel scene would see. How far the matcher
/// would reach if it searched at several scales.
fn zoom_centre(src: &Frame, zoom: f32, dst: &mut Frame) {
    let (w, h) = (src.width as usize, src.height as usize);
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    for y in 0..h {
        for x in 0..w {
            let sx = (cx + (x as f32 + 0.5 - cx) / zoom - 0.5).clamp(0.0, (w - 1) as f32);
            let sy = (cy + (y as f32 + 0.5 - cy) / zoom - 0.5).clamp(0.0, (h - 1) as f32);
            let (x0, y0) = (sx as usize, sy as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| src.rgb[(yy * w + xx) * 3 + c] as f32;
                let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
                let bot = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
                dst.rgb[(y * w + x) * 3 + c] = (top * (1.0 - fy) + bot * fy + 0.5) as u8;
            }
        }
    }
}
