//! `kprl-eval pose-error`: how good is the PBVS baseline's pose, before any control? The
//! solver's error against ground truth on rendered pairs, by distance.
//!
//! For each goal of an episode file, views are placed `d` metres behind the goal camera
//! (direction within +-20 deg of straight back, heading within +-15 deg of the goal's, both
//! drawn from a fixed seed), for each `d` of [`PoseErrorSpec::distances`]. Pairs whose view
//! shows less than [`PoseErrorSpec::min_covisible`] of the goal view (rendered depth of
//! both) are left out: the question is the solver's accuracy when the goal is in sight.
//!
//! Each pair runs one step of the runtime's own control loop with the PBVS policy (the
//! config's extractor and matcher), so the correspondences are exactly what the policy sees
//! in `kprl-eval`; the same pair with oracle correspondences (from the renderer's geometry)
//! gives the upper bound, and every source runs once per goal-depth noise level.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context as _, Result};
use pbvs::geometry::wrap_angle;
use pbvs::{PbvsHandle, PlanarPose};
use runtime::clock::SimClock;
use runtime::config::Config;
use runtime::control::{ArrivalCheck, ControlLoop, LoopConfig, StepRecord};
use runtime::msg::Frame;
use runtime::perception::Extractor;
use sim_backend::rng::Rng;
use sim_backend::{Episode, Pose, Scene, SimBackend, SimCamera, SimDriveBase};

use crate::eval::sim_config;
use crate::pbvs_harness::{build_pbvs, render_with_depth, OracleCorrespondences, PbvsSpec};
use crate::wiring;

/// What to measure.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PoseErrorSpec {
    /// Distances of the views behind the goal camera, metres.
    pub distances: Vec<f64>,
    /// Pairs whose view shows less than this share of the goal view are left out.
    pub min_covisible: f64,
    /// Goal-depth noise levels (multiplicative standard deviation, 0 = the rendered depth).
    pub depth_noise: Vec<f64>,
    /// Seed of the view placement.
    pub seed: u64,
}

impl Default for PoseErrorSpec {
    fn default() -> Self {
        PoseErrorSpec {
            distances: vec![0.5, 1.0, 1.5, 2.0, 3.0],
            min_covisible: 0.1,
            depth_noise: vec![0.0, 0.05, 0.2],
            seed: 1,
        }
    }
}

/// Position and yaw error "good enough to servo on" in [`PoseErrorCell::within`].
pub const GOOD_POSITION_M: f64 = 0.5;
pub const GOOD_YAW_DEG: f64 = 10.0;

/// One (distance, correspondence source, depth noise) cell.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct PoseErrorCell {
    pub distance_m: f64,
    /// `matches` (the loop's matcher) or `oracle` (the renderer's geometry).
    pub source: String,
    pub depth_noise: f64,
    /// Pairs measured (the view in free space and showing enough of the goal view).
    pub pairs: usize,
    /// Views left out: inside an obstacle, or too little of the goal view in sight.
    pub left_out: usize,
    /// Mean matches (matches source) or oracle correspondences per pair.
    pub mean_correspondences: f64,
    /// Share of pairs with a pose measurement.
    pub measured: f64,
    pub median_position_m: f64,
    pub p90_position_m: f64,
    pub median_yaw_deg: f64,
    pub p90_yaw_deg: f64,
    /// Share of pairs measured within [`GOOD_POSITION_M`] and [`GOOD_YAW_DEG`].
    pub within: f64,
}

/// The goal camera relative to a camera at `view` (the solver's convention:
/// [`PlanarPose`]).
pub fn true_relative_pose(view: Pose, goal: Pose) -> PlanarPose {
    let (dx, dy) = (goal.x - view.x, goal.y - view.y);
    let (s, c) = view.yaw.sin_cos();
    let ahead = dx * c + dy * s;
    let left = -dx * s + dy * c;
    PlanarPose {
        yaw: wrap_angle(view.yaw - goal.yaw),
        tx: -left,
        tz: ahead,
    }
}

/// Ends the step before any motion: the policy has run, the robot stays.
struct StopNow;
impl ArrivalCheck for StopNow {
    fn arrived(&mut self, _: &StepRecord) -> bool {
        true
    }
}

type SimLoop = ControlLoop<SimCamera, SimDriveBase, SimClock, Box<dyn Extractor>, pbvs::PbvsPolicy>;

