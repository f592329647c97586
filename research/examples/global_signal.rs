//! Research: which global descriptor says "nearer" at 2-5 m from the goal in our scenes?
//!
//! Renders views around goals of the 8 training scenes (within 5 m, heading within 90 deg
//! of the goal's) and prints, per candidate descriptor, the median cosine distance to the
//! goal view's descriptor by geodesic distance (views facing within 20 deg of the goal's
//! heading), and AUCs: how often a nearer view is closer in descriptor space than a farther
//! one (0.5 = no signal), and how often facing the goal's way beats facing away.
//!
//! `cargo run --release --example global_signal [GOALS_PER_SCENE]` (default 20: 6,400 views,
//! ~30 s).
use std::sync::Arc;

use runtime::features::{colour_histogram_into, cosine_distance, Features, COLOUR_BINS};
use runtime::msg::Frame;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use sim_backend::episode::sample_episode;
use sim_backend::motion::{wrap_angle, Pose};
use sim_backend::rng::{mix_seed, Rng};
use sim_backend::scene::TRAIN_SCENE_SEEDS;
use sim_backend::{Scene, SimBackend, SimConfig};

fn tiny(f: &Frame, gw: usize, gh: usize, gray: bool) -> Vec<f32> {
    let (w, h) = (f.width as usize, f.height as usize);
    let ch = if gray { 1 } else { 3 };
    let mut v = vec![0f32; gw * gh * ch];
    let mut n = vec![0f32; gw * gh];
    for y in 0..h {
        for x in 0..w {
            let c = (y * gh / h) * gw + x * gw / w;
            n[c] += 1.0;
            let p = &f.rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
            if gray {
                v[c] += (p[0] as f32 + p[1] as f32 + p[2] as f32) / 3.0;
            } else {
                for k in 0..3 {
                    v[c * 3 + k] += p[k] as f32;
                }
            }
        }
    }
    for c in 0..gw * gh {
        for k in 0..ch {
            v[c * ch + k] /= n[c];
        }
    }
    for k in 0..ch {
        let m: f32 = (0..gw * gh).map(|c| v[c * ch + k]).sum::<f32>() / (gw * gh) as f32;
        for c in 0..gw * gh {
            v[c * ch + k] -= m;
        }
    }
    v
}

/// The runtime's histogram (`models.colour_histogram`).
fn hist(f: &Frame) -> Vec<f32> {
    let mut h = [0.0f32; COLOUR_BINS];
    colour_histogram_into(&f.rgb, 1.0, &mut h);
    h.to_vec()
}

/// Per vertical band (of `bands`), a joint RGB histogram with 2^bits levels per channel
/// (bits = 3 - shift), square-rooted (Hellinger), each band L2-normalised.
fn hist_bands(f: &Frame, shift: u32, bands: usize) -> Vec<f32> {
    let levels = 8usize >> shift;
    let nb = levels * levels * levels;
    let w = f.width as usize;
    let mut v = vec![0f32; nb * bands];
    for (i, p) in f.rgb.chunks(3).enumerate() {
        let x = i % w;
        let band = x * bands / w;
        let b = |c: u8| (c >> (5 + shift)) as usize;
        v[band * nb + b(p[0]) * levels * levels + b(p[1]) * levels + b(p[2])] += 1.0;
    }
    v.iter_mut().for_each(|x| *x = x.sqrt());
    for c in v.chunks_mut(nb) {
        let n = c.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-9);
        c.iter_mut().for_each(|x| *x /= n);
    }
    v
}

fn cat(a: &[f32], b: &[f32], wb: f32) -> Vec<f32> {
    let na = a.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-9);
    let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-9);
    a.iter()
        .map(|x| x / na)
        .chain(b.iter().map(|x| wb * x / nb))
        .collect()
}

const NAMES: [&str; 9] = [
    "vlad",
    "tiny8x6",
    "hist512",
    "hist64",
    "hist512x3",
    "hist64x3",
    "hist64x6",
    "vlad+hist512",
    "vlad+hist64x3",
];

fn descs(f: &Frame, feats: &Features) -> Vec<Vec<f32>> {
    vec![
        feats.global.to_vec(),
        tiny(f, 8, 6, false),
        hist(f),
        hist_bands(f, 1, 1),
        hist_bands(f, 0, 3),
        hist_bands(f, 1, 6),
        cat(&feats.global, &hist(f), 1.0),
        cat(&feats.global, &hist_bands(f, 1, 3), 1.0),
    ]
}

struct S {
    geo: f32,
    yaw: f32,
    d: Vec<f32>,
}

