//! After warm-up, a control step allocates nothing in code we own: camera (simulator
//! render), extractor and matching, goal template search, free-space estimate and scan
//! memory, policy, arrival check, command and motion wait, stats.
//!
//! A counting global allocator (`support::alloc`) counts allocations made on this test's
//! thread while armed.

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
use support::alloc::{count_allocs, Counting};

mod support;

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn control_steps_do_not_allocate_after_warm_up() {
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
