//! Geometric verification of matches for a camera that moves in a plane.
//!
//! Descriptor matching alone keeps many wrong pairs once the goal is more than a metre or two
//! away: with XFeat at 160x120 and K = 256, fewer than one match in ten is correct at 2 m
//! (`kprl-eval match-range`). Correct matches obey the two views' epipolar geometry; wrong
//! ones mostly do not. The robot's camera moves in the floor plane and turns about its own
//! vertical axis, so the essential matrix `E = [t]x R` (R a rotation about the camera's y
//! axis, t in the x-z plane) has only four non-zero entries:
//!
//! ```text
//!     | 0   e01  0  |
//! E = | e10  0  e12 |        b^T E a = 0 for the rays a (observation) and b (goal)
//!     | 0   e21  0  |
//! ```
//!
//! Each match gives one linear equation in `(e01, e10, e12, e21)`, so three matches fix a
//! hypothesis (its null vector). [`PlanarVerifier::verify`] runs a deterministic RANSAC over
//! such triples, scores each hypothesis by the matches within `max_error_px` (Sampson
//! distance) of their epipolar line, refits the best on its inliers and keeps only those.
//! Fewer than `min_inliers` agreeing matches mean no consensus: every match is dropped.
//! No allocation; the work is `iterations x n` small dot products (a few µs at n = 50).

use heapless::Vec as HVec;
use nalgebra::{Matrix4, SymmetricEigen, Vector4};

use crate::features::{Features, MatchPair, MAX_KEYPOINTS};

/// Square-pixel pinhole intrinsics of the extractor's input image. Keypoint `(x, y)` is the
/// pixel whose centre is at `(x + 0.5, y + 0.5)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length, pixels.
    pub f: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// A `width` x `height` image with horizontal field of view `hfov_deg`, principal point
    /// at the centre.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        Intrinsics {
            f: (width as f64 / 2.0) / (hfov_deg.to_radians() / 2.0).tan(),
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// The ray `(x, y, 1)` through keypoint pixel `(u, v)`.
    #[inline]
    pub fn ray(&self, u: f32, v: f32) -> [f64; 3] {
        [
            (u as f64 + 0.5 - self.cx) / self.f,
            (v as f64 + 0.5 - self.cy) / self.f,
            1.0,
        ]
    }
}

/// Settings of [`PlanarVerifier`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanarEpipolarConfig {
    /// A match agrees with a hypothesis when its Sampson distance is at most this, pixels.
    pub max_error_px: f32,
    /// Fewer agreeing matches than this is no consensus: all matches are dropped.
    pub min_inliers: usize,
    /// RANSAC hypotheses (triples of matches) tried per call.
    pub iterations: usize,
}

impl Default for PlanarEpipolarConfig {
    fn default() -> Self {
        PlanarEpipolarConfig {
            max_error_px: 2.0,
            min_inliers: 6,
            iterations: 200,
        }
    }
}

/// A `PX:MIN` string that is not a [`PlanarEpipolarConfig`].
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("match verification {0:?}: {1} (expected PX:MIN, e.g. 2:6: the inlier threshold in pixels > 0, the minimum consensus >= 3)")]
pub struct ParseVerifyError(String, &'static str);

impl std::str::FromStr for PlanarEpipolarConfig {
    type Err = ParseVerifyError;

    /// `PX:MIN`: `max_error_px` and `min_inliers`; the default iterations.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |why| ParseVerifyError(s.to_string(), why);
        let (px, min) = s.split_once(':').ok_or_else(|| err("no ':'"))?;
        let max_error_px: f32 = px.trim().parse().map_err(|_| err("PX is not a number"))?;
        let min_inliers: usize = min.trim().parse().map_err(|_| err("MIN is not a count"))?;
        if !(max_error_px > 0.0 && max_error_px.is_finite()) {
            return Err(err("PX must be > 0"));
        }
        if min_inliers < 3 {
            return Err(err("MIN must be >= 3"));
        }
        Ok(PlanarEpipolarConfig {
            max_error_px,
            min_inliers,
            ..Default::default()
        })
    }
}

/// The planar essential matrix's four entries `(e01, e10, e12, e21)`, unit norm.
pub type PlanarEssential = [f64; 4];

