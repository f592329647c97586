//! Motion and collision of the simulated agent.

use runtime::Action;
use sim_backend::motion::{apply_motion, Pose};
use sim_backend::rng::Rng;
use sim_backend::scene::AGENT_RADIUS;
use sim_backend::{Scene, SimBackend, SimConfig, TEST_SCENE_SEEDS, TRAIN_SCENE_SEEDS};

fn centre_start(sim: &SimBackend) -> Pose {
    // Start of a sampled episode is a convenient navigable pose.
    let eps = sim_backend::episode::sample_episodes_in_scene(sim.scene(), 1, 3, 0).unwrap();
    eps[0].start
}

#[test]
fn random_walks_never_enter_obstacles_and_do_collide() {
    for (k, &seed) in [
        TRAIN_SCENE_SEEDS[0],
        TRAIN_SCENE_SEEDS[5],
        TEST_SCENE_SEEDS[3],
    ]
    .iter()
    .enumerate()
    {
        let sim = SimBackend::new(
            Scene::generate(seed),
            SimConfig {
                seed: k as u64,
                ..SimConfig::default()
            },
        );
        let scene = sim.scene().clone();
        sim.set_pose(centre_start(&sim)).unwrap();
        let mut rng = Rng::new(99 + k as u64);
        let mut collisions = 0;
        let mut travelled = 0.0;
        for step in 0..4000 {
            // Forward-heavy walk so the agent keeps hitting walls and furniture.
            let a = match rng.index(10) {
                0 | 1 => Action::TurnLeft,
                2 => Action::TurnRight,
                _ => Action::Forward,
            };
            let r = sim.step(a);
            let p = sim.pose();
            assert!(
                !scene.disk_collides(p.x as f32, p.y as f32, AGENT_RADIUS),
                "scene {seed} step {step}: agent at ({:.3}, {:.3}) overlaps an obstacle",
                p.x,
                p.y
            );
            assert!(
                r.distance_m <= 0.3,
                "a step never moves more than ~0.25 m + noise"
            );
            collisions += r.collided as u32;
            travelled += r.distance_m;
        }
        assert!(
            collisions > 20,
            "scene {seed}: a forward-heavy walk must collide, got {collisions}"
        );
        assert!(
            travelled > 50.0,
            "scene {seed}: the agent must get around ({travelled:.1} m)"
        );
        assert_eq!(sim.collision_count(), collisions);
    }
}

#[test]
fn noise_free_actions_are_exact_and_sliding_keeps_tangential_motion() {
    let scene = Scene::generate(TRAIN_SCENE_SEEDS[1]);
    let sim = SimBackend::new(
        scene.clone(),
        SimConfig {
            noise: false,
            ..SimConfig::default()
        },
    );
    let p0 = centre_start(&sim);
    sim.set_pose(p0).unwrap();
    sim.step(Action::TurnLeft);
    let p1 = sim.pose();
    assert!((p1.yaw - sim_backend::motion::wrap_angle(p0.yaw + 10f64.to_radians())).abs() < 1e-9);
    assert_eq!((p1.x, p1.y), (p0.x, p0.y));
    sim.step(Action::TurnRight);
    sim.step(Action::TurnRight);
    assert!(
        (sim.pose().yaw - sim_backend::motion::wrap_angle(p0.yaw - 10f64.to_radians())).abs()
            < 1e-9
    );

    // Walk east until blocked; then a diagonal move into the wall slides along it.
    let mut p = Pose::new(p0.x, p0.y, 0.0);
    let mut hit = None;
    for _ in 0..200 {
        let r = apply_motion(&scene, p, 0.25, 0.0, 0.0);
        if r.collided {
            hit = Some(r);
            break;
        }
        assert!((r.distance - 0.25).abs() < 1e-9);
        p = r.pose;
    }
    let hit = hit.expect("walking east must meet a wall");
    assert!(hit.distance < 0.25 - 1e-9, "collided motion is shortened");
    let against = hit.pose;
    // Push 45 degrees into the wall: the y component survives if the way north or south is free.
    let s = 0.25 / 2f64.sqrt();
    let up = apply_motion(&scene, against, s, s, 0.0);
    let down = apply_motion(&scene, against, s, -s, 0.0);
    assert!(up.collided && down.collided);
    assert!(
        (up.pose.y - against.y).abs() > 0.02 || (down.pose.y - against.y).abs() > 0.02,
        "sliding moves along the wall"
    );
    assert!((up.pose.x - against.x).abs() < 0.06, "but not through it");
}

#[test]
fn same_seed_same_noisy_trajectory() {
    let run = |seed: u64| {
        let sim = SimBackend::new(
            Scene::generate(TRAIN_SCENE_SEEDS[2]),
            SimConfig {
                seed,
                ..SimConfig::default()
            },
        );
        let ep = &sim_backend::episode::sample_episodes_in_scene(sim.scene(), 1, 11, 0).unwrap()[0];
        sim.set_episode(ep).unwrap();
        for a in [
            Action::Forward,
            Action::TurnLeft,
            Action::Forward,
            Action::Forward,
            Action::TurnRight,
        ] {
            sim.step(a);
        }
        sim.pose()
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}
