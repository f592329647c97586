//! `kprl-train`: trains a KeypointRL policy (or a baseline) offline in the simulator with
//! PPO, and exports it as the ONNX step function `kprl-run` loads.
//!
//! ```text
//! kprl-train --config models/policy/train.toml --out runs/shipped   # train the recipe's stages
//! kprl-train --config models/policy/train.toml --out runs/shipped --resume   # continue
//! kprl-train plot runs/shipped/STAGE/train.csv --out fig3.png       # Figure 3
//! ```
//!
//! Every environment observes through the extractor the robot runs (XFeat ONNX by default,
//! `models/generated/xfeat.onnx`, built on first use) and the runtime's matching; the
//! reward is the paper's self-supervised one unless a stage sets `reward = "dense"`.
//! The recipe format is `train::recipe`'s.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context as _, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use runtime::features::MatchRule;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use runtime::policy_arch::PolicyArch;
use sim_backend::{Scene, TRAIN_SCENE_SEEDS};
use train::ppo::ExtractorFactory;
use train::recipe::{MatchRuleKind, Recipe, Stage, Variant};
use train::{Teacher, TrainConfig, Trainer, UpdateStats};

#[derive(Parser)]
#[command(
    about = "Train a KeypointRL policy with PPO in the simulator and export it to ONNX",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    train: TrainArgs,
}

