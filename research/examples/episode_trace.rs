//! Research: one held-out episode, step by step. Runs `models/eval/test_episodes.json`
//! episode `--id N` through the runtime's loop (as `kprl-eval` does: simulated clock, ANS
//! noise, oracle arrival, `action_seed = 1`) and prints per step the pose, the geodesic
//! distance and heading error to the goal, the match count, the template search's best
//! window, the scan memory and the command sent. For reading why an episode failed.
//!
//! `cargo run --release --example episode_trace -- --id 24 [--policy builtin:scan-memory]
//! [--episodes models/eval/val_episodes.json]`
use std::io::Write as _;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context as _;
use kprl::wiring;
use runtime::clock::SimClock;
use runtime::config::Config;
use runtime::control::{ArrivalCheck, ControlLoop, LoopConfig, StepRecord};
use runtime::msg::{Action, Frame};
use runtime::scan_memory::ScanMemory;
use sim_backend::motion::wrap_angle;
use sim_backend::{EpisodeSet, Scene, SimBackend};

struct Tracer<'a> {
    sim: &'a SimBackend,
    memory: ScanMemory,
    /// stdout went away (e.g. piped into `head`): end the episode quietly.
    closed: bool,
}

impl ArrivalCheck for Tracer<'_> {
    fn arrived(&mut self, r: &StepRecord) -> bool {
        self.memory.observe(&r.template, r.ahead_m);
        let pose = self.sim.pose();
        let goal = self.sim.episode().map(|e| e.goal);
        let yaw_err = goal.map_or(0.0, |g| wrap_angle(pose.yaw - g.yaw).to_degrees());
        let done = self.sim.is_success();
        let letter = match r.chosen {
            Some(Action::Forward) => 'F',
            Some(Action::TurnLeft) => 'L',
            Some(Action::TurnRight) => 'R',
            None => '-',
        };
        let line = writeln!(
            std::io::stdout().lock(),
            "{:3} x {:5.2} y {:5.2} yaw {:6.1} | geo {:4.2} yaw_err {:6.1} | n {:2} | tmpl {:5.2} s {:4.2} off {:5.2} ahead {:4.2} | turns {:2} best {:5.2} to_best {:3} fwd {} | {letter}{}",
            r.step,
            pose.x,
            pose.y,
            pose.yaw.to_degrees(),
            self.sim.geodesic_to_goal(),
            yaw_err,
            r.n_match,
            r.template.score,
            r.template.scale,
            r.template.offset,
            r.ahead_m.min(9.99),
            self.memory.turns(),
            self.memory.row()[4],
            self.memory.turns_to_best(),
            self.memory.forwards(),
            if done { "  ARRIVED" } else { "" }
        );
        if line.is_err() {
            self.closed = true;
            return true;
        }
        if let (Some(a), false) = (r.chosen, done) {
            self.memory.commit(a);
        }
        done
    }
}

/// One held-out episode, step by step (see the module docs).
#[derive(clap::Parser)]
struct Args {
    /// Episode id in the episode file.
    #[arg(long)]
    id: u64,
    /// Episode file (e.g. models/eval/val_episodes.json).
    #[arg(long, default_value = "models/eval/test_episodes.json")]
    episodes: std::path::PathBuf,
    /// `models.policy` to run (a builtin, "keypointrl" or an ONNX path).
    #[arg(long, default_value = "builtin:scan-memory")]
    policy: String,
    /// Robot config TOML (default: the built-in defaults with `control.action_seed = 1`,
    /// as in the evaluations).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
}

fn main() -> anyhow::Result<()> {
    let args = <Args as clap::Parser>::parse();
    let root = kprl::xfeat_files::repo_root();
    let id = args.id;
    let set = EpisodeSet::load(&root.join(&args.episodes))?;
    let ep = set
        .episodes
        .iter()
        .find(|e| e.id == id)
        .with_context(|| format!("no episode {id}"))?;
    let mut cfg = match &args.config {
        Some(p) => Config::from_file(p)?,
        None => {
            let mut c = Config::default();
            c.control.action_seed = 1;
            c
        }
    };
    cfg.models.policy = args.policy;
    let extractor = wiring::build_extractor(&cfg)?;
    let policy = wiring::build_policy(&cfg, extractor.global_dim())?;
    let (w, h) = extractor.input_size();
    let clock = SimClock::new();
    let sim = SimBackend::with_clock(
        Scene::generate(ep.scene_seed),
        kprl::eval::sim_config(w, h),
        Arc::new(clock.clone()),
    );
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock,
        extractor,
        policy,
        LoopConfig::from_config(&cfg),
        Arc::new(AtomicBool::new(false)),
    )?;
    sim.set_episode(ep)?;
    let mut goal = Frame::new(w, h);
    sim.render_goal(&mut goal)?;
    println!("episode {id} (scene {}): {ep}", ep.scene_seed);
    let mut tracer = Tracer {
        sim: &sim,
        memory: ScanMemory::new(LoopConfig::from_config(&cfg).scan_gate),
        closed: false,
    };
    lp.set_next_episode_index(ep.id);
    let report = lp.run_episode(&goal, &mut tracer)?;
    if tracer.closed {
        return Ok(());
    }
    let out = sim.outcome()?;
    println!(
        "steps {} success {} collisions {} path {:.2} m",
        report.steps, out.success, out.collisions, out.path_length
    );
    Ok(())
}
