//! Research: can a small convolutional network, trained on the simulator's
//! free pose labels, tell from a view and the goal view whether the robot stands in front
//! of the goal camera? The strongest untried lever a sceptic review named for issue 5.
//!
//! Data as `examples/infront_probe`: views from random navigable points 1.5–5 m from a
//! goal, facing within 30 degrees of the goal's heading; label 1 = in front of the goal
//! camera's plane. Fit on the 8 training scenes and 3001..=3040 (`--goals` goals per scene,
//! `--views` views per goal), scored on the 160 val goals (20 views each). Input: both
//! frames as 80x60 grey (padded to 80x64), stacked as two channels (so filters compare the two images
//! locally); mirrored pairs as augmentation (the label does not change). Four stride-2 4x4
//! convolutions (16-32-64-64), FC 64, one logit; AdamW, binary cross-entropy. Prints the
//! val AUC after each epoch. The data are deterministic; the weights' initialisation is not
//! (candle 0.11 cannot seed its CPU generator), so a re-run's AUC differs by a few hundredths.
//!
//! `cargo run --release --example infront_cnn [-- --goals 40 --views 20 --epochs 8]`
use anyhow::Context as _;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{conv2d, linear, Conv2dConfig, Optimizer, VarBuilder, VarMap};
use runtime::msg::Frame;
use sim_backend::motion::Pose;
use sim_backend::render::Renderer;
use sim_backend::rng::Rng;
use sim_backend::scene::TRAIN_SCENE_SEEDS;
use sim_backend::{EpisodeSet, Scene};

#[path = "common/goal_views.rs"]
mod goal_views;
const W: usize = 80;
/// 60 rows of image plus 2 zero rows above and below, so every stride-2 layer halves exactly.
const H: usize = 64;
const PX: usize = W * H;

/// 160x120 render -> 80x60 grey in 0..1 (2x2 box), padded to 80x64.
fn grey_half(f: &Frame, out: &mut Vec<f32>) {
    let w = f.width as usize;
    out.extend(std::iter::repeat_n(0.0, 2 * W));
    for y in 0..60 {
        for x in 0..W {
            let mut acc = 0.0;
            for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let i = ((2 * y + dy) * w + 2 * x + dx) * 3;
                acc += f.rgb[i..i + 3].iter().map(|&c| c as f32).sum::<f32>();
            }
            out.push(acc / (12.0 * 255.0));
        }
    }
    out.extend(std::iter::repeat_n(0.0, 2 * W));
}

/// Appends `n` (obs, goal) pairs around `goal`: pixels to `x` (2 * PX each), labels to `y`.
fn pairs(
    scene: &Scene,
    goal: Pose,
    n: usize,
    rng: &mut Rng,
    r: &Renderer,
    x: &mut Vec<f32>,
    y: &mut Vec<f32>,
) {
    let mut frame = Frame::new(160, 120);
    let mut goal_frame = Frame::new(160, 120);
    r.render(scene, goal, &mut goal_frame);
    let mut g = Vec::with_capacity(PX);
    grey_half(&goal_frame, &mut g);
    for pose in goal_views::view_poses(scene, goal, n, rng) {
        r.render(scene, pose, &mut frame);
        grey_half(&frame, x);
        x.extend_from_slice(&g);
        let (along, _) = goal_views::offsets(goal, pose);
        y.push((along > 0.0) as u8 as f32);
    }
}

struct Net {
    convs: Vec<candle_nn::Conv2d>,
    fc: candle_nn::Linear,
    out: candle_nn::Linear,
}

