//! The simulator as a robot backend: [`SimCamera`] (`runtime::hal::Camera`) and
//! [`SimDriveBase`] (`runtime::hal::DriveBase`) sharing one world, plus what an evaluator
//! needs (episodes, ground truth, the success oracle, SPL inputs).
//!
//! ```no_run
//! use sim_backend::{Scene, SimBackend, SimConfig};
//! use runtime::{Action, Camera, DriveBase, Frame, Instant};
//! let sim = SimBackend::new(Scene::default_scene(), SimConfig::default());
//! let (mut cam, mut base) = (sim.camera(), sim.base());
//! let mut frame = Frame::new(160, 120);
//! cam.capture(&mut frame).unwrap();
//! base.execute(Action::Forward).unwrap();
//! assert!(base.poll_motion(Instant::ZERO).unwrap().is_some()); // motion_duration 0
//! ```
//!
//! # Semantics
//! - `execute` applies the (noisy) motion to the world at once and records when it
//!   started on the backend clock; `poll_motion(now)` returns `Ok(None)` until
//!   `now >= start + motion_duration`, then the [`MotionReport`] once (duration zero
//!   completes at the first poll). After that, polls return `Ok(None)` until the next
//!   `execute`. Executing while a motion is still unreported is refused with
//!   `HalError::Protocol` (a real base cannot take two commands); `stop` cancels it.
//! - `capture` renders the current pose and stamps `t_capture` with the clock's `now()`
//!   and a sequence number that increases by one per capture.
//! - Hot-path calls (`capture`, `execute`, `poll_motion`, `stop`, `status`) do not
//!   allocate (the trajectory buffer is reserved for 2 x [`MAX_STEPS`] poses per episode).
//! - The world is an `Arc<Mutex<..>>`, so the camera may live on its own thread.

use crate::episode::{is_success, Episode, EpisodeOutcome, MAX_STEPS};
use crate::motion::{
    ans_to_relative, apply_motion, nominal_relative, wrap_angle, NoiseModel, Pose,
};
use crate::nav::DistanceField;
use crate::render::Renderer;
use crate::rng::{mix_seed, Rng};
use crate::scene::{Scene, AGENT_RADIUS};
use crate::SimError;
use core::time::Duration;
use runtime::clock::SimClock;
use runtime::hal::{Camera, Clock, DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Frame, Instant, MotionReport};
use std::sync::{Arc, Mutex, MutexGuard};

/// Simulator settings.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Rendered image size (default 160x120).
    pub width: u32,
    pub height: u32,
    /// Apply the Active Neural SLAM actuation noise (default true); false = exact
    /// 0.25 m / 10 deg actions (tests).
    pub noise: bool,
    /// Seed of the actuation noise. Each episode reseeds with (seed, episode id).
    pub seed: u64,
    /// Simulated time one action takes before `poll_motion` reports it (default 0).
    pub motion_duration: Duration,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            width: 160,
            height: 120,
            noise: true,
            seed: 0,
            motion_duration: Duration::ZERO,
        }
    }
}

struct EpisodeState {
    episode: Episode,
    field: DistanceField,
    /// The oracle expert has reached the goal area and is turning to the goal heading.
    oracle_aligning: bool,
}

struct Pending {
    started: Instant,
    report: MotionReport,
}

/// Mutable simulation state shared by the camera, the base and the backend handle.
struct World {
    pose: Pose,
    rng: Rng,
    noise: Option<NoiseModel>,
    episode: Option<EpisodeState>,
    pending: Option<Pending>,
    last_collided: bool,
    steps: u32,
    collisions: u32,
    path_length: f64,
    trajectory: Vec<Pose>,
    frame_seq: u64,
}

impl World {
    fn step(&mut self, scene: &Scene, action: Action) -> MotionReport {
        let (tx, ty, dyaw) = self.sample_motion(action);
        self.apply(scene, tx, ty, dyaw)
    }

    /// The noisy (or nominal) relative motion of `action`: (tx, ty, dyaw).
    fn sample_motion(&mut self, action: Action) -> (f64, f64, f64) {
        match &self.noise {
            Some(m) => ans_to_relative(m.sample(action, &mut self.rng)),
            None => nominal_relative(action),
        }
    }

