//! Agent motion: the Active Neural SLAM actuation-noise model and collision with sliding.
//!
//! Each action samples the whole relative motion `(dx forward m, dy lateral m, dtheta deg)`
//! in the pre-move robot frame from a Gaussian mixture (pick component by weight, then
//! `mean + L z`, `L` the Cholesky factor of the component covariance, `z ~ N(0, I3)`, no
//! truncation). It is applied as in the facts file: `dist = hypot(dx, dy)`,
//! `move_angle = atan2(-dy, dx)`, translate `dist` along the heading rotated
//! counter-clockwise by `move_angle`, then turn by `-dtheta` degrees.
//!
//! The translation is swept in sub-steps of at most 5 cm against the occupancy grid with
//! the agent disk; a blocked sub-step slides along the free axis (walls and furniture are
//! axis-aligned), and the motion counts as *collided* when it was shortened.

use crate::rng::Rng;
use crate::scene::{Scene, AGENT_RADIUS};
use runtime::Action;

/// Agent pose in world coordinates (metres, radians CCW from +x).
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose {
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Pose { x, y, yaw }
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let t = core::f64::consts::TAU;
    let mut r = a.rem_euclid(t);
    if r > core::f64::consts::PI {
        r -= t;
    }
    r
}

/// One mixture component: weight, mean (dx, dy, dtheta_deg) and lower-triangular
/// Cholesky factor of its covariance.
#[derive(Clone, Copy, Debug)]
pub struct Component {
    pub weight: f64,
    pub mean: [f64; 3],
    pub chol: [[f64; 3]; 3],
}

/// Cholesky factor of a symmetric positive-definite 3x3 matrix (row-major).
#[allow(clippy::needless_range_loop)] // index form mirrors the textbook recurrence
pub fn cholesky3(c: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut l = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let mut s = c[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                l[i][j] = s.max(0.0).sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    l
}

/// The ANS actuation-noise mixtures (numbers from the facts file).
#[derive(Clone, Debug)]
pub struct NoiseModel {
    pub forward: Vec<Component>,
    pub left: Vec<Component>,
    pub right: Vec<Component>,
}

fn comp(weight: f64, mean: [f64; 3], cov: [[f64; 3]; 3]) -> Component {
    Component {
        weight,
        mean,
        chol: cholesky3(cov),
    }
}

impl NoiseModel {
    pub fn active_neural_slam() -> Self {
        NoiseModel {
            forward: vec![
                comp(
                    0.579551,
                    [0.244986, 0.00221222, 0.0124581],
                    [
                        [1.3768e-5, -1.0901e-6, 3.6722e-7],
                        [-1.0901e-6, 6.708e-6, 6.5149e-6],
                        [3.6722e-7, 6.5149e-6, 3.2303e-5],
                    ],
                ),
                comp(
                    0.420449,
                    [0.246516, 0.00180695, 0.00472327],
                    [
                        [1.1163e-5, 3.1074e-7, 5.939e-6],
                        [3.1074e-7, 6.8101e-6, 3.7866e-6],
                        [5.939e-6, 3.7866e-6, 3.7954e-5],
                    ],
                ),
            ],
            left: vec![
                comp(
                    0.56855,
                    [-0.0015164, -0.0200573, 348.484],
                    [
                        [3.6654e-6, -4.1369e-7, -7.0415e-5],
                        [-4.1369e-7, 2.4048e-6, 1.5877e-4],
                        [-7.0415e-5, 1.5877e-4, 0.10488],
                    ],
                ),
                comp(
                    0.43145,
                    [-0.00156179, -0.0190304, 349.071],
                    [
                        [4.5141e-6, -2.5367e-7, 6.0259e-5],
                        [-2.5367e-7, 1.9402e-6, 8.814e-5],
                        [6.0259e-5, 8.814e-5, 0.069979],
                    ],
                ),
            ],
            right: vec![comp(
                1.0,
                [-0.000781959, 0.0194712, 11.0899],
                [
                    [5.2271e-6, -1.7065e-7, -8.5592e-5],
                    [-1.7065e-7, 2.3317e-6, 3.289e-4],
                    [-8.5592e-5, 3.289e-4, 0.2341],
                ],
            )],
        }
    }

    /// Samples (dx m, dy m, dtheta deg) for `action` in the ANS convention.
    pub fn sample(&self, action: Action, rng: &mut Rng) -> [f64; 3] {
        let comps = match action {
            Action::Forward => &self.forward,
            Action::TurnLeft => &self.left,
            Action::TurnRight => &self.right,
        };
        let u = rng.f64();
        let mut acc = 0.0;
        let mut c = &comps[comps.len() - 1];
        for k in comps {
            acc += k.weight;
            if u < acc {
                c = k;
                break;
            }
        }
        let z = [rng.normal(), rng.normal(), rng.normal()];
        let mut x = c.mean;
        for (i, xi) in x.iter_mut().enumerate() {
            for (j, zj) in z.iter().enumerate() {
                *xi += c.chol[i][j] * zj;
            }
        }
        x
    }
}

/// Converts an ANS sample to (forward-ish translation in the robot frame, yaw change):
/// returns (tx, ty) in the pre-move robot frame (x forward, y left) and dyaw in radians.
pub fn ans_to_relative(s: [f64; 3]) -> (f64, f64, f64) {
    let dist = s[0].hypot(s[1]);
    let move_angle = (-s[1]).atan2(s[0]);
    let tx = dist * move_angle.cos();
    let ty = dist * move_angle.sin();
    let dyaw = wrap_angle((-s[2]).to_radians());
    (tx, ty, dyaw)
}

/// Noise-free relative motion for an action: (tx, ty, dyaw).
pub fn nominal_relative(action: Action) -> (f64, f64, f64) {
    let (f, yaw) = action.nominal_motion();
    (f, 0.0, yaw)
}

/// Result of one move.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MoveResult {
    pub pose: Pose,
    /// Distance actually travelled (metres).
    pub distance: f64,
    pub collided: bool,
}

