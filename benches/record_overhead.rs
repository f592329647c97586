//! What `--record` costs the control loop: per-step time with and without recording.
//!
//! `cargo bench -p kprl --bench record_overhead` (or `-- --steps 200 --blocks 10`).
//!
//! The simulator loop (placeholder extractor and policy, 160x120) runs on a fast-forward
//! clock, so a measured step is pure work: capture (render) + extract + match + policy +
//! command, plus — when recording — copying the step into a pool slot and queueing it. Between
//! steps the bench sleeps `--gap-ms` of real time *outside* the measured span: that is the
//! rest of the latency budget L, in which the writer thread encodes and compresses (on this
//! 2-core machine it still competes with the loop for CPU, which the numbers include).
//! Blocks with and without recording alternate, so drift in machine load hits both alike.
//! Prints the median step time of each variant and their ratio.

use core::time::Duration;
use recorder::{EpisodeStart, Recorder, RecorderConfig};
use runtime::clock::FastForwardClock;
use runtime::control::{ControlLoop, LoopConfig, NeverArrive, StepView};
use runtime::hal::DriveBase;
use runtime::msg::Frame;
use runtime::placeholder::{PatchExtractor, ServoPolicy};
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::{Scene, SimBackend, SimConfig};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let steps = arg("--steps", 200) as u32;
    let blocks = arg("--blocks", 10);
    let gap = Duration::from_millis(arg("--gap-ms", 5));
    let (w, h) = (160, 120);
    let clock = FastForwardClock::new();
    let scene = Scene::default_scene();
    let eps = sample_episodes_in_scene(&scene, blocks as usize * 2, 1, 0).unwrap();
    let sim = SimBackend::with_clock(
        scene,
        SimConfig {
            width: w,
            height: h,
            noise: true,
            seed: 1,
            ..SimConfig::default()
        },
        Arc::new(clock.clone()),
    );
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock,
        PatchExtractor::new(w, h),
        ServoPolicy::default(),
        LoopConfig::default(),
        Arc::new(AtomicBool::new(false)),
    )
    .unwrap();
    let path = std::env::temp_dir().join(format!("kprl-bench-{}.mcap", std::process::id()));
    let mut cfg = RecorderConfig::new(w, h);
    cfg.sim_pose = true;
    let mut rec = Recorder::create(&path, cfg, Default::default(), 0).unwrap();
    let mut goal = Frame::new(w, h);
    let (mut with, mut without) = (Vec::new(), Vec::new());
    let (mut rec_only, mut block_ratio) = (Vec::new(), Vec::new());
    for (b, ep) in eps.iter().enumerate() {
        let recording = b % 2 == 1;
        sim.set_episode(ep).unwrap();
        sim.render_goal(&mut goal).unwrap();
        if recording {
            rec.begin_episode(EpisodeStart {
                index: b as u32,
                t_ns: 0,
                goal: goal.clone(),
                info: serde_json::json!({}),
            });
        }
        lp.begin_episode(&goal).unwrap();
        let mut times = Vec::with_capacity(steps as usize);
        for step in 0..steps {
            let t = Instant::now();
            let (outcome, motion) = lp.step(step, &mut NeverArrive).unwrap();
            let t_rec = Instant::now();
            if recording {
                let status = lp.base.status();
                let view = StepView {
                    record: lp.last_step(),
                    outcome,
                    motion: &motion,
                    status,
                    frame: lp.frame(),
                    observation: lp.observation(),
                    goal: lp.goal_features(),
                    matches: lp.matches(),
                };
                rec.record_step(&view, None, |_| {});
                rec_only.push(t_rec.elapsed().as_secs_f64() * 1e6);
            }
            times.push(t.elapsed().as_secs_f64() * 1e6);
            std::thread::sleep(gap);
        }
        let m = median(&mut times.clone());
        if recording {
            with.extend(times);
            if let Some(prev) = block_ratio.last_mut() {
                *prev = m / *prev;
            }
        } else {
            without.extend(times);
            block_ratio.push(m);
        }
    }
    let dropped = rec.dropped();
    let report = rec.finish().unwrap();
    let (mw, mo) = (median(&mut with), median(&mut without));
    let mut ratios: Vec<f64> = block_ratio.into_iter().filter(|r| *r < 10.0).collect();
    println!("record_overhead: {blocks} blocks of {steps} steps each way, {gap:?} real gap between steps");
    println!("  step without recording: median {mo:.1} us");
    println!("  step with recording:    median {mw:.1} us");
    println!(
        "  record_step alone:      median {:.2} us",
        median(&mut rec_only)
    );
    println!(
        "  ratio with/without (medians): {:.4}  (+{:.2} %); median of per-block ratios {:.4}",
        mw / mo,
        (mw / mo - 1.0) * 100.0,
        median(&mut ratios)
    );
    println!(
        "  recorded {} steps, dropped {dropped}, {:.1} MB",
        report.steps_recorded,
        report.bytes as f64 / 1e6
    );
    let _ = std::fs::remove_file(&path);
}
