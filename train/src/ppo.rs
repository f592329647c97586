//! Recurrent PPO (with an optional imitation warm-up) over lock-stepped worker threads.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;

use candle_core::{DType, Device, Tensor, Var, D};
use runtime::features::MATCH_FEATURE_DIM;
use runtime::msg::Action;
use runtime::perception::Extractor;
use runtime::policy_arch::PolicyArch;

use super::env::{EnvConfig, Finished, Obs, Worker};
use super::net::{CResult, Net, SeqInput};
use sim_backend::rng::{mix_seed, Rng};
use sim_backend::Scene;

/// Every knob of a training run (saved beside the checkpoints).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub arch: PolicyArch,
    pub env: EnvConfig,
    /// Detection scale the environments' extractor ran at (`models.extractor_upsample` of
    /// the runtime that deploys the policy must match; recorded, not used by the trainer).
    #[serde(default = "one")]
    pub extractor_upsample: usize,
    /// Keypoints the environments' extractor kept per image (`models.keypoints` of the
    /// deploying runtime must match; recorded, not used by the trainer).
    #[serde(default = "paper_keypoints")]
    pub keypoints: usize,
    /// Whether the environments' extractor appended the colour histogram to the global
    /// descriptor (`models.colour_histogram` of the deploying runtime must match; recorded).
    #[serde(default)]
    pub colour_histogram: bool,
    pub seed: u64,
    /// Total environment frames (policy steps) to train for.
    pub frames: u64,
    /// Frames at the start spent on the imitation warm-up (0 = pure PPO).
    pub bc_frames: u64,
    /// Frames over which the warm-up's expert mixing decays from 1 to 0 (`None` = the whole
    /// warm-up). Shorter than `bc_frames`: the rest of the warm-up imitates the expert on
    /// states the network's own actions reach (DAgger without the expert driving).
    #[serde(default)]
    pub bc_mix_frames: Option<u64>,
    pub workers: usize,
    pub envs_per_worker: usize,
    /// Rollout length per environment per update.
    pub rollout: usize,
    pub epochs: usize,
    /// Minibatches per epoch (environments are split between them; sequences stay whole).
    pub minibatches: usize,
    pub lr: f64,
    pub lr_final: f64,
    pub gamma: f32,
    pub gae_lambda: f32,
    pub clip: f32,
    pub value_clip: f32,
    pub vf_coef: f32,
    /// Value-loss weight during the imitation warm-up (`None` = `vf_coef`). The critic's
    /// regression on returns of up to r_success shares the trunk with the imitated actor;
    /// 0 trains the warm-up on the expert's labels alone.
    #[serde(default)]
    pub bc_vf_coef: Option<f32>,
    /// Weight of the imitation cross-entropy (to the teacher's label on the network's own
    /// states) kept in the PPO loss after the warm-up; 0 = pure PPO. PPO alone erodes what
    /// the warm-up taught (on the privileged check, a recipe's `privileged_goal`, training success fell from 0.6 to 0.28 without it).
    #[serde(default)]
    pub ppo_bc_coef: f32,
    pub ent_coef: f32,
    /// A finished run's folder (`policy.safetensors` + `train_config.json`, same
    /// architecture) whose weights this run starts from, with a fresh optimiser, schedule
    /// and frame count: continued training under other settings (a PPO fine-tune after an
    /// imitation run). `None` = fresh weights from the seed.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    pub max_grad_norm: f32,
    pub adam_eps: f64,
}

impl TrainConfig {
    pub fn frames_per_update(&self) -> u64 {
        (self.workers * self.envs_per_worker * self.rollout) as u64
    }
    pub fn n_envs(&self) -> usize {
        self.workers * self.envs_per_worker
    }
}

/// What one update did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct UpdateStats {
    pub update: u64,
    pub frames: u64,
    pub phase: &'static str,
    pub fps: f64,
    pub episodes: u64,
    /// Over the last 100 finished episodes.
    pub success_rate: f64,
    pub spl: f64,
    pub mean_return: f64,
    pub mean_steps: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub bc_loss: f64,
    pub grad_norm: f64,
    /// Mean |pi_new / pi_old - 1| on the update's first minibatch, before any step: 0 up
    /// to rounding when the sequence forward of the optimiser reproduces the rollout's
    /// step-by-step forward (PPO's ratio must start at 1). Not in the CSV.
    pub first_ratio_dev: f64,
    pub lr: f64,
    pub elapsed_s: f64,
    /// Seconds spent stepping environments / optimising in this update.
    pub rollout_s: f64,
    pub optimise_s: f64,
}

