//! The goal template search ([`runtime::template`]) on the simulator's held-out episodes:
//! from the start position, does the heading where the goal template scores best actually
//! see the goal? Ground truth is the renderer's depth ([`Pinhole::covisible`]).
//!
//! Keypoint matching recognises the goal from the start in ~0.4 % of these episodes and the
//! global descriptor's best heading sees it in ~40 % of those where it is in view; this test holds the template search to doing clearly better, and the
//! learned score (the default) to beating plain cross-correlation.

use std::path::PathBuf;
use std::sync::Arc;

use runtime::template::{GoalTemplate, TemplateScore};
use runtime::Frame;
use sim_backend::render::Renderer;
use sim_backend::{EpisodeSet, Pose, Scene};

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn best_template_heading_sees_the_goal() {
    let set = EpisodeSet::load(&repo_root().join("models/eval/test_episodes.json")).unwrap();
    let (w, h) = (160usize, 120usize);
    let renderer = Renderer::new(w as u32, h as u32);
    let cam = renderer.pinhole();
    let mut frame = Frame::new(w as u32, h as u32);
    let (mut goal_depth, mut depth) = (vec![0f32; w * h], vec![0f32; w * h]);
    // [learned (the default), plain NCC]
    let mut templates = [
        GoalTemplate::new(w as u32, h as u32),
        GoalTemplate::with_score(w as u32, h as u32, TemplateScore::Ncc),
    ];
    let mut scene: Option<(u64, Arc<Scene>)> = None;
    // Starts with the goal in view; of those, best-template heading sees it; and random
    // headings that see it (chance).
    let (mut in_view, mut hits, mut chance) = (0usize, [0usize; 2], 0usize);
    for ep in &set.episodes {
        let sc = match &scene {
            Some((seed, sc)) if *seed == ep.scene_seed => sc.clone(),
            _ => {
                let sc = Arc::new(Scene::generate(ep.scene_seed));
                scene = Some((ep.scene_seed, sc.clone()));
                sc
            }
        };
        renderer.render_with_depth(&sc, ep.goal, &mut frame, &mut goal_depth);
        templates.iter_mut().for_each(|t| t.set_goal(&frame));
        let (mut best_score, mut best_covis) = ([f32::NEG_INFINITY; 2], [0.0; 2]);
        let mut max_covis = 0.0f64;
        let mut seeing = 0;
        for k in 0..36 {
            let pose = Pose::new(ep.start.x, ep.start.y, (k as f64 * 10.0).to_radians());
            renderer.render_with_depth(&sc, pose, &mut frame, &mut depth);
            let covis = cam.covisible(w, h, ep.goal, &goal_depth, pose, &depth);
            max_covis = max_covis.max(covis);
            seeing += (covis >= 0.3) as usize;
            for (i, t) in templates.iter_mut().enumerate() {
                let m = t.search(&frame);
                assert!((-1.0001..=1.0001).contains(&m.score), "{m:?}");
                if m.score > best_score[i] {
                    (best_score[i], best_covis[i]) = (m.score, covis);
                }
            }
        }
        if max_covis >= 0.3 {
            in_view += 1;
            for i in 0..2 {
                hits[i] += (best_covis[i] >= 0.3) as usize;
            }
            chance += seeing;
        }
    }
    let rate = hits.map(|h| h as f64 / in_view as f64);
    let chance = chance as f64 / (36 * in_view) as f64;
    println!(
        "{} episodes, goal in view from the start in {in_view}: best template heading sees it in {:.3} learned, {:.3} NCC (chance {chance:.3})",
        set.episodes.len(),
        rate[0],
        rate[1]
    );
    assert!(in_view >= 60, "too few in-view starts ({in_view}) to judge");
    // Measured 0.683 learned and 0.615 NCC vs chance 0.243 (and the global descriptor's
    // 0.404).
    assert!(
        rate[1] >= 0.5,
        "NCC template recognition {:.3} < 0.5",
        rate[1]
    );
    assert!(
        rate[0] >= 0.6,
        "learned template recognition {:.3} < 0.6",
        rate[0]
    );
    assert!(
        rate[0] > rate[1],
        "learned {:.3} not above NCC {:.3}",
        rate[0],
        rate[1]
    );
    assert!(
        rate[1] >= 2.0 * chance,
        "{:.3} not twice chance {chance:.3}",
        rate[1]
    );
}