/// Reusable RANSAC state (a few KB): build once, call [`PlanarVerifier::verify`] every step.
#[derive(Clone, Debug)]
pub struct PlanarVerifier {
    pub cfg: PlanarEpipolarConfig,
    pub intrinsics: Intrinsics,
    /// The linear equation of each match.
    coeffs: [[f64; 4]; MAX_KEYPOINTS],
    /// The epipolar terms of each match: the rays a (observation) and b (goal).
    rays: [([f64; 3], [f64; 3]); MAX_KEYPOINTS],
    side: [Side; MAX_KEYPOINTS],
    /// Whether `+t` (not `-t`) won the last [`Self::count`].
    forward: bool,
    inliers: [bool; MAX_KEYPOINTS],
    best: [bool; MAX_KEYPOINTS],
}

/// Where a match's triangulated point lies for a hypothesis's translation `t`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    /// Off its epipolar line, or in front of one camera and behind the other.
    Neither,
    /// In front of both cameras for `t`.
    Front,
    /// In front of both for `-t`.
    Behind,
    /// No depth to tell (a ray along the translation, or no translation): either.
    Both,
}

/// The rotation and translation direction of a planar essential matrix: `X_goal = R X_obs
/// + t`, R a rotation by `yaw` about the camera's y axis, `t = (tx, 0, tz)` up to sign and
/// scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanarMotion {
    pub cos_yaw: f64,
    pub sin_yaw: f64,
    pub tx: f64,
    pub tz: f64,
}

impl PlanarMotion {
    /// `E = [t]x R` has `e01 = -tz`, `e21 = tx`, `e10 = tz cos + tx sin`, `e12 = tz sin -
    /// tx cos`.
    pub fn from_essential(e: &PlanarEssential) -> Option<Self> {
        let [e01, e10, e12, e21] = *e;
        let (tx, tz) = (e21, -e01);
        let t2 = tx * tx + tz * tz;
        if t2 < 1e-12 {
            return None;
        }
        let c = (tz * e10 - tx * e12) / t2;
        let s = (tx * e10 + tz * e12) / t2;
        let n = c.hypot(s);
        if n < 1e-12 {
            return None;
        }
        Some(PlanarMotion {
            cos_yaw: c / n,
            sin_yaw: s / n,
            tx,
            tz,
        })
    }

    /// The goal camera's heading relative to the observation's, radians, positive when the
    /// goal looks further left (counter-clockwise seen from above).
    pub fn yaw_left(&self) -> f64 {
        self.sin_yaw.atan2(self.cos_yaw)
    }

    /// Direction of the goal camera's position from the observation camera, radians from
    /// its optical axis, positive to the left: `-R^T t` in the observation's frame.
    pub fn bearing_left(&self) -> f64 {
        let (c, s) = (self.cos_yaw, self.sin_yaw);
        let x = -(c * self.tx - s * self.tz);
        let z = -(s * self.tx + c * self.tz);
        (-x).atan2(z)
    }