    /// Moves by (tx, ty, dyaw) in the robot frame with collision, and does the bookkeeping.
    fn apply(&mut self, scene: &Scene, tx: f64, ty: f64, dyaw: f64) -> MotionReport {
        let r = apply_motion(scene, self.pose, tx, ty, dyaw);
        let yaw_rad = wrap_angle(r.pose.yaw - self.pose.yaw);
        self.pose = r.pose;
        self.steps += 1;
        self.collisions += r.collided as u32;
        self.path_length += r.distance;
        self.last_collided = r.collided;
        if self.trajectory.len() < self.trajectory.capacity() {
            self.trajectory.push(r.pose);
        }
        MotionReport {
            distance_m: r.distance,
            yaw_rad,
            collided: r.collided,
        }
    }
}

type SharedClock = Arc<dyn Clock + Send + Sync>;

/// The simulator: one scene, one agent; hands out camera and base handles. Clones share
/// the same world.
#[derive(Clone)]
pub struct SimBackend {
    scene: Arc<Scene>,
    world: Arc<Mutex<World>>,
    clock: SharedClock,
    sim_clock: Option<SimClock>,
    cfg: SimConfig,
    renderer: Arc<Renderer>,
}

fn lock(w: &Mutex<World>) -> MutexGuard<'_, World> {
    w.lock().unwrap_or_else(|e| e.into_inner())
}

impl SimBackend {
    /// A simulator on a fresh [`SimClock`] (get it with [`SimBackend::sim_clock`]). The agent
    /// starts at the first navigable cell facing +x, with no episode.
    pub fn new(scene: Scene, cfg: SimConfig) -> SimBackend {
        let clock = SimClock::new();
        let mut b = Self::with_clock(scene, cfg, Arc::new(clock.clone()));
        b.sim_clock = Some(clock);
        b
    }

    /// A simulator whose camera stamps and motion timing use `clock` (e.g. a
    /// `runtime::clock::MonotonicClock` for `kprl-run --backend sim`).
    pub fn with_clock(
        scene: Scene,
        cfg: SimConfig,
        clock: Arc<dyn Clock + Send + Sync>,
    ) -> SimBackend {
        Self::with_shared_scene_and_clock(Arc::new(scene), cfg, clock)
    }

    /// A simulator on a fresh [`SimClock`] over a scene shared with other simulators (the
    /// trainer runs many robots in the same scenes).
    pub fn from_shared_scene(scene: Arc<Scene>, cfg: SimConfig) -> SimBackend {
        let clock = SimClock::new();
        let mut b = Self::with_shared_scene_and_clock(scene, cfg, Arc::new(clock.clone()));
        b.sim_clock = Some(clock);
        b
    }

    fn with_shared_scene_and_clock(
        scene: Arc<Scene>,
        cfg: SimConfig,
        clock: Arc<dyn Clock + Send + Sync>,
    ) -> SimBackend {
        let start = scene
            .nav
            .navigable_cells()
            .next()
            .map(|(a, b)| crate::nav::NavGrid::centre_of(a, b))
            .unwrap_or((0.0, 0.0));
        let world = World {
            pose: Pose::new(start.0 as f64, start.1 as f64, 0.0),
            rng: Rng::new(cfg.seed),
            noise: cfg.noise.then(NoiseModel::active_neural_slam),
            episode: None,
            pending: None,
            last_collided: false,
            steps: 0,
            collisions: 0,
            path_length: 0.0,
            trajectory: Vec::with_capacity(2 * MAX_STEPS as usize + 1),
            frame_seq: 0,
        };
        SimBackend {
            renderer: Arc::new(Renderer::new(cfg.width, cfg.height)),
            scene,
            world: Arc::new(Mutex::new(world)),
            clock,
            sim_clock: None,
            cfg,
        }
    }

    /// A camera handle (any number may exist; they share the world).
    pub fn camera(&self) -> SimCamera {
        SimCamera {
            scene: self.scene.clone(),
            world: self.world.clone(),
            renderer: self.renderer.clone(),
            clock: self.clock.clone(),
        }
    }

