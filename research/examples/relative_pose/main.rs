//! Research: how well does two-view geometry ([`geometry`]) say where the goal
//! image was taken, from the runtime's own keypoints and matches?
//!
//! For each episode of a file (default: the val set), renders the start position at 36
//! headings, matches each view against the goal view (the runtime's extractor and matcher),
//! and where an estimate exists compares it with the simulator's poses: the bearing to the
//! goal, the goal's heading relative to the robot's, the side of the goal camera the robot
//! is on (the "in front of the goal camera" problem), and the floor-height distance guess.
//!
//! `cargo run --release --example relative_pose [-- --episodes FILE] [--inlier-px P]
//! [--min-inliers N] [--near R] [--keypoints N] [--ratio R] [--extractor FILE [--upsample S]] [--limit N]
//! [--dump DIR]`
//! (~30 s at 160x120 for 160 episodes). The simulator's noise is in the actuation,
//! not the camera, so these are the frames `kprl-eval` sees at those poses.
use std::sync::Arc;

use runtime::features::{match_features, DescriptorCode, Features, MatchSet};
use runtime::msg::Frame;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
mod geometry;

use geometry::{estimate, Intrinsics, PoseConfig};
use sim_backend::motion::{wrap_angle, Pose};
use sim_backend::render::Renderer;
use sim_backend::scene::CAMERA_HEIGHT;
use sim_backend::{EpisodeSet, Scene};

