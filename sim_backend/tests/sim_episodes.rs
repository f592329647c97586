//! Episode sampling, files, success and SPL.

use runtime::Action;
use sim_backend::episode::{
    sample_episodes, sample_episodes_in_scene, summarize, Episode, EpisodeSet, MAX_STEPS,
    START_MAX_M, START_MIN_M,
};
use sim_backend::motion::{wrap_angle, Pose};
use sim_backend::nav::DistanceField;
use sim_backend::scene::{Split, AGENT_RADIUS};
use sim_backend::{Scene, SimBackend, SimConfig, SimError, TEST_SCENE_SEEDS, TRAIN_SCENE_SEEDS};

fn check_episode(scene: &Scene, e: &Episode) {
    assert!(
        !scene.disk_collides(e.start.x as f32, e.start.y as f32, AGENT_RADIUS),
        "start navigable"
    );
    assert!(
        !scene.disk_collides(e.goal.x as f32, e.goal.y as f32, AGENT_RADIUS),
        "goal navigable"
    );
    let f = DistanceField::from_goal(&scene.nav, e.goal.x as f32, e.goal.y as f32, f32::INFINITY)
        .expect("goal on nav grid");
    let d = f.at(e.start.x as f32, e.start.y as f32) as f64;
    assert!(d.is_finite(), "start reachable");
    assert!(
        (d - e.geodesic_m).abs() < 1e-4,
        "stored geodesic {} vs {}",
        e.geodesic_m,
        d
    );
    assert!((START_MIN_M..=START_MAX_M).contains(&d), "geodesic {d}");
    let ang = wrap_angle(e.start.yaw - e.goal.yaw).abs().to_degrees();
    assert!(
        (30.0 - 1e-6..=90.0 + 1e-6).contains(&ang),
        "heading offset {ang}"
    );
    let path = f.path_from(e.start.x as f32, e.start.y as f32);
    assert!(path.len() >= 3, "a path exists");
    let len: f32 = path
        .windows(2)
        .map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1))
        .sum();
    assert!(
        len as f64 >= d * 0.9 - 0.1,
        "descent path length {len} vs geodesic {d}"
    );
}

#[test]
fn sampled_episodes_meet_the_paper_ranges() {
    for &seed in TRAIN_SCENE_SEEDS
        .iter()
        .chain(TEST_SCENE_SEEDS.iter().take(4))
    {
        let scene = Scene::generate(seed);
        let eps = sample_episodes_in_scene(&scene, 25, 1, 0).unwrap();
        assert_eq!(eps.len(), 25);
        for e in &eps {
            assert_eq!(e.scene_seed, seed);
            check_episode(&scene, e);
        }
        // not all the same episode
        assert!(eps.windows(2).any(|w| w[0].start != w[1].start));
    }
    let d = Scene::default_scene();
    for e in &sample_episodes_in_scene(&d, 10, 2, 0).unwrap() {
        check_episode(&d, e);
    }
}