    /// A drive-base handle.
    pub fn base(&self) -> SimDriveBase {
        SimDriveBase {
            scene: self.scene.clone(),
            world: self.world.clone(),
            clock: self.clock.clone(),
            motion_duration: self.cfg.motion_duration,
        }
    }

    /// The simulated clock, when built with [`SimBackend::new`].
    pub fn sim_clock(&self) -> Option<SimClock> {
        self.sim_clock.clone()
    }

    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Starts `episode`: places the agent at its start, computes the goal's geodesic
    /// field, resets counters and the trajectory, and reseeds the noise with
    /// (config seed, episode id) so each episode replays identically.
    pub fn set_episode(&self, episode: &Episode) -> Result<(), SimError> {
        if episode.scene_seed != self.scene.seed {
            return Err(SimError::SceneMismatch {
                episode: episode.scene_seed,
                scene: self.scene.seed,
            });
        }
        let s = episode.start;
        if self
            .scene
            .disk_collides(s.x as f32, s.y as f32, AGENT_RADIUS)
        {
            return Err(SimError::NotNavigable {
                x: s.x,
                y: s.y,
                scene: self.scene.seed,
            });
        }
        let g = episode.goal;
        let field =
            DistanceField::from_goal(&self.scene.nav, g.x as f32, g.y as f32, f32::INFINITY)
                .ok_or(SimError::NotNavigable {
                    x: g.x,
                    y: g.y,
                    scene: self.scene.seed,
                })?;
        if !field.at(s.x as f32, s.y as f32).is_finite() {
            return Err(SimError::Unreachable {
                x: g.x,
                y: g.y,
                scene: self.scene.seed,
            });
        }
        let mut w = lock(&self.world);
        w.pose = s;
        w.rng = Rng::new(mix_seed(self.cfg.seed, episode.id));
        w.pending = None;
        w.last_collided = false;
        w.steps = 0;
        w.collisions = 0;
        w.path_length = 0.0;
        w.trajectory.clear();
        w.trajectory.push(s);
        w.episode = Some(EpisodeState {
            episode: episode.clone(),
            field,
            oracle_aligning: false,
        });
        Ok(())
    }

    /// The current episode, if one is set.
    pub fn episode(&self) -> Option<Episode> {
        lock(&self.world)
            .episode
            .as_ref()
            .map(|e| e.episode.clone())
    }

    /// Moves the agent to `pose` (no episode bookkeeping beyond the trajectory). Refuses
    /// poses where the agent would overlap an obstacle.
    pub fn set_pose(&self, pose: Pose) -> Result<(), SimError> {
        if self
            .scene
            .disk_collides(pose.x as f32, pose.y as f32, AGENT_RADIUS)
        {
            return Err(SimError::NotNavigable {
                x: pose.x,
                y: pose.y,
                scene: self.scene.seed,
            });
        }
        lock(&self.world).pose = pose;
        Ok(())
    }

    /// Ground-truth pose.
    pub fn pose(&self) -> Pose {
        lock(&self.world).pose
    }

    /// Renders the goal view of the current episode into `out` (configured resolution).
    pub fn render_goal(&self, out: &mut Frame) -> Result<(), SimError> {
        let goal = lock(&self.world)
            .episode
            .as_ref()
            .map(|e| e.episode.goal)
            .ok_or(SimError::NoEpisode)?;
        self.render_at(goal, out)
    }

    /// Renders the view from any pose into `out` (configured resolution).
    pub fn render_at(&self, pose: Pose, out: &mut Frame) -> Result<(), SimError> {
        if self.renderer.render(&self.scene, pose, out) {
            Ok(())
        } else {
            let (want_w, want_h) = self.renderer.resolution();
            Err(SimError::FrameSize {
                want_w,
                want_h,
                got_w: out.width,
                got_h: out.height,
            })
        }
    }

    /// Executes one action immediately, bypassing the HAL timing (for training loops).
    pub fn step(&self, action: Action) -> MotionReport {
        lock(&self.world).step(&self.scene, action)
    }

