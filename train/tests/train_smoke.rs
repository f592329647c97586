//! Smoke version of training (CI): a few thousand frames of the real trainer — worker
//! threads, simulator, the runtime's matching, imitation warm-up then PPO — on the fast
//! placeholder extractor. Asserts the critic learns, runs are deterministic, checkpoints
//! resume, and the result exports to an ONNX policy the runtime runs.

use std::path::PathBuf;
use std::sync::Arc;

use runtime::features::RewardConfig;
use runtime::onnx_policy::OnnxPolicy;
use runtime::perception::Extractor;
use runtime::placeholder::PatchExtractor;
use runtime::policy_arch::{Fusion, PolicyArch};
use sim_backend::{Scene, TRAIN_SCENE_SEEDS};
use train::ppo::ExtractorFactory;
use train::{EnvConfig, RewardKind, Teacher, TrainConfig, Trainer};

fn factory() -> ExtractorFactory {
    Arc::new(|| Ok(Box::new(PatchExtractor::new(160, 120)) as Box<dyn Extractor + Send>))
}

fn config(frames: u64, bc_frames: u64) -> TrainConfig {
    let gdim = PatchExtractor::new(160, 120).global_dim();
    TrainConfig {
        arch: PolicyArch::new(gdim, Fusion::Paper),
        extractor_upsample: 1,
        // The placeholder extractor keeps at most the paper's 48.
        keypoints: runtime::features::PAPER_KEYPOINTS,
        colour_histogram: false,
        env: EnvConfig {
            reward: RewardKind::SelfSupervised,
            reward_cfg: RewardConfig {
                w_match: 0.1,
                r_success: 10.0,
            },
            max_steps: 200,
            match_rule: runtime::features::MatchRule::default(),
            keypoints: runtime::features::PAPER_KEYPOINTS,
            privileged_goal: false,
            template_input: false,
            memory_input: false,
            teacher: Teacher::Oracle,
            teacher_min_matches: runtime::placeholder::RATIO_SERVO_MIN_MATCHES,
            scan_gate: Default::default(),
            start_range_m: [1.5, 5.0],
        },
        seed: 3,
        frames,
        bc_frames,
        bc_mix_frames: None,
        workers: 2,
        envs_per_worker: 2,
        rollout: 64,
        epochs: 4,
        minibatches: 1,
        lr: 3e-3,
        lr_final: 3e-3,
        gamma: 0.99,
        gae_lambda: 0.95,
        clip: 0.2,
        value_clip: 0.2,
        vf_coef: 0.5,
        bc_vf_coef: None,
        ppo_bc_coef: 0.0,
        ent_coef: 0.01,
        init_from: None,
        max_grad_norm: 0.5,
        adam_eps: 1e-5,
    }
}

fn scenes() -> Vec<Arc<Scene>> {
    TRAIN_SCENE_SEEDS[..2]
        .iter()
        .map(|&s| Arc::new(Scene::generate(s)))
        .collect()
}

