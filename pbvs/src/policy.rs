//! The PBVS policy: relative pose of the goal camera from the loop's matches and the goal
//! view's depth, then a discrete controller.
//!
//! Per step:
//! 1. Correspondences: every match of [`PolicyInput::matches`] gives a goal keypoint
//!    (back-projected with the goal depth image to a 3-D point in the goal camera frame) and
//!    the current keypoint (a 2-D point). With a [`CorrespondenceSource`] (the evaluation's
//!    oracle) those come from the renderer's geometry instead.
//! 2. Pose: [`Ransac`] over the planar 2-D/3-D problem ([`crate::geometry`]). At least
//!    `min_matches` usable correspondences and `ransac.min_inliers` inliers make a
//!    *measurement*.
//! 3. Memory: without a measurement, the last estimate is dead-reckoned through the commanded
//!    actions' nominal motion (0.25 m, 10 deg) for up to `hold_steps` steps.
//! 4. Control (with an estimate): farther than `goal_radius_m` from the goal position, turn
//!    toward it until its bearing is within `bearing_tol_deg`, else drive forward; within
//!    `goal_radius_m`, turn toward the goal heading until within `heading_tol_deg`, then take
//!    the action whose nominal motion lowers the estimated error most.
//! 5. Search (no estimate): rotate in place (left), the stated search behaviour.
//!
//! The goal depth comes through [`PbvsHandle::set_goal_depth`] before each episode (the
//! simulator's depth render of the goal view; on a robot, the depth channel of an RGB-D goal
//! photo). [`PbvsHandle::status`] tells the harness what the policy believes, e.g. whether the
//! estimate lies in the stop region (self-decided stopping) and how the episode was tracked.
//! After construction `step` allocates nothing: the correspondence and RANSAC buffers are
//! fixed-size and the goal depth buffer is sized once.

use std::sync::{Arc, Mutex, MutexGuard};

use runtime::config::ActionSelection;
use runtime::features::MatchSet;
use runtime::msg::Action;
use runtime::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};

use crate::geometry::{
    wrap_angle, Correspondence, Estimate, Intrinsics, PlanarPose, Ransac, RansacConfig,
    MAX_CORRESPONDENCES,
};

/// A goal-view pixel and the current-view pixel showing the same point (continuous pixel
/// coordinates: pixel column `i` spans `[i, i + 1)`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PixelPair {
    pub goal: [f32; 2],
    pub obs: [f32; 2],
}

/// Correspondences from somewhere other than the matcher (the evaluation's oracle, from the
/// renderer's geometry). Called once per step; must not allocate.
pub trait CorrespondenceSource: Send {
    /// Fills `out` from the front; returns how many were written.
    fn fill(&mut self, out: &mut [PixelPair]) -> usize;
}

/// Settings of [`PbvsPolicy`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PbvsConfig {
    /// Image size of the keypoints (the extractor's input) and of the goal depth image.
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    /// Inlier threshold of the pose RANSAC, pixels.
    pub inlier_px: f64,
    pub ransac: RansacConfig,
    /// Fewer usable correspondences than this: no measurement this step.
    pub min_matches: usize,
    /// Steps an estimate is dead-reckoned without a new measurement before searching.
    pub hold_steps: u32,
    /// The controller drives to within this distance of the goal position, metres.
    pub goal_radius_m: f64,
    pub bearing_tol_deg: f64,
    pub heading_tol_deg: f64,
    /// Self-decided stopping: the estimate within this distance and yaw of the goal.
    pub stop_radius_m: f64,
    pub stop_yaw_deg: f64,
    /// Self-decided stopping also needs this many RANSAC inliers in this step's pose: the
    /// matcher's wrong matches can agree on a small consensus anywhere, and a stop cannot
    /// be undone.
    pub stop_min_inliers: usize,
    /// Goal depths outside this range are unusable (no return, or implausible).
    pub min_depth_m: f32,
    pub max_depth_m: f32,
    /// The motion dead reckoning assumes per action, indexed by [`Action::index`]: (metres
    /// forward, metres left, radians counter-clockwise), the translation in the pre-move
    /// frame, then the turn. Default: the nominal 0.25 m and 10 deg; a robot uses its
    /// calibrated odometry.
    pub odometry: [[f64; 3]; Action::COUNT],
}

