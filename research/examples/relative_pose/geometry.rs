//! Two-view geometry for a camera that moves on a floor: where was the goal image taken,
//! seen from here?
//!
//! The camera looks horizontally at a fixed height, so between the observation and the goal
//! view there is one rotation about the vertical axis (yaw `phi`) and a horizontal
//! translation. In camera coordinates (x right, y down, z forward) a point `X_obs` seen from
//! the observation is `X_goal = R_y(phi) X_obs + t`, `t = (tx, 0, tz)`. The essential matrix
//! `[t]x R_y(phi)` then has four non-zero entries, and each match (normalised image points
//! `(x1, y1)` here, `(x2, y2)` in the goal view) gives one linear equation in them:
//!
//! ```text
//! e0 * x2*y1 + e1 * y2*x1 + e2 * y2 + e3 * y1 = 0,   (e0, e1, e2, e3) = (-tz, tz c + tx s, tz s - tx c, tx)
//! ```
//!
//! Three matches fix the solution up to scale. [`estimate`] runs a small RANSAC over
//! triples, refits on the inliers, picks the sign of `t` by cheirality (points in front of
//! both cameras), and returns the goal camera's bearing and heading relative to the robot.
//! The distance is up to scale; [`PlanarPose::floor_scale_m`] offers a metric guess from the
//! known camera height (the lowest triangulated points are on the floor).
//!
//! Everything is on the stack: no allocation, so it could run in the control loop. It lives
//! in this research example, not in the runtime, until something there uses it (too few matches
//! reach it at the runtime's resolution from the start positions).
use nalgebra::{Matrix2, Matrix4, SymmetricEigen, Vector2, Vector4};

use runtime::features::{Features, MatchSet, MAX_KEYPOINTS};
use sim_backend::render::Pinhole;

/// Pinhole intrinsics in the extractor's pixel coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length in pixels (square pixels).
    pub f: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// The simulator renderer's camera (`sim_backend::render::Renderer::pinhole`).
    pub fn of(cam: &Pinhole) -> Self {
        Intrinsics {
            f: cam.f as f32,
            cx: cam.cx as f32,
            cy: cam.cy as f32,
        }
    }

    fn normalise(&self, u: f32, v: f32) -> (f32, f32) {
        ((u - self.cx) / self.f, (v - self.cy) / self.f)
    }
}

/// Settings of [`estimate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseConfig {
    /// Inlier threshold on the Sampson epipolar distance, in pixels.
    pub inlier_px: f32,
    /// RANSAC triples tried (drawn by a fixed generator, so results are repeatable).
    pub iterations: u32,
    /// Fewer inliers than this: no estimate.
    pub min_inliers: usize,
}

impl Default for PoseConfig {
    fn default() -> Self {
        PoseConfig {
            inlier_px: 1.5,
            iterations: 200,
            min_inliers: 6,
        }
    }
}

/// The goal view's pose relative to the robot's camera, distance up to scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanarPose {
    /// Direction from the robot to where the goal image was taken, in the robot's frame:
    /// radians, 0 = straight ahead, positive = to the left (counter-clockwise).
    pub bearing: f32,
    /// The goal camera's heading minus the robot's: radians, positive = the goal looks
    /// further to the left.
    pub yaw: f32,
    /// The robot's position in the goal camera's frame, unit length: `[lateral (right),
    /// forward]`. `forward > 0`: the robot stands in front of the goal camera (in the
    /// half-plane it looks into).
    pub robot_in_goal: [f32; 2],
    /// Matches consistent with the estimate.
    pub inliers: usize,
    /// Inliers that triangulate in front of both cameras (the sign of `t` is the one with
    /// more of them).
    pub in_front_both: usize,
    /// Smallest over second-smallest eigenvalue of the refit: near 1 the translation is not
    /// determined (pure rotation, or too little parallax).
    pub degeneracy: f32,
    /// Height below the camera of the lowest inlier, at unit baseline: the floor is
    /// `camera_height` below the camera, so `camera_height / lowest_drop` is a guess of the
    /// baseline in metres (too large when no floor point is matched).
    pub lowest_drop: f32,
}

