//! Research: what would knowing "I am in front of the goal" be worth to the scan?
//!
//! The scan fails mostly where the robot stands in front of the goal
//! camera, between the goal and what the goal image shows: it recognises that view and
//! drives towards it, away from the goal. This runs an episode file with
//! `builtin:scan-memory` (the config's scan rules) and, while the robot is more than
//! `--margin` m in front of the goal camera's plane and not within 1 m of the goal, hands
//! the step to a privileged response (the simulator's pose; not deployable):
//! - `--respond away`: turn to face opposite the goal's heading and drive: what a perfect
//!   in-front flag plus a hand-written "turn round and back off" would give;
//! - `--respond oracle`: the simulator's shortest-path expert: the bound if those starts
//!   were solved outright.
//!
//! At most `--budget` privileged steps per episode (so a robot pinned against a wall hands
//! back to the scan). Prints SR and SPL, split by start side.
//!
//! `cargo run --release --example headroom -- --episodes models/eval/val_episodes.json
//! --respond away [--config FILE]`
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context as _;
use kprl::wiring;
use runtime::clock::SimClock;
use runtime::config::Config;
use runtime::control::{ArrivalCheck, ControlLoop, LoopConfig, StepRecord};
use runtime::msg::{Action, Frame};
use runtime::placeholder::ScanMemoryPolicy;
use runtime::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};
use sim_backend::motion::wrap_angle;
use sim_backend::{EpisodeSet, Scene, SimBackend};

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Respond {
    Away,
    Oracle,
}

#[derive(clap::Parser)]
struct Args {
    #[arg(long, default_value = "models/eval/val_episodes.json")]
    episodes: std::path::PathBuf,
    #[arg(long, value_enum, default_value = "away")]
    respond: Respond,
    /// How far in front of the goal camera's plane (metres) before the response takes over.
    #[arg(long, default_value_t = 0.3)]
    margin: f64,
    /// Privileged steps allowed per episode.
    #[arg(long, default_value_t = 100)]
    budget: u32,
    /// Robot config TOML (default: the built-in defaults with `control.action_seed = 1`).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
}

/// The scan, overruled by the privileged response while in front of the goal.
struct Headroom {
    scan: ScanMemoryPolicy,
    sim: SimBackend,
    respond: Respond,
    margin: f64,
    budget: u32,
    used: u32,
}

impl Headroom {
    fn privileged(&self) -> Option<Action> {
        let ep = self.sim.episode()?;
        let (p, g) = (self.sim.pose(), ep.goal);
        let ahead = (p.x - g.x) * g.yaw.cos() + (p.y - g.y) * g.yaw.sin();
        if self.used >= self.budget || ahead <= self.margin || self.sim.geodesic_to_goal() < 1.0 {
            return None;
        }
        match self.respond {
            Respond::Oracle => self.sim.oracle_action(),
            Respond::Away => {
                let err = wrap_angle(g.yaw + std::f64::consts::PI - p.yaw).to_degrees();
                Some(if err > 10.0 {
                    Action::TurnLeft
                } else if err < -10.0 {
                    Action::TurnRight
                } else {
                    Action::Forward
                })
            }
        }
    }
}

impl Policy for Headroom {
    fn name(&self) -> &str {
        "scan-memory+privileged-in-front"
    }
    fn reset(&mut self) {
        self.scan.reset();
        self.used = 0;
    }
    fn uses_template(&self) -> bool {
        true
    }
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        match self.privileged() {
            Some(a) => {
                self.used += 1;
                out.logits = [0.0; Action::COUNT];
                out.logits[a.index()] = 1.0;
                out.value = 0.0;
                Ok(())
            }
            None => self.scan.step(input, out),
        }
    }
}

struct Oracle<'a>(&'a SimBackend);

impl ArrivalCheck for Oracle<'_> {
    fn arrived(&mut self, _: &StepRecord) -> bool {
        self.0.is_success()
    }
}

fn main() -> anyhow::Result<()> {
    let args = <Args as clap::Parser>::parse();
    let root = kprl::xfeat_files::repo_root();
    let set = EpisodeSet::load(&root.join(&args.episodes))?;
    let mut cfg = match &args.config {
        Some(p) => Config::from_file(p)?,
        None => {
            let mut c = Config::default();
            c.control.action_seed = 1;
            c
        }
    };
    cfg.models.policy = "builtin:scan-memory".into();
    let first = set.episodes.first().context("no episodes")?;
    let extractor = wiring::build_extractor(&cfg)?;
    let (w, h) = extractor.input_size();
    let sim_cfg = kprl::eval::sim_config(w, h);
    let clock = SimClock::new();
    let mk = |seed: u64| {
        SimBackend::with_clock(
            Scene::generate(seed),
            sim_cfg.clone(),
            Arc::new(clock.clone()),
        )
    };
    let mut sim = mk(first.scene_seed);
    let policy = Headroom {
        scan: ScanMemoryPolicy::default(),
        sim: sim.clone(),
        respond: args.respond,
        margin: args.margin,
        budget: args.budget,
        used: 0,
    };
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock.clone(),
        extractor,
        policy,
        LoopConfig::from_config(&cfg),
        Arc::new(AtomicBool::new(false)),
    )?;
    let mut goal = Frame::new(w, h);
    // [in front, behind]: (episodes, successes, SPL sum)
    let mut side = [(0u32, 0u32, 0.0f64); 2];
    let mut privileged_steps = 0u64;
    for ep in &set.episodes {
        if ep.scene_seed != sim.scene().seed {
            sim = mk(ep.scene_seed);
            lp.camera = sim.camera();
            lp.base = sim.base();
            lp.policy.sim = sim.clone();
        }
        sim.set_episode(ep)?;
        sim.render_goal(&mut goal)?;
        lp.set_next_episode_index(ep.id);
        lp.run_episode(&goal, &mut Oracle(&sim))?;
        privileged_steps += lp.policy.used as u64;
        let out = sim.outcome()?;
        let s = &mut side[usize::from(!ep.starts_in_front_of_goal())];
        s.0 += 1;
        s.1 += out.success as u32;
        s.2 += out.spl();
    }
    let n: u32 = side.iter().map(|s| s.0).sum();
    let ok: u32 = side.iter().map(|s| s.1).sum();
    let spl: f64 = side.iter().map(|s| s.2).sum();
    println!(
        "{} episodes, respond {}, margin {} m, budget {}: SR {:.3} SPL {:.3}; in front {} eps SR {:.3}, behind {} eps SR {:.3}; privileged steps {:.1} per episode",
        n,
        if args.respond == Respond::Away { "away" } else { "oracle" },
        args.margin,
        args.budget,
        ok as f64 / n.max(1) as f64,
        spl / n.max(1) as f64,
        side[0].0,
        side[0].1 as f64 / side[0].0.max(1) as f64,
        side[1].0,
        side[1].1 as f64 / side[1].0.max(1) as f64,
        privileged_steps as f64 / n.max(1) as f64
    );
    Ok(())
}
