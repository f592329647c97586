//! Research: do the extractor's global descriptors of a view and the goal view
//! say whether the robot stands in front of the goal camera? A learned probe's data.
//!
//! Renders, per goal, views from random navigable points 1.5–5 m away, facing within 30
//! degrees of the goal's heading (where the scan ends up when it has found the goal's
//! view), and writes per view: the label (1 = in front of the goal camera's plane), the
//! along-axis and lateral offsets, the scene seed, then `g_obs`, `g_goal` (VLAD) and both
//! frames' 40x30 grey images. Fit scenes: the 8 training scenes and 3001..=3040; eval: the
//! val episodes' goals. Output: little-endian f32 rows, `DIR/{fit,val}.f32`, row length
//! printed. `cargo run --release --example infront_probe -- DIR`.
use anyhow::Context as _;
use runtime::features::Features;
use runtime::msg::Frame;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use sim_backend::motion::Pose;
use sim_backend::render::Renderer;
use sim_backend::rng::Rng;
use sim_backend::scene::TRAIN_SCENE_SEEDS;
use sim_backend::{EpisodeSet, Scene};
use std::io::Write as _;

#[path = "common/goal_views.rs"]
mod goal_views;
const SMALL_W: usize = 40;
const SMALL_H: usize = 30;

fn grey_small(f: &Frame, out: &mut Vec<f32>) {
    let (w, h) = (f.width as usize, f.height as usize);
    let (sx, sy) = (w / SMALL_W, h / SMALL_H);
    for y in 0..SMALL_H {
        for x in 0..SMALL_W {
            let mut acc = 0.0;
            for dy in 0..sy {
                for dx in 0..sx {
                    let i = ((y * sy + dy) * w + x * sx + dx) * 3;
                    acc += f.rgb[i..i + 3].iter().map(|&c| c as f32).sum::<f32>();
                }
            }
            out.push(acc / (3.0 * 255.0 * (sx * sy) as f32));
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn samples(
    scene: &Scene,
    goal: Pose,
    n: usize,
    rng: &mut Rng,
    renderer: &Renderer,
    ex: &mut OnnxExtractor,
    out: &mut Vec<f32>,
) -> anyhow::Result<()> {
    let (w, h) = ex.input_size();
    let mut frame = Frame::new(w, h);
    let mut goal_frame = Frame::new(w, h);
    let (mut fg, mut fo) = (
        Features::boxed(w, h, ex.desc_dim()),
        Features::boxed(w, h, ex.desc_dim()),
    );
    renderer.render(scene, goal, &mut goal_frame);
    ex.extract(&goal_frame, &mut fg)?;
    for pose in goal_views::view_poses(scene, goal, n, rng) {
        renderer.render(scene, pose, &mut frame);
        ex.extract(&frame, &mut fo)?;
        let (along, lateral) = goal_views::offsets(goal, pose);
        out.extend([
            (along > 0.0) as u8 as f32,
            along as f32,
            lateral as f32,
            scene.seed as f32,
        ]);
        out.extend(fo.global.iter());
        out.extend(fg.global.iter());
        grey_small(&frame, out);
        grey_small(&goal_frame, out);
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let dir = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .context("usage: infront_probe DIR")?,
    );
    std::fs::create_dir_all(&dir)?;
    let root = kprl::xfeat_files::repo_root();
    let mut ex = OnnxExtractor::load(
        &kprl::xfeat_files::ensure_xfeat(&root)?.0,
        &OnnxExtractorConfig::default(),
    )?;
    let (w, h) = ex.input_size();
    let renderer = Renderer::new(w, h);
    let row = 4 + 2 * ex.global_dim() + 2 * SMALL_W * SMALL_H;
    let mut rng = Rng::new(16);
    // Fit: 20 goals per scene (the held-out sampler's goals), 10 views each.
    let mut fit = Vec::new();
    for seed in TRAIN_SCENE_SEEDS.iter().copied().chain(3001..=3040) {
        let scene = Scene::generate(seed);
        for ep in sim_backend::episode::sample_episodes_in_scene(&scene, 20, 7, 0)? {
            samples(&scene, ep.goal, 10, &mut rng, &renderer, &mut ex, &mut fit)?;
        }
    }
    // Val: the val episodes' goals, 10 views each.
    let set = EpisodeSet::load(&root.join("models/eval/val_episodes.json"))?;
    let mut val = Vec::new();
    let mut cache: Option<(u64, Scene)> = None;
    for ep in &set.episodes {
        if cache.as_ref().is_none_or(|(s, _)| *s != ep.scene_seed) {
            cache = Some((ep.scene_seed, Scene::generate(ep.scene_seed)));
        }
        let scene = &cache.as_ref().unwrap().1;
        samples(scene, ep.goal, 10, &mut rng, &renderer, &mut ex, &mut val)?;
    }
    for (name, v) in [("fit", &fit), ("val", &val)] {
        let mut f =
            std::io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}.f32")))?);
        for x in v.iter() {
            f.write_all(&x.to_le_bytes())?;
        }
        f.flush()?;
        println!("{name}: {} rows of {row}", v.len() / row);
    }
    Ok(())
}