impl PlanarPose {
    /// The baseline in metres if the lowest matched point is on the floor `camera_height_m`
    /// below the camera; `None` when no inlier lies below the camera.
    pub fn floor_scale_m(&self, camera_height_m: f32) -> Option<f32> {
        (self.lowest_drop > 1e-3).then(|| camera_height_m / self.lowest_drop)
    }

    /// Is the robot in front of the goal camera?
    pub fn robot_in_front(&self) -> bool {
        self.robot_in_goal[1] > 0.0
    }
}

/// Normalised correspondences of one match set, on the stack.
struct Correspondences {
    obs: [(f32, f32); MAX_KEYPOINTS],
    goal: [(f32, f32); MAX_KEYPOINTS],
    n: usize,
}

impl Correspondences {
    fn new(obs: &Features, goal: &Features, matches: &MatchSet, k: &Intrinsics) -> Self {
        let mut c = Correspondences {
            obs: [(0.0, 0.0); MAX_KEYPOINTS],
            goal: [(0.0, 0.0); MAX_KEYPOINTS],
            n: 0,
        };
        for p in &matches.pairs {
            let (Some(a), Some(b)) = (
                obs.keypoints.get(p.obs as usize),
                goal.keypoints.get(p.goal as usize),
            ) else {
                continue;
            };
            c.obs[c.n] = k.normalise(a.x, a.y);
            c.goal[c.n] = k.normalise(b.x, b.y);
            c.n += 1;
        }
        c
    }

    /// The equation's coefficient row of match `i`.
    fn row(&self, i: usize) -> Vector4<f64> {
        let (x1, y1) = self.obs[i];
        let (x2, y2) = self.goal[i];
        let (x1, y1, x2, y2) = (x1 as f64, y1 as f64, x2 as f64, y2 as f64);
        Vector4::new(x2 * y1, y2 * x1, y2, y1)
    }

    /// Squared norm of the residual's gradient in the image coordinates of match `i`.
    fn gradient(&self, i: usize, e: &Vector4<f64>) -> f64 {
        let (x1, y1) = self.obs[i];
        let (x2, y2) = self.goal[i];
        let (x1, y1, x2, y2) = (x1 as f64, y1 as f64, x2 as f64, y2 as f64);
        // First two components of E x1 = (e0 y1, e1 x1 + e2, e3 y1) and of
        // E^T x2 = (e1 y2, e0 x2 + e3, e2 y2).
        let ex1 = (e[0] * y1, e[1] * x1 + e[2]);
        let etx2 = (e[1] * y2, e[0] * x2 + e[3]);
        (ex1.0 * ex1.0 + ex1.1 * ex1.1 + etx2.0 * etx2.0 + etx2.1 * etx2.1).max(1e-18)
    }

    /// Sampson distance (normalised units) of match `i` to the epipolar geometry `e`.
    fn sampson(&self, i: usize, e: &Vector4<f64>) -> f64 {
        let r = e.dot(&self.row(i));
        (r * r / self.gradient(i, e)).sqrt()
    }
}

/// Null vector of the normal matrix `a` and its smallest / second-smallest eigenvalue ratio.
fn null_vector(a: Matrix4<f64>) -> (Vector4<f64>, f64) {
    let eig = SymmetricEigen::new(a);
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let (l0, l1) = (
        eig.eigenvalues[order[0]].max(0.0),
        eig.eigenvalues[order[1]].max(0.0),
    );
    let ratio = if l1 > 0.0 { l0 / l1 } else { 1.0 };
    (eig.eigenvectors.column(order[0]).into_owned(), ratio)
}

