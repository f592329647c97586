//! ImageNav episodes as the paper samples them, their files, and the metrics.
//!
//! - Start 1.5-5.0 m geodesic from the goal ([`START_MIN_M`], [`START_MAX_M`]), start
//!   heading 30-90 degrees away from the goal heading (either side), both poses navigable
//!   and the goal reachable (it always is: each scene's navigable space is one piece, and
//!   the sampler checks the geodesic anyway). Goal views do not face a wall or a tall
//!   piece of furniture closer than 1 m, so the goal image shows something.
//! - Success: geodesic distance < 1.0 m AND |yaw difference| (wrapped to [0, pi]) < 20 deg.
//! - Episodes last at most [`MAX_STEPS`] = 500 actions (Habitat ImageNav uses 1000; 500 is
//!   ample for <= 5 m episodes with 0.25 m / 10 deg actions).
//! - SPL = (1/N) sum_i S_i l_i / max(p_i, l_i), l_i = geodesic start->goal, p_i = summed
//!   step lengths actually travelled.

use crate::motion::{wrap_angle, Pose};
use crate::nav::{DistanceField, NavGrid};
use crate::rng::{mix_seed, Rng};
use crate::scene::{Scene, Split, CELL};
use crate::SimError;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const MAX_STEPS: u32 = 500;
pub const SUCCESS_DISTANCE_M: f64 = 1.0;
pub const SUCCESS_YAW_DEG: f64 = 20.0;
pub const START_MIN_M: f64 = 1.5;
pub const START_MAX_M: f64 = 5.0;
pub const START_ANGLE_MIN_DEG: f64 = 30.0;
pub const START_ANGLE_MAX_DEG: f64 = 90.0;
/// Format version written into episode files.
pub const EPISODE_FILE_VERSION: u32 = 1;

/// One ImageNav episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Index within its set (also seeds the actuation noise of the run).
    pub id: u64,
    pub scene_seed: u64,
    pub start: Pose,
    pub goal: Pose,
    /// Geodesic start->goal distance in metres (l_i of SPL).
    pub geodesic_m: f64,
}

impl Episode {
    /// The start lies in the half-plane the goal camera faces: the robot begins between
    /// the goal and what the goal image shows, so driving towards what it recognises
    /// leads away from the goal. These starts are the harder ones for a scan that drives at what it recognises.
    pub fn starts_in_front_of_goal(&self) -> bool {
        let (dx, dy) = (self.start.x - self.goal.x, self.start.y - self.goal.y);
        dx * self.goal.yaw.cos() + dy * self.goal.yaw.sin() > 0.0
    }
}

impl std::fmt::Display for Episode {
    /// `start (x, y, yaw deg) goal (x, y, yaw deg), geodesic d m`, for logs.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "start ({:.2}, {:.2}, {:.0} deg) goal ({:.2}, {:.2}, {:.0} deg), geodesic {:.2} m",
            self.start.x,
            self.start.y,
            self.start.yaw.to_degrees(),
            self.goal.x,
            self.goal.y,
            self.goal.yaw.to_degrees(),
            self.geodesic_m
        )
    }
}

/// A saved set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSet {
    pub version: u32,
    /// The split the scenes come from, if sampled per split.
    pub split: Option<Split>,
    pub max_steps: u32,
    /// Seed the set was sampled with.
    pub seed: u64,
    pub episodes: Vec<Episode>,
}

impl EpisodeSet {
    pub fn save(&self, path: &Path) -> Result<(), SimError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| SimError::Json {
            path: path.display().to_string(),
            error: e,
        })?;
        std::fs::write(path, text).map_err(|e| SimError::Io {
            path: path.display().to_string(),
            error: e,
        })
    }

    pub fn load(path: &Path) -> Result<EpisodeSet, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::Io {
            path: path.display().to_string(),
            error: e,
        })?;
        serde_json::from_str(&text).map_err(|e| SimError::Json {
            path: path.display().to_string(),
            error: e,
        })
    }

    pub fn get(&self, index: usize) -> Result<&Episode, SimError> {
        self.episodes.get(index).ok_or(SimError::EpisodeIndex {
            index,
            len: self.episodes.len(),
        })
    }
}

/// The success test: geodesic < 1 m and |yaw - goal yaw| < 20 deg.
pub fn is_success(geodesic_m: f64, yaw: f64, goal_yaw: f64) -> bool {
    geodesic_m < SUCCESS_DISTANCE_M
        && wrap_angle(yaw - goal_yaw).abs() < SUCCESS_YAW_DEG.to_radians()
}

/// What happened in one episode.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub success: bool,
    /// l_i: geodesic start->goal.
    pub geodesic_start: f64,
    /// p_i: summed distances actually travelled.
    pub path_length: f64,
    pub final_geodesic: f64,
    pub steps: u32,
    pub collisions: u32,
}