fn dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("train_smoke")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn imitation_then_ppo_learns_checkpoints_resume_and_export() {
    // 16 updates x 256 frames = 4096 frames: 12 of imitation, 4 of PPO.
    let cfg = config(4096, 3072);
    let mut t = Trainer::new(cfg.clone(), scenes(), factory(), None).unwrap();
    let mut stats = Vec::new();
    while !t.done() {
        stats.push(t.update().unwrap());
    }
    assert_eq!(t.state.frames, 4096);
    let bc: Vec<f64> = stats
        .iter()
        .filter(|s| s.phase == "imitation")
        .map(|s| s.bc_loss)
        .collect();
    let ppo: Vec<_> = stats.iter().filter(|s| s.phase == "ppo").collect();
    assert_eq!((bc.len(), ppo.len()), (12, 4));
    eprintln!("imitation loss per update: {bc:.3?}");
    let vl: Vec<f64> = stats.iter().map(|s| s.value_loss).collect();
    eprintln!("value loss per update: {vl:.4?}");
    // The critic must learn the returns: its loss falls several-fold from the first update.
    // (The imitation loss is only checked for sanity: within this budget it does not fall
    // measurably, as in full runs.)
    assert!(bc.iter().all(|l| l.is_finite() && *l > 0.0), "{bc:?}");
    let late = vl[vl.len() - 4..].iter().sum::<f64>() / 4.0;
    assert!(
        late < vl[0] / 3.0,
        "the critic did not learn: value loss {:.3} -> {late:.3}",
        vl[0]
    );
    for s in &ppo {
        assert!(s.policy_loss.is_finite() && s.value_loss.is_finite() && s.entropy > 0.0);
        assert!(s.grad_norm > 0.0);
    }
    // PPO's probability ratio starts at 1: the optimiser's sequence forward (from the
    // rollout's initial state, resets where episodes ended) reproduces the action
    // probabilities the rollout sampled with, step by step.
    let devs: Vec<f64> = stats.iter().map(|s| s.first_ratio_dev).collect();
    eprintln!("first-minibatch mean |ratio - 1| per update: {devs:?}");
    assert!(devs.iter().all(|d| *d < 1e-4), "{devs:?}");
    assert!(t.state.episodes > 0, "no episode finished in 4096 frames");

    // Checkpoint, resume: counters and weights come back, training continues.
    let d = dir("resume");
    t.save_checkpoint(&d).unwrap();
    let mut cfg2 = cfg.clone();
    cfg2.frames = 4096 + 256;
    let mut r = Trainer::new(cfg2, scenes(), factory(), Some(&d)).unwrap();
    assert_eq!(r.state.frames, 4096);
    assert_eq!(r.state.update, t.state.update);
    for ((n1, v1), (n2, v2)) in t.net.vars().iter().zip(r.net.vars()) {
        assert_eq!(*n1, n2);
        let a: Vec<f32> = v1.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = v2.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b, "{n1} not restored");
    }
    r.update().unwrap();
    assert_eq!(r.state.frames, 4096 + 256);

    // init_from: a new run (own counters, optimiser) that starts from the saved weights...
    let mut cfg3 = cfg.clone();
    (cfg3.frames, cfg3.bc_frames, cfg3.init_from) = (256, 0, Some(d.clone()));
    let f = Trainer::new(cfg3.clone(), scenes(), factory(), None).unwrap();
    assert_eq!((f.state.frames, f.state.update), (0, 0));
    for ((n1, v1), (_, v2)) in t.net.vars().iter().zip(f.net.vars()) {
        let a: Vec<f32> = v1.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = v2.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b, "{n1} not taken from init_from");
    }
    drop(f);
    // ...and only from a run of the same architecture.
    cfg3.arch = PolicyArch::new(cfg.arch.global_dim, Fusion::GlobalOnly);
    let err = Trainer::new(cfg3.clone(), scenes(), factory(), None)
        .err()
        .expect("a global-only run must not start from KeypointRL weights");
    assert!(
        err.contains("init_from") && err.contains("architecture"),
        "{err}"
    );
    cfg3.init_from = Some(d.join("missing"));
    cfg3.arch = cfg.arch;
    let err = Trainer::new(cfg3, scenes(), factory(), None)
        .err()
        .expect("no such folder");
    assert!(err.contains("train_config.json"), "{err}");

    // Export and run in the runtime.
    let st = d.join("policy.safetensors");
    let (f, q) = (d.join("p.onnx"), d.join("p_int8.onnx"));
    models::policy::export_policy_files(
        &cfg.arch,
        &st,
        &f,
        &q,
        "smoke",
        "train_smoke",
        &Default::default(),
    )
    .unwrap();
    let p = OnnxPolicy::load(&f, cfg.arch.global_dim).unwrap();
    assert_eq!(p.state_dim(), cfg.arch.state_dim());
    OnnxPolicy::load(&q, cfg.arch.global_dim).unwrap();
}