/// Rotation `(cos, sin)` and translation `(tx, tz)` from the four entries.
fn decompose(e: &Vector4<f64>) -> Option<((f64, f64), (f64, f64))> {
    let (tx, tz) = (e[3], -e[0]);
    let n2 = tx * tx + tz * tz;
    if n2 < 1e-12 {
        return None;
    }
    // (b, c') = [[tz, tx], [-tx, tz]] (cos, sin)  =>  (cos, sin) = [[tz, -tx], [tx, tz]] (b, c') / |t|^2.
    let c = (tz * e[1] - tx * e[2]) / n2;
    let s = (tx * e[1] + tz * e[2]) / n2;
    let r = (c * c + s * s).sqrt();
    if r < 1e-9 {
        return None;
    }
    let tn = n2.sqrt();
    Some(((c / r, s / r), (tx / tn, tz / tn)))
}

/// Depths `(z_obs, z_goal)` of match `i` under `(cos, sin)`, `t`: least squares over the
/// three projection equations.
fn triangulate(c: &Correspondences, i: usize, rot: (f64, f64), t: (f64, f64)) -> (f64, f64) {
    let (x1, y1) = c.obs[i];
    let (x2, y2) = c.goal[i];
    let (x1, y1, x2, y2) = (x1 as f64, y1 as f64, x2 as f64, y2 as f64);
    let (cs, sn) = rot;
    // z1 * a_k - z2 * b_k = r_k
    let rows = [
        (cs * x1 + sn, x2, -t.0),
        (cs - sn * x1, 1.0, -t.1),
        (y1, y2, 0.0),
    ];
    let mut m = Matrix2::<f64>::zeros();
    let mut rhs = Vector2::<f64>::zeros();
    for (a, b, r) in rows {
        let v = Vector2::new(a, -b);
        m += v * v.transpose();
        rhs += v * r;
    }
    match m.try_inverse() {
        Some(inv) => {
            let z = inv * rhs;
            (z[0], z[1])
        }
        None => (0.0, 0.0),
    }
}

/// xorshift64*: a fixed, allocation-free sample generator.
struct Draw(u64);

impl Draw {
    fn below(&mut self, n: usize) -> usize {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 33) % n as u64) as usize
    }
}