    /// Depths of the point seen along `a` (observation) and `b` (goal) for `+t`: from
    /// `z_g b = z_o R a + t` in x and z.
    fn side(&self, a: &[f64; 3], b: &[f64; 3]) -> Side {
        let ra0 = self.cos_yaw * a[0] + self.sin_yaw * a[2];
        let ra2 = -self.sin_yaw * a[0] + self.cos_yaw * a[2];
        let det = ra0 - b[0] * ra2;
        let z_g = (self.tz * ra0 - self.tx * ra2) / det;
        let z_o = (b[0] * self.tz - self.tx) / det;
        if !z_g.is_finite() || !z_o.is_finite() || det.abs() < 1e-9 {
            return Side::Both;
        }
        match (z_o > 0.0, z_g > 0.0) {
            (true, true) => Side::Front,
            (false, false) => Side::Behind,
            _ => Side::Neither,
        }
    }
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn det3(m: [[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// The null vector of three equations in four unknowns (the generalised cross product),
/// unit norm; `None` when the three are (nearly) dependent.
fn null_vector(r: [&[f64; 4]; 3]) -> Option<PlanarEssential> {
    let mut p = [0.0; 4];
    for (k, pk) in p.iter_mut().enumerate() {
        let mut m = [[0.0; 3]; 3];
        for (row, eq) in m.iter_mut().zip(r) {
            let mut c = 0;
            for (j, &v) in eq.iter().enumerate() {
                if j != k {
                    row[c] = v;
                    c += 1;
                }
            }
        }
        let d = det3(m);
        *pk = if k % 2 == 0 { d } else { -d };
    }
    normalised(p)
}

/// A true planar essential matrix has `e10^2 + e12^2 = e01^2 + e21^2` (both are |t|^2).
/// Hypotheses far from it are degenerate fits (all points on one image row or column) that
/// random pairs agree with by chance.
fn is_planar(e: &PlanarEssential) -> bool {
    let rows = e[1] * e[1] + e[2] * e[2];
    let cols = e[0] * e[0] + e[3] * e[3];
    (rows - cols).abs() <= MAX_IMBALANCE * (rows + cols)
}

/// How far from `is_planar`'s equality a hypothesis may be (noise in three matches).
const MAX_IMBALANCE: f64 = 0.25;

fn normalised(p: [f64; 4]) -> Option<PlanarEssential> {
    let n = p.iter().map(|v| v * v).sum::<f64>().sqrt();
    (n > 1e-12 && n.is_finite()).then(|| p.map(|v| v / n))
}

impl PlanarVerifier {
    pub fn new(cfg: PlanarEpipolarConfig, intrinsics: Intrinsics) -> Box<Self> {
        Box::new(PlanarVerifier {
            cfg,
            intrinsics,
            coeffs: [[0.0; 4]; MAX_KEYPOINTS],
            rays: [([0.0; 3], [0.0; 3]); MAX_KEYPOINTS],
            side: [Side::Neither; MAX_KEYPOINTS],
            forward: true,
            inliers: [false; MAX_KEYPOINTS],
            best: [false; MAX_KEYPOINTS],
        })
    }

    /// Squared Sampson distance of match `i` to hypothesis `e`, in pixels squared.
    #[inline]
    fn sq_error(&self, i: usize, e: &PlanarEssential) -> f64 {
        let (a, b) = &self.rays[i];
        let [e01, e10, e12, e21] = *e;
        let ea = [e01 * a[1], e10 * a[0] + e12 * a[2], e21 * a[1]];
        let etb = [e10 * b[1], e01 * b[0] + e21 * b[2]];
        let r = b[0] * ea[0] + b[1] * ea[1] + b[2] * ea[2];
        let den = ea[0] * ea[0] + ea[1] * ea[1] + etb[0] * etb[0] + etb[1] * etb[1];
        if den <= 1e-300 {
            return f64::INFINITY;
        }
        self.intrinsics.f * self.intrinsics.f * r * r / den
    }

    /// Marks the inliers of `e` in `self.inliers`; returns their number. An inlier is near
    /// its epipolar line and its point lies in front of both cameras (cheirality): `e` and
    /// `-e` are the same constraint with opposite translations, so the sign with more
    /// points in front wins. Without this, a match sliding toward the epipole (the wrong
    /// way for the motion) would count as well as one sliding away.
    fn count(&mut self, n: usize, e: &PlanarEssential) -> usize {
        let t2 = (self.cfg.max_error_px as f64).powi(2);
        let Some(motion) = PlanarMotion::from_essential(e) else {
            return 0;
        };
        let (mut fwd, mut back) = (0, 0);
        for i in 0..n {
            let side = if self.sq_error(i, e) <= t2 {
                let (a, b) = &self.rays[i];
                motion.side(a, b)
            } else {
                Side::Neither
            };
            self.side[i] = side;
            fwd += matches!(side, Side::Front | Side::Both) as usize;
            back += matches!(side, Side::Behind | Side::Both) as usize;
        }
        self.forward = fwd >= back;
        let keep = if self.forward {
            Side::Front
        } else {
            Side::Behind
        };
        for i in 0..n {
            self.inliers[i] = self.side[i] == keep || self.side[i] == Side::Both;
        }
        fwd.max(back)
    }

    /// The least-squares hypothesis of the matches marked in `self.best`.
    fn refit(&self, n: usize) -> Option<PlanarEssential> {
        let mut m = Matrix4::<f64>::zeros();
        for i in (0..n).filter(|&i| self.best[i]) {
            let c = Vector4::from(self.coeffs[i]);
            m += c * c.transpose();
        }
        let eig = SymmetricEigen::new(m);
        let (k, _) = eig
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))?;
        let v = eig.eigenvectors.column(k);
        normalised([v[0], v[1], v[2], v[3]])
    }

    /// Keeps in `pairs` only the matches that agree with the best planar epipolar geometry
    /// between `obs` and `goal`, in their order; drops them all without a consensus of
    /// `min_inliers`. Returns the relative motion when there is one, its translation
    /// pointing the way that puts the kept points in front of both cameras.
    pub fn verify(
        &mut self,
        obs: &Features,
        goal: &Features,
        pairs: &mut HVec<MatchPair, MAX_KEYPOINTS>,
    ) -> Option<PlanarMotion> {
        let n = pairs.len();
        let need = self.cfg.min_inliers.max(3);
        if n < need {
            pairs.clear();
            return None;
        }
        for (i, p) in pairs.iter().enumerate() {
            let ko = &obs.keypoints[p.obs as usize];
            let kg = &goal.keypoints[p.goal as usize];
            let a = self.intrinsics.ray(ko.x, ko.y);
            let b = self.intrinsics.ray(kg.x, kg.y);
            self.rays[i] = (a, b);
            self.coeffs[i] = [b[0] * a[1], b[1] * a[0], b[1] * a[2], b[2] * a[1]];
        }
        // Seeded by n alone: the same matches give the same answer every run.
        let mut rng = 0x6B70_726C_u64 ^ n as u64;
        let mut best_count = 0;
        let mut best_e = None;
        for _ in 0..self.cfg.iterations {
            let i = (splitmix64(&mut rng) % n as u64) as usize;
            let j = (splitmix64(&mut rng) % n as u64) as usize;
            let k = (splitmix64(&mut rng) % n as u64) as usize;
            if i == j || j == k || i == k {
                continue;
            }
            let e = null_vector([&self.coeffs[i], &self.coeffs[j], &self.coeffs[k]]);
            let Some(e) = e.filter(is_planar) else {
                continue;
            };
            let c = self.count(n, &e);
            if c > best_count {
                best_count = c;
                best_e = Some((e, self.forward));
                self.best[..n].copy_from_slice(&self.inliers[..n]);
            }
        }
        if best_count >= 4 {
            if let Some(e) = self.refit(n).filter(is_planar) {
                let c = self.count(n, &e);
                if c >= best_count {
                    best_count = c;
                    best_e = Some((e, self.forward));
                    self.best[..n].copy_from_slice(&self.inliers[..n]);
                }
            }
        }
        if best_count < need {
            pairs.clear();
            return None;
        }
        let mut w = 0;
        for r in 0..n {
            if self.best[r] {
                pairs[w] = pairs[r];
                w += 1;
            }
        }
        pairs.truncate(w);
        let (e, forward) = best_e?;
        let m = PlanarMotion::from_essential(&e)?;
        Some(if forward {
            m
        } else {
            PlanarMotion {
                tx: -m.tx,
                tz: -m.tz,
                ..m
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Keypoint;

    /// Features holding the given pixel positions (descriptors unused here).
    fn features(points: &[(f32, f32)]) -> Box<Features> {
        let mut f = Features::boxed(160, 120, 8);
        for &(x, y) in points {
            let _ = f.keypoints.push(Keypoint {
                x,
                y,
                ..Keypoint::default()
            });
        }
        f
    }

    /// Pixel of camera-frame point `p` (None behind the camera or outside the image).
    fn project(cam: &Intrinsics, p: [f64; 3]) -> Option<(f32, f32)> {
        if p[2] <= 0.1 {
            return None;
        }
        let u = cam.f * p[0] / p[2] + cam.cx - 0.5;
        let v = cam.f * p[1] / p[2] + cam.cy - 0.5;
        ((0.0..160.0).contains(&u) && (0.0..120.0).contains(&v)).then_some((u as f32, v as f32))
    }

    /// `n_true` points seen from two planar poses plus `n_false` random pairs.
    fn scene(
        n_true: usize,
        n_false: usize,
        yaw: f64,
        t: [f64; 2],
    ) -> (Box<Features>, Box<Features>, usize) {
        let cam = Intrinsics::from_hfov(160, 120, 90.0);
        let mut rng = 7u64;
        let mut uni = |a: f64, b: f64| {
            a + (b - a) * (splitmix64(&mut rng) >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut o, mut g) = (Vec::new(), Vec::new());
        let (s, c) = yaw.sin_cos();
        let mut n = 0;
        while n < n_true {
            // A point in the observation's camera frame, then in the goal's.
            let p = [uni(-3.0, 3.0), uni(-1.2, 1.0), uni(1.0, 6.0)];
            let q = [
                c * p[0] + s * p[2] + t[0],
                p[1],
                -s * p[0] + c * p[2] + t[1],
            ];
            if let (Some(a), Some(b)) = (project(&cam, p), project(&cam, q)) {
                o.push(a);
                g.push(b);
                n += 1;
            }
        }
        for _ in 0..n_false {
            o.push((uni(0.0, 159.0) as f32, uni(0.0, 119.0) as f32));
            g.push((uni(0.0, 159.0) as f32, uni(0.0, 119.0) as f32));
        }
        (features(&o), features(&g), n_true)
    }

    fn all_pairs(n: usize) -> HVec<MatchPair, MAX_KEYPOINTS> {
        (0..n as u16)
            .map(|i| MatchPair { obs: i, goal: i })
            .collect()
    }

    #[test]
    fn keeps_the_matches_of_a_planar_motion_and_drops_random_ones() {
        for (yaw, t) in [(0.3, [0.4, -1.5]), (-0.6, [-0.8, -0.5]), (0.0, [0.0, -2.0])] {
            let (o, g, n_true) = scene(20, 30, yaw, t);
            let mut pairs = all_pairs(50);
            let mut v = PlanarVerifier::new(
                PlanarEpipolarConfig::default(),
                Intrinsics::from_hfov(160, 120, 90.0),
            );
            let m = v.verify(&o, &g, &mut pairs).expect("a consensus");
            let got = m.yaw_left();
            // Up to 3 random pairs near the line pull the least-squares refit a little.
            assert!((got - yaw).abs() < 0.04, "yaw {yaw}: recovered {got}");
            // The goal camera sits at -R^T t in the observation's frame (x right, z ahead).
            let (s, c) = yaw.sin_cos();
            let goal = [-(c * t[0] - s * t[1]), -(s * t[0] + c * t[1])];
            let want = (-goal[0]).atan2(goal[1]);
            let bearing = m.bearing_left();
            assert!(
                (bearing - want).abs() < 0.05,
                "t {t:?}: bearing {bearing}, want {want}"
            );
            let true_kept = pairs.iter().filter(|p| (p.obs as usize) < n_true).count();
            let false_kept = pairs.len() - true_kept;
            assert!(
                true_kept >= 18,
                "yaw {yaw}: kept {true_kept} of {n_true} true matches"
            );
            assert!(
                false_kept <= 3,
                "yaw {yaw}: kept {false_kept} of 30 random pairs"
            );
        }
    }

    #[test]
    fn the_px_min_form_parses_and_bad_input_names_what_is_wrong() {
        let c: PlanarEpipolarConfig = "1.5:8".parse().unwrap();
        assert_eq!((c.max_error_px, c.min_inliers), (1.5, 8));
        for (bad, why) in [
            ("2", "no ':'"),
            ("x:6", "PX is not"),
            ("2:two", "MIN is not"),
            ("0:6", "PX must"),
            ("2:2", "MIN must"),
        ] {
            let e = bad.parse::<PlanarEpipolarConfig>().unwrap_err().to_string();
            assert!(e.contains(why) && e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn random_pairs_alone_have_no_consensus() {
        let (o, g, _) = scene(0, 40, 0.0, [0.0, -1.0]);
        let mut pairs = all_pairs(40);
        let mut v = PlanarVerifier::new(
            PlanarEpipolarConfig::default(),
            Intrinsics::from_hfov(160, 120, 90.0),
        );
        let e = v.verify(&o, &g, &mut pairs);
        assert!(
            e.is_none(),
            "consensus of {} random pairs: {e:?}",
            pairs.len()
        );
        assert!(pairs.is_empty());
    }

    #[test]
    fn too_few_matches_are_dropped_and_the_answer_is_deterministic() {
        let (o, g, _) = scene(5, 0, 0.2, [0.3, -1.0]);
        let mut pairs = all_pairs(5);
        let mut v = PlanarVerifier::new(
            PlanarEpipolarConfig::default(),
            Intrinsics::from_hfov(160, 120, 90.0),
        );
        assert!(v.verify(&o, &g, &mut pairs).is_none());
        assert!(pairs.is_empty());
        let (o, g, _) = scene(15, 15, 0.2, [0.3, -1.0]);
        let mut a = all_pairs(30);
        let mut b = all_pairs(30);
        v.verify(&o, &g, &mut a);
        v.verify(&o, &g, &mut b);
        assert_eq!(a, b);
    }
}
