//! The simulator through the HAL traits, as the control loop uses it.

use core::time::Duration;
use runtime::hal::{Camera, Clock, DriveBase, HalError};
use runtime::msg::{Action, Frame, Instant};
use sim_backend::episode::sample_episodes_in_scene;
use sim_backend::{Scene, SimBackend, SimConfig};

#[test]
fn zero_duration_motion_completes_at_first_poll() {
    let sim = SimBackend::new(Scene::default_scene(), SimConfig::default());
    let ep = sample_episodes_in_scene(sim.scene(), 1, 0, 0)
        .unwrap()
        .remove(0);
    sim.set_episode(&ep).unwrap();
    let mut base = sim.base();
    let before = sim.pose();
    base.execute(Action::Forward).unwrap();
    assert!(base.status().moving);
    let r = base
        .poll_motion(Instant::ZERO)
        .unwrap()
        .expect("duration 0: done at first poll");
    assert!(r.distance_m > 0.0 || r.collided);
    assert!(!base.status().moving);
    assert_eq!(
        base.poll_motion(Instant::ZERO).unwrap(),
        None,
        "reported once"
    );
    assert_ne!(sim.pose(), before);
    assert_eq!(sim.steps(), 1);
    assert!((sim.path_length() - r.distance_m).abs() < 1e-12);
}

#[test]
fn motion_takes_simulated_time_and_refuses_overlap() {
    let cfg = SimConfig {
        motion_duration: Duration::from_millis(300),
        ..SimConfig::default()
    };
    let sim = SimBackend::new(Scene::default_scene(), cfg);
    let clock = sim.sim_clock().unwrap();
    let mut base = sim.base();
    base.execute(Action::TurnLeft).unwrap();
    assert_eq!(base.poll_motion(clock.now()).unwrap(), None);
    assert_eq!(
        base.execute(Action::Forward),
        Err(HalError::Protocol(
            "execute while the previous motion is still running"
        ))
    );
    clock.advance(Duration::from_millis(299));
    assert_eq!(base.poll_motion(clock.now()).unwrap(), None);
    clock.advance(Duration::from_millis(1));
    let r = base
        .poll_motion(clock.now())
        .unwrap()
        .expect("done after 300 ms");
    assert!(
        r.yaw_rad > 5f64.to_radians(),
        "left turn turns left: {}",
        r.yaw_rad
    );
    // stop cancels a running motion
    base.execute(Action::TurnRight).unwrap();
    base.stop().unwrap();
    assert!(!base.status().moving);
    base.execute(Action::TurnRight).unwrap();
    assert!(base.status().healthy);
}

#[test]
fn camera_stamps_frames_and_checks_size_and_goal_differs_from_start() {
    let sim = SimBackend::new(
        Scene::default_scene(),
        SimConfig {
            width: 128,
            height: 96,
            ..SimConfig::default()
        },
    );
    let clock = sim.sim_clock().unwrap();
    let ep = sample_episodes_in_scene(sim.scene(), 1, 5, 0)
        .unwrap()
        .remove(0);
    sim.set_episode(&ep).unwrap();
    let mut cam = sim.camera();
    assert_eq!(cam.resolution(), (128, 96));
    let mut f = Frame::new(128, 96);
    clock.advance(Duration::from_millis(42));
    cam.capture(&mut f).unwrap();
    assert_eq!(f.t_capture, Instant::from_nanos(42_000_000));
    assert_eq!(f.seq, 1);
    let first = f.rgb.clone();
    cam.capture(&mut f).unwrap();
    assert_eq!(f.seq, 2);
    assert_eq!(f.rgb, first, "same pose, same image");
    let mut goal = Frame::new(128, 96);
    sim.render_goal(&mut goal).unwrap();
    assert_ne!(
        goal.rgb, first,
        "start faces 30-90 deg away from the goal view"
    );
    let mut wrong = Frame::new(64, 64);
    assert!(matches!(
        cam.capture(&mut wrong),
        Err(HalError::FrameSize {
            expected_w: 128,
            expected_h: 96,
            ..
        })
    ));
    assert!(sim.render_goal(&mut wrong).is_err());
    let mut depth = vec![0.0f32; 128 * 96];
    cam.capture_with_depth(&mut f, &mut depth).unwrap();
    assert_eq!(f.rgb, first);
    assert!(depth.iter().all(|d| d.is_finite() && *d > 0.0));
}

#[test]
fn camera_and_base_are_send_for_a_capture_thread() {
    fn is_send<T: Send>() {}
    is_send::<sim_backend::SimCamera>();
    is_send::<sim_backend::SimDriveBase>();
}