#[derive(Subcommand)]
enum Cmd {
    /// Plots success rate vs training frames (the paper's Figure 3) from train.csv files.
    Plot {
        /// One or more train.csv files (one line each, labelled by their folder name). Join
        /// a run's and its --init-from fine-tune's with a comma (A/train.csv,B/train.csv)
        /// to draw them as one line, the second's frames after the first's.
        csv: Vec<PathBuf>,
        #[arg(long, default_value = "training_curve.png")]
        out: PathBuf,
    },
    /// Imitation probe: records expert-driven rollouts once, trains fresh networks on them by
    /// supervised learning and prints held-out cross-entropy/accuracy against the label
    /// prior — whether the observations carry the expert's decision at all.
    Probe(ProbeArgs),
    /// Fits the learned arrival detector (`control.arrival = "logistic"`): labels views around
    /// goals of the training scenes with the simulator's success test and fits P(arrived |
    /// n_match, cos_dist) by logistic regression; prints the `[control]` lines to use.
    Arrival(ArrivalArgs),
    /// Fits the goal template search's learned score (a KISSME metric on tiny images,
    /// labelled by the renderer's depth; `runtime::template::TemplateScore::Learned`) on
    /// non-test scenes, prints its recognition on held-out ones against plain NCC and
    /// writes the file the runtime embeds.
    TemplateMetric(TemplateMetricArgs),
    /// Fits the free-distance estimate of the scan memory's gate (`runtime::open_space`: ridge regression of ln(free distance ahead) on coarse statistics of the view's centre band, labelled by marching the agent's disk through the map) on non-test scenes, prints how well it tells open from blocked on held-out ones and writes the file the runtime embeds
    OpenSpace(OpenSpaceArgs),
    /// Exports a checkpoint folder to policy.onnx + policy_int8.onnx.
    Export {
        /// A folder written by kprl-train (policy.safetensors + train_config.json).
        dir: PathBuf,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum TeacherArg {
    /// The simulator's geodesic oracle (knows the map and the goal pose).
    Oracle,
    /// `builtin:scan-template` on the robot's own observation (its plan carries on when
    /// the network overrules it).
    ScanTemplate,
    /// `builtin:scan-memory`: the same scan, a function of the view and the loop's scan
    /// memory alone (imitable exactly with --memory-input).
    ScanMemory,
}

impl TeacherArg {
    fn teacher(self) -> Teacher {
        match self {
            TeacherArg::Oracle => Teacher::Oracle,
            TeacherArg::ScanTemplate => Teacher::ScanTemplate,
            TeacherArg::ScanMemory => Teacher::ScanMemory,
        }
    }
}

#[derive(clap::Args)]
struct TrainArgs {
    /// The training recipe: a TOML file of `[[stage]]` tables, run in order, each into
    /// `--out/<name>/` (its keys: docs/training.md). `models/policy/train.toml` trains the
    /// shipped policy.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Output folder: a folder per stage with its checkpoints, train.csv, policy.onnx and
    /// policy_int8.onnx.
    #[arg(long, default_value = "runs/keypointrl")]
    out: PathBuf,
    /// Continue: finished stages are kept, the interrupted one resumes from its checkpoint
    /// (its config must be the recipe's). Without --config, --out is one run's folder, which
    /// resumes with its saved config.
    #[arg(long)]
    resume: bool,
    /// Seed of the first stage; stage i (counting from 0) trains with this + i, or + its
    /// `seed_offset`.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// No progress bar (log lines instead), e.g. when writing to a file.
    #[arg(long)]
    no_progress: bool,
    /// Check the recipe against --out and print what each stage would do (start, resume,
    /// done, or differ from the config it was trained with); trains and writes nothing.
    #[arg(long, requires = "config")]
    dry_run: bool,
}

#[derive(clap::Args)]
struct ProbeArgs {
    /// Training rollouts to record (each 128 steps x 8 environments).
    #[arg(long, default_value_t = 12)]
    chunks: usize,
    /// Held-out rollouts recorded after the training ones.
    #[arg(long, default_value_t = 4)]
    val_chunks: usize,
    #[arg(long, default_value_t = 15)]
    epochs: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Sequences per minibatch.
    #[arg(long, default_value_t = 4)]
    batch_envs: usize,
    /// Networks to train (repeatable); default: keypointrl, global-only, local-only.
    #[arg(long, value_enum)]
    variant: Vec<Variant>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Episode step limit while recording (the expert needs ~30 steps).
    #[arg(long, default_value_t = 300)]
    max_steps: u32,
    #[command(flatten)]
    ex: ExtractorArgs,
    /// Learner sanity check: the first match row is the true relative goal pose (as
    /// a recipe's `privileged_goal`); use with --variant local-only.
    #[arg(long)]
    privileged_goal: bool,
    /// Whose actions are recorded and imitated.
    #[arg(long, value_enum, default_value = "oracle")]
    teacher: TeacherArg,
    /// The networks also see the goal template search (as a recipe's `template_input`).
    #[arg(long)]
    template_input: bool,
    /// ... and the scan memory (as a recipe's `memory_input`).
    #[arg(long, requires = "template_input")]
    memory_input: bool,
    /// As a recipe's `descriptor_gain`.
    #[arg(long, default_value_t = 1.0)]
    descriptor_gain: f32,
    /// Also write the reports as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// The extractor the environments (training, probe, arrival fit) observe through.
#[derive(clap::Args)]
struct ExtractorArgs {
    /// Extractor ONNX file the environments observe through (default: the generated XFeat).
    #[arg(long)]
    extractor: Option<PathBuf>,
    /// Detection scale, as the runtime's `models.extractor_upsample`: the file takes frames
    /// this many times the camera frame (e.g. 2 with `xfeat_320x240.onnx` for 160x120).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=4))]
    extractor_upsample: u8,
    /// Keypoints the extractor keeps per image, K, as the runtime's `models.keypoints`: the
    /// policy's match rows and n_max of the fusion weight.
    #[arg(long, default_value_t = runtime::features::DEFAULT_KEYPOINTS as u16,
          value_parser = clap::value_parser!(u16).range(1..=runtime::features::MAX_KEYPOINTS as i64))]
    keypoints: u16,
    /// The matcher, as the runtime's `control.match_rule`: mutual nearest neighbours with a
    /// cosine-similarity floor (XFeat's own rule) or with Lowe's ratio test.
    #[arg(long, value_enum, default_value_t = MatchRuleKind::Cosine)]
    match_rule: MatchRuleKind,
    /// The rule's threshold (`control.match_min_cosine` or `control.match_ratio`; default
    /// 0.82 for cosine, 0.8 for ratio).
    #[arg(long)]
    match_threshold: Option<f32>,
    /// A scan teacher servos on the matches from this many on, as the runtime's
    /// `control.servo_min_matches` (default: 130 with the cosine rule, 3 with the ratio test).
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=runtime::features::MAX_KEYPOINTS as i64))]
    servo_min_matches: Option<u16>,
    /// Append the frame's 512-bin colour histogram to the global descriptor, as the
    /// runtime's `models.colour_histogram` (a distance signal beyond ~2 m in our scenes).
    #[arg(long)]
    colour_histogram: bool,
}

#[derive(clap::Args)]
struct TemplateMetricArgs {
    /// Episodes sampled per scene.
    #[arg(long, default_value_t = 30)]
    episodes_per_scene: usize,
    /// Scenes to fit on, besides the 8 training scenes: seeds 3001..=3000+N (never a test
    /// scene's).
    #[arg(long, default_value_t = 48)]
    extra_scenes: u64,
    /// Held-out scenes to report recognition on: the next N seeds after the fit's.
    #[arg(long, default_value_t = 8)]
    validation_scenes: u64,
    /// Added to both pair moment matrices (regularises the inverses).
    #[arg(long, default_value_t = 0.01)]
    ridge: f64,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Where to write the metric.
    #[arg(long, default_value = "runtime/data/template_metric.bin")]
    out: PathBuf,
}