/// `bc_vf_coef = Some(0)`: the imitation warm-up trains on the expert's labels alone, so
/// the critic head gets no gradient and stays exactly as initialised; with the default (the
/// PPO weight) it moves.
#[test]
fn imitation_without_value_loss_leaves_the_critic_alone() {
    use runtime::policy_arch::names::CRITIC_W;
    let critic_after = |bc_vf_coef: Option<f32>| {
        let mut cfg = config(1024, 1024);
        cfg.bc_vf_coef = bc_vf_coef;
        let mut t = Trainer::new(cfg, scenes(), factory(), None).unwrap();
        let read = |t: &Trainer| -> Vec<f32> {
            let v = t
                .net
                .vars()
                .into_iter()
                .find(|(n, _)| *n == CRITIC_W)
                .unwrap()
                .1;
            v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
        };
        let before = read(&t);
        let mut bc_loss = Vec::new();
        while !t.done() {
            let s = t.update().unwrap();
            assert_eq!(s.phase, "imitation");
            bc_loss.push(s.bc_loss);
        }
        assert!(bc_loss.iter().all(|l| l.is_finite() && *l > 0.0));
        (before, read(&t))
    };
    let (before, after) = critic_after(Some(0.0));
    assert_eq!(before, after, "the critic moved without a value loss");
    let (before, after) = critic_after(None);
    assert_ne!(
        before, after,
        "the critic did not move with the default value loss"
    );
}

/// `template_input`: the environment appends the goal template row, the network trains on
/// it, and the export takes it as the `template` input the runtime feeds. A network and an
/// environment that disagree are refused.
#[test]
fn template_input_trains_and_exports() {
    for memory in [false, true] {
        let mut cfg = config(512, 256);
        cfg.arch = cfg.arch.with_template_input(true);
        let mismatched = Trainer::new(cfg.clone(), scenes(), factory(), None);
        let err = mismatched
            .err()
            .expect("a mismatched config must be refused");
        assert!(err.contains("template_input"), "{err}");
        cfg.env.template_input = true;
        if memory {
            cfg.arch = cfg.arch.with_memory_input(true);
            let err = Trainer::new(cfg.clone(), scenes(), factory(), None)
                .err()
                .expect("a network with the memory row and an env without it must be refused");
            assert!(err.contains("memory_input"), "{err}");
            cfg.env.memory_input = true;
            cfg.env.teacher = Teacher::ScanMemory;
            // The runtime's default scan rules, so the env estimates free space each view.
            cfg.env.scan_gate = runtime::control::LoopConfig::default().scan_gate;
        }
        let mut t = Trainer::new(cfg.clone(), scenes(), factory(), None).unwrap();
        while !t.done() {
            let s = t.update().unwrap();
            assert!(s.value_loss.is_finite() && s.grad_norm > 0.0, "{s:?}");
        }
        let d = dir(if memory {
            "template-memory"
        } else {
            "template"
        });
        t.save_checkpoint(&d).unwrap();
        let (f, q) = (d.join("p.onnx"), d.join("p_int8.onnx"));
        models::policy::export_policy_files(
            &cfg.arch,
            &d.join("policy.safetensors"),
            &f,
            &q,
            "smoke-template",
            "train_smoke",
            &Default::default(),
        )
        .unwrap();
        let p = OnnxPolicy::load(&f, cfg.arch.global_dim).unwrap();
        assert!(p.template_input());
        assert_eq!(p.memory_input(), memory);
    }
}

/// `ppo_bc_coef > 0` keeps the imitation loss in PPO updates (reported as bc_loss, a
/// cross-entropy of 3 actions weighted by the coefficient); by default PPO updates carry none.
#[test]
fn ppo_can_keep_the_imitation_loss() {
    let ppo_bc = |coef: f32| {
        let mut cfg = config(2048, 1024);
        cfg.ppo_bc_coef = coef;
        let mut t = Trainer::new(cfg, scenes(), factory(), None).unwrap();
        let mut out = Vec::new();
        while !t.done() {
            let s = t.update().unwrap();
            if s.phase == "ppo" {
                out.push(s.bc_loss);
            }
        }
        assert!(!out.is_empty());
        out
    };
    assert!(ppo_bc(0.0).iter().all(|&l| l == 0.0));
    // 0.5 x a cross-entropy between ~0.3 and ln 3.
    assert!(
        ppo_bc(0.5).iter().all(|&l| l > 0.1 && l < 0.56),
        "{:?}",
        ppo_bc(0.5)
    );
}

