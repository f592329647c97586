//! The PBVS baseline in the runtime's loop on the simulator: the pose conventions agree with
//! the renderer's (oracle correspondences give the true relative pose), after warm-up a PBVS
//! step allocates nothing in code we own (matches mode and oracle mode), the evaluation's
//! PBVS rows carry consistent tracking and overlap figures, and `kprl-eval pose-error`'s
//! measurement finds the oracle's pose exact and the noisy depth's worse.

use core::time::Duration;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use kprl::pbvs_harness::{build_pbvs, render_with_depth, PbvsSpec};
use runtime::control::{ArrivalCheck, ControlLoop, LoopConfig, NeverArrive, StepRecord};
use runtime::msg::Frame;
use runtime::placeholder::PatchExtractor;
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::{Episode, Pose, Scene, SimBackend, SimConfig};
use support::alloc::{count_allocs, Counting};

mod support;

#[global_allocator]
static GLOBAL: Counting = Counting;

const W: u32 = 160;
const H: u32 = 120;

struct StopNow;
impl ArrivalCheck for StopNow {
    fn arrived(&mut self, _: &StepRecord) -> bool {
        true
    }
}

fn sim_and_episodes(n: usize) -> (SimBackend, Vec<Episode>) {
    let scene = Scene::default_scene();
    let eps = sample_episodes_in_scene(&scene, n, 11, 0).unwrap();
    let sim = SimBackend::new(
        scene,
        SimConfig {
            width: W,
            height: H,
            noise: true,
            seed: 5,
            motion_duration: Duration::from_millis(20),
        },
    );
    (sim, eps)
}

#[test]
fn oracle_correspondences_give_the_true_relative_pose() {
    let (sim, eps) = sim_and_episodes(12);
    let spec = PbvsSpec {
        oracle_correspondences: true,
        depth_noise: 0.0,
        min_inliers: None,
        stop_inliers: None,
    };
    let (policy, handle, oracle) = build_pbvs(&spec, &sim);
    let oracle = oracle.unwrap();
    let clock = sim.sim_clock().unwrap();
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock,
        PatchExtractor::new(W, H),
        policy,
        LoopConfig::default(),
        Arc::new(AtomicBool::new(false)),
    )
    .unwrap();
    let n = (W * H) as usize;
    let (mut goal, mut depth) = (Frame::new(W, H), vec![0.0f32; n]);
    let mut checked = 0;
    for ep in &eps {
        sim.set_episode(ep).unwrap();
        render_with_depth(&sim, ep.goal, &mut goal, &mut depth).unwrap();
        // 0.8 m behind the goal camera, heading 12 deg to its left.
        let back = ep.goal.yaw + std::f64::consts::PI;
        let view = Pose::new(
            ep.goal.x + 0.8 * back.cos(),
            ep.goal.y + 0.8 * back.sin(),
            ep.goal.yaw + 12f64.to_radians(),
        );
        if sim.set_pose(view).is_err() {
            continue;
        }
        handle.set_goal_depth(&depth).unwrap();
        oracle.set_episode(&sim, ep.goal, &depth).unwrap();
        lp.begin_episode(&goal).unwrap();
        lp.step(0, &mut StopNow).unwrap();
        let s = handle.status();
        if s.usable < 20 {
            continue; // a wall between the two poses
        }
        let e = s.estimate.expect("a pose from oracle correspondences");
        // The goal camera is 0.8 m ahead after turning 12 deg right: right and ahead.
        let (sn, cs) = 12f64.to_radians().sin_cos();
        let (tx, tz) = (0.8 * sn, 0.8 * cs);
        assert!(
            (e.tx - tx).abs() < 0.03 && (e.tz - tz).abs() < 0.03,
            "episode {}: {e:?}, want tx {tx:.3} tz {tz:.3}",
            ep.id
        );
        assert!(
            (e.yaw - 12f64.to_radians()).abs() < 0.5f64.to_radians(),
            "episode {}: yaw {:.2} deg",
            ep.id,
            e.yaw.to_degrees()
        );
        checked += 1;
    }
    assert!(
        checked >= 4,
        "only {checked} episodes had the goal in sight"
    );
}

#[test]
fn pbvs_steps_do_not_allocate_after_warm_up() {
    for oracle_correspondences in [false, true] {
        let (sim, eps) = sim_and_episodes(1);
        let ep = &eps[0];
        sim.set_episode(ep).unwrap();
        let spec = PbvsSpec {
            oracle_correspondences,
            depth_noise: 0.0,
            min_inliers: None,
            stop_inliers: None,
        };
        let (policy, handle, oracle) = build_pbvs(&spec, &sim);
        let mut lp = ControlLoop::new(
            sim.camera(),
            sim.base(),
            sim.sim_clock().unwrap(),
            PatchExtractor::new(W, H),
            policy,
            LoopConfig::default(),
            Arc::new(AtomicBool::new(false)),
        )
        .unwrap();
        let (mut goal, mut depth) = (Frame::new(W, H), vec![0.0f32; (W * H) as usize]);
        render_with_depth(&sim, ep.goal, &mut goal, &mut depth).unwrap();
        handle.set_goal_depth(&depth).unwrap();
        if let Some(o) = &oracle {
            o.set_episode(&sim, ep.goal, &depth).unwrap();
        }
        lp.begin_episode(&goal).unwrap();
        for step in 0..20 {
            lp.step(step, &mut NeverArrive).unwrap();
        }
        let n = count_allocs(|| {
            for step in 20..320 {
                lp.step(step, &mut NeverArrive).unwrap();
            }
        });
        assert_eq!(
            n, 0,
            "{n} allocations in 300 PBVS steps (oracle correspondences: {oracle_correspondences})"
        );
        let t = handle.status().track;
        assert_eq!(t.steps, 320);
        assert_eq!(t.measured_steps + t.held_steps + t.search_steps, 320);
        if oracle_correspondences {
            assert!(t.measured_steps > 0, "{t:?}");
        }
    }
}

