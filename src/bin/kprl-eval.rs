//! `kprl-eval`: the paper's Table I (average return, success rate, SPL) on fixed held-out
//! episodes, through the runtime's own perception, policy and control loop.
//!
//! ```text
//! kprl-eval                                   # shipped KeypointRL f32 + int8, oracle + self-stop
//! kprl-eval --algo global-only=runs/global/policy.onnx --json table.json
//! kprl-eval --algo PBVS=builtin:pbvs --algo "PBVS oracle corr=builtin:pbvs:corr=oracle"
//! kprl-eval pose-error --json pose_error.json  # the PBVS solver's error by distance
//! kprl-eval match-range                       # match counts by distance, K and rule (val goals)
//! ```
//!
//! `builtin:pbvs...` rows (the position-based visual servoing baseline, `pbvs` crate,
//! [`kprl::pbvs_harness`]) take the loop's matches (the config's matcher) and the goal
//! view's rendered depth; their self-stop rows stop on the PBVS pose estimate instead of
//! `control.arrival`. `pose-error` ([`kprl::pbvs_pose_error`]) measures the PBVS pose
//! against ground truth on rendered pairs, before any control.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::Parser;
use kprl::eval::{evaluate, markdown_table, matcher_description, Arrival, EvalSpec};
use kprl::pbvs_pose_error::{pose_error, pose_error_markdown, PoseErrorSpec};
use runtime::config::Config;
use runtime::features::RewardConfig;
use sim_backend::{Episode, EpisodeSet};

#[derive(Parser)]
#[command(about = "Evaluate policies on held-out simulator episodes (the paper's Table I)")]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    table: TableArgs,
}

#[derive(clap::Subcommand)]
enum Command {
    /// The PBVS baseline's pose error against ground truth on rendered pairs (views behind
    /// each goal camera at several distances), with the loop's matches and with oracle
    /// correspondences, at several goal-depth noise levels.
    PoseError(PoseErrorArgs),
    /// How far from the goal the keypoint matches hold: mean raw and correct matches (goal
    /// keypoints reprojected with the rendered depth, within 3 px) and the share of goals
    /// with >= 5 correct, with the robot straight behind each goal at 0.5-3 m, for every
    /// keypoint budget K, matching rule and detection scale, with extract and match times.
    MatchRange(MatchRangeArgs),
}