    /// Executes `action` whose nominal part an external drive carried out (the `--via-can`
    /// path: simulated ODrive wheels behind the real CAN protocol code). `forward_m` and
    /// `yaw_rad` are the body motion the wheels produced. The actuation noise keeps its
    /// meaning — what the floor adds to a commanded motion — so the applied motion is
    /// `measured + (noise sample - nominal)` (just `measured` without noise). The noise
    /// stream is the same as [`SimBackend::step`]'s, so both paths see the same noise.
    pub fn step_measured(&self, action: Action, forward_m: f64, yaw_rad: f64) -> MotionReport {
        let mut w = lock(&self.world);
        let (sx, sy, syaw) = w.sample_motion(action);
        let (nx, ny, nyaw) = nominal_relative(action);
        w.apply(
            &self.scene,
            forward_m + sx - nx,
            sy - ny,
            wrap_angle(yaw_rad + syaw - nyaw),
        )
    }

    /// Geodesic distance from the agent to the goal (metres; infinity without an episode).
    pub fn geodesic_to_goal(&self) -> f64 {
        let w = lock(&self.world);
        match &w.episode {
            Some(e) => e.field.at(w.pose.x as f32, w.pose.y as f32) as f64,
            None => f64::INFINITY,
        }
    }

    /// The success oracle: geodesic < 1 m and |yaw - goal yaw| < 20 deg.
    pub fn is_success(&self) -> bool {
        let w = lock(&self.world);
        match &w.episode {
            Some(e) => is_success(
                e.field.at(w.pose.x as f32, w.pose.y as f32) as f64,
                w.pose.yaw,
                e.episode.goal.yaw,
            ),
            None => false,
        }
    }

    /// Summed distance actually travelled since the episode started.
    pub fn path_length(&self) -> f64 {
        lock(&self.world).path_length
    }

    /// Motions that were shortened by an obstacle since the episode started.
    pub fn collision_count(&self) -> u32 {
        lock(&self.world).collisions
    }

    /// Actions executed since the episode started.
    pub fn steps(&self) -> u32 {
        lock(&self.world).steps
    }

    /// True when the episode succeeded or used up [`MAX_STEPS`].
    pub fn episode_done(&self) -> bool {
        self.is_success() || self.steps() >= MAX_STEPS
    }

    /// Poses since the episode started (start first).
    pub fn trajectory(&self) -> Vec<Pose> {
        lock(&self.world).trajectory.clone()
    }

    /// The episode's outcome so far (success judged now).
    pub fn outcome(&self) -> Result<EpisodeOutcome, SimError> {
        let success = self.is_success();
        let final_geodesic = self.geodesic_to_goal();
        let w = lock(&self.world);
        let e = w.episode.as_ref().ok_or(SimError::NoEpisode)?;
        Ok(EpisodeOutcome {
            success,
            geodesic_start: e.episode.geodesic_m,
            path_length: w.path_length,
            final_geodesic,
            steps: w.steps,
            collisions: w.collisions,
        })
    }

    /// A shortest-path-following expert (knows the map): heads for the farthest point of
    /// the geodesic path within 0.6 m that it can reach in a straight line, walks when
    /// facing it, and once within 0.5 m of the goal turns
    /// to the goal heading (turn drift stays well inside the 1 m radius). For sanity checks and demonstrations; `None` without an episode.
    pub fn oracle_action(&self) -> Option<Action> {
        let mut w = lock(&self.world);
        let p = w.pose;
        let e = w.episode.as_mut()?;
        let d = e.field.at(p.x as f32, p.y as f32) as f64;
        let turn_to = |err: f64| {
            if err > 0.0 {
                Action::TurnLeft
            } else {
                Action::TurnRight
            }
        };
        // Hysteresis: turning drifts the agent a few cm, which must not flip it back to
        // path following.
        e.oracle_aligning = d < 0.5 || (e.oracle_aligning && d < 0.95);
        if e.oracle_aligning {
            return Some(turn_to(wrap_angle(e.episode.goal.yaw - p.yaw)));
        }
        let path = e.field.path_from(p.x as f32, p.y as f32);
        let (px, py) = (p.x as f32, p.y as f32);
        let clear = |tx: f32, ty: f32| {
            let len = (tx - px).hypot(ty - py);
            let n = (len / 0.04).ceil().max(1.0) as usize;
            (1..=n).all(|k| {
                let t = k as f32 / n as f32;
                !self
                    .scene
                    .disk_collides(px + (tx - px) * t, py + (ty - py) * t, AGENT_RADIUS)
            })
        };
        let mut target = *path.get(1).or(path.last())?;
        let mut acc = 0.0f32;
        for win in path.windows(2) {
            acc += (win[1].0 - win[0].0).hypot(win[1].1 - win[0].1);
            if acc > 0.6 {
                break;
            }
            if clear(win[1].0, win[1].1) {
                target = win[1];
            }
        }
        let want = (target.1 as f64 - p.y).atan2(target.0 as f64 - p.x);
        let err = wrap_angle(want - p.yaw);
        if err.abs() > 12f64.to_radians() {
            Some(turn_to(err))
        } else {
            Some(Action::Forward)
        }
    }
}

