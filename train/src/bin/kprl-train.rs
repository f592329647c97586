//! `kprl-train`: trains a KeypointRL policy (or a baseline) offline in the simulator with
//! PPO, and exports it as the ONNX step function `kprl-run` loads.
//!
//! ```text
//! kprl-train --variant keypointrl --frames 1000000 --out runs/keypointrl     # train
//! kprl-train --out runs/keypointrl --resume                                  # continue
//! kprl-train plot runs/keypointrl/train.csv --out fig3.png                   # Figure 3
//! ```
//!
//! Every environment observes through the extractor the robot runs (XFeat ONNX by default,
//! `models/generated/xfeat.onnx`, built on first use) and the runtime's matching; the
//! reward is the paper's self-supervised one unless `--reward dense`.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context as _, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use runtime::features::{MatchRule, RewardConfig};
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use runtime::policy_arch::{Fusion, GlobalInput, PolicyArch};
use sim_backend::{Scene, TRAIN_SCENE_SEEDS};
use train::ppo::ExtractorFactory;
use train::{EnvConfig, RewardKind, Teacher, TrainConfig, Trainer, UpdateStats};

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
enum Variant {
    /// The paper's method: local + global with the situational fusion weight.
    Keypointrl,
    /// Global descriptor only (the NetVLAD baseline analogue).
    GlobalOnly,
    /// Keypoint branch only.
    LocalOnly,
    /// Fixed 0.5 fusion (ablation).
    FixedFusion,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum GlobalInputArg {
    /// [g_obs, g_goal] concatenated (the paper's Siamese input).
    Concat,
    /// g_obs plus the per-VLAD-cluster similarity of the two views and each view's cluster
    /// occupancy (`runtime::policy_arch::GlobalInput::Similarity`).
    Similarity,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Reward {
    /// w_match * delta n_match + 1[success] * r_success (the paper).
    SelfSupervised,
    /// Habitat's -0.01 + (d_prev - d_now) + 2.5 * 1[success] (uses the simulator's distance).
    Dense,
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
    /// Output folder: checkpoints, train.csv, policy.onnx, policy_int8.onnx.
    #[arg(long, default_value = "runs/keypointrl")]
    out: PathBuf,
    /// Continue from the checkpoint in --out (same config; the saved one is used).
    #[arg(long)]
    resume: bool,
    #[arg(long, value_enum, default_value = "keypointrl")]
    variant: Variant,
    /// What the global branch sees.
    #[arg(long, value_enum, default_value = "concat")]
    global_input: GlobalInputArg,
    /// VLAD clusters of the extractor's global descriptor (`kprl-models build-xfeat
    /// --vlad-k`), the blocks of `--global-input similarity`.
    #[arg(long, default_value_t = 32)]
    global_clusters: usize,
    /// The global branch also sees the goal template search (`runtime::template`: where,
    /// and how small, the goal image's coarse colour layout appears in the view); the
    /// exported file takes it as its `template` input.
    #[arg(long)]
    template_input: bool,
    /// The template row is followed by the loop's scan memory (`runtime::scan_memory`: turns
    /// sent since the last forward step, the best template heading among them, forward
    /// steps since the last turn); needs --template-input.
    #[arg(long, requires = "template_input")]
    memory_input: bool,
    /// The scan memory heads for the best template view among those estimated at least
    /// this free ahead, metres (`control.scan_open_min_m`; `runtime::open_space`); 0 = off.
    /// The exported file records it (`kprl.scan_gate`). The defaults of the three
    /// `--scan-*` flags are the runtime's.
    #[arg(long, default_value_t = runtime_gate().open_min_m)]
    scan_open_min_m: f32,
    /// The scan memory ends an advance when the view ahead is estimated less free than
    /// this, metres (`control.scan_stop_min_m`); 0 = off.
    #[arg(long, default_value_t = runtime_gate().stop_min_m)]
    scan_stop_min_m: f32,
    /// The scan memory lets an advance go on, up to this many forward steps, while the way
    /// ahead is estimated open and the template scores as well as when it set out
    /// (`control.scan_extend_to`); 0 = off.
    #[arg(long, default_value_t = runtime_gate().extend_to)]
    scan_extend_to: u32,
    /// Factor on the global descriptors' input scale (sqrt(G) times this). Below 1 the
    /// global FC fits the 2G descriptor entries more slowly than the template and memory
    /// entries beside them.
    #[arg(long, default_value_t = 1.0)]
    descriptor_gain: f32,
    /// Environment frames to train for.
    #[arg(long, default_value_t = 1_000_000)]
    frames: u64,
    /// Frames of imitation warm-up (the --teacher's actions, DAgger-style mixing) before PPO; 0 = pure PPO.
    #[arg(long, default_value_t = 0)]
    bc_frames: u64,
    /// Frames over which the warm-up's expert mixing decays from 1 to 0 (default: all of
    /// --bc-frames); after it the network drives and still learns the expert's labels.
    #[arg(long)]
    bc_mix_frames: Option<u64>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Worker threads (each runs its own extractor).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    #[arg(long, default_value_t = 4)]
    envs_per_worker: usize,
    /// Steps per environment per update.
    #[arg(long, default_value_t = 128)]
    rollout: usize,
    #[arg(long, default_value_t = 4)]
    epochs: usize,
    #[arg(long, default_value_t = 2)]
    minibatches: usize,
    #[arg(long, default_value_t = 2.5e-4)]
    lr: f64,
    #[arg(long, value_enum, default_value = "self-supervised")]
    reward: Reward,
    /// w_match of the self-supervised reward.
    #[arg(long, default_value_t = 0.1)]
    w_match: f32,
    /// r_success of the self-supervised reward.
    #[arg(long, default_value_t = 10.0)]
    r_success: f32,
    /// Episode step limit during training.
    #[arg(long, default_value_t = 500)]
    max_steps: u32,
    /// Geodesic start distance of the training episodes, MIN,MAX metres (a curriculum
    /// stage; the task's, and every evaluation's, is 1.5,5).
    #[arg(long, value_delimiter = ',', default_values_t = [1.5, 5.0])]
    start_distance: Vec<f64>,
    #[arg(long, default_value_t = 0.01)]
    ent_coef: f32,
    #[command(flatten)]
    ex: ExtractorArgs,
    /// Value-loss weight during the imitation warm-up (default: the PPO weight 0.5); 0
    /// trains the warm-up on the expert's labels alone.
    #[arg(long)]
    bc_value_coef: Option<f32>,
    /// Keep the imitation loss (cross-entropy to the --teacher's label on the network's own
    /// states, times this weight) in the PPO loss after the warm-up; 0: pure PPO.
    #[arg(long, default_value_t = 0.0)]
    ppo_bc_coef: f32,
    /// Start from the weights of a finished run (a kprl-train --out folder) with the same
    /// --variant and input flags; the optimiser, LR schedule and frame count start afresh,
    /// so --frames counts this run's frames only. For a PPO fine-tune after imitation.
    #[arg(long, value_name = "DIR")]
    init_from: Option<PathBuf>,
    /// Learner sanity check, not deployable: the network's first match row is the true goal
    /// pose relative to the robot instead of a match (use with --variant local-only). No
    /// ONNX file is exported.
    #[arg(long)]
    privileged_goal: bool,
    /// Who labels the imitation loss (the warm-up and --ppo-bc-coef).
    #[arg(long, value_enum, default_value = "oracle")]
    teacher: TeacherArg,
    /// Save a checkpoint every N updates.
    #[arg(long, default_value_t = 5)]
    checkpoint_every: u64,
    /// Keep the policy every this many training frames, in
    /// `--out/snapshots/frames-NNNNNNN/` (the policy, its config and state, without the
    /// optimiser; `kprl-train export` takes it), so a checkpoint can be chosen on the val
    /// episodes after the run; 0 = none.
    #[arg(long, default_value_t = 100_000)]
    snapshot_every: u64,
    /// No progress bar (log lines instead), e.g. when writing to a file.
    #[arg(long)]
    no_progress: bool,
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
    /// `kprl-train --privileged-goal`); use with --variant local-only.
    #[arg(long)]
    privileged_goal: bool,
    /// Whose actions are recorded and imitated.
    #[arg(long, value_enum, default_value = "oracle")]
    teacher: TeacherArg,
    /// The networks also see the goal template search (as `kprl-train --template-input`).
    #[arg(long)]
    template_input: bool,
    /// ... and the scan memory (as `kprl-train --memory-input`).
    #[arg(long, requires = "template_input")]
    memory_input: bool,
    /// As `kprl-train --descriptor-gain`.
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
    #[arg(long, value_enum, default_value_t = MatchRuleArg::Cosine)]
    match_rule: MatchRuleArg,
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
    /// Also match every view against the goal view's centre zoomed by this factor (> 1,
    /// repeatable): how far the matcher would reach if it searched the goal at several
    /// scales (a research measurement; the runtime matches the plain goal view).
    #[arg(long)]
    goal_zoom: Vec<f32>,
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

fn config_from_args(a: &TrainArgs, global_dim: usize) -> Result<TrainConfig> {
    let fusion = fusion_of(a.variant);
    Ok(TrainConfig {
        arch: PolicyArch {
            global_clusters: a.global_clusters,
            descriptor_gain: a.descriptor_gain,
            ..PolicyArch::new(global_dim, fusion)
        }
        .with_global_input(match a.global_input {
            GlobalInputArg::Concat => GlobalInput::Concat,
            GlobalInputArg::Similarity => GlobalInput::Similarity,
        })
        .with_template_input(a.template_input)
        .with_memory_input(a.memory_input),
        extractor_upsample: a.ex.extractor_upsample as usize,
        keypoints: a.ex.keypoints as usize,
        colour_histogram: a.ex.colour_histogram,
        env: EnvConfig {
            reward: match a.reward {
                Reward::SelfSupervised => RewardKind::SelfSupervised,
                Reward::Dense => RewardKind::Dense,
            },
            reward_cfg: RewardConfig {
                w_match: a.w_match,
                r_success: a.r_success,
            },
            max_steps: a.max_steps,
            match_rule: a.ex.match_rule()?,
            teacher_min_matches: a.ex.servo_min_matches()?,
            keypoints: a.ex.keypoints as usize,
            privileged_goal: a.privileged_goal,
            template_input: a.template_input,
            memory_input: a.memory_input,
            teacher: a.teacher.teacher(),
            scan_gate: runtime::scan_memory::OpenGate {
                open_min_m: a.scan_open_min_m,
                stop_min_m: a.scan_stop_min_m,
                extend_to: a.scan_extend_to,
            },
            start_range_m: start_range(&a.start_distance)?,
        },
        seed: a.seed,
        frames: a.frames,
        bc_frames: a.bc_frames,
        bc_mix_frames: a.bc_mix_frames,
        workers: a.workers,
        envs_per_worker: a.envs_per_worker,
        rollout: a.rollout,
        epochs: a.epochs,
        minibatches: a.minibatches,
        lr: a.lr,
        lr_final: 0.0,
        gamma: 0.99,
        gae_lambda: 0.95,
        clip: 0.2,
        value_clip: 0.2,
        vf_coef: 0.5,
        bc_vf_coef: a.bc_value_coef,
        ppo_bc_coef: a.ppo_bc_coef,
        ent_coef: a.ent_coef,
        init_from: a.init_from.clone(),
        max_grad_norm: 0.5,
        adam_eps: 1e-5,
    })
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

#[derive(Clone, Copy, Debug, ValueEnum)]
enum MatchRuleArg {
    Cosine,
    Ratio,
}

impl ExtractorArgs {
    /// The matcher the flags name, checked.
    fn match_rule(&self) -> Result<MatchRule> {
        let (kind, default) = match self.match_rule {
            MatchRuleArg::Cosine => ("cosine", runtime::features::DEFAULT_MIN_COSINE),
            MatchRuleArg::Ratio => ("ratio", runtime::features::DEFAULT_RATIO),
        };
        let t = self.match_threshold.unwrap_or(default);
        if !(t > 0.0 && t <= 1.0) {
            bail!("--match-threshold {t} is out of range: allowed (0, 1]");
        }
        Ok(MatchRule::from_parts(kind, t).expect("known rule"))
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

fn fusion_of(v: Variant) -> Fusion {
    match v {
        Variant::Keypointrl => Fusion::Paper,
        Variant::GlobalOnly => Fusion::GlobalOnly,
        Variant::LocalOnly => Fusion::LocalOnly,
        Variant::FixedFusion => Fusion::Fixed,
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

/// The runtime's default scan rules: the `--scan-*` flags default to them, so a training run
/// with no flags matches `kprl-run` with no config.
fn runtime_gate() -> runtime::scan_memory::OpenGate {
    runtime::control::LoopConfig::default().scan_gate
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
    if let Some(z) = a
        .goal_zoom
        .iter()
        .find(|z| !(z.is_finite() && **z > 1.0 && **z <= 8.0))
    {
        bail!("--goal-zoom {z}: must be in (1, 8]");
    }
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
        &a.goal_zoom,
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
    let args = Cli::parse_from(["kprl-train", "--seed", &p.seed.to_string()]).train;
    let mut cfg = config_from_args(&args, global_dim)?;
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
            ..PolicyArch::new(global_dim, fusion_of(v))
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

fn train(a: TrainArgs) -> Result<()> {
    if a.workers == 0 || a.envs_per_worker == 0 || a.rollout == 0 {
        bail!("--workers, --envs-per-worker and --rollout must be at least 1");
    }
    a.ex.match_rule()?;
    if let Some(v) = a.bc_value_coef.filter(|v| !(v.is_finite() && *v >= 0.0)) {
        bail!("--bc-value-coef {v} is out of range: allowed >= 0");
    }
    let (ex_path, global_dim, scenes, factory) = a.ex.environments()?;
    let resume = a.resume && a.out.join("train_state.json").exists();
    let cfg = if resume {
        let p = a.out.join("train_config.json");
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
    } else {
        if a.resume {
            eprintln!(
                "kprl-train: no checkpoint in {}; starting fresh",
                a.out.display()
            );
        }
        config_from_args(&a, global_dim)?
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut trainer = Trainer::new(
        cfg.clone(),
        scenes,
        factory,
        resume.then_some(a.out.as_path()),
    )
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
    let csv_path = a.out.join("train.csv");
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if !resume {
        csv.set_len(0)?;
        writeln!(csv, "{}", UpdateStats::CSV_HEADER)?;
    }
    let bar = if a.no_progress {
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
        if a.no_progress {
            eprintln!(
                "update {} frames {} {msg} [rollout {:.1} s, optimise {:.1} s]",
                s.update, s.frames, s.rollout_s, s.optimise_s
            );
        }
        let every = a.snapshot_every;
        let snapshot = every > 0 && s.frames / every > frames_before / every;
        frames_before = s.frames;
        if snapshot || s.update % a.checkpoint_every.max(1) == 0 || trainer.done() {
            trainer
                .save_checkpoint(&a.out)
                .map_err(anyhow::Error::msg)?;
        }
        if snapshot {
            // Copied beside, then renamed: a run killed mid-copy leaves no partial snapshot
            // (a resume would not make it again).
            let snaps = a.out.join("snapshots");
            let name = format!("frames-{:07}", s.frames);
            let tmp = snaps.join(format!(".{name}.tmp"));
            let _ = std::fs::remove_dir_all(&tmp);
            std::fs::create_dir_all(&tmp).with_context(|| format!("{}", tmp.display()))?;
            for f in [
                "policy.safetensors",
                "train_config.json",
                "train_state.json",
            ] {
                std::fs::copy(a.out.join(f), tmp.join(f))
                    .with_context(|| format!("snapshot {}", tmp.join(f).display()))?;
            }
            std::fs::rename(&tmp, snaps.join(&name))
                .with_context(|| format!("snapshot {}", snaps.join(&name).display()))?;
        }
    }
    bar.finish();
    trainer
        .save_checkpoint(&a.out)
        .map_err(anyhow::Error::msg)?;
    if cfg.env.privileged_goal {
        eprintln!(
            "kprl-train: --privileged-goal run: no ONNX export (the runtime has no such input)"
        );
    } else {
        export(&a.out)?;
    }
    train::plot::plot_success(&[csv_path], &a.out.join("training_curve.png"))?;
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

/// `--start-distance MIN,MAX` checked: both finite, 0 < MIN <= MAX <= 10 m.
fn start_range(v: &[f64]) -> Result<[f64; 2]> {
    match *v {
        [lo, hi] if lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 10.0 => {
            Ok([lo, hi])
        }
        _ => bail!(
            "--start-distance {v:?}: expected MIN,MAX metres with 0 < MIN <= MAX <= 10, e.g. 0.5,2"
        ),
    }
}