#[derive(clap::Args)]
struct OpenSpaceArgs {
    /// Episodes sampled per scene (each gives its start and goal at 36 headings).
    #[arg(long, default_value_t = 12)]
    episodes_per_scene: usize,
    /// Scenes to fit on, besides the 8 training scenes: seeds 3001..=3000+N (never a test
    /// scene's).
    #[arg(long, default_value_t = 48)]
    extra_scenes: u64,
    /// Held-out scenes to report on: the next N seeds after the fit's.
    #[arg(long, default_value_t = 8)]
    validation_scenes: u64,
    /// Added to the normal equations' diagonal (not the bias's).
    #[arg(long, default_value_t = 0.1)]
    ridge: f64,
    #[arg(long, default_value_t = 77)]
    seed: u64,
    /// "Open" in the printed quality: at least this free ahead, metres.
    #[arg(long, default_value_t = 1.1)]
    open_m: f32,
    /// Where to write the model.
    #[arg(long, default_value = "runtime/data/open_space.bin")]
    out: PathBuf,
}

#[derive(clap::Args)]
struct ArrivalArgs {
    /// Goals sampled per training scene.
    #[arg(long, default_value_t = 100)]
    goals_per_scene: usize,
    /// Views rendered around each goal (half within 1.5 m / 40 deg of it, half within 4 m).
    #[arg(long, default_value_t = 24)]
    views_per_goal: usize,
    /// Largest false-positive rate allowed on the sampled (nearby, hard) negatives.
    #[arg(long, default_value_t = 0.01)]
    max_fpr: f64,
    /// The match count's scale in the model (`control.arrival_logistic.match_scale`): the
    /// feature is min(n_match, N) / N. Default: --keypoints, so it does not saturate.
    #[arg(long)]
    match_scale: Option<u32>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    ex: ExtractorArgs,
    /// Also write the fitted model, its quality and every sample as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Keeps freed tensor memory in glibc's heap instead of returning it to the kernel.
///
/// candle allocates a fresh buffer per op; at K = 256 the match MLP's activations are
/// 33 MB, above glibc's largest mmap threshold (32 MB), so every op mapped new pages and
/// the kernel zeroed them on first touch. Without mmap and trimming, the heap keeps those
/// pages and reuses them: the PPO update ran 2.5x faster (`optimise` 29.8 s -> 11.9 s per
/// 1,024 frames, two runs side by side on 2 cores).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any other thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() {
    keep_freed_memory();
    if let Err(e) = try_main() {
        eprintln!("kprl-train: {e:#}");
        std::process::exit(1);
    }
}

fn try_main() -> Result<()> {
    // candle's CPU kernels: one thread per process; the workers use the other core.
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let cli = Cli::parse();
    match cli.cmd {
        Some(Cmd::Plot { csv, out }) => train::plot::plot_success(&csv, &out),
        Some(Cmd::Export { dir }) => export(&dir),
        Some(Cmd::Probe(p)) => probe(p),
        Some(Cmd::Arrival(a)) => arrival(a),
        Some(Cmd::TemplateMetric(a)) => template_metric(a),
        Some(Cmd::OpenSpace(a)) => open_space(a),
        None => train(cli.train),
    }
}

fn extractor_path(extractor: &Option<PathBuf>) -> Result<PathBuf> {
    match extractor {
        Some(p) => Ok(p.clone()),
        None => Ok(kprl::xfeat_files::ensure_xfeat(&kprl::xfeat_files::repo_root())?.0),
    }
}

/// The extractor file, its global descriptor size, the training scenes and a factory that
/// loads one extractor per worker thread.
fn environments(
    extractor: &Option<PathBuf>,
    upsample: usize,
    keypoints: u16,
    colour_histogram: bool,
) -> Result<(PathBuf, usize, Vec<Arc<Scene>>, ExtractorFactory)> {
    let ex_path = extractor_path(extractor)?;
    let ecfg = OnnxExtractorConfig {
        upsample,
        max_keypoints: keypoints as usize,
        colour_histogram,
        ..OnnxExtractorConfig::default()
    };
    let probe = OnnxExtractor::load(&ex_path, &ecfg)
        .with_context(|| format!("loading the extractor {}", ex_path.display()))?;
    let global_dim = probe.global_dim();
    if global_dim == 0 {
        bail!(
            "{}: the extractor has no global descriptor output; KeypointRL needs one",
            ex_path.display()
        );
    }
    drop(probe);
    let scenes: Vec<Arc<Scene>> = TRAIN_SCENE_SEEDS
        .iter()
        .map(|&s| Arc::new(Scene::generate(s)))
        .collect();
    let exp = ex_path.clone();
    let factory: ExtractorFactory = Arc::new(move || {
        OnnxExtractor::load(&exp, &ecfg)
            .map(|e| Box::new(e) as Box<dyn Extractor + Send>)
            .map_err(|e| e.to_string())
    });
    Ok((ex_path, global_dim, scenes, factory))
}

impl ExtractorArgs {
    /// The matcher the flags name, checked.
    fn match_rule(&self) -> Result<MatchRule> {
        match self.match_rule.rule(self.match_threshold) {
            Some(rule) => Ok(rule),
            None => bail!(
                "--match-threshold {} is out of range: allowed (0, 1]",
                self.match_threshold.unwrap_or_default()
            ),
        }
    }