/// The simulated camera: renders the agent's current view.
pub struct SimCamera {
    scene: Arc<Scene>,
    world: Arc<Mutex<World>>,
    renderer: Arc<Renderer>,
    clock: SharedClock,
}

impl SimCamera {
    /// Renders RGB and z-depth (metres, `width*height`, row-major) of the current view.
    pub fn capture_with_depth(
        &mut self,
        out: &mut Frame,
        depth: &mut [f32],
    ) -> Result<(), HalError> {
        let (pose, seq) = self.begin(out)?;
        if !self
            .renderer
            .render_with_depth(&self.scene, pose, out, depth)
        {
            return Err(HalError::Protocol("depth buffer size is not width*height"));
        }
        out.t_capture = self.clock.now();
        out.seq = seq;
        Ok(())
    }

    fn begin(&self, out: &Frame) -> Result<(Pose, u64), HalError> {
        let (w, h) = self.renderer.resolution();
        if out.width != w || out.height != h || out.rgb.len() != (w * h * 3) as usize {
            return Err(HalError::FrameSize {
                expected_w: w,
                expected_h: h,
                got_w: out.width,
                got_h: out.height,
            });
        }
        let mut world = lock(&self.world);
        world.frame_seq += 1;
        Ok((world.pose, world.frame_seq))
    }
}

impl Camera for SimCamera {
    fn resolution(&self) -> (u32, u32) {
        self.renderer.resolution()
    }

    fn capture(&mut self, out: &mut Frame) -> Result<(), HalError> {
        let (pose, seq) = self.begin(out)?;
        self.renderer.render(&self.scene, pose, out);
        out.t_capture = self.clock.now();
        out.seq = seq;
        Ok(())
    }
}

/// The simulated drive base: executes actions with the actuation noise and collisions.
pub struct SimDriveBase {
    scene: Arc<Scene>,
    world: Arc<Mutex<World>>,
    clock: SharedClock,
    motion_duration: Duration,
}

impl DriveBase for SimDriveBase {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        let started = self.clock.now();
        let mut w = lock(&self.world);
        if w.pending.is_some() {
            return Err(HalError::Protocol(
                "execute while the previous motion is still running",
            ));
        }
        let report = w.step(&self.scene, action);
        w.pending = Some(Pending { started, report });
        Ok(())
    }

    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        let mut w = lock(&self.world);
        match &w.pending {
            Some(p) if now.saturating_since(p.started) >= self.motion_duration => {
                let r = p.report;
                w.pending = None;
                Ok(Some(r))
            }
            _ => Ok(None),
        }
    }

    fn stop(&mut self) -> Result<(), HalError> {
        lock(&self.world).pending = None;
        Ok(())
    }

    fn status(&mut self) -> BaseStatus {
        let w = lock(&self.world);
        BaseStatus {
            healthy: true,
            moving: w.pending.is_some(),
            collided: w.last_collided,
            error_bits: 0,
        }
    }

    fn motion_timeout(&self) -> Duration {
        self.motion_duration + Duration::from_secs(5)
    }
}
