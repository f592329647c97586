//! The PBVS baseline in the simulator harness: which variant a `builtin:pbvs...` name asks
//! for, the goal view's depth (rendered, optionally perturbed), and the oracle
//! correspondences taken from the renderer's geometry.
//!
//! Names (`kprl-eval --algo NAME=POLICY`):
//! - `builtin:pbvs`: correspondences from the loop's matches (whatever matcher the config
//!   sets), goal depth from the simulator's depth render of the goal view.
//! - `builtin:pbvs:corr=oracle`: correspondences from geometry instead (goal pixels on a
//!   10-pixel grid, back-projected with the goal depth, projected into the current view,
//!   kept where the current depth shows the same surface): the upper bound.
//! - `builtin:pbvs:depth_noise=S`: the goal depth multiplied per pixel by `1 + S n`,
//!   `n` standard normal (seeded by the episode id).
//!
//! - `builtin:pbvs:min_inliers=N`: the pose RANSAC's consensus minimum instead of the
//!   policy's default (`pbvs::PbvsConfig::new`).
//! - `builtin:pbvs:stop_inliers=N`: the inliers a measured pose needs for a self-decided
//!   stop (`pbvs::PbvsConfig::stop_min_inliers`).
//!
//! Options combine with commas: `builtin:pbvs:corr=oracle,depth_noise=0.05`.

use std::sync::{Arc, Mutex};

use anyhow::{bail, Context as _, Result};
use pbvs::{CorrespondenceSource, Intrinsics, PbvsConfig, PbvsHandle, PbvsPolicy, PixelPair};
use runtime::msg::{Action, Frame};
use sim_backend::motion::{ans_to_relative, NoiseModel};
use sim_backend::{Pose, SimBackend};

/// A PBVS row's variant.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PbvsSpec {
    /// Correspondences from the renderer's geometry instead of the matcher.
    pub oracle_correspondences: bool,
    /// Multiplicative goal-depth noise (standard deviation, e.g. 0.05 for 5 %).
    pub depth_noise: f64,
    /// The pose RANSAC's minimum consensus, when not the policy's default.
    pub min_inliers: Option<usize>,
    /// Inliers a self-decided stop needs, when not the policy's default.
    pub stop_inliers: Option<usize>,
}

/// `Some` for a `builtin:pbvs...` policy name, `None` for any other name.
pub fn parse_pbvs(name: &str) -> Result<Option<PbvsSpec>> {
    let Some(rest) = name.strip_prefix("builtin:pbvs") else {
        return Ok(None);
    };
    let mut spec = PbvsSpec::default();
    let opts = match rest {
        "" => return Ok(Some(spec)),
        r => r
            .strip_prefix(':')
            .with_context(|| format!("policy {name:?}: expected builtin:pbvs[:key=value,...]"))?,
    };
    for kv in opts.split(',') {
        match kv.split_once('=') {
            Some(("corr", "oracle")) => spec.oracle_correspondences = true,
            Some(("corr", "matches")) => spec.oracle_correspondences = false,
            Some(("depth_noise", v)) => {
                let s: f64 = v
                    .parse()
                    .with_context(|| format!("policy {name:?}: depth_noise = {v:?}"))?;
                if !(0.0..=1.0).contains(&s) {
                    bail!("policy {name:?}: depth_noise must be in [0, 1], got {s}");
                }
                spec.depth_noise = s;
            }
            Some((key @ ("min_inliers" | "stop_inliers"), v)) => {
                let n: usize = v
                    .parse()
                    .with_context(|| format!("policy {name:?}: {key} = {v:?}"))?;
                if !(3..=runtime::features::MAX_KEYPOINTS).contains(&n) {
                    bail!(
                        "policy {name:?}: {key} must be in 3..={}, got {n}",
                        runtime::features::MAX_KEYPOINTS
                    );
                }
                if key == "min_inliers" {
                    spec.min_inliers = Some(n);
                } else {
                    spec.stop_inliers = Some(n);
                }
            }
            _ => bail!(
                "policy {name:?}: unknown option {kv:?} (use corr=oracle, corr=matches, \
                 depth_noise=S, min_inliers=N, stop_inliers=N)"
            ),
        }
    }
    Ok(Some(spec))
}