#[derive(clap::Args)]
struct PoseErrorArgs {
    /// Episode file whose goals are used; default: the committed 240 test episodes.
    #[arg(long, default_value = "models/eval/test_episodes.json")]
    episodes: PathBuf,
    /// Use only the first N episodes' goals.
    #[arg(long)]
    limit: Option<usize>,
    /// Extractor ("xfeat", "xfeat-int8", a path, "builtin:patch").
    #[arg(long, default_value = "xfeat")]
    extractor: String,
    /// Robot config (TOML): the matcher and image size.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Distances of the views behind the goal camera, metres.
    #[arg(long, value_delimiter = ',', default_value = "0.5,1,1.5,2,3")]
    distances: Vec<f64>,
    /// Leave out views showing less than this share of the goal view.
    #[arg(long, default_value_t = 0.1)]
    min_covisible: f64,
    /// Goal-depth noise levels (multiplicative standard deviation).
    #[arg(long, value_delimiter = ',', default_value = "0,0.05,0.2")]
    depth_noise: Vec<f64>,
    /// Seed of the view placement.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write the cells as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(clap::Args)]
struct TableArgs {
    /// Episode file (JSON, kprl-sim episodes); default: the committed 240 test episodes.
    #[arg(long, default_value = "models/eval/test_episodes.json")]
    episodes: PathBuf,
    /// Evaluate only the first N episodes.
    #[arg(long)]
    limit: Option<usize>,
    /// `NAME=POLICY` (a policy file or a builtin name); repeatable. Default: `KeypointRL=keypointrl`
    /// and `KeypointRL int8=keypointrl-int8`.
    #[arg(long = "algo")]
    algos: Vec<String>,
    /// Extractor for every row ("xfeat", "xfeat-int8", a path, "builtin:patch").
    #[arg(long, default_value = "xfeat")]
    extractor: String,
    /// Arrival rule: the simulator's success oracle (the paper's protocol), self-decided
    /// stopping (`control.arrival`, as on a robot), or both.
    #[arg(long, value_enum, default_value = "both")]
    arrival: ArrivalArg,
    /// Robot config (TOML) for the loop settings.
    #[arg(long)]
    config: Option<PathBuf>,
    /// `NAME=CONFIG`: the row `NAME` (of `--algo`) runs with this config file instead of
    /// `--config`, e.g. a policy trained with `models.colour_histogram = true` beside ones
    /// trained without; repeatable.
    #[arg(long = "row-config")]
    row_configs: Vec<String>,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Write all results (per episode) as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Reward constants for the average-return column (the training defaults).
    #[arg(long, default_value_t = 0.1)]
    w_match: f32,
    #[arg(long, default_value_t = 10.0)]
    r_success: f32,
}

#[derive(clap::Args)]
struct MatchRangeArgs {
    /// Episode file whose goals are used; default: the committed val episodes.
    #[arg(long, default_value = "models/eval/val_episodes.json")]
    episodes: PathBuf,
    /// Use only the first N goals.
    #[arg(long)]
    limit: Option<usize>,
    /// Keypoint budgets K (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "48,128,256")]
    keypoints: Vec<usize>,
    /// Detection scales (`models.extractor_upsample`, comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    upsample: Vec<usize>,
    /// Matching rules as RULE:THRESHOLD (comma-separated), RULE `cosine` or `ratio`.
    #[arg(long, value_delimiter = ',', default_value = "ratio:0.8,cosine:0.82")]
    rules: Vec<String>,
    /// Distances behind the goal, metres (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0.5,1,1.5,2,3")]
    distances: Vec<f64>,
    /// Write the rows as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn match_range(a: MatchRangeArgs) -> Result<()> {
    use kprl::match_range::{markdown, match_range, MatchRangeSpec};
    let path = if a.episodes.is_relative() && !a.episodes.exists() {
        kprl::xfeat_files::repo_root().join(&a.episodes)
    } else {
        a.episodes.clone()
    };
    let mut eps = EpisodeSet::load(&path)?.episodes;
    if let Some(n) = a.limit {
        eps.truncate(n);
    }
    if eps.is_empty() {
        bail!("{}: no episodes", path.display());
    }
    if let Some(k) = a
        .keypoints
        .iter()
        .find(|k| !(1..=runtime::features::MAX_KEYPOINTS).contains(k))
    {
        bail!(
            "--keypoints {k}: allowed 1..={}",
            runtime::features::MAX_KEYPOINTS
        );
    }
    if let Some(d) = a.distances.iter().find(|d| !(d.is_finite() && **d > 0.0)) {
        bail!("--distances {d}: each must be a positive number of metres");
    }
    let rules = a
        .rules
        .iter()
        .map(|r| {
            r.split_once(':')
                .and_then(|(k, t)| {
                    let t: f32 = t.trim().parse().ok()?;
                    (t > 0.0 && t <= 1.0).then_some(())?;
                    runtime::features::MatchRule::from_parts(k.trim(), t)
                })
                .with_context(|| {
                    format!(
                        "--rules {r:?}: expected cosine:T or ratio:T with T in (0, 1], e.g. \
                         cosine:0.82"
                    )
                })
        })
        .collect::<Result<Vec<_>>>()?;
    let spec = MatchRangeSpec {
        distances_m: a.distances.clone(),
        keypoints: a.keypoints.clone(),
        rules,
        ..MatchRangeSpec::default()
    };
    let (w, h) = (spec.width, spec.height);
    let file = |up: usize| -> Result<PathBuf> {
        Ok(kprl::bench::ensure_xfeat_sized(w * up as u32, h * up as u32)?.0)
    };
    eprintln!(
        "kprl-eval match-range: {} goals of {}, K {:?}, scales {:?}",
        eps.len(),
        path.display(),
        a.keypoints,
        a.upsample
    );
    let rows = match_range(&eps, &spec, &a.upsample, &file, &mut |r| {
        eprintln!(
            "  {}x K={} {}: extract {:.2} ms, match {:.3} ms",
            r.upsample, r.keypoints, r.rule, r.extract_ms_p50, r.match_ms_p50
        )
    })?;
    print!("{}", markdown(&rows, &spec));
    if let Some(p) = &a.json {
        let doc = serde_json::json!({
            "episodes": path.display().to_string(),
            "goals": eps.len(),
            "tolerance_px": spec.tolerance_px,
            "min_correct": spec.min_correct,
            "rows": rows,
        });
        std::fs::write(p, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum ArrivalArg {
    Oracle,
    SelfStop,
    Both,
}

fn main() {
    if let Err(e) = try_main() {
        eprintln!("kprl-eval: {e:#}");
        std::process::exit(1);
    }
}

fn try_main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Some(Command::PoseError(a)) => run_pose_error(a),
        Some(Command::MatchRange(a)) => match_range(a),
        None => run_table(cli.table),
    }
}

fn load_config(path: Option<&PathBuf>) -> Result<Config> {
    match path {
        Some(p) => Config::from_file(p).with_context(|| format!("loading {}", p.display())),
        None => Ok(Config::default()),
    }
}

/// The episode file (relative paths also from the repository root) and its first `limit`.
fn load_episodes(file: &std::path::Path, limit: Option<usize>) -> Result<(PathBuf, Vec<Episode>)> {
    let path = if file.is_relative() && !file.exists() {
        kprl::xfeat_files::repo_root().join(file)
    } else {
        file.to_path_buf()
    };
    let mut eps = EpisodeSet::load(&path)?.episodes;
    if let Some(n) = limit {
        eps.truncate(n);
    }
    if eps.is_empty() {
        bail!("{}: no episodes", path.display());
    }
    Ok((path, eps))
}

fn run_pose_error(a: PoseErrorArgs) -> Result<()> {
    let mut cfg = load_config(a.config.as_ref())?;
    cfg.models.extractor = a.extractor.clone();
    let (path, eps) = load_episodes(&a.episodes, a.limit)?;
    let spec = PoseErrorSpec {
        distances: a.distances,
        min_covisible: a.min_covisible,
        depth_noise: a.depth_noise,
        seed: a.seed,
    };
    let t0 = std::time::Instant::now();
    let cells = pose_error(&cfg, &eps, &spec)?;
    eprintln!(
        "kprl-eval pose-error: {} goals in {:.0} s",
        eps.len(),
        t0.elapsed().as_secs_f64()
    );
    println!(
        "Goals of {} ({} episodes); extractor {:?}; matcher: {}; views behind the goal camera \
         (+-20 deg off straight back, heading +-15 deg, seed {}) showing >= {} of the goal view\n",
        path.display(),
        eps.len(),
        a.extractor,
        matcher_description(&cfg),
        spec.seed,
        spec.min_covisible
    );
    print!("{}", pose_error_markdown(&cells));
    if let Some(j) = &a.json {
        let doc = serde_json::json!({ "spec": spec, "episodes": path, "cells": cells });
        std::fs::write(j, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", j.display()))?;
        eprintln!("kprl-eval pose-error: wrote {}", j.display());
    }
    Ok(())
}

fn run_table(cli: TableArgs) -> Result<()> {
    let cfg = load_config(cli.config.as_ref())?;
    let (path, eps) = load_episodes(&cli.episodes, cli.limit)?;
    let algos: Vec<(String, String)> = if cli.algos.is_empty() {
        vec![
            ("KeypointRL".into(), "keypointrl".into()),
            ("KeypointRL int8".into(), "keypointrl-int8".into()),
        ]
    } else {
        cli.algos
            .iter()
            .map(|a| {
                a.split_once('=')
                    .map(|(n, p)| (n.to_string(), p.to_string()))
                    .with_context(|| format!("--algo {a:?}: expected NAME=POLICY"))
            })
            .collect::<Result<_>>()?
    };
    let mut row_cfg = std::collections::HashMap::new();
    for rc in &cli.row_configs {
        let (name, file) = rc
            .split_once('=')
            .with_context(|| format!("--row-config {rc:?}: expected NAME=CONFIG"))?;
        if !algos.iter().any(|(n, _)| n == name) {
            bail!("--row-config {rc:?}: no --algo is named {name:?}");
        }
        let c = Config::from_file(std::path::Path::new(file))
            .with_context(|| format!("loading {file}"))?;
        row_cfg.insert(name.to_string(), c);
    }
    let reward = RewardConfig {
        w_match: cli.w_match,
        r_success: cli.r_success,
    };
    let mut results = Vec::new();
    let self_stop = Arrival::SelfStop(runtime::control::SelfArrival::from_config(&cfg));
    let arrivals = match cli.arrival {
        ArrivalArg::Oracle => vec![Arrival::Oracle],
        ArrivalArg::SelfStop => vec![self_stop],
        ArrivalArg::Both => vec![Arrival::Oracle, self_stop],
    };
    for arrival in arrivals {
        for (name, policy) in &algos {
            let is_pbvs = kprl::pbvs_harness::parse_pbvs(policy)
                .with_context(|| format!("--algo {name}"))?
                .is_some();
            let arrival = match arrival {
                Arrival::SelfStop(_) if is_pbvs => Arrival::PoseEstimate,
                a => a,
            };
            let spec = EvalSpec {
                algorithm: name.clone(),
                extractor: cli.extractor.clone(),
                policy: policy.clone(),
                arrival,
            };
            let t0 = std::time::Instant::now();
            let r = evaluate(
                &spec,
                row_cfg.get(name).unwrap_or(&cfg),
                &eps,
                cli.threads,
                reward,
            )
            .with_context(|| format!("evaluating {name}"))?;
            // The row's own rule: a self-stop row's thresholds follow its policy's matcher.
            eprintln!(
                "kprl-eval: {name} ({}): SR {:.3} SPL {:.3} on {} episodes in {:.0} s",
                r.spec.arrival.describe(),
                r.success_rate,
                r.spl,
                r.episodes.len(),
                t0.elapsed().as_secs_f64()
            );
            results.push(r);
        }
    }
    println!(
        "Episodes: {} ({} episodes, {} scenes)\n",
        path.display(),
        eps.len(),
        {
            let mut s: Vec<u64> = eps.iter().map(|e| e.scene_seed).collect();
            s.sort_unstable();
            s.dedup();
            s.len()
        }
    );
    let default_matcher = matcher_description(&cfg);
    println!(
        "Extractor {:?}; matcher (from --config): {}\n",
        cli.extractor, default_matcher
    );
    // A policy file trained with another matcher or keypoint count runs with its own (once
    // per row name: the oracle and self-stop results of a row share it).
    let mut named: Vec<&str> = Vec::new();
    for r in results.iter().filter(|r| r.matcher != default_matcher) {
        if named.contains(&r.spec.algorithm.as_str()) {
            continue;
        }
        named.push(&r.spec.algorithm);
        println!(
            "Row {:?} runs with its policy file's observation: {}\n",
            r.spec.algorithm, r.matcher
        );
    }
    print!("{}", markdown_table(&results));
    if let Some(j) = &cli.json {
        std::fs::write(j, serde_json::to_string_pretty(&results)?)
            .with_context(|| format!("writing {}", j.display()))?;
        eprintln!("kprl-eval: wrote {}", j.display());
    }
    Ok(())
}