fn test_episodes(n: usize) -> Vec<Episode> {
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let set = sim_backend::EpisodeSet::load(&root.join("models/eval/test_episodes.json")).unwrap();
    set.episodes.into_iter().take(n).collect()
}

#[test]
fn evaluation_rows_of_pbvs_record_tracking_and_overlap() {
    use kprl::eval::{evaluate, markdown_table, Arrival, EvalSpec};
    let episodes = test_episodes(6);
    let cfg = runtime::config::Config::default();
    let reward = runtime::features::RewardConfig {
        w_match: 0.1,
        r_success: 10.0,
    };
    let mut results = Vec::new();
    for arrival in [Arrival::Oracle, Arrival::PoseEstimate] {
        let spec = EvalSpec {
            algorithm: "PBVS oracle corr".into(),
            extractor: "builtin:patch".into(),
            policy: "builtin:pbvs:corr=oracle".into(),
            arrival,
        };
        let r = evaluate(&spec, &cfg, &episodes, 2, reward).unwrap();
        assert_eq!(r.episodes.len(), episodes.len());
        for e in &r.episodes {
            let p = e.pbvs.expect("PBVS rows carry tracking");
            // The policy stepped once per loop step, arrival step included.
            assert_eq!(
                p.measured_steps + p.held_steps + p.search_steps,
                e.steps,
                "{e:?}"
            );
            assert!((0.0..=1.0).contains(&e.start_covisible), "{e:?}");
            assert!((0.0..=1.0).contains(&e.end_covisible), "{e:?}");
            if !e.stopped {
                assert_eq!(e.steps, cfg.control.max_steps as u32, "{e:?}");
            }
            if arrival == Arrival::Oracle && e.stopped {
                assert!(e.success, "{e:?}");
            }
            if e.start_covisible > 0.2 {
                // Goal in sight at the start: oracle correspondences lock on at step 0.
                assert_eq!(p.first_lock_step, Some(0), "{e:?}");
            }
        }
        assert!(
            r.episodes.iter().any(|e| e.success),
            "no episode of {} succeeded with oracle correspondences: {:?}",
            arrival.describe(),
            r.episodes
        );
        results.push(r);
    }
    let md = markdown_table(&results);
    assert!(
        md.contains("PBVS tracking") && md.contains("covisible (0.3, 1]"),
        "{md}"
    );
    assert!(
        md.contains("self-stop (PBVS estimate within 0.75 m and 15 deg, >= 40 inliers)"),
        "{md}"
    );
    // The pose-estimate arrival needs a PBVS policy.
    let wrong = EvalSpec {
        algorithm: "scan".into(),
        extractor: "builtin:patch".into(),
        policy: "builtin:scan-memory".into(),
        arrival: Arrival::PoseEstimate,
    };
    assert!(evaluate(&wrong, &cfg, &episodes[..1], 1, reward).is_err());
}

#[test]
fn pose_error_with_oracle_correspondences_is_small_and_grows_with_depth_noise() {
    use kprl::pbvs_pose_error::{pose_error, pose_error_markdown, PoseErrorSpec};
    let mut cfg = runtime::config::Config::default();
    cfg.models.extractor = "builtin:patch".into();
    let spec = PoseErrorSpec {
        distances: vec![1.0, 2.0],
        min_covisible: 0.1,
        depth_noise: vec![0.0, 0.2],
        seed: 1,
    };
    let cells = pose_error(&cfg, &test_episodes(16), &spec).unwrap();
    assert_eq!(cells.len(), 2 * 2 * 2);
    let cell = |d: f64, src: &str, s: f64| {
        cells
            .iter()
            .find(|c| c.distance_m == d && c.source == src && c.depth_noise == s)
            .unwrap()
    };
    for d in [1.0, 2.0] {
        let exact = cell(d, "oracle", 0.0);
        let noisy = cell(d, "oracle", 0.2);
        assert!(exact.pairs >= 4, "{exact:?}");
        assert_eq!(exact.pairs + exact.left_out, 16);
        assert_eq!(exact.pairs, cell(d, "matches", 0.0).pairs);
        assert!(exact.measured > 0.9, "{exact:?}");
        assert!(exact.median_position_m < 0.05, "{exact:?}");
        assert!(exact.median_yaw_deg < 1.0, "{exact:?}");
        assert!(
            noisy.median_position_m > exact.median_position_m,
            "{noisy:?} vs {exact:?}"
        );
    }
    let md = pose_error_markdown(&cells);
    assert_eq!(md.lines().count(), 2 + cells.len(), "{md}");
    assert!(pose_error(&cfg, &[], &spec).is_err());
    let bad = PoseErrorSpec {
        distances: vec![-1.0],
        ..spec
    };
    assert!(pose_error(&cfg, &test_episodes(1), &bad).is_err());
}