/// What the oracle needs to know about the current episode.
struct OracleState {
    sim: Option<SimBackend>,
    goal: Pose,
    goal_depth: Vec<f32>,
    depth: Vec<f32>,
    frame: Frame,
}

/// Correspondences from the renderer's geometry (see the module documentation).
#[derive(Clone)]
pub struct OracleCorrespondences {
    state: Arc<Mutex<OracleState>>,
    width: usize,
    height: usize,
    /// Grid step over the goal view, pixels.
    pub step: usize,
}

impl OracleCorrespondences {
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        OracleCorrespondences {
            state: Arc::new(Mutex::new(OracleState {
                sim: None,
                goal: Pose::new(0.0, 0.0, 0.0),
                goal_depth: vec![0.0; n],
                depth: vec![0.0; n],
                frame: Frame::new(width, height),
            })),
            width: width as usize,
            height: height as usize,
            step: 10,
        }
    }

    /// The episode about to run: its simulator, goal pose and (noise-free) goal depth.
    pub fn set_episode(&self, sim: &SimBackend, goal: Pose, goal_depth: &[f32]) -> Result<()> {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if goal_depth.len() != s.goal_depth.len() {
            bail!(
                "oracle correspondences: goal depth has {} values, want {}",
                goal_depth.len(),
                s.goal_depth.len()
            );
        }
        s.sim = Some(sim.clone());
        s.goal = goal;
        s.goal_depth.copy_from_slice(goal_depth);
        Ok(())
    }
}

impl CorrespondenceSource for OracleCorrespondences {
    fn fill(&mut self, out: &mut [PixelPair]) -> usize {
        let mut guard = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let s = &mut *guard;
        let Some(sim) = s.sim.as_ref() else {
            return 0;
        };
        let pose = sim.pose();
        if !sim
            .renderer()
            .render_with_depth(sim.scene(), pose, &mut s.frame, &mut s.depth)
        {
            return 0;
        }
        let cam = sim.renderer().pinhole();
        let (w, h) = (self.width, self.height);
        let half = self.step / 2;
        let mut n = 0;
        for r in (half..h).step_by(self.step) {
            for c in (half..w).step_by(self.step) {
                if n == out.len() {
                    return n;
                }
                let (gu, gv) = (c as f64 + 0.5, r as f64 + 0.5);
                let p = cam.back_project(s.goal, gu, gv, s.goal_depth[r * w + c] as f64);
                let Some((u, v, z)) = cam.project(pose, p) else {
                    continue;
                };
                if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                    continue;
                }
                // The same surface, not something in front of it (the covisibility rule).
                if (s.depth[v as usize * w + u as usize] as f64) < z * 0.95 {
                    continue;
                }
                out[n] = PixelPair {
                    goal: [gu as f32, gv as f32],
                    obs: [u as f32, v as f32],
                };
                n += 1;
            }
        }
        n
    }
}

/// The simulator camera's intrinsics (the renderer's pinhole: HFOV 90 deg, principal point at
/// the image centre). On a robot these come from the camera's calibration.
pub fn sim_intrinsics(sim: &SimBackend) -> Intrinsics {
    let p = sim.renderer().pinhole();
    Intrinsics {
        f: p.f,
        cx: p.cx,
        cy: p.cy,
    }
}

/// A PBVS policy for `spec` on `sim`'s camera (its resolution and intrinsics), with the
/// simulator's mean actuation as its odometry, its handle, and the oracle it reads (for
/// `corr=oracle`; give it each episode with [`OracleCorrespondences::set_episode`]).
pub fn build_pbvs(
    spec: &PbvsSpec,
    sim: &SimBackend,
) -> (PbvsPolicy, PbvsHandle, Option<OracleCorrespondences>) {
    let (width, height) = sim.renderer().resolution();
    let mut cfg = PbvsConfig {
        intrinsics: sim_intrinsics(sim),
        odometry: calibrated_odometry(),
        ..PbvsConfig::new(width, height)
    };
    if let Some(n) = spec.min_inliers {
        cfg.ransac.min_inliers = n;
        cfg.min_matches = cfg.min_matches.max(n);
    }
    if let Some(n) = spec.stop_inliers {
        cfg.stop_min_inliers = n;
    }
    if spec.oracle_correspondences {
        let oracle = OracleCorrespondences::new(width, height);
        let (p, h) = PbvsPolicy::with_source(cfg, Box::new(oracle.clone()));
        (p, h, Some(oracle))
    } else {
        let (p, h) = PbvsPolicy::new(cfg);
        (p, h, None)
    }
}