impl PbvsConfig {
    /// Default [`PbvsConfig::stop_radius_m`]: inside the task's 1 m success radius.
    pub const DEFAULT_STOP_RADIUS_M: f64 = 0.75;
    /// Default [`PbvsConfig::stop_min_inliers`], chosen on the first 60 val episodes with the
    /// default matcher (K = 256, cosine 0.82): self-stop SR 0.033 / 0.100 / 0.267 / 0.350 /
    /// 0.350 / 0.300 / 0.167 at 5 / 10 / 20 / 40 / 60 / 80 / 120, SPL 0.200 at 40 and 0.186
    /// at 60 (`kprl-eval --episodes models/eval/val_episodes.json --limit 60 --arrival
    /// self-stop --algo "PBVS s40=builtin:pbvs:stop_inliers=40"`, one row per value).
    pub const DEFAULT_STOP_MIN_INLIERS: usize = 40;
    /// Default [`PbvsConfig::stop_yaw_deg`]: inside the task's 20 deg.
    pub const DEFAULT_STOP_YAW_DEG: f64 = 15.0;

    /// Defaults for a `width` x `height` camera with a 90 deg horizontal field of view (the
    /// simulator's).
    pub fn new(width: u32, height: u32) -> Self {
        PbvsConfig {
            width,
            height,
            intrinsics: Intrinsics::from_hfov(width, height, 90.0),
            inlier_px: 3.0,
            ransac: RansacConfig::default(),
            min_matches: 5,
            hold_steps: 40,
            goal_radius_m: 0.4,
            bearing_tol_deg: 15.0,
            heading_tol_deg: 8.0,
            stop_radius_m: Self::DEFAULT_STOP_RADIUS_M,
            stop_yaw_deg: Self::DEFAULT_STOP_YAW_DEG,
            stop_min_inliers: Self::DEFAULT_STOP_MIN_INLIERS,
            min_depth_m: 0.05,
            max_depth_m: 50.0,
            odometry: Action::ALL.map(|a| {
                let (f, yaw) = a.nominal_motion();
                [f, 0.0, yaw]
            }),
        }
    }
}

/// Where the policy's goal estimate came from at a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Mode {
    /// A pose was measured from this step's correspondences.
    Measured,
    /// The last measurement, dead-reckoned.
    Held,
    /// No estimate: rotating in place.
    #[default]
    Search,
}

/// How an episode was tracked (counted by the policy, since the last reset).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Track {
    pub steps: u32,
    pub measured_steps: u32,
    pub held_steps: u32,
    pub search_steps: u32,
    /// First step with a measurement.
    pub first_lock_step: Option<u32>,
    /// Times the estimate was dropped after `hold_steps` without a measurement.
    pub losses: u32,
    /// The mode of the last step.
    pub last_mode: Mode,
}

/// What the policy believes after its last step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PbvsStatus {
    pub mode: Mode,
    /// The goal camera relative to the current camera.
    pub estimate: Option<PlanarPose>,
    /// Correspondences usable this step (finite goal depth) and the pose's inliers.
    pub usable: usize,
    pub inliers: usize,
    /// This step measured a pose and it lies inside the stop region (a dead-reckoned
    /// estimate never counts).
    pub in_stop_region: bool,
    pub track: Track,
}

struct Shared {
    goal_depth: Vec<f32>,
    /// Set by [`PbvsHandle::set_goal_depth`], consumed by the next reset.
    fresh: bool,
    status: PbvsStatus,
}

/// Errors of the PBVS handle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PbvsError {
    #[error(
        "goal depth image has {got} values, the policy's camera needs {want} (width x height)"
    )]
    DepthSize { got: usize, want: usize },
}

/// The harness's side of a [`PbvsPolicy`]: goal depth in, status out. Clones share state.
#[derive(Clone)]
pub struct PbvsHandle {
    shared: Arc<Mutex<Shared>>,
}