fn auc(a: &[f32], b: &[f32]) -> f64 {
    // P(a < b): a should be nearer (smaller distance).
    let mut wins = 0.0;
    for x in a {
        for y in b {
            if x < y {
                wins += 1.0
            } else if x == y {
                wins += 0.5
            }
        }
    }
    wins / (a.len() * b.len()).max(1) as f64
}

fn main() -> anyhow::Result<()> {
    let root = kprl::xfeat_files::repo_root();
    let (path, _) = kprl::xfeat_files::ensure_xfeat(&root)?;
    let mut ex = OnnxExtractor::load(&path, &OnnxExtractorConfig::default())?;
    let (w, h) = ex.input_size();
    let d = ex.desc_dim();
    let goals_per_scene: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(20);
    let views = 40;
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
    let mut rng = Rng::new(mix_seed(1, 0x5151));
    let mut out: Vec<S> = vec![];
    let mut id = 1000u64;
    for &seed in TRAIN_SCENE_SEEDS.iter() {
        let scene = Arc::new(Scene::generate(seed));
        let sim = SimBackend::from_shared_scene(scene.clone(), cfg.clone());
        for _ in 0..goals_per_scene {
            let ep = loop {
                id += 1;
                if let Some(ep) = sample_episode(&scene, &mut rng, id) {
                    break ep;
                }
            };
            sim.set_episode(&ep)?;
            sim.render_goal(&mut frame)?;
            ex.extract(&frame, &mut goal)?;
            let gd = descs(&frame, &goal);
            let mut taken = 0;
            let mut tries = 0;
            while taken < views && tries < views * 20 {
                tries += 1;
                let r = 5.0 * rng.f64().sqrt();
                let th = rng.range_f64(-std::f64::consts::PI, std::f64::consts::PI);
                let yaw = wrap_angle(ep.goal.yaw + rng.range_f64(-90.0, 90.0).to_radians());
                let pose = Pose::new(ep.goal.x + r * th.cos(), ep.goal.y + r * th.sin(), yaw);
                if sim.set_pose(pose).is_err() {
                    continue;
                }
                let geo = sim.geodesic_to_goal();
                if !geo.is_finite() {
                    continue;
                }
                sim.render_at(pose, &mut frame)?;
                ex.extract(&frame, &mut obs)?;
                let od = descs(&frame, &obs);
                out.push(S {
                    geo: geo as f32,
                    yaw: wrap_angle(yaw - ep.goal.yaw).abs().to_degrees() as f32,
                    d: od
                        .iter()
                        .zip(&gd)
                        .map(|(a, b)| cosine_distance(a, b))
                        .collect(),
                });
                taken += 1;
            }
        }
    }
    println!("{} views", out.len());
    let bins = [
        (0.0, 0.5),
        (0.5, 1.0),
        (1.0, 1.5),
        (1.5, 2.0),
        (2.0, 3.0),
        (3.0, 4.0),
        (4.0, 6.0),
        (6.0, 99.0),
    ];
    let sel = |lo: f32, hi: f32, ylo: f32, yhi: f32, k: usize| -> Vec<f32> {
        out.iter()
            .filter(|s| s.geo >= lo && s.geo < hi && s.yaw >= ylo && s.yaw < yhi)
            .map(|s| s.d[k])
            .collect()
    };
    let med = |mut v: Vec<f32>| {
        if v.is_empty() {
            return f32::NAN;
        }
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    print!("| desc |");
    for (lo, hi) in bins {
        print!(" {lo}-{hi} |");
    }
    println!(" AUC 1-2m<3-4m | AUC 2-3<4-6 | AUC 3-4m yaw<20 vs yaw>45 |");
    for (k, name) in NAMES.iter().enumerate() {
        print!("| {name} |");
        for (lo, hi) in bins {
            print!(" {:.3} |", med(sel(lo, hi, 0.0, 20.0, k)));
        }
        print!(
            " {:.3} |",
            auc(&sel(1.0, 2.0, 0.0, 20.0, k), &sel(3.0, 4.0, 0.0, 20.0, k))
        );
        print!(
            " {:.3} |",
            auc(&sel(2.0, 3.0, 0.0, 20.0, k), &sel(4.0, 6.0, 0.0, 20.0, k))
        );
        println!(
            " {:.3} |",
            auc(&sel(3.0, 4.0, 0.0, 20.0, k), &sel(3.0, 4.0, 45.0, 91.0, k))
        );
    }
    let counts: Vec<usize> = bins
        .iter()
        .map(|&(lo, hi)| sel(lo, hi, 0.0, 20.0, 0).len())
        .collect();
    println!("counts (yaw<20): {counts:?}");
    Ok(())
}