/// The simulator's mean motion per action (the ANS actuation model's mixture means, e.g.
/// left turns of about 11.5 deg, not the nominal 10): the odometry a robot would calibrate.
pub fn calibrated_odometry() -> [[f64; 3]; Action::COUNT] {
    let model = NoiseModel::active_neural_slam();
    Action::ALL.map(|a| {
        let comps = match a {
            Action::Forward => &model.forward,
            Action::TurnLeft => &model.left,
            Action::TurnRight => &model.right,
        };
        let mut mean = [0.0; 3];
        for c in comps {
            for (m, v) in mean.iter_mut().zip(c.mean) {
                *m += c.weight * v;
            }
        }
        let (f, l, yaw) = ans_to_relative(mean);
        [f, l, yaw]
    })
}

/// Renders the view from `pose` with its z-depth into `frame` and `depth`.
pub fn render_with_depth(
    sim: &SimBackend,
    pose: Pose,
    frame: &mut Frame,
    depth: &mut [f32],
) -> Result<()> {
    if !sim
        .renderer()
        .render_with_depth(sim.scene(), pose, frame, depth)
    {
        bail!("render: frame or depth buffer does not match the renderer's resolution");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibrated_odometry_is_the_actuation_model_mean() {
        let o = calibrated_odometry();
        assert!((o[0][0] - 0.2456).abs() < 0.001, "{:?}", o[0]);
        assert!((o[1][2].to_degrees() - 11.27).abs() < 0.3, "{:?}", o[1]);
        assert!((o[2][2].to_degrees() + 11.09).abs() < 0.05, "{:?}", o[2]);
    }

    #[test]
    fn intrinsics_are_the_renderers_and_its_90_degree_field_of_view() {
        let sim = SimBackend::new(
            sim_backend::Scene::default_scene(),
            sim_backend::SimConfig {
                width: 160,
                height: 120,
                ..sim_backend::SimConfig::default()
            },
        );
        let k = sim_intrinsics(&sim);
        let nominal = Intrinsics::from_hfov(160, 120, 90.0);
        assert!((k.f - nominal.f).abs() < 1e-4, "{k:?}");
        assert_eq!((k.cx, k.cy), (80.0, 60.0));
        let (p, _, o) = build_pbvs(&PbvsSpec::default(), &sim);
        assert!(o.is_none());
        assert_eq!((p.config().width, p.config().height), (160, 120));
    }

    #[test]
    fn names_parse_and_bad_options_are_errors() {
        assert_eq!(parse_pbvs("keypointrl").unwrap(), None);
        assert_eq!(
            parse_pbvs("builtin:pbvs").unwrap(),
            Some(PbvsSpec::default())
        );
        let s = parse_pbvs("builtin:pbvs:min_inliers=12").unwrap().unwrap();
        assert_eq!(s.min_inliers, Some(12));
        let s = parse_pbvs("builtin:pbvs:stop_inliers=30").unwrap().unwrap();
        assert_eq!((s.min_inliers, s.stop_inliers), (None, Some(30)));
        let s = parse_pbvs("builtin:pbvs:corr=oracle,depth_noise=0.2")
            .unwrap()
            .unwrap();
        assert!(s.oracle_correspondences && (s.depth_noise - 0.2).abs() < 1e-12);
        for bad in [
            "builtin:pbvsx",
            "builtin:pbvs:",
            "builtin:pbvs:corr=magic",
            "builtin:pbvs:depth_noise=-1",
            "builtin:pbvs:depth_noise=abc",
            "builtin:pbvs:min_inliers=2",
            "builtin:pbvs:min_inliers=x",
        ] {
            assert!(parse_pbvs(bad).is_err(), "{bad}");
        }
    }
}
