//! After warm-up, a control step allocates nothing in code we own: camera (simulator
//! render), extractor and matching, goal template search, free-space estimate and scan
//! memory, policy, arrival check, command and motion wait, stats.
//!
//! A counting global allocator (`support::alloc`) counts allocations made on this test's
//! thread while armed.
//!
//! On the real path (the generated XFeat file and the shipped policy, run by tract) the
//! same holds outside tract's inference; tract's own allocations (the intermediate tensors
//! of each run) are counted apart, reported, and held to a fixed bound per step.

use core::time::Duration;
use runtime::clock::SimClock;
use runtime::control::{ControlLoop, LogisticArrival, LoopConfig, SelfArrival};
use runtime::msg::Frame;
use runtime::placeholder::{PatchExtractor, ScanServoPolicy, ScanSignal};
use runtime::policy::Policy;
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::{Scene, SimBackend, SimConfig};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use support::alloc::{count_allocs, count_split, AllocCounts, Counting};

mod support;

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The tests of this file run one at a time, so the whole-process count is this test's.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn control_steps_do_not_allocate_after_warm_up() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (w, h) = (160, 120);
    let scene = Scene::default_scene();
    let ep = sample_episodes_in_scene(&scene, 1, 3, 0).unwrap().remove(0);
    let sim = SimBackend::new(
        scene,
        SimConfig {
            width: w,
            height: h,
            noise: true,
            seed: 5,
            motion_duration: Duration::from_millis(20),
        },
    );
    sim.set_episode(&ep).unwrap();
    let clock: SimClock = sim.sim_clock().unwrap();
    let mut goal = Frame::new(w, h);
    sim.render_goal(&mut goal).unwrap();
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock,
        PatchExtractor::new(w, h),
        // A policy that reads the goal template, so the loop runs the template search too.
        ScanServoPolicy::new(ScanSignal::Template),
        // With the scan memory's gate on, so every step also estimates the free distance.
        LoopConfig {
            scan_gate: runtime::scan_memory::OpenGate {
                open_min_m: 1.0,
                stop_min_m: 0.3,
                extend_to: 8,
            },
            ..LoopConfig::default()
        },
        Arc::new(AtomicBool::new(false)),
    )
    .unwrap();
    assert!(lp.policy().uses_template());
    lp.begin_episode(&goal).unwrap();
    // The learned arrival rule is evaluated every step (p_min = 1 never fires: P < 1 here).
    let mut arrival = SelfArrival::Logistic(LogisticArrival {
        bias: 0.0,
        w_match: 1.0,
        w_cos: -1.0,
        match_scale: 48,
        p_min: 1.0,
    });
    for step in 0..20 {
        lp.step(step, &mut arrival).unwrap();
    }
    let mut moved = 0;
    let n = count_allocs(|| {
        for step in 20..1020 {
            let (outcome, _) = lp.step(step, &mut arrival).unwrap();
            moved += (outcome == runtime::control::StepOutcome::Moved) as u32;
        }
    });
    assert_eq!(moved, 1000, "every step must have moved the base");
    assert!(
        lp.last_step().ahead_m.is_finite(),
        "the free-space estimate ran"
    );
    assert_eq!(
        n, 0,
        "{n} heap allocations in 1000 control steps after warm-up"
    );
    // The counter works: an allocation while armed is seen.
    let seen = count_allocs(|| drop(std::hint::black_box(vec![1u8; 16])));
    assert_eq!(seen, 1);
}

/// Allocations tract's inference may make in one control step after warm-up: one XFeat
/// extract plus one policy step (its plan allocates each node's output tensor and the
/// `Arc` around it, reductions 6-8 each; tract 0.23 has no option to pool them). Measured
/// with tract 0.23.10 at 160x120: 367 per step (XFeat's nodes 286, the policy's 80), the
/// same every step; the whole process then made 367 (before the
/// extractor's input was filled in place and the policy's inputs stopped being cloned:
/// 383, 16 of them ours). The small margin is for a tract upgrade; growth beyond it is a
/// regression to look at.
const TRACT_ALLOCS_PER_STEP: u64 = 380;