    /// `--servo-min-matches`, else the matcher's default.
    fn servo_min_matches(&self) -> Result<usize> {
        Ok(match self.servo_min_matches {
            Some(n) => n as usize,
            None => runtime::placeholder::default_servo_min_matches(self.match_rule()?),
        })
    }

    fn environments(&self) -> Result<(PathBuf, usize, Vec<Arc<Scene>>, ExtractorFactory)> {
        environments(
            &self.extractor,
            self.extractor_upsample as usize,
            self.keypoints,
            self.colour_histogram,
        )
    }
}

fn template_metric(a: TemplateMetricArgs) -> Result<()> {
    use train::template_metric::{collect, fit, validate};
    if a.episodes_per_scene == 0 || !(a.ridge.is_finite() && a.ridge > 0.0) {
        bail!("--episodes-per-scene must be >= 1 and --ridge > 0");
    }
    let (fit_seeds, val_seeds) = fit_scenes(a.extra_scenes, a.validation_scenes)?;
    let t0 = std::time::Instant::now();
    let pairs = collect(&fit_seeds, a.episodes_per_scene, a.seed)?;
    let metric = fit(&pairs, a.ridge).map_err(anyhow::Error::msg)?;
    println!(
        "fitted on {} scenes x {} episodes: {} positive, {} negative pairs, d_ref {:.3} ({:.0} s)",
        fit_seeds.len(),
        a.episodes_per_scene,
        pairs.positive.len(),
        pairs.negative.len(),
        metric.d_ref,
        t0.elapsed().as_secs_f64()
    );
    if !val_seeds.is_empty() {
        let (ncc, learned) = validate(&val_seeds, a.episodes_per_scene, a.seed, &metric)?;
        println!(
            "held-out scenes {}..={} ({} starts with the goal in view): best heading sees the goal: NCC {:.3}, learned {:.3}; per-heading AUC: NCC {:.3}, learned {:.3}",
            val_seeds[0],
            val_seeds[val_seeds.len() - 1],
            learned.starts_in_view,
            ncc.best_heading_sees,
            learned.best_heading_sees,
            ncc.auc,
            learned.auc
        );
    }
    std::fs::write(&a.out, metric.to_bytes())
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {} (rebuild to embed it)", a.out.display());
    Ok(())
}

/// Fit and validation scenes for a fit on renders: the training scenes plus 3001.., then
/// `validation` more; refuses any test scene, and a val-split scene to fit on.
fn fit_scenes(extra: u64, validation: u64) -> Result<(Vec<u64>, Vec<u64>)> {
    use sim_backend::scene::TEST_SCENE_SEEDS;
    let fit_seeds: Vec<u64> = TRAIN_SCENE_SEEDS
        .iter()
        .copied()
        .chain(3001..=3000 + extra)
        .collect();
    let val_seeds: Vec<u64> = (3001 + extra..=3000 + extra + validation).collect();
    if let Some(s) = fit_seeds
        .iter()
        .chain(&val_seeds)
        .find(|s| TEST_SCENE_SEEDS.contains(s))
    {
        bail!("scene {s} is a test scene: lower --extra-scenes / --validation-scenes");
    }
    // The val split's scenes may validate a fit but never train one: rules are picked there.
    if let Some(s) = fit_seeds
        .iter()
        .find(|s| sim_backend::VAL_SCENE_SEEDS.contains(s))
    {
        bail!(
            "scene {s} is in the val split (kprl-sim episodes --split val): lower --extra-scenes"
        );
    }
    Ok((fit_seeds, val_seeds))
}

fn open_space(a: OpenSpaceArgs) -> Result<()> {
    use train::open_space::{collect, fit, quality};
    if a.episodes_per_scene == 0 || !(a.ridge.is_finite() && a.ridge >= 0.0) {
        bail!("--episodes-per-scene must be >= 1 and --ridge >= 0");
    }
    let (fit_seeds, val_seeds) = fit_scenes(a.extra_scenes, a.validation_scenes)?;
    let t0 = std::time::Instant::now();
    let views = collect(&fit_seeds, a.episodes_per_scene, a.seed)?;
    let model = fit(&views, a.ridge).map_err(anyhow::Error::msg)?;
    let show = |what: &str, q: train::open_space::OpenQuality| {
        println!(
            "{what}: {} views, corr(ln estimate, ln free) {:.3}, AUC(free >= {} m) {:.3}; the heading estimated freest is open in {:.3} of positions (a random heading: {:.3})",
            q.views, q.log_corr, a.open_m, q.auc, q.top_heading_open, q.open_rate
        )
    };
    show(
        &format!(
            "fit ({} scenes, {:.0} s)",
            fit_seeds.len(),
            t0.elapsed().as_secs_f64()
        ),
        quality(&model, &views, a.open_m),
    );
    if !val_seeds.is_empty() {
        let held = collect(&val_seeds, a.episodes_per_scene, a.seed)?;
        show(
            &format!(
                "held-out scenes {}..={}",
                val_seeds[0],
                val_seeds[val_seeds.len() - 1]
            ),
            quality(&model, &held, a.open_m),
        );
    }
    std::fs::write(&a.out, model.to_bytes())
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {} (rebuild to embed it)", a.out.display());
    Ok(())
}