/// One correspondence source at one noise level: its own loop and PBVS policy.
struct Probe {
    source: &'static str,
    depth_noise: f64,
    lp: SimLoop,
    handle: PbvsHandle,
    oracle: Option<OracleCorrespondences>,
}

/// What one probe measured at one distance.
#[derive(Default)]
struct Samples {
    pairs: usize,
    correspondences: f64,
    position: Vec<f64>,
    yaw_deg: Vec<f64>,
    within: usize,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn scene_for(seed: u64) -> Scene {
    if seed == sim_backend::scene::DEFAULT_SCENE_SEED {
        Scene::default_scene()
    } else {
        Scene::generate(seed)
    }
}

/// Measures the PBVS pose error on `episodes`' goals (see the module documentation).
pub fn pose_error(
    cfg: &Config,
    episodes: &[Episode],
    spec: &PoseErrorSpec,
) -> Result<Vec<PoseErrorCell>> {
    let Some(first) = episodes.first() else {
        bail!("no episodes");
    };
    if spec.distances.is_empty() || spec.distances.iter().any(|d| !(d.is_finite() && *d > 0.0)) {
        bail!("distances must be positive, got {:?}", spec.distances);
    }
    if spec.depth_noise.is_empty() || spec.depth_noise.iter().any(|s| !(0.0..=1.0).contains(s)) {
        bail!(
            "depth noise levels must be in [0, 1], got {:?}",
            spec.depth_noise
        );
    }
    let (w, h) = (
        cfg.models.input_width as u32,
        cfg.models.input_height as u32,
    );
    let sim_cfg = sim_config(w, h);
    let clock = SimClock::new();
    let mk = |seed: u64| {
        SimBackend::with_clock(scene_for(seed), sim_cfg.clone(), Arc::new(clock.clone()))
    };
    let mut sim = mk(first.scene_seed);
    let stop = Arc::new(AtomicBool::new(false));
    let lcfg = LoopConfig::from_config(cfg);
    let mut probes = Vec::new();
    for (source, oracle_correspondences) in [("matches", false), ("oracle", true)] {
        for &depth_noise in &spec.depth_noise {
            let extractor = wiring::build_extractor(cfg)?;
            if extractor.input_size() != (w, h) {
                bail!(
                    "the extractor's input is {:?}, the config's models.input_width x \
                     input_height {w}x{h}",
                    extractor.input_size()
                );
            }
            let ps = PbvsSpec {
                oracle_correspondences,
                depth_noise,
                min_inliers: None,
                stop_inliers: None,
            };
            let (policy, handle, oracle) = build_pbvs(&ps, &sim);
            let lp = ControlLoop::new(
                sim.camera(),
                sim.base(),
                clock.clone(),
                extractor,
                policy,
                lcfg,
                stop.clone(),
            )
            .context("building the control loop")?;
            probes.push(Probe {
                source,
                depth_noise,
                lp,
                handle,
                oracle,
            });
        }
    }
    let n = w as usize * h as usize;
    let (mut goal, mut scratch) = (Frame::new(w, h), Frame::new(w, h));
    let (mut goal_depth, mut view_depth) = (vec![0.0f32; n], vec![0.0f32; n]);
    let mut noisy = vec![0.0f32; n];
    let mut samples: Vec<Vec<Samples>> = spec
        .distances
        .iter()
        .map(|_| probes.iter().map(|_| Samples::default()).collect())
        .collect();
    let mut left_out = vec![0usize; spec.distances.len()];
    let mut rng = Rng::new(spec.seed);
    for ep in episodes {
        if ep.scene_seed != sim.scene().seed {
            sim = mk(ep.scene_seed);
            for p in &mut probes {
                p.lp.camera = sim.camera();
                p.lp.base = sim.base();
            }
        }
        render_with_depth(&sim, ep.goal, &mut goal, &mut goal_depth)?;
        for (k, &d) in spec.distances.iter().enumerate() {
            // Drawn before any test, so each goal and distance gets the same view whatever
            // else is left out.
            let phi = rng.range_f64(-20.0, 20.0).to_radians();
            let psi = rng.range_f64(-15.0, 15.0).to_radians();
            let back = ep.goal.yaw + std::f64::consts::PI + phi;
            let view = Pose::new(
                ep.goal.x + d * back.cos(),
                ep.goal.y + d * back.sin(),
                ep.goal.yaw + psi,
            );
            if sim.set_pose(view).is_err() {
                left_out[k] += 1;
                continue;
            }
            render_with_depth(&sim, view, &mut scratch, &mut view_depth)?;
            let cov = sim.renderer().pinhole().covisible(
                w as usize,
                h as usize,
                ep.goal,
                &goal_depth,
                view,
                &view_depth,
            );
            if cov < spec.min_covisible {
                left_out[k] += 1;
                continue;
            }
            let truth = true_relative_pose(view, ep.goal);
            for (p, out) in probes.iter_mut().zip(&mut samples[k]) {
                noisy.copy_from_slice(&goal_depth);
                pbvs::perturb_depth(&mut noisy, p.depth_noise, ep.id);
                p.handle.set_goal_depth(&noisy)?;
                if let Some(o) = &p.oracle {
                    o.set_episode(&sim, ep.goal, &goal_depth)?;
                }
                p.lp.begin_episode(&goal)?;
                p.lp.step(0, &mut StopNow)?;
                let status = p.handle.status();
                out.pairs += 1;
                out.correspondences += if p.oracle.is_some() {
                    status.usable as f64
                } else {
                    p.lp.last_step().n_match as f64
                };
                if let (pbvs::Mode::Measured, Some(e)) = (status.mode, status.estimate) {
                    let pos = (e.tx - truth.tx).hypot(e.tz - truth.tz);
                    let yaw = wrap_angle(e.yaw - truth.yaw).abs().to_degrees();
                    out.position.push(pos);
                    out.yaw_deg.push(yaw);
                    out.within += usize::from(pos < GOOD_POSITION_M && yaw < GOOD_YAW_DEG);
                }
            }
        }
    }
    let mut cells = Vec::new();
    for (k, row) in samples.iter_mut().enumerate() {
        for (p, c) in probes.iter().zip(row.iter_mut()) {
            let np = c.pairs.max(1) as f64;
            cells.push(PoseErrorCell {
                distance_m: spec.distances[k],
                source: p.source.to_string(),
                depth_noise: p.depth_noise,
                pairs: c.pairs,
                left_out: left_out[k],
                mean_correspondences: c.correspondences / np,
                measured: c.position.len() as f64 / np,
                median_position_m: quantile(&mut c.position, 0.5),
                p90_position_m: quantile(&mut c.position, 0.9),
                median_yaw_deg: quantile(&mut c.yaw_deg, 0.5),
                p90_yaw_deg: quantile(&mut c.yaw_deg, 0.9),
                within: c.within as f64 / np,
            });
        }
    }
    Ok(cells)
}

/// The cells as a Markdown table (errors over the pairs with a measurement).
pub fn pose_error_markdown(cells: &[PoseErrorCell]) -> String {
    let mut s = format!(
        "| distance | correspondences | goal depth noise | pairs (left out) | mean correspondences | \
         pose measured | median position error m | p90 | median yaw error deg | p90 | \
         within {GOOD_POSITION_M} m and {GOOD_YAW_DEG} deg |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for c in cells {
        s.push_str(&format!(
            "| {} m | {} | {:.0} % | {} ({}) | {:.1} | {:.3} | {:.3} | {:.3} | {:.2} | {:.2} | {:.3} |\n",
            c.distance_m,
            c.source,
            c.depth_noise * 100.0,
            c.pairs,
            c.left_out,
            c.mean_correspondences,
            c.measured,
            c.median_position_m,
            c.p90_position_m,
            c.median_yaw_deg,
            c.p90_yaw_deg,
            c.within
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn true_relative_pose_follows_the_solvers_convention() {
        // The goal 2 m ahead and 0.5 m to the right of a camera facing +y, turned 30 deg
        // to the right (clockwise) of it.
        let view = Pose::new(1.0, 1.0, std::f64::consts::FRAC_PI_2);
        let goal = Pose::new(1.5, 3.0, std::f64::consts::FRAC_PI_2 - 30f64.to_radians());
        let t = true_relative_pose(view, goal);
        assert!(
            (t.tx - 0.5).abs() < 1e-12 && (t.tz - 2.0).abs() < 1e-12,
            "{t:?}"
        );
        assert!((t.yaw - 30f64.to_radians()).abs() < 1e-12, "{t:?}");
    }

    #[test]
    fn quantiles_of_nothing_are_nan_not_a_panic() {
        assert!(quantile(&mut [], 0.5).is_nan());
        assert_eq!(quantile(&mut [3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(quantile(&mut [3.0, 1.0, 2.0], 0.9), 3.0);
    }
}