#[test]
fn real_models_allocate_only_inside_tract() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    if let Err(e) = kprl::xfeat_files::ensure_xfeat(&kprl::xfeat_files::repo_root()) {
        if std::env::var("KPRL_REQUIRE_XFEAT").as_deref() == Ok("1") {
            panic!("KPRL_REQUIRE_XFEAT=1 but the XFeat files cannot be built: {e:#}");
        }
        eprintln!("SKIPPED: the XFeat files cannot be built here: {e:#}");
        return;
    }
    // The defaults a user runs: models.extractor = "xfeat", models.policy = "keypointrl".
    let mut cfg = runtime::config::Config::default();
    kprl::wiring::adopt_policy_observation(&mut cfg).unwrap();
    let extractor = kprl::wiring::build_extractor(&cfg).unwrap();
    let policy = kprl::wiring::build_policy(&cfg, extractor.global_dim()).unwrap();
    assert_eq!(extractor.name(), "xfeat");
    assert!(
        !kprl::wiring::is_placeholder(policy.name()),
        "{}",
        policy.name()
    );
    let (w, h) = extractor.input_size();
    let scene = Scene::default_scene();
    let eps = sample_episodes_in_scene(&scene, 4, 7, 0).unwrap();
    let sim = SimBackend::new(
        scene,
        SimConfig {
            width: w,
            height: h,
            noise: true,
            seed: 5,
            motion_duration: Duration::from_millis(20),
        },
    );
    sim.set_episode(&eps[0]).unwrap();
    let clock: SimClock = sim.sim_clock().unwrap();
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock,
        extractor,
        policy,
        LoopConfig::from_config(&cfg),
        Arc::new(AtomicBool::new(false)),
    )
    .unwrap();
    let mut goal = Frame::new(w, h);
    let mut next = 0;
    let mut begin = |lp: &mut ControlLoop<_, _, _, _, _>, next: &mut usize| {
        sim.set_episode(&eps[*next % eps.len()]).unwrap();
        *next += 1;
        sim.render_goal(&mut goal).unwrap();
        lp.begin_episode(&goal).unwrap();
    };
    begin(&mut lp, &mut next);
    let mut arrival = runtime::control::NeverArrive;
    let (warmup, steps) = (5u32, 60u32);
    let mut per_step: Vec<AllocCounts> = Vec::new();
    let mut in_episode = 0;
    let mut matched = 0;
    for i in 0..warmup + steps {
        // A new episode (outside the count) when the simulator ends one.
        if sim.episode_done() || in_episode == 200 {
            begin(&mut lp, &mut next);
            in_episode = 0;
        }
        let c = count_split(|| {
            lp.step(in_episode, &mut arrival).unwrap();
        });
        in_episode += 1;
        matched += (lp.last_step().n_match > 0) as u32;
        if i >= warmup {
            per_step.push(c);
        }
    }
    let max = |f: fn(&AllocCounts) -> u64| per_step.iter().map(f).max().unwrap();
    let min = |f: fn(&AllocCounts) -> u64| per_step.iter().map(f).min().unwrap();
    println!(
        "allocations per control step over {steps} steps, XFeat + shipped policy at {w}x{h}: \
         ours {}..={}, inside tract {}..={}, whole process {}..={}",
        min(|c| c.ours),
        max(|c| c.ours),
        min(|c| c.tract),
        max(|c| c.tract),
        min(|c| c.process),
        max(|c| c.process),
    );
    assert!(
        matched > 0,
        "no step matched the goal: is this the real path?"
    );
    assert_eq!(
        max(|c| c.ours),
        0,
        "allocations outside tract's inference: {per_step:?}"
    );
    assert!(
        max(|c| c.tract) <= TRACT_ALLOCS_PER_STEP,
        "tract allocated {} times in one step (bound {TRACT_ALLOCS_PER_STEP})",
        max(|c| c.tract)
    );
    assert_eq!(
        min(|c| c.tract),
        max(|c| c.tract),
        "tract's allocations vary from step to step: {per_step:?}"
    );
}