impl EpisodeOutcome {
    /// S_i * l_i / max(p_i, l_i).
    pub fn spl(&self) -> f64 {
        if !self.success {
            return 0.0;
        }
        let denom = self.path_length.max(self.geodesic_start);
        if denom <= 0.0 {
            1.0
        } else {
            self.geodesic_start / denom
        }
    }
}

/// Success rate and SPL over a set of outcomes.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct Metrics {
    pub episodes: usize,
    pub success_rate: f64,
    pub spl: f64,
}

pub fn summarize(outcomes: &[EpisodeOutcome]) -> Metrics {
    let n = outcomes.len();
    if n == 0 {
        return Metrics::default();
    }
    Metrics {
        episodes: n,
        success_rate: outcomes.iter().filter(|o| o.success).count() as f64 / n as f64,
        spl: outcomes.iter().map(EpisodeOutcome::spl).sum::<f64>() / n as f64,
    }
}

/// Free distance straight ahead of `pose` at eye level: stops at walls and furniture
/// taller than 0.5 m.
fn view_clearance(scene: &Scene, pose: Pose) -> f64 {
    let (s, c) = pose.yaw.sin_cos();
    let mut d = 0.0;
    while d < 20.0 {
        let x = pose.x + c * d;
        let y = pose.y + s * d;
        let i = (x / CELL as f64).floor() as i32;
        let j = (y / CELL as f64).floor() as i32;
        match scene.cell(i, j) {
            Some(cell) if cell.h <= 0.5 => d += 0.05,
            _ => return d,
        }
    }
    d
}

/// Nav cell centre coordinate in f64 (round numbers in episode files).
fn centre_f64(a: usize) -> f64 {
    // NAV_RES = 0.05 m, written in f64 so 0.05 stays 0.05
    (a as f64 + 0.5) * 0.05
}

/// Samples one episode in `scene`, or `None` if this attempt found no valid start.
pub fn sample_episode(scene: &Scene, rng: &mut Rng, id: u64) -> Option<Episode> {
    sample_episode_within(scene, rng, id, START_MIN_M, START_MAX_M)
}

/// [`sample_episode`] with the start `min_m..=max_m` geodesic from the goal instead of the
/// task's 1.5-5.0 m (a training curriculum; evaluation episodes keep the task's range).
pub fn sample_episode_within(
    scene: &Scene,
    rng: &mut Rng,
    id: u64,
    min_m: f64,
    max_m: f64,
) -> Option<Episode> {
    let cells: Vec<(usize, usize)> = scene.nav.navigable_cells().collect();
    sample_with_cells(scene, &cells, rng, id, min_m, max_m)
}

fn sample_with_cells(
    scene: &Scene,
    cells: &[(usize, usize)],
    rng: &mut Rng,
    id: u64,
    min_m: f64,
    max_m: f64,
) -> Option<Episode> {
    if cells.is_empty() {
        return None;
    }
    let (ga, gb) = cells[rng.index(cells.len())];
    let (gx, gy) = NavGrid::centre_of(ga, gb);
    let goal_yaw = rng.range_f64(-core::f64::consts::PI, core::f64::consts::PI);
    let goal = Pose::new(centre_f64(ga), centre_f64(gb), goal_yaw);
    if view_clearance(scene, goal) < 1.0 {
        return None;
    }
    let field = DistanceField::from_goal(&scene.nav, gx, gy, max_m as f32 + 0.3)?;
    let mut starts = Vec::new();
    for (k, &d) in field.dist.iter().enumerate() {
        if d.is_finite() && (d as f64) >= min_m && (d as f64) <= max_m {
            starts.push(k);
        }
    }
    if starts.is_empty() {
        return None;
    }
    let k = starts[rng.index(starts.len())];
    let (sa, sb) = (k % field.nx, k / field.nx);
    let (sx, sy) = NavGrid::centre_of(sa, sb);
    let geodesic = field.at(sx, sy) as f64;
    if !(min_m..=max_m).contains(&geodesic) {
        return None;
    }
    let off = rng
        .range_f64(START_ANGLE_MIN_DEG, START_ANGLE_MAX_DEG)
        .to_radians();
    let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
    let start = Pose::new(
        centre_f64(sa),
        centre_f64(sb),
        wrap_angle(goal_yaw + sign * off),
    );
    Some(Episode {
        id,
        scene_seed: scene.seed,
        start,
        goal,
        geodesic_m: geodesic,
    })
}