fn arrival(a: ArrivalArgs) -> Result<()> {
    use train::arrival::{collect, fit, quality};
    if a.goals_per_scene == 0 || a.views_per_goal < 2 || !(0.0..1.0).contains(&a.max_fpr) {
        bail!("--goals-per-scene must be >= 1, --views-per-goal >= 2 and --max-fpr in [0, 1)");
    }
    let rule = a.ex.match_rule()?;
    let (ex_path, _, scenes, factory) = a.ex.environments()?;
    let mut ex = factory().map_err(anyhow::Error::msg)?;
    let t0 = std::time::Instant::now();
    let samples = collect(
        ex.as_mut(),
        &scenes,
        a.goals_per_scene,
        a.views_per_goal,
        rule,
        a.ex.keypoints as usize,
        a.seed,
    )
    .map_err(anyhow::Error::msg)?;
    let match_scale = a.match_scale.unwrap_or(a.ex.keypoints as u32);
    if !(1..=runtime::features::MAX_KEYPOINTS as u32).contains(&match_scale) {
        bail!(
            "--match-scale {match_scale}: must be in 1..={}",
            runtime::features::MAX_KEYPOINTS
        );
    }
    let model = fit(&samples, a.max_fpr, match_scale).map_err(anyhow::Error::msg)?;
    let fitted = quality(&samples, |s| {
        model.probability(s.n_match as usize, s.cos_dist) >= model.p_min
    });
    let count_min = train::arrival::fit_count(&samples, a.max_fpr);
    let count = quality(&samples, |s| s.n_match as usize >= count_min);
    eprintln!(
        "kprl-train arrival: {} views ({} successes) through {} in {:.0} s",
        samples.len(),
        fitted.positives,
        ex_path.display(),
        t0.elapsed().as_secs_f64()
    );
    println!(
        "fitted logistic: precision {:.3} recall {:.3} false-positive rate {:.4}",
        fitted.precision, fitted.recall, fitted.false_positive_rate
    );
    println!(
        "n_match >= {count_min}: precision {:.3} recall {:.3} false-positive rate {:.4}",
        count.precision, count.recall, count.false_positive_rate
    );
    println!(
        "\ngoal signal by distance and heading error ({} keypoints per image):\n{}\n",
        a.ex.keypoints,
        train::arrival::signal_by_distance(&samples)
    );
    println!(
        "[control]\narrival = \"logistic\"\narrival_logistic = {{ bias = {}, w_match = {}, w_cos = {}, match_scale = {}, p_min = {} }}\n# or arrival = \"match-count\" with\narrival_min_matches = {count_min}",
        model.bias, model.w_match, model.w_cos, model.match_scale, model.p_min
    );
    if let Some(path) = &a.json {
        let doc = serde_json::json!({
            "extractor": ex_path.display().to_string(),
            "extractor_upsample": a.ex.extractor_upsample,
            "keypoints": a.ex.keypoints,
            "max_fpr": a.max_fpr,
            "match_rule": rule.kind(),
            "match_threshold": rule.threshold(),
            "seed": a.seed,
            "model": model,
            "fitted": fitted,
            "count_min_matches": count_min,
            "count": count,
            "samples": samples,
        });
        std::fs::write(path, serde_json::to_string(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn probe(p: ProbeArgs) -> Result<()> {
    use train::probe::{imitation_probe, ProbeConfig};
    if p.chunks == 0 || p.val_chunks == 0 || p.epochs == 0 || p.batch_envs == 0 {
        bail!("--chunks, --val-chunks, --epochs and --batch-envs must be at least 1");
    }
    let (ex_path, global_dim, scenes, factory) = p.ex.environments()?;
    // The default training settings (rollout 128, 8 environments), with this seed.
    // The default stage (rollout 128, 8 environments), with this seed.
    let mut cfg = Stage::default().train_config(global_dim, p.seed, None);
    cfg.env.max_steps = p.max_steps;
    cfg.extractor_upsample = p.ex.extractor_upsample as usize;
    cfg.keypoints = p.ex.keypoints as usize;
    cfg.env.keypoints = cfg.keypoints;
    cfg.env.match_rule = p.ex.match_rule()?;
    cfg.colour_histogram = p.ex.colour_histogram;
    cfg.env.privileged_goal = p.privileged_goal;
    cfg.env.teacher = p.teacher.teacher();
    cfg.env.teacher_min_matches = p.ex.servo_min_matches()?;
    cfg.env.template_input = p.template_input;
    cfg.env.memory_input = p.memory_input;
    cfg.arch = cfg
        .arch
        .with_template_input(p.template_input)
        .with_memory_input(p.memory_input);
    let (n_envs, t_len) = (cfg.n_envs(), cfg.rollout);
    let mut trainer =
        Trainer::new(cfg.clone(), scenes, factory, None).map_err(anyhow::Error::msg)?;
    let t0 = std::time::Instant::now();
    let total = p.chunks + p.val_chunks;
    eprintln!(
        "kprl-train probe: recording {} expert rollouts ({} frames) through {}",
        total,
        total * n_envs * t_len,
        ex_path.display()
    );
    let mut data = trainer.collect_expert(total).map_err(anyhow::Error::msg)?;
    drop(trainer);
    let val = data.split_off(p.chunks);
    eprintln!(
        "kprl-train probe: recorded in {:.0} s",
        t0.elapsed().as_secs_f64()
    );
    let variants = if p.variant.is_empty() {
        vec![Variant::Keypointrl, Variant::GlobalOnly, Variant::LocalOnly]
    } else {
        p.variant.clone()
    };
    let pc = ProbeConfig {
        epochs: p.epochs,
        lr: p.lr,
        batch_envs: p.batch_envs,
        max_grad_norm: 0.5,
        seed: p.seed,
    };
    let mut reports = Vec::new();
    for v in variants {
        let t1 = std::time::Instant::now();
        // The recorded rows carry the template (and memory) rows when the config asked.
        let arch = PolicyArch {
            descriptor_gain: p.descriptor_gain,
            ..PolicyArch::new(global_dim, v.fusion())
        }
        .with_template_input(cfg.arch.template_input)
        .with_memory_input(cfg.arch.memory_input);
        let r = imitation_probe(&data, &val, n_envs, t_len, arch, &pc)?;
        println!(
            "\n{}: {} training rows, {} held-out; expert prior F/L/R {:.2}/{:.2}/{:.2}; prior CE {:.3}, majority accuracy {:.3} ({:.0} s)",
            r.variant,
            r.train_rows,
            r.val_rows,
            r.prior[0],
            r.prior[1],
            r.prior[2],
            r.prior_val_ce,
            r.majority_val_acc,
            t1.elapsed().as_secs_f64()
        );
        println!("| epoch | train CE | held-out CE | held-out acc | recall F / L / R |");
        println!("|---|---|---|---|---|");
        for e in &r.epochs {
            println!(
                "| {} | {:.3} | {:.3} | {:.3} | {:.2} / {:.2} / {:.2} |",
                e.epoch,
                e.train_ce,
                e.val_ce,
                e.val_acc,
                e.val_recall[0],
                e.val_recall[1],
                e.val_recall[2]
            );
        }
        reports.push(r);
    }
    if let Some(path) = &p.json {
        std::fs::write(path, serde_json::to_string_pretty(&reports)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// `kprl-train [--config FILE] --out DIR [--resume]`: runs the recipe's stages in order, or
/// resumes one run folder.
fn train(a: TrainArgs) -> Result<()> {
    let Some(path) = &a.config else {
        if a.resume && a.out.join("train_state.json").exists() {
            let cfg = saved_config(&a.out)?;
            // The saved config names the extractor's settings; the file is the default XFeat.
            let defaults = Stage {
                keypoints: cfg.keypoints as u16,
                extractor_upsample: cfg.extractor_upsample as u8,
                colour_histogram: cfg.colour_histogram,
                ..Stage::default()
            };
            let envs = stage_environments(&defaults)?;
            return run_stage(
                cfg,
                &a.out,
                envs,
                true,
                (defaults.checkpoint_every, defaults.snapshot_every),
                a.no_progress,
            );
        }
        bail!(
            "kprl-train needs --config FILE, a training recipe (models/policy/train.toml trains \
             the shipped policy; docs/training.md lists the keys), or --resume with --out naming \
             a run folder ({} holds no train_state.json)",
            a.out.display()
        );
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the recipe {}", path.display()))?;
    let recipe = Recipe::from_toml_str(&text, &path.display().to_string())?;
    if !a.resume && !a.dry_run {
        // Refused before anything runs: a finished stage is hours of training.
        if let Some(d) = recipe
            .stage
            .iter()
            .map(|s| a.out.join(&s.name))
            .find(|d| d.join("train_state.json").exists())
        {
            bail!(
                "{} holds a training run already: pass --resume to continue it, or choose \
                 another --out",
                d.display()
            );
        }
    }
    if !a.dry_run {
        std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
        // The recipe beside its stages, so the folder says how it was made.
        std::fs::write(a.out.join("recipe.toml"), &text)
            .with_context(|| format!("writing {}", a.out.join("recipe.toml").display()))?;
    }
    let mut differing = 0;
    for (i, stage) in recipe.stage.iter().enumerate() {
        let dir = a.out.join(&stage.name);
        let envs = stage_environments(stage)?;
        let global_dim = envs.1;
        let init = stage.init_from.as_ref().map(|n| a.out.join(n));
        let seed = a.seed + stage.seed_offset.unwrap_or(i as u64);
        let cfg = stage.train_config(global_dim, seed, init);
        let existing = dir.join("train_state.json").exists();
        let mut status = format!("starts fresh, {} frames", cfg.frames);
        if existing {
            let saved = saved_config(&dir)?;
            let diff =
                config_differences(&serde_json::to_value(&saved)?, &serde_json::to_value(&cfg)?);
            if !diff.is_empty() {
                let msg = format!(
                    "stage {:?}: {} was trained with another config (differs in {}); restore \
                     the recipe and --seed it ran with, or choose another --out",
                    stage.name,
                    dir.display(),
                    diff.join(", ")
                );
                if !a.dry_run {
                    bail!(msg);
                }
                println!("{msg}");
                differing += 1;
                continue;
            }
            let state = saved_state(&dir)?;
            if state.frames >= saved.frames && dir.join("policy.onnx").exists() {
                let msg = format!(
                    "stage {:?} is done ({} frames in {})",
                    stage.name,
                    state.frames,
                    dir.display()
                );
                if a.dry_run {
                    println!("{msg}");
                } else {
                    eprintln!("kprl-train: {msg}");
                }
                continue;
            }
            status = format!(
                "resumes at {} of {} frames (config matches)",
                state.frames, saved.frames
            );
        }
        if a.dry_run {
            println!("stage {:?} in {}: {status}", stage.name, dir.display());
            continue;
        }
        eprintln!(
            "kprl-train: stage {} of {}, {:?}, into {}",
            i + 1,
            recipe.stage.len(),
            stage.name,
            dir.display()
        );
        run_stage(
            cfg,
            &dir,
            envs,
            a.resume && existing,
            (stage.checkpoint_every, stage.snapshot_every),
            a.no_progress,
        )?;
    }
    if differing > 0 {
        bail!(
            "{differing} stage(s) differ from the runs in {}",
            a.out.display()
        );
    }
    Ok(())
}

/// The keys (dotted paths) whose values differ between two configs.
fn config_differences(a: &serde_json::Value, b: &serde_json::Value) -> Vec<String> {
    fn walk(a: &serde_json::Value, b: &serde_json::Value, at: &str, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let at = if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}.{k}")
                    };
                    let null = serde_json::Value::Null;
                    walk(
                        x.get(k).unwrap_or(&null),
                        y.get(k).unwrap_or(&null),
                        &at,
                        out,
                    );
                }
            }
            _ if a != b => out.push(at.to_string()),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(a, b, "", &mut out);
    out
}

fn saved_config(dir: &Path) -> Result<TrainConfig> {
    let p = dir.join("train_config.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

fn saved_state(dir: &Path) -> Result<train::ppo::TrainState> {
    let p = dir.join("train_state.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

/// The environments a stage observes through (its extractor keys).
fn stage_environments(
    stage: &Stage,
) -> Result<(PathBuf, usize, Vec<Arc<Scene>>, ExtractorFactory)> {
    environments(
        &stage.extractor,
        stage.extractor_upsample as usize,
        stage.keypoints,
        stage.colour_histogram,
    )
}

/// Trains one run folder to `cfg.frames` through `envs` (`stage_environments`), then
/// exports it; `every` is (checkpoint every N updates, snapshot every N frames).
fn run_stage(
    cfg: TrainConfig,
    dir: &Path,
    envs: (PathBuf, usize, Vec<Arc<Scene>>, ExtractorFactory),
    resume: bool,
    every: (u64, u64),
    no_progress: bool,
) -> Result<()> {
    let (ex_path, _, scenes, factory) = envs;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut trainer = Trainer::new(cfg.clone(), scenes, factory, resume.then_some(dir))
        .map_err(anyhow::Error::msg)?;
    eprintln!(
        "kprl-train: {} ({} params), {} envs x {} steps per update, {} frames ({} imitation), reward {:?}, extractor {}{}",
        cfg.arch.fusion.as_str(),
        trainer.net.param_count(),
        cfg.n_envs(),
        cfg.rollout,
        cfg.frames,
        cfg.bc_frames,
        cfg.env.reward,
        ex_path.display(),
        if resume {
            format!(", resumed at {} frames", trainer.state.frames)
        } else {
            String::new()
        }
    );
    let csv_path = dir.join("train.csv");
    if resume {
        // Rows logged after the checkpoint are logged again from it: drop them first.
        let text = std::fs::read_to_string(&csv_path)
            .with_context(|| format!("reading {}", csv_path.display()))?;
        std::fs::write(
            &csv_path,
            UpdateStats::csv_up_to(&text, trainer.state.update),
        )
        .with_context(|| format!("writing {}", csv_path.display()))?;
    }
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if !resume {
        csv.set_len(0)?;
        writeln!(csv, "{}", UpdateStats::CSV_HEADER)?;
    }
    let bar = if no_progress {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(cfg.frames);
        b.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} frames {msg} (eta {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.set_position(trainer.state.frames);
        b
    };
    let mut frames_before = trainer.state.frames;
    while !trainer.done() {
        let s = trainer.update().map_err(anyhow::Error::msg)?;
        writeln!(csv, "{}", s.csv_row())?;
        csv.flush()?;
        let msg = format!(
            "{} {:.0} fps, SR {:.2} SPL {:.2} ret {:.2} ({} eps)",
            s.phase, s.fps, s.success_rate, s.spl, s.mean_return, s.episodes
        );
        bar.set_position(s.frames);
        bar.set_message(msg.clone());
        if no_progress {
            eprintln!(
                "update {} frames {} {msg} [rollout {:.1} s, optimise {:.1} s]",
                s.update, s.frames, s.rollout_s, s.optimise_s
            );
        }
        let (checkpoint_every, snapshot_every) = every;
        let snapshot =
            snapshot_every > 0 && s.frames / snapshot_every > frames_before / snapshot_every;
        frames_before = s.frames;
        if snapshot || s.update % checkpoint_every.max(1) == 0 || trainer.done() {
            trainer.save_checkpoint(dir).map_err(anyhow::Error::msg)?;
        }
        if snapshot {
            // Copied beside, then renamed: a run killed mid-copy leaves no partial snapshot
            // (a resume would not make it again).
            let snaps = dir.join("snapshots");
            let name = format!("frames-{:07}", s.frames);
            let tmp = snaps.join(format!(".{name}.tmp"));
            let _ = std::fs::remove_dir_all(&tmp);
            std::fs::create_dir_all(&tmp).with_context(|| format!("{}", tmp.display()))?;
            for f in [
                "policy.safetensors",
                "train_config.json",
                "train_state.json",
            ] {
                std::fs::copy(dir.join(f), tmp.join(f))
                    .with_context(|| format!("snapshot {}", tmp.join(f).display()))?;
            }
            std::fs::rename(&tmp, snaps.join(&name))
                .with_context(|| format!("snapshot {}", snaps.join(&name).display()))?;
        }
    }
    bar.finish();
    trainer.save_checkpoint(dir).map_err(anyhow::Error::msg)?;
    if cfg.env.privileged_goal {
        eprintln!(
            "kprl-train: privileged_goal run: no ONNX export (the runtime has no such input)"
        );
    } else {
        export(dir)?;
    }
    train::plot::plot_success(&[csv_path], &dir.join("training_curve.png"))?;
    Ok(())
}

/// Writes `<dir>/policy.onnx` and `<dir>/policy_int8.onnx` from the checkpoint in `dir`.
fn export(dir: &Path) -> Result<()> {
    let p = dir.join("train_config.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let cfg: TrainConfig =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    let st = dir.join("train_state.json");
    let state: train::ppo::TrainState = serde_json::from_str(
        &std::fs::read_to_string(&st).with_context(|| format!("reading {}", st.display()))?,
    )?;
    let training = format!(
        "kprl-train {} frames ({} imitation){}, seed {}, reward {:?} (w_match {}, r_success {}), {} envs, rollout {}",
        state.frames,
        cfg.bc_frames,
        cfg.init_from
            .as_ref()
            .map(|d| format!(" after --init-from {}", d.display()))
            .unwrap_or_default(),
        cfg.seed,
        cfg.env.reward,
        cfg.env.reward_cfg.w_match,
        cfg.env.reward_cfg.r_success,
        cfg.n_envs(),
        cfg.rollout
    );
    let (f32_path, int8_path) = (dir.join("policy.onnx"), dir.join("policy_int8.onnx"));
    models::policy::export_policy_files(
        &cfg.arch,
        &dir.join("policy.safetensors"),
        &f32_path,
        &int8_path,
        cfg.arch.fusion.as_str(),
        &training,
        &runtime::onnx_policy::TrainedObservation {
            keypoints: cfg.keypoints,
            match_rule: cfg.env.match_rule,
            colour_histogram: cfg.colour_histogram,
            // The training env's template search is GoalTemplate::new's: the default score.
            template_score: runtime::template::TemplateScore::default(),
            scan_gate: cfg.env.scan_gate,
        },
    )
    .with_context(|| format!("exporting {}", dir.display()))?;
    eprintln!(
        "kprl-train: wrote {} and {}",
        f32_path.display(),
        int8_path.display()
    );
    Ok(())
}