const SUBSTEP: f64 = 0.05;

/// Moves the agent disk from `pose` by (tx, ty) in the robot frame, sliding along
/// blocked axes, then turns by `dyaw`. Never ends overlapping an obstacle if it started
/// free.
pub fn apply_motion(scene: &Scene, pose: Pose, tx: f64, ty: f64, dyaw: f64) -> MoveResult {
    let (s, c) = pose.yaw.sin_cos();
    let wx = tx * c - ty * s;
    let wy = tx * s + ty * c;
    let len = wx.hypot(wy);
    let n = ((len / SUBSTEP).ceil() as usize).max(1);
    let (sx, sy) = (wx / n as f64, wy / n as f64);
    let r = AGENT_RADIUS;
    let free = |x: f64, y: f64| !scene.disk_collides(x as f32, y as f32, r);
    let (mut x, mut y) = (pose.x, pose.y);
    let mut dist = 0.0;
    let mut collided = false;
    if len > 0.0 {
        for _ in 0..n {
            if free(x + sx, y + sy) {
                x += sx;
                y += sy;
                dist += sx.hypot(sy);
            } else {
                collided = true;
                if sx != 0.0 && free(x + sx, y) {
                    x += sx;
                    dist += sx.abs();
                } else if sy != 0.0 && free(x, y + sy) {
                    y += sy;
                    dist += sy.abs();
                }
            }
        }
    }
    MoveResult {
        pose: Pose {
            x,
            y,
            yaw: wrap_angle(pose.yaw + dyaw),
        },
        distance: dist,
        collided,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_reconstructs_covariance() {
        let m = NoiseModel::active_neural_slam();
        let cov = [
            [5.2271e-6, -1.7065e-7, -8.5592e-5],
            [-1.7065e-7, 2.3317e-6, 3.289e-4],
            [-8.5592e-5, 3.289e-4, 0.2341],
        ];
        let l = m.right[0].chol;
        for i in 0..3 {
            for j in 0..3 {
                let v: f64 = (0..3).map(|k| l[i][k] * l[j][k]).sum();
                assert!(
                    (v - cov[i][j]).abs() < 1e-9 + 1e-6 * cov[i][j].abs(),
                    "({i},{j}) {v} vs {}",
                    cov[i][j]
                );
            }
        }
    }

    #[test]
    fn noise_means_match_the_ans_model() {
        let m = NoiseModel::active_neural_slam();
        let mut rng = Rng::new(7);
        let n = 20_000;
        let mean = |a: Action, rng: &mut Rng| {
            let mut acc = [0.0; 3];
            for _ in 0..n {
                let (tx, ty, dyaw) = ans_to_relative(m.sample(a, rng));
                acc[0] += tx;
                acc[1] += ty;
                acc[2] += dyaw.to_degrees();
            }
            acc.map(|v| v / n as f64)
        };
        let f = mean(Action::Forward, &mut rng);
        assert!((f[0] - 0.245).abs() < 0.005, "forward {f:?}");
        assert!(f[2].abs() < 0.5, "forward turn {f:?}");
        let l = mean(Action::TurnLeft, &mut rng);
        assert!((l[2] - 11.5).abs() < 0.5, "left {l:?}");
        assert!(l[1] > 0.0, "left turn drifts left: {l:?}");
        let r = mean(Action::TurnRight, &mut rng);
        assert!((r[2] + 11.1).abs() < 0.5, "right {r:?}");
        assert!(r[1] < 0.0, "right turn drifts right: {r:?}");
        // Forward samples spread: not a constant.
        let a = ans_to_relative(m.sample(Action::Forward, &mut rng));
        let b = ans_to_relative(m.sample(Action::Forward, &mut rng));
        assert_ne!(a, b);
    }

    #[test]
    fn wrap_angle_range() {
        for k in -20..20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -core::f64::consts::PI - 1e-12 && w <= core::f64::consts::PI + 1e-12);
            assert!(
                ((a - w) / core::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / core::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }
}