#[test]
fn episode_sets_round_trip_and_bad_files_are_named() {
    let set = sample_episodes(Split::Test, 30, 4).unwrap();
    assert_eq!(set.episodes.len(), 30);
    assert_eq!(set.max_steps, MAX_STEPS);
    let scenes: std::collections::BTreeSet<u64> =
        set.episodes.iter().map(|e| e.scene_seed).collect();
    assert_eq!(scenes.len(), 24, "round-robin over all 24 test scenes");
    assert!(scenes.iter().all(|s| TEST_SCENE_SEEDS.contains(s)));
    let dir = std::env::temp_dir().join(format!("kprl-sim-ep-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("set.json");
    set.save(&p).unwrap();
    assert_eq!(EpisodeSet::load(&p).unwrap(), set);
    // Same seed, same set.
    assert_eq!(sample_episodes(Split::Test, 30, 4).unwrap(), set);

    let bad = dir.join("bad.json");
    std::fs::write(&bad, "{\"version\": 1, \"episodes\": 3}").unwrap();
    let e = EpisodeSet::load(&bad).unwrap_err();
    assert!(matches!(e, SimError::Json { .. }));
    assert!(e.to_string().contains("bad.json"), "{e}");
    let missing = EpisodeSet::load(&dir.join("nope.json")).unwrap_err();
    assert!(matches!(missing, SimError::Io { .. }) && missing.to_string().contains("nope.json"));
    assert!(matches!(
        set.get(99),
        Err(SimError::EpisodeIndex { index: 99, len: 30 })
    ));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn success_and_spl_on_hand_made_trajectories() {
    // Noise-free agent in an open spot: goal 2 m straight ahead, facing the same way.
    let scene = Scene::generate(TRAIN_SCENE_SEEDS[3]);
    let sim = SimBackend::new(
        scene.clone(),
        SimConfig {
            noise: false,
            ..SimConfig::default()
        },
    );
    // find a navigable point with 2.5 m of clear floor to the east
    let (x, y) = scene
        .nav
        .navigable_cells()
        .map(|(a, b)| sim_backend::nav::NavGrid::centre_of(a, b))
        .find(|&(x, y)| {
            (0..=26).all(|k| !scene.disk_collides(x + k as f32 * 0.1, y, AGENT_RADIUS + 0.05))
        })
        .expect("an open 2.6 m corridor of floor");
    let goal = Pose::new(x as f64 + 2.0, y as f64, 0.0);
    let ep = Episode {
        id: 0,
        scene_seed: scene.seed,
        start: Pose::new(x as f64, y as f64, 0.0),
        goal,
        geodesic_m: 2.0,
    };
    sim.set_episode(&ep).unwrap();
    assert!(!sim.is_success());
    assert!((sim.geodesic_to_goal() - 2.0).abs() < 0.06);
    // Four forward steps: 1.0 m from the goal -> not yet (< 1 m required).
    for _ in 0..4 {
        sim.step(Action::Forward);
    }
    assert!((sim.geodesic_to_goal() - 1.0).abs() < 0.06);
    // Five: 0.75 m, facing the goal heading -> success, SPL = 2.0 / max(1.25, 2.0) = 1.
    sim.step(Action::Forward);
    assert!(sim.is_success());
    let o = sim.outcome().unwrap();
    assert!((o.path_length - 1.25).abs() < 1e-9);
    assert_eq!(o.spl(), 1.0);
    // Turn 30 degrees away: no longer success (yaw 30 > 20).
    for _ in 0..3 {
        sim.step(Action::TurnLeft);
    }
    assert!(!sim.is_success());

    // A detour: back and forth before arriving -> SPL = l / p.
    sim.set_episode(&ep).unwrap();
    for a in [Action::Forward, Action::Forward] {
        sim.step(a);
    }
    for _ in 0..18 {
        sim.step(Action::TurnLeft);
    }
    sim.step(Action::Forward);
    sim.step(Action::Forward);
    for _ in 0..18 {
        sim.step(Action::TurnLeft);
    }
    for _ in 0..5 {
        sim.step(Action::Forward);
    }
    assert!(sim.is_success());
    let o = sim.outcome().unwrap();
    assert!(
        (o.path_length - 2.25).abs() < 1e-9,
        "path {}",
        o.path_length
    );
    let l = ep.geodesic_m;
    assert!((o.spl() - l / 2.25).abs() < 1e-9);
    let failed = sim_backend::EpisodeOutcome {
        success: false,
        ..o
    };
    let m = summarize(&[o, failed]);
    assert!((m.success_rate - 0.5).abs() < 1e-12);
    assert!((m.spl - l / 2.25 / 2.0).abs() < 1e-9);
}

#[test]
fn map_aware_expert_solves_most_test_episodes_under_noise() {
    // End-to-end sanity of noise + collisions + geodesics + success: a shortest-path
    // follower must succeed nearly always within MAX_STEPS.
    let set = sample_episodes(Split::Test, 48, 9).unwrap();
    let mut outcomes = Vec::new();
    let mut sim: Option<SimBackend> = None;
    for ep in &set.episodes {
        if sim.as_ref().is_none_or(|s| s.scene().seed != ep.scene_seed) {
            sim = Some(SimBackend::new(
                Scene::generate(ep.scene_seed),
                SimConfig::default(),
            ));
        }
        let s = sim.as_ref().unwrap();
        s.set_episode(ep).unwrap();
        while !s.episode_done() {
            s.step(s.oracle_action().unwrap());
        }
        outcomes.push(s.outcome().unwrap());
    }
    let m = summarize(&outcomes);
    assert!(
        m.success_rate >= 0.9,
        "expert success rate {}",
        m.success_rate
    );
    assert!(m.spl >= 0.7, "expert SPL {}", m.spl);
    assert!(m.spl <= m.success_rate);
}

#[test]
fn set_episode_rejects_wrong_scene_and_bad_start() {
    let scene = Scene::generate(TRAIN_SCENE_SEEDS[0]);
    let sim = SimBackend::new(scene.clone(), SimConfig::default());
    let mut ep = sample_episodes_in_scene(&scene, 1, 0, 0).unwrap().remove(0);
    ep.scene_seed = 12345;
    assert!(matches!(
        sim.set_episode(&ep),
        Err(SimError::SceneMismatch { .. })
    ));
    ep.scene_seed = scene.seed;
    ep.start = Pose::new(0.05, 0.05, 0.0); // inside the outer wall
    assert!(matches!(
        sim.set_episode(&ep),
        Err(SimError::NotNavigable { .. })
    ));
    assert!(matches!(sim.outcome(), Err(SimError::NoEpisode)));
}

/// The committed validation set (`models/eval/val_episodes.json`, where scan rules are
/// picked) is exactly what `kprl-sim episodes --split val --count 160 --seed 11` writes, and
/// lies on the val scenes only: none of them a training or test scene.
#[test]
fn committed_val_set_is_the_samplers_and_off_the_train_and_test_scenes() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/eval/val_episodes.json");
    let committed = EpisodeSet::load(&path).unwrap();
    assert_eq!(committed, sample_episodes(Split::Val, 160, 11).unwrap());
    let scenes: std::collections::BTreeSet<u64> =
        committed.episodes.iter().map(|e| e.scene_seed).collect();
    assert_eq!(scenes.len(), sim_backend::VAL_SCENE_SEEDS.len());
    for s in scenes {
        assert!(sim_backend::VAL_SCENE_SEEDS.contains(&s));
        assert!(!TEST_SCENE_SEEDS.contains(&s) && !TRAIN_SCENE_SEEDS.contains(&s));
    }
}