impl UpdateStats {
    pub const CSV_HEADER: &'static str = "update,frames,phase,fps,episodes,success_rate,spl,mean_return,mean_steps,policy_loss,value_loss,entropy,bc_loss,grad_norm,lr,elapsed_s,rollout_s,optimise_s";

    /// `train.csv` as it stood at the checkpoint of `update`: the rows of later updates,
    /// which a resume from that checkpoint logs again, are dropped (the header and every
    /// row up to `update` are kept as they are).
    pub fn csv_up_to(text: &str, update: u64) -> String {
        let mut out = String::with_capacity(text.len());
        for (i, line) in text.lines().enumerate() {
            let row_update = line.split(',').next().and_then(|u| u.parse::<u64>().ok());
            if i == 0 || row_update.is_some_and(|u| u <= update) {
                out.push_str(line);
                out.push('\n');
            }
        }
        out
    }
    pub fn csv_row(&self) -> String {
        format!(
            "{},{},{},{:.1},{},{:.4},{:.4},{:.4},{:.1},{:.5},{:.5},{:.5},{:.5},{:.4},{:.3e},{:.1},{:.2},{:.2}",
            self.update,
            self.frames,
            self.phase,
            self.fps,
            self.episodes,
            self.success_rate,
            self.spl,
            self.mean_return,
            self.mean_steps,
            self.policy_loss,
            self.value_loss,
            self.entropy,
            self.bc_loss,
            self.grad_norm,
            self.lr,
            self.elapsed_s,
            self.rollout_s,
            self.optimise_s
        )
    }
}

fn paper_keypoints() -> usize {
    runtime::features::PAPER_KEYPOINTS
}

fn one() -> usize {
    1
}

/// Resumable counters (saved as `train_state.json`).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    pub update: u64,
    pub frames: u64,
    pub episodes: u64,
    pub adam_step: u64,
    pub elapsed_s: f64,
    /// Recent episodes: (success, spl, return, steps).
    pub recent: Vec<(bool, f64, f32, u32)>,
}

enum Cmd {
    Reset,
    Step(Vec<Action>),
}

struct WorkerHandle {
    tx: Sender<Cmd>,
    rx: Receiver<Result<Vec<Obs>, String>>,
    _join: JoinHandle<()>,
}

/// Creates an extractor inside a worker thread.
pub type ExtractorFactory =
    Arc<dyn Fn() -> Result<Box<dyn Extractor + Send>, String> + Send + Sync>;

/// Adam with bias correction; state kept so a run can resume exactly.
pub(super) struct Adam {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
}