/// Samples `count` episodes in one scene (ids `first_id..`), deterministically from `seed`.
pub fn sample_episodes_in_scene(
    scene: &Scene,
    count: usize,
    seed: u64,
    first_id: u64,
) -> Result<Vec<Episode>, SimError> {
    let mut rng = Rng::new(mix_seed(seed, scene.seed));
    let cells: Vec<(usize, usize)> = scene.nav.navigable_cells().collect();
    let mut out = Vec::with_capacity(count);
    let mut attempts = 0;
    while out.len() < count && attempts < count * 50 + 100 {
        attempts += 1;
        if let Some(e) = sample_with_cells(
            scene,
            &cells,
            &mut rng,
            first_id + out.len() as u64,
            START_MIN_M,
            START_MAX_M,
        ) {
            out.push(e);
        }
    }
    if out.len() < count {
        return Err(SimError::Sampling {
            scene: scene.seed,
            wanted: count,
            got: out.len(),
        });
    }
    Ok(out)
}

/// Samples `count` episodes spread round-robin over the split's scenes.
pub fn sample_episodes(split: Split, count: usize, seed: u64) -> Result<EpisodeSet, SimError> {
    let seeds = split.seeds();
    let mut episodes = Vec::with_capacity(count);
    for (k, &scene_seed) in seeds.iter().enumerate() {
        let n = count / seeds.len() + usize::from(k < count % seeds.len());
        if n == 0 {
            continue;
        }
        let scene = Scene::generate(scene_seed);
        let mut eps = sample_episodes_in_scene(&scene, n, seed, 0)?;
        episodes.append(&mut eps);
    }
    for (i, e) in episodes.iter_mut().enumerate() {
        e.id = i as u64;
    }
    Ok(EpisodeSet {
        version: EPISODE_FILE_VERSION,
        split: Some(split),
        max_steps: MAX_STEPS,
        seed,
        episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_start_in_front_of_the_goal_is_where_the_goal_camera_looks() {
        let ep = |sx: f64, sy: f64, gyaw_deg: f64| Episode {
            id: 0,
            scene_seed: 0,
            start: Pose::new(sx, sy, 0.0),
            goal: Pose::new(1.0, 1.0, gyaw_deg.to_radians()),
            geodesic_m: 1.0,
        };
        assert!(
            ep(2.0, 1.0, 0.0).starts_in_front_of_goal(),
            "east of a goal facing east"
        );
        assert!(!ep(0.0, 1.0, 0.0).starts_in_front_of_goal(), "west of it");
        assert!(
            ep(1.0, 0.5, -90.0).starts_in_front_of_goal(),
            "south of a goal facing south"
        );
        assert!(!ep(1.2, 1.5, -90.0).starts_in_front_of_goal());
    }

    #[test]
    fn curriculum_starts_lie_in_the_asked_range() {
        let scene = Scene::generate(crate::TRAIN_SCENE_SEEDS[0]);
        let mut rng = Rng::new(9);
        let eps: Vec<Episode> = (0..400)
            .filter_map(|id| sample_episode_within(&scene, &mut rng, id, 0.5, 2.0))
            .collect();
        assert!(
            eps.len() >= 40,
            "only {} episodes in 400 attempts",
            eps.len()
        );
        assert!(eps.iter().all(|e| (0.5..=2.0).contains(&e.geodesic_m)));
        assert!(
            eps.iter().any(|e| e.geodesic_m < 1.0),
            "no start within the 1 m success radius"
        );
    }

    #[test]
    fn success_rule() {
        assert!(is_success(0.5, 0.1, 0.0));
        assert!(!is_success(1.0, 0.0, 0.0), "1 m is not < 1 m");
        assert!(!is_success(0.2, 21f64.to_radians(), 0.0));
        // wrap: 359 deg vs 1 deg is 2 deg apart
        assert!(is_success(0.2, 359f64.to_radians(), 1f64.to_radians()));
    }

    #[test]
    fn spl_on_hand_made_outcomes() {
        let a = EpisodeOutcome {
            success: true,
            geodesic_start: 2.0,
            path_length: 4.0,
            ..Default::default()
        };
        let b = EpisodeOutcome {
            success: false,
            geodesic_start: 3.0,
            path_length: 3.0,
            ..Default::default()
        };
        let c = EpisodeOutcome {
            success: true,
            geodesic_start: 3.0,
            path_length: 2.5,
            ..Default::default()
        };
        assert_eq!(a.spl(), 0.5);
        assert_eq!(b.spl(), 0.0);
        assert_eq!(c.spl(), 1.0, "a path shorter than l (noise) is capped at 1");
        let m = summarize(&[a, b, c]);
        assert!((m.success_rate - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.spl - 0.5).abs() < 1e-12);
        assert_eq!(summarize(&[]).episodes, 0);
    }
}