fn lock(m: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl PbvsHandle {
    /// The goal view's z-depth (metres along the optical axis, row-major, width x height)
    /// for the next episode; read when the loop resets the policy.
    pub fn set_goal_depth(&self, depth: &[f32]) -> Result<(), PbvsError> {
        let mut s = lock(&self.shared);
        if depth.len() != s.goal_depth.len() {
            return Err(PbvsError::DepthSize {
                got: depth.len(),
                want: s.goal_depth.len(),
            });
        }
        s.goal_depth.copy_from_slice(depth);
        s.fresh = true;
        Ok(())
    }

    /// The policy's state after its last step.
    pub fn status(&self) -> PbvsStatus {
        lock(&self.shared).status
    }
}

/// Position-based visual servoing behind the runtime's [`Policy`] trait.
pub struct PbvsPolicy {
    cfg: PbvsConfig,
    shared: Arc<Mutex<Shared>>,
    goal_depth: Vec<f32>,
    depth_ok: bool,
    source: Option<Box<dyn CorrespondenceSource>>,
    pixels: Box<[PixelPair; MAX_CORRESPONDENCES]>,
    corr: Box<[Correspondence; MAX_CORRESPONDENCES]>,
    ransac: Box<Ransac>,
    estimate: Option<PlanarPose>,
    age: u32,
    last_action: Option<Action>,
    status: PbvsStatus,
    name: String,
}

impl PbvsPolicy {
    /// A policy reading correspondences from the loop's matches, and its handle.
    pub fn new(cfg: PbvsConfig) -> (Self, PbvsHandle) {
        Self::build(cfg, None, "pbvs")
    }

    /// A policy reading correspondences from `source` (ignoring the matcher), and its handle.
    pub fn with_source(
        cfg: PbvsConfig,
        source: Box<dyn CorrespondenceSource>,
    ) -> (Self, PbvsHandle) {
        Self::build(cfg, Some(source), "pbvs (oracle correspondences)")
    }

    fn build(
        cfg: PbvsConfig,
        source: Option<Box<dyn CorrespondenceSource>>,
        name: &str,
    ) -> (Self, PbvsHandle) {
        let n = cfg.width as usize * cfg.height as usize;
        let shared = Arc::new(Mutex::new(Shared {
            goal_depth: vec![0.0; n],
            fresh: false,
            status: PbvsStatus::default(),
        }));
        let mut ransac_cfg = cfg.ransac;
        ransac_cfg.inlier_threshold = cfg.inlier_px / cfg.intrinsics.f;
        let p = PbvsPolicy {
            cfg,
            shared: shared.clone(),
            goal_depth: vec![0.0; n],
            depth_ok: false,
            source,
            pixels: Box::new([PixelPair::default(); MAX_CORRESPONDENCES]),
            corr: Box::new([Correspondence::default(); MAX_CORRESPONDENCES]),
            ransac: Ransac::new(ransac_cfg),
            estimate: None,
            age: 0,
            last_action: None,
            status: PbvsStatus::default(),
            name: name.to_string(),
        };
        (p, PbvsHandle { shared })
    }

    pub fn config(&self) -> &PbvsConfig {
        &self.cfg
    }

    /// Pixel pairs of the matches (goal keypoint = observation keypoint + displacement).
    fn pairs_from_matches(&mut self, m: &MatchSet) -> usize {
        let (w, h) = (self.cfg.width as f32, self.cfg.height as f32);
        let mut n = 0;
        for (row, &mask) in m.rows.iter().zip(&m.mask).take(m.n_match()) {
            if mask == 0.0 || n == self.pixels.len() {
                continue;
            }
            let (ox, oy) = (row[0] * w, row[1] * h);
            // Keypoints are pixel indices; their centres are at +0.5.
            self.pixels[n] = PixelPair {
                goal: [ox + row[2] * w + 0.5, oy + row[3] * h + 0.5],
                obs: [ox + 0.5, oy + 0.5],
            };
            n += 1;
        }
        n
    }

    /// Back-projects the goal pixels with the goal depth; returns the usable count.
    fn correspondences(&mut self, n_pixels: usize) -> usize {
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        let k = self.cfg.intrinsics;
        let mut n = 0;
        for p in &self.pixels[..n_pixels] {
            let (gu, gv) = (p.goal[0] as f64, p.goal[1] as f64);
            if !(gu >= 0.0 && gv >= 0.0 && gu < w as f64 && gv < h as f64) {
                continue;
            }
            let z = self.goal_depth[gv as usize * w + gu as usize];
            if !(z >= self.cfg.min_depth_m && z <= self.cfg.max_depth_m) {
                continue;
            }
            let obs = k.normalise(p.obs[0] as f64, p.obs[1] as f64);
            if !(obs[0].is_finite() && obs[1].is_finite()) {
                continue;
            }
            self.corr[n] = Correspondence {
                goal: k.back_project(gu, gv, z as f64),
                obs,
            };
            n += 1;
        }
        n
    }

    /// The estimate after the robot made `a`'s odometry motion (the goal did not move).
    pub fn dead_reckon(cfg: &PbvsConfig, p: PlanarPose, a: Action) -> PlanarPose {
        let [fwd, left, alpha] = cfg.odometry[a.index()];
        // Moving left by `left` puts the goal that much further right; then a left turn by
        // alpha rotates (right, forward) clockwise by alpha.
        let (x, z) = (p.tx + left, p.tz - fwd);
        let (s, c) = alpha.sin_cos();
        PlanarPose {
            tx: c * x + s * z,
            tz: -s * x + c * z,
            yaw: wrap_angle(p.yaw + alpha),
        }
    }

    /// Stop-region test of an estimate.
    pub fn in_stop_region(&self, p: &PlanarPose) -> bool {
        p.distance() < self.cfg.stop_radius_m && p.yaw.abs() < self.cfg.stop_yaw_deg.to_radians()
    }

    /// The controller (see the module documentation).
    pub fn control(cfg: &PbvsConfig, p: &PlanarPose) -> Action {
        let toward = |angle_right: f64| {
            if angle_right > 0.0 {
                Action::TurnRight
            } else {
                Action::TurnLeft
            }
        };
        if p.distance() > cfg.goal_radius_m {
            let b = p.bearing();
            return if b.abs() > cfg.bearing_tol_deg.to_radians() {
                toward(b)
            } else {
                Action::Forward
            };
        }
        if p.yaw.abs() > cfg.heading_tol_deg.to_radians() {
            return toward(p.yaw);
        }
        // At the goal by the estimate: the action lowering (distance / 1 m)^2 +
        // (yaw / 20 deg)^2 the most; ties keep the order forward, left, right.
        let cost = |q: &PlanarPose| q.distance().powi(2) + (q.yaw / 20f64.to_radians()).powi(2);
        let mut best = (f64::INFINITY, Action::Forward);
        for a in Action::ALL {
            let c = cost(&Self::dead_reckon(cfg, *p, a));
            if c < best.0 {
                best = (c, a);
            }
        }
        best.1
    }
}

impl Policy for PbvsPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self) {
        let mut s = lock(&self.shared);
        self.depth_ok = s.fresh;
        if s.fresh {
            self.goal_depth.copy_from_slice(&s.goal_depth);
            s.fresh = false;
        }
        self.estimate = None;
        self.age = 0;
        self.last_action = None;
        self.status = PbvsStatus::default();
        s.status = self.status;
    }

    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        if !self.depth_ok {
            return Err(PolicyError::Inference(
                "PBVS: no goal depth image was set for this episode (PbvsHandle::set_goal_depth)",
            ));
        }
        // The previous step's action has been executed (or the episode would have ended).
        if let (Some(p), Some(a)) = (self.estimate, self.last_action) {
            self.estimate = Some(Self::dead_reckon(&self.cfg, p, a));
        }
        let n_pixels = match self.source.as_mut() {
            Some(src) => {
                let n = src.fill(&mut self.pixels[..]);
                n.min(MAX_CORRESPONDENCES)
            }
            None => self.pairs_from_matches(input.matches),
        };
        let usable = self.correspondences(n_pixels);
        let mut measured: Option<Estimate> = None;
        if usable >= self.cfg.min_matches {
            measured = self.ransac.estimate(&self.corr[..usable]).ok();
        }
        let mode = if let Some(e) = measured {
            self.estimate = Some(e.pose);
            self.age = 0;
            Mode::Measured
        } else if self.estimate.is_some() && self.age < self.cfg.hold_steps {
            self.age += 1;
            Mode::Held
        } else {
            if self.estimate.take().is_some() {
                self.status.track.losses += 1;
            }
            Mode::Search
        };
        let action = match &self.estimate {
            Some(p) => Self::control(&self.cfg, p),
            None => Action::TurnLeft,
        };
        self.last_action = Some(action);
        let t = &mut self.status.track;
        t.steps += 1;
        match mode {
            Mode::Measured => {
                t.measured_steps += 1;
                t.first_lock_step.get_or_insert(t.steps - 1);
            }
            Mode::Held => t.held_steps += 1,
            Mode::Search => t.search_steps += 1,
        }
        t.last_mode = mode;
        self.status.mode = mode;
        self.status.estimate = self.estimate;
        self.status.usable = usable;
        self.status.inliers = measured.map_or(0, |e| e.inliers);
        // Stop only on a pose measured this step: a dead-reckoned estimate drifts.
        self.status.in_stop_region = mode == Mode::Measured
            && self.status.inliers >= self.cfg.stop_min_inliers
            && self.estimate.is_some_and(|p| self.in_stop_region(&p));
        lock(&self.shared).status = self.status;
        *out = PolicyOutput {
            logits: [UNCHOSEN_LOGIT; Action::COUNT],
            value: 0.0,
        };
        out.logits[action.index()] = 0.0;
        Ok(())
    }

    /// The controller's action is the action: dead reckoning assumes it was executed.
    fn preferred_action_selection(&self) -> ActionSelection {
        ActionSelection::Greedy
    }
}