impl Adam {
    pub(super) fn zeros(vars: &[(&'static str, Var)]) -> CResult<Self> {
        let zeros = |v: &Var| Tensor::zeros(v.shape(), DType::F32, &Device::Cpu);
        Ok(Adam {
            m: vars.iter().map(|(_, v)| zeros(v)).collect::<CResult<_>>()?,
            v: vars.iter().map(|(_, v)| zeros(v)).collect::<CResult<_>>()?,
            step: 0,
        })
    }

    /// Backprop `loss`, clip the global gradient norm to `max_norm`, one Adam step on
    /// `vars`. Returns the gradient norm before clipping.
    pub(super) fn step(
        &mut self,
        vars: &[(&'static str, Var)],
        loss: &Tensor,
        lr: f64,
        max_norm: f64,
        eps: f64,
    ) -> CResult<f64> {
        let grads = loss.backward()?;
        let mut gs = Vec::with_capacity(vars.len());
        let mut sq = 0.0f64;
        for (_, v) in vars {
            let g = match grads.get(v.as_tensor()) {
                Some(g) => g.clone(),
                None => v.as_tensor().zeros_like()?,
            };
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            gs.push(g);
        }
        let norm = sq.sqrt();
        let scale = if norm > max_norm {
            max_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.step += 1;
        let (b1, b2) = (0.9f64, 0.999f64);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        for (i, (_, v)) in vars.iter().enumerate() {
            let g = (&gs[i] * scale)?;
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let s = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let step = ((&m / bc1)? / ((&s / bc2)?.sqrt()? + eps)?)?;
            v.set(&(v.as_tensor() - (step * lr)?)?)?;
            self.m[i] = m;
            self.v[i] = s;
        }
        Ok(norm)
    }
}

/// Observations of a rollout, row `t * n_envs + b`, as the network's host inputs plus the
/// expert's label per row.
pub struct Rows {
    /// Match rows per observation, K.
    k: usize,
    g2: usize,
    matches: Vec<f32>,
    mask: Vec<f32>,
    glob: Vec<f32>,
    w: Vec<f32>,
    keep: Vec<f32>,
    /// The teacher's action index per row ([`crate::env::EnvConfig::teacher`]).
    pub expert: Vec<u32>,
}

impl Rows {
    pub fn new(rows: usize, k: usize, g2: usize) -> Self {
        Rows {
            k,
            g2,
            matches: vec![0.0; rows * k * MATCH_FEATURE_DIM],
            mask: vec![0.0; rows * k],
            glob: vec![0.0; rows * g2],
            w: vec![0.0; rows],
            keep: vec![0.0; rows],
            expert: vec![0; rows],
        }
    }

    pub fn len(&self) -> usize {
        self.w.len()
    }

    pub fn is_empty(&self) -> bool {
        self.w.is_empty()
    }

    pub fn set(&mut self, r: usize, o: &Obs) {
        let (k, mr) = (self.k, self.k * MATCH_FEATURE_DIM);
        self.matches[r * mr..(r + 1) * mr].copy_from_slice(o.rows[..k].as_flattened());
        self.mask[r * k..(r + 1) * k].copy_from_slice(&o.mask[..k]);
        self.glob[r * self.g2..(r + 1) * self.g2].copy_from_slice(&o.globals);
        self.w[r] = o.w_global;
        self.keep[r] = if o.done { 0.0 } else { 1.0 };
        self.expert[r] = o.expert.index() as u32;
    }

    /// `t_len` consecutive steps of all `batch` environments starting at row `r0`.
    pub fn seq_input(&self, r0: usize, t_len: usize, batch: usize) -> CResult<SeqInput> {
        let (k, mr) = (self.k, self.k * MATCH_FEATURE_DIM);
        let r1 = r0 + t_len * batch;
        SeqInput::from_host(
            t_len,
            batch,
            k,
            self.g2,
            &self.matches[r0 * mr..r1 * mr],
            &self.mask[r0 * k..r1 * k],
            &self.glob[r0 * self.g2..r1 * self.g2],
            &self.w[r0..r1],
            &self.keep[r0..r1],
        )
    }

    /// The `t_len`-step sequences of the environments `envs` (of `n_envs`), step-major.
    pub fn seq_input_of(&self, envs: &[usize], t_len: usize, n_envs: usize) -> CResult<SeqInput> {
        let pick = |src: &[f32], width: usize| -> Vec<f32> {
            let mut v = Vec::with_capacity(t_len * envs.len() * width);
            for t in 0..t_len {
                for &e in envs {
                    let r = t * n_envs + e;
                    v.extend_from_slice(&src[r * width..(r + 1) * width]);
                }
            }
            v
        };
        SeqInput::from_host(
            t_len,
            envs.len(),
            self.k,
            self.g2,
            &pick(&self.matches, self.k * MATCH_FEATURE_DIM),
            &pick(&self.mask, self.k),
            &pick(&self.glob, self.g2),
            &pick(&self.w, 1),
            &pick(&self.keep, 1),
        )
    }
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub net: Net,
    vars: Vec<(&'static str, Var)>,
    adam: Adam,
    pub state: TrainState,
    workers: Vec<WorkerHandle>,
    obs: Vec<Obs>,
    /// Recurrent state before `obs` (`[n_envs, 2H]`).
    h: Tensor,
    recent: VecDeque<Finished>,
}

fn cerr(e: candle_core::Error) -> String {
    format!("{e}")
}

/// Loads `dir`'s weights into `net` after checking that `dir`'s run had the same
/// architecture (the shapes alone do not tell, e.g., a descriptor gain apart).
fn load_initial_weights(net: &mut Net, arch: &PolicyArch, dir: &Path) -> Result<(), String> {
    let p = dir.join("train_config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        format!(
            "init_from: {}: {e} (expected a folder written by kprl-train)",
            p.display()
        )
    })?;
    let theirs: TrainConfig =
        serde_json::from_str(&text).map_err(|e| format!("init_from: {}: {e}", p.display()))?;
    if theirs.arch != *arch {
        return Err(format!(
            "init_from: {} was trained with architecture {:?}, this run has {:?}: pass the \
             same variant and input keys as that run",
            dir.display(),
            theirs.arch,
            arch
        ));
    }
    net.load(&dir.join("policy.safetensors"))
        .map_err(|e| format!("init_from: {e}"))
}

impl Trainer {
    /// Starts workers and a fresh network (or resumes from `resume_dir` when it holds a
    /// checkpoint).
    pub fn new(
        cfg: TrainConfig,
        scenes: Vec<Arc<Scene>>,
        factory: ExtractorFactory,
        resume_dir: Option<&Path>,
    ) -> Result<Self, String> {
        if cfg.arch.template_input != cfg.env.template_input {
            return Err(format!(
                "arch.template_input ({}) and env.template_input ({}) differ: the network \
                 and the environment must agree on the template row",
                cfg.arch.template_input, cfg.env.template_input
            ));
        }
        if cfg.arch.memory_input != cfg.env.memory_input {
            return Err(format!(
                "arch.memory_input ({}) and env.memory_input ({}) differ: the network and \
                 the environment must agree on the scan memory row",
                cfg.arch.memory_input, cfg.env.memory_input
            ));
        }
        let mut net = Net::new(cfg.arch, mix_seed(cfg.seed, 1)).map_err(cerr)?;
        let mut state = TrainState::default();
        let vars = net.vars();
        let mut adam = Adam::zeros(&vars).map_err(cerr)?;
        let resuming = resume_dir.is_some_and(|d| d.join("train_state.json").exists());
        if let (Some(dir), false) = (&cfg.init_from, resuming) {
            load_initial_weights(&mut net, &cfg.arch, dir)?;
        }
        if let Some(dir) = resume_dir {
            let st = dir.join("train_state.json");
            if st.exists() {
                let text =
                    std::fs::read_to_string(&st).map_err(|e| format!("{}: {e}", st.display()))?;
                state =
                    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", st.display()))?;
                net.load(&dir.join("policy.safetensors")).map_err(cerr)?;
                let moments =
                    candle_core::safetensors::load(dir.join("adam.safetensors"), &Device::Cpu)
                        .map_err(cerr)?;
                for (i, (name, _)) in vars.iter().enumerate() {
                    let get = |k: String| {
                        moments
                            .get(&k)
                            .cloned()
                            .ok_or(format!("adam.safetensors: no {k}"))
                    };
                    adam.m[i] = get(format!("m.{name}"))?;
                    adam.v[i] = get(format!("v.{name}"))?;
                }
                adam.step = state.adam_step;
            }
        }
        let mut workers = Vec::new();
        for w in 0..cfg.workers {
            let (tx, crx) = channel::<Cmd>();
            let (ctx, rx) = channel();
            let scenes = scenes.clone();
            let factory = factory.clone();
            let (n, ecfg) = (cfg.envs_per_worker, cfg.env);
            // Worker seeds depend on the update a run (re)starts at, so a resumed run is
            // deterministic from its checkpoint.
            let wseed = mix_seed(mix_seed(cfg.seed, 100 + w as u64), state.update);
            let gdim = cfg.arch.global_dim;
            let join = std::thread::Builder::new()
                .name(format!("kprl-train-worker-{w}"))
                .spawn(move || {
                    let ex = match factory() {
                        Ok(e) => e,
                        Err(e) => {
                            let _ = ctx.send(Err(e));
                            return;
                        }
                    };
                    let mut wk = Worker::new(ex, scenes, n, ecfg, wseed);
                    let mut out: Vec<Obs> = (0..n).map(|_| Obs::new(gdim)).collect();
                    while let Ok(cmd) = crx.recv() {
                        let r = match cmd {
                            Cmd::Reset => wk.reset_all(&mut out),
                            Cmd::Step(a) => wk.step(&a, &mut out),
                        };
                        if ctx.send(r.map(|_| out.clone())).is_err() {
                            return;
                        }
                    }
                })
                .map_err(|e| format!("spawning a worker: {e}"))?;
            workers.push(WorkerHandle {
                tx,
                rx,
                _join: join,
            });
        }
        let n_envs = cfg.n_envs();
        let h = net.zero_state(n_envs).map_err(cerr)?;
        let mut t = Trainer {
            recent: state
                .recent
                .iter()
                .map(|&(success, spl, ret, steps)| Finished {
                    success,
                    spl,
                    ret,
                    steps,
                })
                .collect(),
            cfg,
            net,
            vars,
            adam,
            state,
            workers,
            obs: Vec::new(),
            h,
        };
        t.obs = t.exchange(None)?;
        for o in &mut t.obs {
            o.done = true; // state starts at zero
        }
        Ok(t)
    }

    /// Sends a command to every worker and gathers all environments' observations.
    fn exchange(&mut self, actions: Option<&[Action]>) -> Result<Vec<Obs>, String> {
        let per = self.cfg.envs_per_worker;
        for (w, wk) in self.workers.iter().enumerate() {
            let cmd = match actions {
                None => Cmd::Reset,
                Some(a) => Cmd::Step(a[w * per..(w + 1) * per].to_vec()),
            };
            wk.tx
                .send(cmd)
                .map_err(|_| "a training worker stopped".to_string())?;
        }
        let mut all = Vec::with_capacity(self.cfg.n_envs());
        for wk in &self.workers {
            let r = wk
                .rx
                .recv()
                .map_err(|_| "a training worker stopped".to_string())?;
            all.extend(r?);
        }
        Ok(all)
    }

    fn lr_now(&self) -> f64 {
        let frac = (self.state.frames as f64 / self.cfg.frames.max(1) as f64).min(1.0);
        self.cfg.lr + (self.cfg.lr_final - self.cfg.lr) * frac
    }

    pub fn done(&self) -> bool {
        self.state.frames >= self.cfg.frames
    }

    /// One rollout + one update.
    pub fn update(&mut self) -> Result<UpdateStats, String> {
        let t0 = std::time::Instant::now();
        let c = self.cfg.clone();
        let (t_len, n) = (c.rollout, c.n_envs());
        let g2 = c.arch.globals_row_len();
        let bc = self.state.frames < c.bc_frames;
        // Probability of executing the expert's action during the warm-up (DAgger-style
        // mixing, decaying to 0 over the warm-up).
        let beta = if bc {
            let mix = c.bc_mix_frames.unwrap_or(c.bc_frames).max(1);
            (1.0 - self.state.frames as f64 / mix as f64).max(0.0)
        } else {
            0.0
        };
        let mut rng = Rng::new(mix_seed(c.seed, 0x5eed_0000 + self.state.update));
        let rows = n * t_len;
        let mut obs_rows = Rows::new(rows, self.cfg.env.keypoints, g2);
        let mut b_act = vec![0u32; rows];
        let mut b_logp = vec![0.0f32; rows];
        let mut b_val = vec![0.0f32; rows];
        let mut b_rew = vec![0.0f32; rows];
        let mut b_done = vec![0.0f32; rows];
        let h_start = self.h.clone();
        let mut finished = 0u64;

        for t in 0..t_len {
            for (b, o) in self.obs.iter().enumerate() {
                obs_rows.set(t * n + b, o);
            }
            let r0 = t * n;
            let x = obs_rows.seq_input(r0, 1, n).map_err(cerr)?;
            let out = self.net.forward(&x, &self.h).map_err(cerr)?;
            self.h = out.state.detach();
            let logits: Vec<Vec<f32>> = out.logits.to_vec2().map_err(cerr)?;
            let values: Vec<f32> = out.values.to_vec1().map_err(cerr)?;
            let mut actions = Vec::with_capacity(n);
            for b in 0..n {
                let l = &logits[b];
                let mx = l.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = l.iter().map(|v| (v - mx).exp()).collect();
                let z: f32 = e.iter().sum();
                let a = if bc && rng.f64() < beta {
                    obs_rows.expert[r0 + b] as usize
                } else {
                    let u = rng.f64() as f32 * z;
                    let mut acc = 0.0;
                    let mut k = 2;
                    for (i, v) in e.iter().enumerate() {
                        acc += v;
                        if u < acc {
                            k = i;
                            break;
                        }
                    }
                    k
                };
                b_act[r0 + b] = a as u32;
                b_logp[r0 + b] = (e[a] / z).ln();
                b_val[r0 + b] = values[b];
                actions.push(Action::ALL[a]);
            }
            let next = self.exchange(Some(&actions))?;
            for (b, o) in next.iter().enumerate() {
                b_rew[r0 + b] = o.reward;
                b_done[r0 + b] = if o.done { 1.0 } else { 0.0 };
                if let Some(f) = o.finished {
                    finished += 1;
                    self.recent.push_back(f);
                    if self.recent.len() > 100 {
                        self.recent.pop_front();
                    }
                }
            }
            self.obs = next;
        }

        // Bootstrap values of the observations after the rollout.
        let k = self.cfg.env.keypoints;
        let mut last_m = Vec::with_capacity(n * k * MATCH_FEATURE_DIM);
        let mut last_mask = Vec::with_capacity(n * k);
        let mut last_g = Vec::with_capacity(n * g2);
        let mut last_w = Vec::with_capacity(n);
        let mut last_keep = Vec::with_capacity(n);
        for o in &self.obs {
            last_m.extend_from_slice(o.rows[..k].as_flattened());
            last_mask.extend_from_slice(&o.mask[..k]);
            last_g.extend_from_slice(&o.globals);
            last_w.push(o.w_global);
            last_keep.push(if o.done { 0.0 } else { 1.0 });
        }
        let x = SeqInput::from_host(
            1, n, k, g2, &last_m, &last_mask, &last_g, &last_w, &last_keep,
        )
        .map_err(cerr)?;
        let boot: Vec<f32> = self
            .net
            .forward(&x, &self.h)
            .map_err(cerr)?
            .values
            .to_vec1()
            .map_err(cerr)?;

        // GAE.
        let mut adv = vec![0.0f32; rows];
        let mut ret = vec![0.0f32; rows];
        for (b, &boot_v) in boot.iter().enumerate().take(n) {
            let mut gae = 0.0f32;
            for t in (0..t_len).rev() {
                let r = t * n + b;
                let next_v = if t + 1 < t_len { b_val[r + n] } else { boot_v };
                let nonterminal = 1.0 - b_done[r];
                let delta = b_rew[r] + c.gamma * next_v * nonterminal - b_val[r];
                gae = delta + c.gamma * c.gae_lambda * nonterminal * gae;
                adv[r] = gae;
                ret[r] = gae + b_val[r];
            }
        }

        // Optimise.
        let rollout_s = t0.elapsed().as_secs_f64();
        let lr = self.lr_now();
        let mut env_order: Vec<usize> = (0..n).collect();
        let mb = c.minibatches.clamp(1, n);
        let per_mb = n / mb;
        let (mut pl_sum, mut vl_sum, mut ent_sum, mut bc_sum, mut gn_sum, mut count) =
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0f64);
        let mut first_ratio_dev = None;
        for _epoch in 0..c.epochs {
            for i in (1..n).rev() {
                env_order.swap(i, rng.index(i + 1));
            }
            for k in 0..mb {
                let envs = &env_order[k * per_mb..(k + 1) * per_mb];
                let bsz = envs.len();
                let pick = |src: &[f32], width: usize| -> Vec<f32> {
                    let mut v = Vec::with_capacity(t_len * bsz * width);
                    for t in 0..t_len {
                        for &e in envs {
                            let r = t * n + e;
                            v.extend_from_slice(&src[r * width..(r + 1) * width]);
                        }
                    }
                    v
                };
                let pick_u = |src: &[u32]| -> Vec<u32> {
                    let mut v = Vec::with_capacity(t_len * bsz);
                    for t in 0..t_len {
                        for &e in envs {
                            v.push(src[t * n + e]);
                        }
                    }
                    v
                };
                let x = obs_rows.seq_input_of(envs, t_len, n).map_err(cerr)?;
                let idx = Tensor::new(
                    envs.iter().map(|&e| e as u32).collect::<Vec<_>>(),
                    &Device::Cpu,
                )
                .map_err(cerr)?;
                let h0 = h_start.index_select(&idx, 0).map_err(cerr)?;
                let (loss, parts) = self
                    .loss(
                        &x,
                        &h0,
                        bc,
                        &pick_u(&b_act),
                        &pick_u(&obs_rows.expert),
                        &pick(&b_logp, 1),
                        &pick(&b_val, 1),
                        &pick(&adv, 1),
                        &pick(&ret, 1),
                    )
                    .map_err(cerr)?;
                first_ratio_dev.get_or_insert(parts[4]);
                let gn = self.apply(&loss, lr).map_err(cerr)?;
                pl_sum += parts[0];
                vl_sum += parts[1];
                ent_sum += parts[2];
                bc_sum += parts[3];
                gn_sum += gn;
                count += 1.0;
            }
        }

        let steps_done = (t_len * n) as u64;
        self.state.update += 1;
        self.state.frames += steps_done;
        self.state.episodes += finished;
        let dt = t0.elapsed().as_secs_f64();
        self.state.elapsed_s += dt;
        self.state.recent = self
            .recent
            .iter()
            .map(|f| (f.success, f.spl, f.ret, f.steps))
            .collect();
        let k = self.recent.len().max(1) as f64;
        Ok(UpdateStats {
            update: self.state.update,
            frames: self.state.frames,
            phase: if bc { "imitation" } else { "ppo" },
            fps: steps_done as f64 / dt,
            episodes: self.state.episodes,
            success_rate: self.recent.iter().filter(|f| f.success).count() as f64 / k,
            spl: self.recent.iter().map(|f| f.spl).sum::<f64>() / k,
            mean_return: self.recent.iter().map(|f| f.ret as f64).sum::<f64>() / k,
            mean_steps: self.recent.iter().map(|f| f.steps as f64).sum::<f64>() / k,
            policy_loss: pl_sum / count,
            value_loss: vl_sum / count,
            entropy: ent_sum / count,
            bc_loss: bc_sum / count,
            grad_norm: gn_sum / count,
            first_ratio_dev: first_ratio_dev.unwrap_or(0.0),
            lr,
            elapsed_s: self.state.elapsed_s,
            rollout_s,
            optimise_s: dt - rollout_s,
        })
    }

    /// PPO (or imitation) loss of one minibatch; returns the loss and its parts
    /// (policy, value, entropy, imitation).
    #[allow(clippy::too_many_arguments)]
    fn loss(
        &self,
        x: &SeqInput,
        h0: &Tensor,
        bc: bool,
        act: &[u32],
        expert: &[u32],
        old_logp: &[f32],
        old_v: &[f32],
        adv: &[f32],
        ret: &[f32],
    ) -> CResult<(Tensor, [f64; 5])> {
        let c = &self.cfg;
        let dev = &Device::Cpu;
        let m = act.len();
        let out = self.net.forward(x, h0)?;
        let logp_all = candle_nn::ops::log_softmax(&out.logits, D::Minus1)?;
        let p_all = logp_all.exp()?;
        let entropy = (p_all * &logp_all)?.sum(D::Minus1)?.neg()?.mean_all()?;
        let ret_t = Tensor::from_slice(ret, m, dev)?;
        let old_v_t = Tensor::from_slice(old_v, m, dev)?;
        let v = &out.values;
        let vl_plain = (v - &ret_t)?.sqr()?;
        let a = Tensor::from_slice(act, (m, 1), dev)?;
        let ratio =
            (logp_all.gather(&a, 1)?.squeeze(1)? - Tensor::from_slice(old_logp, m, dev)?)?.exp()?;
        let ratio_dev = (&ratio - 1.0)?.abs()?.mean_all()?.to_scalar::<f32>()? as f64;
        // Cross-entropy to the teacher's labels (the warm-up's loss; `ppo_bc_coef` keeps it).
        let imitation_ce = || -> CResult<Tensor> {
            let e = Tensor::from_slice(expert, (m, 1), dev)?;
            logp_all.gather(&e, 1)?.squeeze(1)?.neg()?.mean_all()
        };
        let (policy_loss, value_loss, bc_loss) = if bc {
            let vl = (vl_plain.mean_all()? * 0.5)?;
            (Tensor::zeros((), DType::F32, dev)?, vl, imitation_ce()?)
        } else {
            let mean = adv.iter().sum::<f32>() / m as f32;
            let std = (adv.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / m as f32).sqrt();
            let advn: Vec<f32> = adv.iter().map(|v| (v - mean) / (std + 1e-8)).collect();
            let adv_t = Tensor::from_slice(&advn, m, dev)?;
            let s1 = (&ratio * &adv_t)?;
            let s2 = (ratio.clamp(1.0 - c.clip, 1.0 + c.clip)? * &adv_t)?;
            let pl = s1.minimum(&s2)?.mean_all()?.neg()?;
            let v_clipped = (&old_v_t + (v - &old_v_t)?.clamp(-c.value_clip, c.value_clip)?)?;
            let vl_clip = (v_clipped - &ret_t)?.sqr()?;
            let vl = (vl_plain.maximum(&vl_clip)?.mean_all()? * 0.5)?;
            let bc = if c.ppo_bc_coef > 0.0 {
                (imitation_ce()? * c.ppo_bc_coef as f64)?
            } else {
                Tensor::zeros((), DType::F32, dev)?
            };
            (pl, vl, bc)
        };
        let vf = if bc {
            c.bc_vf_coef.unwrap_or(c.vf_coef)
        } else {
            c.vf_coef
        };
        let loss = ((&policy_loss + (&value_loss * vf as f64)?)? + &bc_loss)?;
        let loss = (loss - (&entropy * c.ent_coef as f64)?)?;
        let parts = [
            policy_loss.to_scalar::<f32>()? as f64,
            value_loss.to_scalar::<f32>()? as f64,
            entropy.to_scalar::<f32>()? as f64,
            bc_loss.to_scalar::<f32>()? as f64,
            ratio_dev,
        ];
        Ok((loss, parts))
    }

    /// Backprop, global-norm clip, Adam step. Returns the gradient norm before clipping.
    fn apply(&mut self, loss: &Tensor, lr: f64) -> CResult<f64> {
        let norm = self.adam.step(
            &self.vars,
            loss,
            lr,
            self.cfg.max_grad_norm as f64,
            self.cfg.adam_eps,
        )?;
        self.state.adam_step = self.adam.step;
        Ok(norm)
    }

    /// Runs `chunks` rollouts of `rollout` steps in every environment with the teacher
    /// expert driving (no network involved) and returns the observations with the expert's
    /// labels, for [`super::probe`]. Continues the environments' episodes.
    pub fn collect_expert(&mut self, chunks: usize) -> Result<Vec<Rows>, String> {
        let (t_len, n) = (self.cfg.rollout, self.cfg.n_envs());
        let g2 = self.cfg.arch.globals_row_len();
        let mut out = Vec::with_capacity(chunks);
        for _ in 0..chunks {
            let mut rows = Rows::new(t_len * n, self.cfg.env.keypoints, g2);
            for t in 0..t_len {
                for (b, o) in self.obs.iter().enumerate() {
                    rows.set(t * n + b, o);
                }
                let actions: Vec<Action> = self.obs.iter().map(|o| o.expert).collect();
                self.obs = self.exchange(Some(&actions))?;
            }
            out.push(rows);
        }
        Ok(out)
    }

    /// Writes `policy.safetensors`, `adam.safetensors`, `train_state.json` and
    /// `train_config.json` into `dir` (each via a temporary file, so a kill mid-write leaves
    /// the previous checkpoint intact).
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), String> {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let tmp = |name: &str| -> PathBuf { dir.join(format!(".{name}.tmp")) };
        let commit = |name: &str| -> Result<(), String> {
            std::fs::rename(tmp(name), dir.join(name)).map_err(|e| format!("{name}: {e}"))
        };
        self.net.save(&tmp("policy.safetensors")).map_err(cerr)?;
        let mut moments = std::collections::HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            moments.insert(format!("m.{name}"), self.adam.m[i].clone());
            moments.insert(format!("v.{name}"), self.adam.v[i].clone());
        }
        candle_core::safetensors::save(&moments, tmp("adam.safetensors")).map_err(cerr)?;
        let write = |name: &str, text: String| -> Result<(), String> {
            std::fs::write(tmp(name), text).map_err(|e| format!("{name}: {e}"))
        };
        write(
            "train_state.json",
            serde_json::to_string_pretty(&self.state).map_err(|e| e.to_string())?,
        )?;
        write(
            "train_config.json",
            serde_json::to_string_pretty(&self.cfg).map_err(|e| e.to_string())?,
        )?;
        // State last: a resume reads train_state.json to decide that a checkpoint exists.
        commit("policy.safetensors")?;
        commit("adam.safetensors")?;
        commit("train_config.json")?;
        commit("train_state.json")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::UpdateStats;

    #[test]
    fn a_resumed_log_drops_the_rows_after_its_checkpoint() {
        let h = UpdateStats::CSV_HEADER;
        let text = format!("{h}\n1,1024,ppo\n2,2048,ppo\n3,3072,ppo\n");
        assert_eq!(
            UpdateStats::csv_up_to(&text, 2),
            format!("{h}\n1,1024,ppo\n2,2048,ppo\n")
        );
        assert_eq!(UpdateStats::csv_up_to(&text, 9), text);
    }
}