/// One view with an estimate.
struct View {
    n_match: usize,
    inliers: usize,
    bearing_err_deg: f64,
    yaw_err_deg: f64,
    side_right: bool,
    /// Floor-height distance guess over the true distance.
    scale_ratio: Option<f64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn summary(label: &str, views: &[&View]) {
    let n = views.len().max(1) as f64;
    let b: Vec<f64> = views.iter().map(|v| v.bearing_err_deg).collect();
    let within = |t: f64| b.iter().filter(|&&e| e <= t).count() as f64 / n;
    println!(
        "{label}: {} views; bearing error median {:.1} deg, <= 10 deg {:.2}, <= 30 deg {:.2}; yaw error median {:.1} deg; side right {:.2}; distance guess / true median {:.2} ({} with a guess)",
        views.len(),
        median(b.clone()),
        within(10.0),
        within(30.0),
        median(views.iter().map(|v| v.yaw_err_deg).collect()),
        views.iter().filter(|v| v.side_right).count() as f64 / n,
        median(views.iter().filter_map(|v| v.scale_ratio).collect()),
        views.iter().filter(|v| v.scale_ratio.is_some()).count(),
    );
}

/// `frame` side by side with `other`, keypoints marked: green where matched (with a line to
/// the partner), red where not. For looking at what the extractor detects.
fn draw_pair(
    path: &std::path::Path,
    frames: [&Frame; 2],
    feats: [&Features; 2],
    m: &MatchSet,
) -> anyhow::Result<()> {
    let (w, h) = (frames[0].width as usize, frames[0].height as usize);
    let mut img = vec![0u8; 2 * w * h * 3];
    for (side, f) in frames.iter().enumerate() {
        for y in 0..h {
            let src = &f.rgb[y * w * 3..(y + 1) * w * 3];
            let dst = (y * 2 * w + side * w) * 3;
            img[dst..dst + w * 3].copy_from_slice(src);
        }
    }
    let mut put = |x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as usize) < 2 * w && (y as usize) < h {
            let i = (y as usize * 2 * w + x as usize) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    };
    let matched = |side: usize, i: usize| {
        m.pairs.iter().any(|p| {
            if side == 0 {
                p.obs as usize == i
            } else {
                p.goal as usize == i
            }
        })
    };
    for (side, f) in feats.iter().enumerate() {
        for (i, k) in f.keypoints.iter().enumerate() {
            let c = if matched(side, i) {
                [0, 255, 0]
            } else {
                [255, 0, 0]
            };
            let (x, y) = (k.x.round() as i64 + (side * w) as i64, k.y.round() as i64);
            for d in -2..=2 {
                put(x + d, y, c);
                put(x, y + d, c);
            }
        }
    }
    for p in &m.pairs {
        let (a, b) = (
            feats[0].keypoints[p.obs as usize],
            feats[1].keypoints[p.goal as usize],
        );
        for t in 0..=64 {
            let t = t as f32 / 64.0;
            let x = a.x + (b.x + w as f32 - a.x) * t;
            let y = a.y + (b.y - a.y) * t;
            put(x.round() as i64, y.round() as i64, [255, 255, 0]);
        }
    }
    let file = std::fs::File::create(path)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), 2 * w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&img)?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let root = kprl::xfeat_files::repo_root();
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let episodes = value("--episodes").map_or_else(
        || root.join("models/eval/val_episodes.json"),
        std::path::PathBuf::from,
    );
    let mut cfg = PoseConfig::default();
    if let Some(p) = value("--inlier-px") {
        cfg.inlier_px = p.parse()?;
    }
    if let Some(n) = value("--min-inliers") {
        cfg.min_inliers = n.parse()?;
    }
    // Lowe ratio of the matcher (the runtime's is 0.8, the paper's).
    let ratio: f32 = value("--ratio").map_or(Ok(0.8), |r| r.parse())?;
    let near: Option<f64> = value("--near").map(|r| r.parse()).transpose()?;
    let mut ex = OnnxExtractor::load(
        &match value("--extractor") {
            Some(p) => std::path::PathBuf::from(p),
            None => kprl::xfeat_files::ensure_xfeat(&root)?.0,
        },
        &OnnxExtractorConfig {
            max_keypoints: value("--keypoints").map_or(Ok(48), |k| k.parse())?,
            // `--upsample S` with a graph S times the render size: renders stay small,
            // detection runs on a finer grid (the runtime's `models.extractor_upsample`).
            upsample: value("--upsample").map_or(Ok(1), |s| s.parse())?,
            ..OnnxExtractorConfig::default()
        },
    )?;
    let (w, h) = ex.input_size();
    let d = ex.desc_dim();
    let set = EpisodeSet::load(&episodes)?;
    let renderer = Renderer::new(w, h);
    let k = Intrinsics::of(&renderer.pinhole());
    let mut frame = Frame::new(w, h);
    let mut goal_frame = Frame::new(w, h);
    let (mut goal, mut obs) = (Features::boxed(w, h, d), Features::boxed(w, h, d));
    let mut m = MatchSet::default();
    let code = DescriptorCode::default_for(d);
    let mut views = Vec::new();
    // Per episode: the view with the most inliers over the circle.
    let mut best_views = Vec::new();
    let (mut n_views, mut n_est) = (0usize, 0usize);
    let mut n_match_hist = [0usize; 49];
    let mut n_match_by_heading = [0usize; 36];
    let mut n_eps = 0usize;
    let mut scene_cache: Option<(u64, Arc<Scene>)> = None;
    // `--limit N`: the first N episodes only (the larger extractors are slow).
    // `--dump DIR`: per episode, the view at the first heading beside the goal view, with
    // keypoints and matches drawn (DIR/episodeN.png).
    let dump = value("--dump").map(std::path::PathBuf::from);
    if let Some(d) = &dump {
        std::fs::create_dir_all(d)?;
    }
    let limit: usize = value("--limit").map_or(Ok(usize::MAX), |n| n.parse())?;
    for ep in set.episodes.iter().take(limit) {
        let scene = match &scene_cache {
            Some((s, sc)) if *s == ep.scene_seed => sc.clone(),
            _ => {
                let sc = Arc::new(Scene::generate(ep.scene_seed));
                scene_cache = Some((ep.scene_seed, sc.clone()));
                sc
            }
        };
        renderer.render(&scene, ep.goal, &mut frame);
        ex.extract(&frame, &mut goal)?;
        if dump.is_some() {
            goal_frame.rgb.copy_from_slice(&frame.rgb);
        }
        // `--near R`: instead of the start, a point R m from the goal (direction from the
        // episode id), to see how the estimate does on the final approach.
        let start = match &near {
            Some(r) => {
                let a = ep.id as f64 * 2.399_963;
                let p = Pose::new(
                    ep.goal.x + r * a.cos(),
                    ep.goal.y + r * a.sin(),
                    ep.goal.yaw,
                );
                if scene.disk_collides(p.x as f32, p.y as f32, 0.2) {
                    continue;
                }
                p
            }
            None => ep.start,
        };
        // Counted only here: the means by heading are over the episodes actually run.
        n_eps += 1;
        let (dx, dy) = (start.x - ep.goal.x, start.y - ep.goal.y);
        let in_front = dx * ep.goal.yaw.cos() + dy * ep.goal.yaw.sin() > 0.0;
        let mut best: Option<View> = None;
        for (step, by_heading) in n_match_by_heading.iter_mut().enumerate() {
            let yaw = start.yaw + (step as f64 * 10.0).to_radians();
            let pose = Pose::new(start.x, start.y, yaw);
            renderer.render(&scene, pose, &mut frame);
            ex.extract(&frame, &mut obs)?;
            match_features(
                &obs,
                &goal,
                &code,
                runtime::features::MatchRule::Ratio { ratio },
                runtime::features::MAX_KEYPOINTS,
                &mut m,
            );
            if let (Some(dir), 0) = (&dump, step) {
                draw_pair(
                    &dir.join(format!("episode{}.png", ep.id)),
                    [&frame, &goal_frame],
                    [&obs, &goal],
                    &m,
                )?;
            }
            n_views += 1;
            n_match_hist[m.n_match().min(n_match_hist.len() - 1)] += 1;
            *by_heading += m.n_match();
            let Some(est) = estimate(&obs, &goal, &m, &k, &cfg) else {
                continue;
            };
            n_est += 1;
            let bearing = (ep.goal.y - pose.y).atan2(ep.goal.x - pose.x) - pose.yaw;
            let dist = (ep.goal.y - pose.y).hypot(ep.goal.x - pose.x);
            let v = View {
                n_match: m.n_match(),
                inliers: est.inliers,
                bearing_err_deg: wrap_angle(est.bearing as f64 - bearing).abs().to_degrees(),
                yaw_err_deg: wrap_angle(est.yaw as f64 - (ep.goal.yaw - pose.yaw))
                    .abs()
                    .to_degrees(),
                side_right: est.robot_in_front() == in_front,
                scale_ratio: est.floor_scale_m(CAMERA_HEIGHT).map(|s| s as f64 / dist),
            };
            if best.as_ref().is_none_or(|b| v.inliers > b.inliers) {
                best = Some(View { ..v });
            }
            views.push(v);
        }
        best_views.push((in_front, best));
    }
    println!(
        "{} episodes from {}, {w}x{h}: {} of {n_views} views give an estimate ({:?})",
        set.episodes.len(),
        episodes.display(),
        n_est,
        cfg
    );
    let at_least = |n: usize| n_match_hist[n..].iter().sum::<usize>() as f64 / n_views as f64;
    println!(
        "views with n_match >= 3: {:.3}, >= 6: {:.3}, >= 10: {:.3}, >= 15: {:.3}",
        at_least(3),
        at_least(6),
        at_least(10),
        at_least(15)
    );
    let by: Vec<String> = [0usize, 1, 2, 3, 6, 9, 18, 27, 33, 34, 35]
        .iter()
        .map(|&k| {
            format!(
                "{}: {:.1}",
                k * 10,
                n_match_by_heading[k] as f64 / n_eps.max(1) as f64
            )
        })
        .collect();
    println!(
        "mean n_match by heading offset from the start's (deg), over {n_eps} episodes: {}",
        by.join(", ")
    );
    let all: Vec<&View> = views.iter().collect();
    summary("all views with an estimate", &all);
    for (lo, hi) in [(6, 9), (10, 14), (15, 24), (25, 48)] {
        let b: Vec<&View> = views
            .iter()
            .filter(|v| v.inliers >= lo && v.inliers <= hi)
            .collect();
        summary(&format!("  {lo}-{hi} inliers"), &b);
    }
    let with: Vec<&View> = best_views.iter().filter_map(|(_, b)| b.as_ref()).collect();
    println!(
        "per episode, the start view with the most inliers ({} of {} episodes have one; median n_match {:.0}):",
        with.len(),
        best_views.len(),
        median(with.iter().map(|v| v.n_match as f64).collect())
    );
    summary("  best view", &with);
    for (label, side) in [("starts in front", true), ("starts behind", false)] {
        let b: Vec<&View> = best_views
            .iter()
            .filter(|(f, _)| *f == side)
            .filter_map(|(_, b)| b.as_ref())
            .collect();
        summary(&format!("  best view, {label}"), &b);
    }
    Ok(())
}
