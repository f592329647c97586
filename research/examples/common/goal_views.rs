//! The views both "in front of the goal camera" examples learn from (`infront_probe`,
//! `infront_cnn`): one definition, so their figures are on the same kind of data.
use sim_backend::motion::Pose;
use sim_backend::nav::NavGrid;
use sim_backend::rng::Rng;
use sim_backend::Scene;

/// `n` poses at random navigable points 1.5–5 m from `goal`, facing within 30 degrees of
/// the goal's heading (where the scan ends up once it has found the goal's view); none if
/// no point qualifies.
pub fn view_poses(scene: &Scene, goal: Pose, n: usize, rng: &mut Rng) -> Vec<Pose> {
    let cells: Vec<(f32, f32)> = scene
        .nav
        .navigable_cells()
        .map(|(a, b)| NavGrid::centre_of(a, b))
        .filter(|&(x, y)| {
            let d = ((x as f64 - goal.x).powi(2) + (y as f64 - goal.y).powi(2)).sqrt();
            (1.5..=5.0).contains(&d)
        })
        .collect();
    if cells.is_empty() {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let (x, y) = cells[rng.index(cells.len())];
            let yaw = goal.yaw + rng.range_f64(-30.0, 30.0).to_radians();
            Pose::new(x as f64, y as f64, yaw)
        })
        .collect()
}

/// `pose`'s offset from `goal` along the goal camera's axis (> 0: in front of its plane)
/// and across it, metres.
pub fn offsets(goal: Pose, pose: Pose) -> (f64, f64) {
    let (c, s) = (goal.yaw.cos(), goal.yaw.sin());
    let (dx, dy) = (pose.x - goal.x, pose.y - goal.y);
    (dx * c + dy * s, -dx * s + dy * c)
}