/// The goal view's pose relative to the observation from their matches, or `None` with
/// too few consistent matches (see [`PoseConfig::min_inliers`]).
pub fn estimate(
    obs: &Features,
    goal: &Features,
    matches: &MatchSet,
    k: &Intrinsics,
    cfg: &PoseConfig,
) -> Option<PlanarPose> {
    let c = Correspondences::new(obs, goal, matches, k);
    if c.n < cfg.min_inliers.max(3) {
        return None;
    }
    let thr = (cfg.inlier_px / k.f) as f64;
    let mut draw = Draw(0x9E37_79B9_7F4A_7C15 ^ c.n as u64);
    let (mut best_count, mut best_e) = (0usize, Vector4::zeros());
    for _ in 0..cfg.iterations {
        let i = draw.below(c.n);
        let j = draw.below(c.n);
        let l = draw.below(c.n);
        if i == j || j == l || i == l {
            continue;
        }
        let mut a = Matrix4::zeros();
        for m in [i, j, l] {
            let r = c.row(m);
            a += r * r.transpose();
        }
        let (e, _) = null_vector(a);
        let count = (0..c.n).filter(|&m| c.sampson(m, &e) < thr).count();
        if count > best_count {
            (best_count, best_e) = (count, e);
        }
    }
    if best_count < cfg.min_inliers {
        return None;
    }
    // Refit on the inliers, each row weighted by its Sampson gradient so the fit
    // minimises (approximately) the distance in the image rather than the algebraic
    // residual; re-select the inliers with each refit.
    let mut e = best_e;
    let mut degeneracy = 1.0;
    for _ in 0..4 {
        let mut a = Matrix4::zeros();
        let mut n = 0;
        for m in 0..c.n {
            if c.sampson(m, &e) < thr {
                let r = c.row(m) / c.gradient(m, &e).sqrt();
                a += r * r.transpose();
                n += 1;
            }
        }
        if n < cfg.min_inliers {
            break;
        }
        (e, degeneracy) = null_vector(a);
    }
    let inlier = |m: usize| c.sampson(m, &e) < thr;
    let inliers = (0..c.n).filter(|&m| inlier(m)).count();
    if inliers < cfg.min_inliers {
        return None;
    }
    let (rot, t) = decompose(&e)?;
    // Cheirality: the sign of t with more points in front of both cameras.
    let front = |t: (f64, f64)| {
        (0..c.n)
            .filter(|&m| inlier(m))
            .filter(|&m| {
                let (z1, z2) = triangulate(&c, m, rot, t);
                z1 > 0.0 && z2 > 0.0
            })
            .count()
    };
    let (pos, neg) = (front(t), front((-t.0, -t.1)));
    let t = if neg > pos { (-t.0, -t.1) } else { t };
    let (cs, sn) = rot;
    // X_goal = R X_obs + t: the goal camera's centre in the robot's frame is -R^T t, the
    // robot's centre in the goal camera's frame is t.
    let gx = -(cs * t.0 - sn * t.1);
    let gz = -(sn * t.0 + cs * t.1);
    // Camera x is to the right; bearing is counter-clockwise from straight ahead.
    let bearing = (-gx).atan2(gz) as f32;
    // R_y(phi) maps the robot's camera axes to the goal's: z_goal-axis in robot frame =
    // R^T (0,0,1) = (-sin, 0, cos), i.e. the goal looks towards x = -sin (to the left when
    // sin > 0, so counter-clockwise yaw = atan2(sin, cos)).
    let yaw = sn.atan2(cs) as f32;
    let mut lowest_drop = 0.0f64;
    for m in (0..c.n).filter(|&m| inlier(m)) {
        let (z1, z2) = triangulate(&c, m, rot, t);
        if z1 > 0.0 && z2 > 0.0 {
            lowest_drop = lowest_drop.max(c.obs[m].1 as f64 * z1);
        }
    }
    Some(PlanarPose {
        bearing,
        yaw,
        robot_in_goal: [t.0 as f32, t.1 as f32],
        inliers,
        in_front_both: pos.max(neg),
        degeneracy: degeneracy as f32,
        lowest_drop: lowest_drop as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::features::{Keypoint, MatchPair};

    /// Planar pose (x, y, yaw) of a camera in the world (yaw counter-clockwise, x, y on the
    /// floor); a world point is (x, y, height).
    fn project(
        k: &Intrinsics,
        cam: (f32, f32, f32),
        height: f32,
        p: (f32, f32, f32),
    ) -> Option<(f32, f32)> {
        let (sin, cos) = cam.2.sin_cos();
        let (dx, dy) = (p.0 - cam.0, p.1 - cam.1);
        let z = dx * cos + dy * sin;
        let lat = -dx * sin + dy * cos;
        if z < 0.1 {
            return None;
        }
        Some((k.cx - k.f * lat / z, k.cy + k.f * (height - p.2) / z))
    }

    /// Features of two cameras looking at the same scattered points, all matched.
    fn scene(
        robot: (f32, f32, f32),
        goal: (f32, f32, f32),
        outliers: usize,
    ) -> (Box<Features>, Box<Features>, MatchSet, Intrinsics) {
        let k = Intrinsics::of(&sim_backend::render::Renderer::new(160, 120).pinhole());
        let (mut o, mut g) = (Features::boxed(160, 120, 8), Features::boxed(160, 120, 8));
        let mut m = MatchSet::default();
        let mut draw = Draw(7);
        let mut tries = 0;
        while m.pairs.len() < 40 && tries < 10_000 {
            tries += 1;
            // Points on walls and floor 3-8 m ahead of the goal, heights 0-2.6 m.
            let (sin, cos) = goal.2.sin_cos();
            let d = 3.0 + draw.below(500) as f32 / 100.0;
            let lat = -3.0 + draw.below(600) as f32 / 100.0;
            let h = if draw.below(3) == 0 {
                0.0
            } else {
                draw.below(260) as f32 / 100.0
            };
            let p = (
                goal.0 + d * cos - lat * sin,
                goal.1 + d * sin + lat * cos,
                h,
            );
            let (Some(a), Some(b)) = (project(&k, robot, 1.25, p), project(&k, goal, 1.25, p))
            else {
                continue;
            };
            if !(0.0..160.0).contains(&a.0) || !(0.0..160.0).contains(&b.0) {
                continue;
            }
            let mut b = b;
            if m.pairs.len() < outliers {
                b = (draw.below(160) as f32, draw.below(120) as f32);
            }
            let i = o.keypoints.len() as u16;
            let _ = o.keypoints.push(Keypoint {
                x: a.0,
                y: a.1,
                ..Keypoint::default()
            });
            let _ = g.keypoints.push(Keypoint {
                x: b.0,
                y: b.1,
                ..Keypoint::default()
            });
            let _ = m.pairs.push(MatchPair { obs: i, goal: i });
        }
        (o, g, m, k)
    }

    fn wrap(a: f32) -> f32 {
        (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
    }

    #[test]
    fn recovers_bearing_yaw_and_side_of_the_goal() {
        // (robot, goal) planar poses; bearing = direction to the goal from the robot.
        let cases = [
            ((0.0, 0.0, 0.0), (2.0, 0.5, 0.2)),
            ((0.0, 0.0, 0.3), (1.0, 1.5, -0.1)),
            // The robot 1.5 m in front of the goal, facing the same way: the goal is behind.
            ((1.5, 0.2, 0.0), (0.0, 0.0, 0.1)),
            ((0.0, 0.0, 0.0), (0.0, -1.0, 0.4)),
        ];
        for (robot, goal) in cases {
            let (o, g, m, k) = scene(robot, goal, 0);
            let est = estimate(&o, &g, &m, &k, &PoseConfig::default())
                .unwrap_or_else(|| panic!("no estimate for {robot:?} -> {goal:?}"));
            let bearing = (goal.1 - robot.1).atan2(goal.0 - robot.0) - robot.2;
            assert!(
                wrap(est.bearing - bearing).abs() < 0.02,
                "bearing {} vs {bearing} for {robot:?} -> {goal:?}",
                est.bearing
            );
            assert!(
                wrap(est.yaw - (goal.2 - robot.2)).abs() < 0.01,
                "yaw {} for {robot:?} -> {goal:?}",
                est.yaw
            );
            let (s, c) = goal.2.sin_cos();
            let ahead = (robot.0 - goal.0) * c + (robot.1 - goal.1) * s;
            assert_eq!(est.robot_in_front(), ahead > 0.0, "{robot:?} -> {goal:?}");
            // Floor points are matched, so the floor gives the baseline.
            let base = ((goal.0 - robot.0).powi(2) + (goal.1 - robot.1).powi(2)).sqrt();
            let scale = est.floor_scale_m(1.25).expect("floor points");
            assert!((scale - base).abs() < 0.05 * base, "{scale} vs {base}");
        }
    }

    #[test]
    fn outliers_are_rejected() {
        let (robot, goal) = ((0.0, 0.0, 0.0), (2.0, 0.5, 0.2));
        let (o, g, m, k) = scene(robot, goal, 12);
        let est = estimate(&o, &g, &m, &k, &PoseConfig::default()).expect("estimate");
        assert!(est.inliers >= 28 && est.inliers <= 31, "{}", est.inliers);
        // A few random matches fall within 1.5 px of the epipolar curves and stay in; the
        // estimate moves by a few degrees (a turn step is 10).
        let bearing = (0.5f32).atan2(2.0);
        assert!(wrap(est.bearing - bearing).abs() < 0.07, "{est:?}");
        assert!(wrap(est.yaw - 0.2).abs() < 0.05, "{est:?}");
        assert!(!est.robot_in_front(), "{est:?}");
    }

    #[test]
    fn too_few_matches_give_no_estimate() {
        let (o, g, mut m, k) = scene((0.0, 0.0, 0.0), (2.0, 0.5, 0.2), 0);
        m.pairs.truncate(5);
        assert!(estimate(&o, &g, &m, &k, &PoseConfig::default()).is_none());
    }
}