/// Logit of the actions the controller did not choose. Finite (the loop refuses non-finite
/// logits) and low enough that even `control.action_selection = "sample"` executes the
/// chosen action (softmax weight e^-60 per other action), so the dead reckoning's
/// assumption that the chosen action was executed holds under every selection mode.
pub const UNCHOSEN_LOGIT: f32 = -60.0;

/// Multiplies every value of `depth` by `1 + sigma * n`, `n` standard normal (drawn from
/// `seed`, clamped so the factor stays positive): the depth-noise sensitivity rows.
pub fn perturb_depth(depth: &mut [f32], sigma: f64, seed: u64) {
    if sigma <= 0.0 {
        return;
    }
    let mut s = seed ^ 0xD1B5_4A32_D192_ED03;
    let mut next = move || {
        s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    for d in depth.iter_mut() {
        let u1 = next().max(1e-300);
        let u2 = next();
        let n = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
        *d *= (1.0 + sigma * n).max(0.05) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::features::{MatchPair, MatchSet};

    const W: u32 = 160;
    const H: u32 = 120;

    /// A goal view of a wall 2 m ahead (depth 2 everywhere) and a current view from `pose`
    /// (the goal camera relative to the current one): matches at a grid of goal pixels.
    fn matches_for(pose: PlanarPose, cfg: &PbvsConfig) -> MatchSet {
        let k = cfg.intrinsics;
        let mut m = MatchSet::default();
        let (w, h) = (W as f32, H as f32);
        'outer: for gy in (10..110).step_by(17) {
            for gx in (10..150).step_by(19) {
                let p = k.back_project(gx as f64 + 0.5, gy as f64 + 0.5, 2.0);
                let Some(n) = crate::geometry::project(pose.apply(p)) else {
                    continue;
                };
                let (ox, oy) = (n[0] * k.f + k.cx - 0.5, n[1] * k.f + k.cy - 0.5);
                if !(0.0..w as f64).contains(&ox) || !(0.0..h as f64).contains(&oy) {
                    continue;
                }
                let r = m.pairs.len();
                if m.pairs
                    .push(MatchPair {
                        obs: r as u16,
                        goal: r as u16,
                    })
                    .is_err()
                {
                    break 'outer;
                }
                let (ox, oy) = (ox as f32, oy as f32);
                m.rows[r] = [
                    ox / w,
                    oy / h,
                    (gx as f32 - ox) / w,
                    (gy as f32 - oy) / h,
                    0.5,
                    0.0,
                    0.0,
                    0.0,
                ];
                m.mask[r] = 1.0;
            }
        }
        m
    }

    fn input(m: &MatchSet) -> PolicyInput<'_> {
        PolicyInput {
            matches: m,
            g_obs: &[],
            g_goal: &[],
            w_global: 0.0,
            template: Default::default(),
            memory: Default::default(),
        }
    }

    #[test]
    fn measures_the_pose_from_matches_and_drives_toward_it() {
        let cfg = PbvsConfig::new(W, H);
        let (mut p, handle) = PbvsPolicy::new(cfg);
        let depth = vec![2.0f32; (W * H) as usize];
        handle.set_goal_depth(&depth).unwrap();
        p.reset();
        // Goal 1.5 m ahead and 0.3 m right, its heading 10 deg to the right.
        let truth = PlanarPose {
            yaw: 10f64.to_radians(),
            tx: 0.3,
            tz: 1.5,
        };
        let m = matches_for(truth, &cfg);
        assert!(m.n_match() >= 20, "{}", m.n_match());
        let mut out = PolicyOutput::default();
        p.step(&input(&m), &mut out).unwrap();
        let s = handle.status();
        assert_eq!(s.mode, Mode::Measured);
        let e = s.estimate.unwrap();
        // Keypoints are whole pixels: sub-pixel rounding only.
        assert!(
            (e.tx - truth.tx).abs() < 0.05 && (e.tz - truth.tz).abs() < 0.1,
            "{e:?}"
        );
        assert!((e.yaw - truth.yaw).abs() < 1f64.to_radians(), "{e:?}");
        assert_eq!(out.greedy_action(), Action::Forward);
        // The other actions are e^-60 as likely under sampling: the chosen one is executed.
        assert_eq!(out.logits, [0.0, UNCHOSEN_LOGIT, UNCHOSEN_LOGIT]);
        assert_eq!(p.preferred_action_selection(), ActionSelection::Greedy);
        assert!(!s.in_stop_region);
        // Nothing matched next: the estimate is dead-reckoned 0.25 m closer.
        let empty = MatchSet::default();
        p.step(&input(&empty), &mut out).unwrap();
        let s2 = handle.status();
        assert_eq!(s2.mode, Mode::Held);
        // Inside the stop region only by dead reckoning: not a stop.
        let near = PlanarPose {
            yaw: 0.0,
            tx: 0.0,
            tz: 0.5,
        };
        let (mut q, qh) = PbvsPolicy::new(cfg);
        qh.set_goal_depth(&depth).unwrap();
        q.reset();
        q.step(&input(&matches_for(near, &cfg)), &mut out).unwrap();
        assert_eq!(qh.status().mode, Mode::Measured);
        assert!(qh.status().in_stop_region, "{:?}", qh.status());
        // The same measurement with a stop threshold above its inliers: tracked, no stop.
        let strict = PbvsConfig {
            stop_min_inliers: qh.status().inliers + 1,
            ..cfg
        };
        let (mut r, rh) = PbvsPolicy::new(strict);
        rh.set_goal_depth(&depth).unwrap();
        r.reset();
        r.step(&input(&matches_for(near, &strict)), &mut out)
            .unwrap();
        assert_eq!(rh.status().mode, Mode::Measured);
        assert!(!rh.status().in_stop_region, "{:?}", rh.status());
        q.step(&input(&empty), &mut out).unwrap();
        assert_eq!(qh.status().mode, Mode::Held);
        assert!(!qh.status().in_stop_region, "{:?}", qh.status());
        assert!((s2.estimate.unwrap().tz - (e.tz - 0.25)).abs() < 1e-9);
        assert_eq!(s2.track.measured_steps, 1);
        assert_eq!(s2.track.held_steps, 1);
    }

    #[test]
    fn searches_by_rotating_and_loses_a_stale_estimate() {
        let cfg = PbvsConfig {
            hold_steps: 3,
            ..PbvsConfig::new(W, H)
        };
        let (mut p, handle) = PbvsPolicy::new(cfg);
        handle.set_goal_depth(&vec![2.0; (W * H) as usize]).unwrap();
        p.reset();
        let mut out = PolicyOutput::default();
        let empty = MatchSet::default();
        p.step(&input(&empty), &mut out).unwrap();
        assert_eq!(out.greedy_action(), Action::TurnLeft);
        assert_eq!(handle.status().mode, Mode::Search);
        let m = matches_for(
            PlanarPose {
                yaw: 0.0,
                tx: 0.0,
                tz: 3.0,
            },
            &cfg,
        );
        p.step(&input(&m), &mut out).unwrap();
        assert_eq!(handle.status().mode, Mode::Measured);
        for _ in 0..3 {
            p.step(&input(&empty), &mut out).unwrap();
            assert_eq!(handle.status().mode, Mode::Held);
        }
        p.step(&input(&empty), &mut out).unwrap();
        let s = handle.status();
        assert_eq!(s.mode, Mode::Search);
        assert_eq!(s.estimate, None);
        assert_eq!(s.track.losses, 1);
        assert_eq!(s.track.first_lock_step, Some(1));
        assert_eq!(s.track.steps, 6);
        // A reset clears the track; without a new goal depth the next step is an error.
        p.reset();
        assert_eq!(handle.status().track, Track::default());
        assert!(p.step(&input(&m), &mut out).is_err());
    }

    #[test]
    fn wrong_depth_size_is_an_error() {
        let (_, handle) = PbvsPolicy::new(PbvsConfig::new(W, H));
        assert_eq!(
            handle.set_goal_depth(&[1.0; 10]),
            Err(PbvsError::DepthSize {
                got: 10,
                want: (W * H) as usize
            })
        );
    }

    #[test]
    fn controller_turns_drives_aligns_and_stops() {
        let cfg = PbvsConfig::new(W, H);
        let at = |yaw_deg: f64, tx: f64, tz: f64| PlanarPose {
            yaw: yaw_deg.to_radians(),
            tx,
            tz,
        };
        // Far, to the right: turn right; far, ahead: forward; far, behind-left: turn left.
        assert_eq!(
            PbvsPolicy::control(&cfg, &at(0.0, 2.0, 1.0)),
            Action::TurnRight
        );
        assert_eq!(
            PbvsPolicy::control(&cfg, &at(50.0, 0.1, 2.0)),
            Action::Forward
        );
        assert_eq!(
            PbvsPolicy::control(&cfg, &at(0.0, -0.5, -2.0)),
            Action::TurnLeft
        );
        // At the position, heading 40 deg to the left: turn left.
        assert_eq!(
            PbvsPolicy::control(&cfg, &at(-40.0, 0.1, 0.1)),
            Action::TurnLeft
        );
        // Dead reckoning: a left turn moves a goal straight ahead to the right.
        let p = PbvsPolicy::dead_reckon(&cfg, at(0.0, 0.0, 2.0), Action::TurnLeft);
        assert!(
            p.tx > 0.3 && (p.yaw - 10f64.to_radians()).abs() < 1e-12,
            "{p:?}"
        );
        let back = PbvsPolicy::dead_reckon(&cfg, p, Action::TurnRight);
        assert!(back.tx.abs() < 1e-12 && (back.tz - 2.0).abs() < 1e-12);
        let (pol, _) = PbvsPolicy::new(cfg);
        assert!(pol.in_stop_region(&at(10.0, 0.3, 0.4)));
        assert!(!pol.in_stop_region(&at(20.0, 0.3, 0.4)));
        assert!(!pol.in_stop_region(&at(0.0, 0.6, 0.6)));
    }

    #[test]
    fn depth_noise_has_the_asked_spread() {
        let mut d = vec![2.0f32; 20_000];
        perturb_depth(&mut d, 0.05, 3);
        let mean = d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64;
        let sd =
            (d.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
        assert!((mean - 2.0).abs() < 0.005, "{mean}");
        assert!((sd / 2.0 - 0.05).abs() < 0.003, "{sd}");
        let mut e = vec![2.0f32; 10];
        perturb_depth(&mut e, 0.0, 3);
        assert!(e.iter().all(|&v| v == 2.0));
    }
}