impl Net {
    fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        // 4x4 kernels, padding 1, stride 2 halve even sizes exactly; candle 0.11's conv
        // backward mis-sizes the gradient when a stride-2 layer does not divide evenly.
        let cfg = Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let ch = [2, 16, 32, 64, 64];
        let convs = (0..4)
            .map(|i| conv2d(ch[i], ch[i + 1], 4, cfg, vb.pp(format!("c{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        // 64x80 -> 32x40 -> 16x20 -> 8x10 -> 4x5
        Ok(Net {
            convs,
            fc: linear(64 * 4 * 5, 64, vb.pp("fc"))?,
            out: linear(64, 1, vb.pp("out"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for c in &self.convs {
            h = c.forward(&h)?.relu()?;
        }
        let h = self.fc.forward(&h.flatten_from(1)?)?.relu()?;
        self.out.forward(&h)?.squeeze(1)
    }
}

fn auc(score: &[f32], label: &[f32]) -> f64 {
    let mut idx: Vec<usize> = (0..score.len()).collect();
    idx.sort_by(|&a, &b| score[a].total_cmp(&score[b]));
    // Mann-Whitney U with average ranks for ties ignored (scores are continuous).
    let (mut rank_sum, mut n_pos) = (0.0, 0.0);
    for (r, &i) in idx.iter().enumerate() {
        if label[i] > 0.5 {
            rank_sum += (r + 1) as f64;
            n_pos += 1.0;
        }
    }
    let n_neg = score.len() as f64 - n_pos;
    (rank_sum - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str, d: usize| -> anyhow::Result<usize> {
        Ok(match args.iter().position(|a| a == flag) {
            Some(i) => args.get(i + 1).context("flag value")?.parse()?,
            None => d,
        })
    };
    let (goals, views, epochs) = (
        value("--goals", 40)?,
        value("--views", 20)?,
        value("--epochs", 8)?,
    );
    let root = kprl::xfeat_files::repo_root();
    let r = Renderer::new(160, 120);
    let mut rng = Rng::new(16);
    let t0 = std::time::Instant::now();
    let (mut xf, mut yf) = (Vec::new(), Vec::new());
    for seed in TRAIN_SCENE_SEEDS.iter().copied().chain(3001..=3040) {
        let scene = Scene::generate(seed);
        for ep in sim_backend::episode::sample_episodes_in_scene(&scene, goals, 7, 0)? {
            pairs(&scene, ep.goal, views, &mut rng, &r, &mut xf, &mut yf);
        }
    }
    let set = EpisodeSet::load(&root.join("models/eval/val_episodes.json"))?;
    let (mut xv, mut yv) = (Vec::new(), Vec::new());
    for ep in &set.episodes {
        let scene = Scene::generate(ep.scene_seed);
        pairs(&scene, ep.goal, 20, &mut rng, &r, &mut xv, &mut yv);
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    println!(
        "data: {} fit pairs ({:.3} in front), {} val pairs ({:.3} in front), {:.0} s",
        yf.len(),
        mean(&yf),
        yv.len(),
        mean(&yv),
        t0.elapsed().as_secs_f64()
    );
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let net = Net::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 1e-3,
            weight_decay: 1e-4,
            ..Default::default()
        },
    )?;
    let n = yf.len();
    let batch = 64;
    let xv_t = Tensor::from_vec(xv.clone(), (yv.len(), 2, H, W), &dev)?;
    for epoch in 0..epochs {
        let t = std::time::Instant::now();
        let mut order: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            order.swap(i, rng.index(i + 1));
        }
        let mut loss_sum = 0.0;
        for chunk in order.chunks(batch) {
            let mut xb = Vec::with_capacity(chunk.len() * 2 * PX);
            let mut yb = Vec::with_capacity(chunk.len());
            for &i in chunk {
                let s = &xf[i * 2 * PX..(i + 1) * 2 * PX];
                if rng.chance(0.5) {
                    // mirror both images
                    for row in s.chunks(W) {
                        xb.extend(row.iter().rev());
                    }
                } else {
                    xb.extend_from_slice(s);
                }
                yb.push(yf[i]);
            }
            let xb = Tensor::from_vec(xb, (chunk.len(), 2, H, W), &dev)?;
            let yb = Tensor::from_vec(yb, chunk.len(), &dev)?;
            let loss = candle_nn::loss::binary_cross_entropy_with_logit(&net.forward(&xb)?, &yb)?;
            opt.backward_step(&loss)?;
            loss_sum += loss.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        }
        let mut sv = Vec::with_capacity(yv.len());
        for i in (0..yv.len()).step_by(256) {
            let k = 256.min(yv.len() - i);
            sv.extend(net.forward(&xv_t.narrow(0, i, k)?)?.to_vec1::<f32>()?);
        }
        // fit AUC on the first 3,200 fit pairs, unmirrored
        let k = 3200.min(n);
        let xs = Tensor::from_vec(xf[..k * 2 * PX].to_vec(), (k, 2, H, W), &dev)?;
        let mut sf = Vec::with_capacity(k);
        for i in (0..k).step_by(256) {
            let m = 256.min(k - i);
            sf.extend(net.forward(&xs.narrow(0, i, m)?)?.to_vec1::<f32>()?);
        }
        println!(
            "epoch {epoch}: loss {:.4}, fit AUC {:.3}, val AUC {:.3}, {:.0} s",
            loss_sum / n as f64,
            auc(&sf, &yf[..k]),
            auc(&sv, &yv),
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