#[test]
fn training_is_deterministic_given_the_seed() {
    let run = || {
        let mut t = Trainer::new(config(512, 256), scenes(), factory(), None).unwrap();
        let mut s = Vec::new();
        while !t.done() {
            s.push(t.update().unwrap());
        }
        let w: Vec<f32> = t.net.vars()[0]
            .1
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        (
            s.iter()
                .map(|u| (u.bc_loss, u.policy_loss, u.episodes))
                .collect::<Vec<_>>(),
            w,
        )
    };
    let (a, wa) = run();
    let (b, wb) = run();
    assert_eq!(a, b);
    assert_eq!(wa, wb);
}

/// The imitation probe on expert rollouts: labels are the expert's (the recorded actions
/// drove the robot, so the label mix is the oracle's), a fresh network fits its training
/// rows well below the label prior, and the held-out report is consistent.
#[test]
fn imitation_probe_fits_expert_rollouts() {
    use train::probe::{imitation_probe, ProbeConfig};
    let cfg = config(4096, 0);
    let (n_envs, t_len) = (cfg.n_envs(), cfg.rollout);
    let mut t = Trainer::new(cfg.clone(), scenes(), factory(), None).unwrap();
    let mut data = t.collect_expert(4).unwrap();
    let val = data.split_off(3);
    assert_eq!(data.len(), 3);
    assert!(data.iter().all(|c| c.len() == n_envs * t_len));
    let pc = ProbeConfig {
        epochs: 12,
        lr: 3e-3,
        batch_envs: 2,
        max_grad_norm: 0.5,
        seed: 5,
    };
    let r = imitation_probe(&data, &val, n_envs, t_len, cfg.arch, &pc).unwrap();
    assert_eq!((r.train_rows, r.val_rows), (3 * 256, 256));
    assert!((r.prior.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    // The oracle both drives and turns: no action is (almost) absent from its labels.
    assert!(r.prior.iter().all(|&p| p > 0.05), "prior {:?}", r.prior);
    let first = &r.epochs[0];
    let last = r.epochs.last().unwrap();
    eprintln!(
        "probe: prior CE {:.3}, train CE {:.3} -> {:.3}, held-out CE {:.3} acc {:.3}",
        r.prior_val_ce, first.train_ce, last.train_ce, last.val_ce, last.val_acc
    );
    assert!(
        last.train_ce < first.train_ce - 0.2,
        "the network does not fit its training rows: {:.3} -> {:.3}",
        first.train_ce,
        last.train_ce
    );
    assert!((0.0..=1.0).contains(&last.val_acc) && last.val_ce.is_finite());
}

/// PPO alone, from scratch, learns the task when its input holds the goal pose (the
/// privileged row, not deployable) and the reward is Habitat's dense one. A learner check
/// that can fail: a sign error in GAE or the clipped objective, or a sequence batch out of
/// step with the rollout, keeps the success rate at the untrained policy's. On the full setup
/// (a recipe stage with `variant = "local-only"`, `privileged_goal = true`, `reward = "dense"`, `--seed 1`, XFeat, 8
/// environments) training success was 0.16 at 10k frames, 0.62 at 41k and 0.93 at 101k.
#[test]
fn ppo_alone_learns_the_task_when_the_goal_pose_is_in_its_input() {
    let mut cfg = config(FRAMES, 0);
    cfg.arch = PolicyArch::new(
        PatchExtractor::new(160, 120).global_dim(),
        Fusion::LocalOnly,
    );
    cfg.env.privileged_goal = true;
    cfg.env.reward = RewardKind::Dense;
    cfg.lr = 1e-3;
    cfg.lr_final = 1e-3;
    const FRAMES: u64 = 40_960;
    let mut t = Trainer::new(cfg, scenes(), factory(), None).unwrap();
    let mut stats = Vec::new();
    while !t.done() {
        stats.push(t.update().unwrap());
    }
    let first = stats.iter().find(|s| s.episodes >= 20).unwrap();
    let last = stats.last().unwrap();
    eprintln!(
        "privileged goal + dense reward: training success {:.2} at {} frames, {:.2} at {} ({} episodes)",
        first.success_rate, first.frames, last.success_rate, last.frames, last.episodes
    );
    assert!(
        last.success_rate >= 0.5 && last.success_rate >= first.success_rate + 0.2,
        "PPO did not learn: {:.2} -> {:.2}",
        first.success_rate,
        last.success_rate
    );
}
