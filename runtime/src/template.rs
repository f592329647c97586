//! Goal template search: where in the current view, and at what scale, does the goal image
//! appear?
//!
//! Keypoint matching finds the goal only within ~1.5 m of it in these scenes ([`docs/matching.md`](../../docs/matching.md)): from
//! farther away the goal's surfaces are 2-4x smaller and their texture is gone. What
//! survives the distance is the coarse colour layout. So the goal image is reduced to a tiny
//! colour image ([`TINY_W`] x [`TINY_H`] cells, zero-mean, unit-norm), and every step it is
//! compared by normalised cross-correlation with windows of the observation at the scales
//! [`SCALES`]. The windows are centred on the image's middle row: with the camera level and
//! at a fixed height, moving in the floor plane scales the scene about that row, so only the
//! horizontal position and the scale are searched. A summed-area table of the observation
//! makes each window's tiny image cost `TINY_W * TINY_H` lookups.
//!
//! No allocation after [`GoalTemplate::new`] (for frames of the size it was made for).

use crate::msg::Frame;

/// Tiny image width in cells.
pub const TINY_W: usize = 8;
/// Tiny image height in cells (keeps the 4:3 frame aspect).
pub const TINY_H: usize = 6;
/// Length of a tiny image: `TINY_W * TINY_H` cells of RGB.
pub const TINY_LEN: usize = TINY_W * TINY_H * 3;
/// Window sizes searched, as a fraction of the frame's side (1 = the whole frame).
pub const SCALES: [f32; 7] = [1.0, 0.8, 0.65, 0.5, 0.4, 0.33, 0.25];
/// Horizontal window stride as a fraction of the window's width.
const STRIDE: f32 = 1.0 / 8.0;

/// How a window is compared with the goal's tiny image (`control.template_score`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TemplateScore {
    /// A learned metric: `1 - |L (window - goal)|^2 / d_ref`, with `L`
    /// ([`METRIC_DIM`] x [`TINY_LEN`]) and `d_ref` (the median distance of non-matching
    /// pairs, so those score about 0 and a perfect match 1) fitted on renders of
    /// non-test scenes, positives being the window the goal view's visible surfaces project
    /// into (`kprl-train template-metric`, `runtime/data/README.md`). Clamped to -1..=1.
    #[default]
    Learned,
    /// Plain normalised cross-correlation, for comparisons (and policy files trained on it).
    Ncc,
}

impl TemplateScore {
    /// The config / metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            TemplateScore::Learned => "learned",
            TemplateScore::Ncc => "ncc",
        }
    }
}

/// Rows of the learned metric's projection.
pub const METRIC_DIM: usize = 32;

/// The fitted metric, little-endian: `b"KPTM"`, version, rows, cols (u32), `d_ref` (f32),
/// then the row-major projection (f32).
const LEARNED_METRIC: &[u8] = include_bytes!("../data/template_metric.bin");
const METRIC_HEADER: usize = 20;
// The embedded file has the shape the code reads (checked at compile time, so parsing
// cannot fail at run time).
const _: () = assert!(LEARNED_METRIC.len() == METRIC_HEADER + 4 * METRIC_DIM * TINY_LEN);

/// `L` and `d_ref` of [`TemplateScore::Learned`].
#[derive(Clone, Debug)]
struct Metric {
    proj: [[f32; TINY_LEN]; METRIC_DIM],
    d_ref: f32,
}

impl Metric {
    fn embedded() -> Box<Metric> {
        let f = |k: usize| {
            f32::from_le_bytes([
                LEARNED_METRIC[k],
                LEARNED_METRIC[k + 1],
                LEARNED_METRIC[k + 2],
                LEARNED_METRIC[k + 3],
            ])
        };
        let mut m = Box::new(Metric {
            proj: [[0.0; TINY_LEN]; METRIC_DIM],
            d_ref: f(16).max(1e-6),
        });
        for (r, row) in m.proj.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = f(METRIC_HEADER + 4 * (r * TINY_LEN + c));
            }
        }
        m
    }

    fn project(&self, v: &[f32; TINY_LEN], out: &mut [f32; METRIC_DIM]) {
        for (o, row) in out.iter_mut().zip(&self.proj) {
            *o = row.iter().zip(v).map(|(a, b)| a * b).sum();
        }
    }
}

/// The best window of one search.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TemplateMatch {
    /// Normalised cross-correlation with the goal's tiny image, -1..=1 (0: no goal set or
    /// a flat image).
    pub score: f32,
    /// The window's size as a fraction of the frame's (the goal looks this much smaller).
    pub scale: f32,
    /// The window centre's horizontal offset from the image centre, in half-widths (-1 =
    /// left edge, +1 = right edge): the goal's bearing is about `atan(offset)` for a 90
    /// degree field of view.
    pub offset: f32,
}

/// Width of [`TemplateMatch::row`].
pub const TEMPLATE_ROW: usize = 3;

impl TemplateMatch {
    /// What a policy network sees: `[score, scale, offset]`, each within -1..=1.
    pub fn row(&self) -> [f32; TEMPLATE_ROW] {
        [self.score, self.scale, self.offset]
    }
}

/// The goal's tiny image and the buffers to search observations for it.
#[derive(Clone, Debug)]
pub struct GoalTemplate {
    width: usize,
    height: usize,
    goal: [f32; TINY_LEN],
    has_goal: bool,
    /// Summed-area table of the last observation, `(width+1) * (height+1) * 3`.
    sat: Vec<u32>,
    window: [f32; TINY_LEN],
    /// `Some` for [`TemplateScore::Learned`].
    metric: Option<Box<Metric>>,
    /// The goal's tiny image through the metric's projection.
    goal_proj: [f32; METRIC_DIM],
}

impl GoalTemplate {
    /// Buffers for observations of `width` x `height` (the camera frame), with the learned
    /// score ([`TemplateScore::Learned`]).
    pub fn new(width: u32, height: u32) -> Self {
        Self::with_score(width, height, TemplateScore::default())
    }

    /// As [`Self::new`] with the given window score.
    pub fn with_score(width: u32, height: u32, score: TemplateScore) -> Self {
        let (w, h) = (width.max(1) as usize, height.max(1) as usize);
        GoalTemplate {
            width: w,
            height: h,
            goal: [0.0; TINY_LEN],
            has_goal: false,
            sat: vec![0; (w + 1) * (h + 1) * 3],
            window: [0.0; TINY_LEN],
            metric: (score == TemplateScore::Learned).then(Metric::embedded),
            goal_proj: [0.0; METRIC_DIM],
        }
    }

    /// Sets the goal from its image (any size: the tiny image is taken from block sums).
    pub fn set_goal(&mut self, goal: &Frame) {
        let (w, h) = (goal.width as usize, goal.height as usize);
        let mut sums = [0u32; TINY_LEN];
        let mut counts = [0u32; TINY_W * TINY_H];
        for y in 0..h {
            let cy = y * TINY_H / h.max(1);
            for x in 0..w {
                let cell = cy * TINY_W + x * TINY_W / w.max(1);
                counts[cell] += 1;
                let p = (y * w + x) * 3;
                for c in 0..3 {
                    sums[cell * 3 + c] += goal.rgb[p + c] as u32;
                }
            }
        }
        for (i, v) in self.goal.iter_mut().enumerate() {
            *v = sums[i] as f32 / counts[i / 3].max(1) as f32;
        }
        self.has_goal = w > 0 && h > 0;
        normalise(&mut self.goal);
        if let Some(m) = &self.metric {
            m.project(&self.goal, &mut self.goal_proj);
        }
    }

    /// Forgets the goal (searches score 0 until the next [`Self::set_goal`]).
    pub fn clear_goal(&mut self) {
        self.has_goal = false;
    }

    /// The goal's tiny image (zero mean, unit norm; all zero before [`Self::set_goal`]).
    pub fn goal_tiny(&self) -> &[f32; TINY_LEN] {
        &self.goal
    }

    /// Searches `obs` for the goal. A frame of another size than [`Self::new`]'s, or no
    /// goal, gives the default (score 0).
    pub fn search(&mut self, obs: &Frame) -> TemplateMatch {
        if !self.has_goal {
            return TemplateMatch::default();
        }
        let (goal, goal_proj) = (self.goal, self.goal_proj);
        // Taken out for the search so the window visitor can borrow it; put back below.
        let metric = self.metric.take();
        let mut proj = [0.0f32; METRIC_DIM];
        let mut best = TemplateMatch {
            score: f32::NEG_INFINITY,
            ..TemplateMatch::default()
        };
        let searched = self.for_each_window(obs, |scale, offset, window| {
            let score = match &metric {
                Some(m) => {
                    m.project(window, &mut proj);
                    let d: f32 = proj
                        .iter()
                        .zip(&goal_proj)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    (1.0 - d / m.d_ref).clamp(-1.0, 1.0)
                }
                None => window.iter().zip(&goal).map(|(a, b)| a * b).sum(),
            };
            if score > best.score {
                best = TemplateMatch {
                    score,
                    scale,
                    offset,
                };
            }
        });
        self.metric = metric;
        if searched {
            best
        } else {
            TemplateMatch::default()
        }
    }

    /// Calls `visit(scale, offset, tiny image)` for every window [`Self::search`] scores
    /// (fields as in [`TemplateMatch`]); false, and no call, for a frame of another size.
    pub fn for_each_window(
        &mut self,
        obs: &Frame,
        mut visit: impl FnMut(f32, f32, &[f32; TINY_LEN]),
    ) -> bool {
        let (w, h) = (self.width, self.height);
        if obs.width as usize != w || obs.height as usize != h {
            return false;
        }
        self.fill_sat(obs);
        for &s in &SCALES {
            let (ww, wh) = (w as f32 * s, h as f32 * s);
            let y0 = (h as f32 - wh) / 2.0;
            let slack = w as f32 - ww;
            let steps = (slack / (ww * STRIDE)).floor() as usize;
            for k in 0..=steps {
                let x0 = if steps == 0 {
                    slack / 2.0
                } else {
                    slack * k as f32 / steps as f32
                };
                self.window_tiny(x0, y0, ww, wh);
                let offset = (x0 + ww / 2.0 - w as f32 / 2.0) / (w as f32 / 2.0);
                visit(s, offset, &self.window);
            }
        }
        true
    }

    fn fill_sat(&mut self, f: &Frame) {
        let (w, h) = (self.width, self.height);
        let stride = (w + 1) * 3;
        for y in 0..h {
            let mut row = [0u32; 3];
            for x in 0..w {
                for (c, run) in row.iter_mut().enumerate() {
                    *run += f.rgb[(y * w + x) * 3 + c] as u32;
                    self.sat[(y + 1) * stride + (x + 1) * 3 + c] =
                        self.sat[y * stride + (x + 1) * 3 + c] + *run;
                }
            }
        }
    }

    /// The tiny image of the window `[x0, x0+ww) x [y0, y0+wh)` into `self.window`.
    fn window_tiny(&mut self, x0: f32, y0: f32, ww: f32, wh: f32) {
        let stride = (self.width + 1) * 3;
        let sat = &self.sat;
        let at = |x: usize, y: usize, c: usize| sat[y * stride + x * 3 + c] as f32;
        let edge = |origin: f32, size: f32, k: usize, n: usize, max: usize| {
            ((origin + size * k as f32 / n as f32).round() as usize).min(max)
        };
        for j in 0..TINY_H {
            let ya = edge(y0, wh, j, TINY_H, self.height - 1);
            let yb = edge(y0, wh, j + 1, TINY_H, self.height).max(ya + 1);
            for i in 0..TINY_W {
                let xa = edge(x0, ww, i, TINY_W, self.width - 1);
                let xb = edge(x0, ww, i + 1, TINY_W, self.width).max(xa + 1);
                let n = ((yb - ya) * (xb - xa)) as f32;
                for c in 0..3 {
                    let s = at(xb, yb, c) + at(xa, ya, c) - at(xa, yb, c) - at(xb, ya, c);
                    self.window[(j * TINY_W + i) * 3 + c] = s / n;
                }
            }
        }
        normalise(&mut self.window);
    }
}

/// Zero mean, unit norm (a flat image stays ~0 rather than dividing by 0).
fn normalise(v: &mut [f32]) {
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-3);
    v.iter_mut().for_each(|x| *x /= norm);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame of coloured vertical stripes with a bright block, deterministic.
    fn scene(w: u32, h: u32) -> Frame {
        let mut f = Frame::new(w, h);
        for y in 0..h as usize {
            for x in 0..w as usize {
                let p = (y * w as usize + x) * 3;
                let band = (x * 7 / w as usize) as u8;
                f.rgb[p] = 30 + band * 30;
                f.rgb[p + 1] = 200 - band * 25;
                f.rgb[p + 2] = if y < h as usize / 3 {
                    220
                } else {
                    40 + band * 10
                };
            }
        }
        f
    }

    /// `src` shrunk by `s` about (cx, middle row) into a grey frame: the goal seen from
    /// farther away, off to one side.
    fn shrink(src: &Frame, s: f32, cx: f32) -> Frame {
        let (w, h) = (src.width as usize, src.height as usize);
        let mut f = Frame::new(src.width, src.height);
        f.rgb.iter_mut().for_each(|v| *v = 90);
        for y in 0..h {
            for x in 0..w {
                let sx = (x as f32 + 0.5 - cx) / s + w as f32 / 2.0;
                let sy = (y as f32 + 0.5 - h as f32 / 2.0) / s + h as f32 / 2.0;
                if sx >= 0.0 && sy >= 0.0 && (sx as usize) < w && (sy as usize) < h {
                    let (d, o) = ((y * w + x) * 3, (sy as usize * w + sx as usize) * 3);
                    f.rgb[d..d + 3].copy_from_slice(&src.rgb[o..o + 3]);
                }
            }
        }
        f
    }

    #[test]
    fn finds_the_goal_at_its_scale_and_bearing() {
        for kind in [TemplateScore::Learned, TemplateScore::Ncc] {
            let goal = scene(160, 120);
            let mut t = GoalTemplate::with_score(160, 120, kind);
            assert_eq!(t.search(&goal).score, 0.0, "no goal set yet");
            t.set_goal(&goal);
            let same = t.search(&goal);
            assert!(same.score > 0.99 && same.scale == 1.0, "{kind:?} {same:?}");
            // Half size, centred at x = 120 (offset +0.5).
            let far = t.search(&shrink(&goal, 0.5, 120.0));
            assert!(far.score > 0.9, "{kind:?} {far:?}");
            assert_eq!(far.scale, 0.5, "{kind:?}");
            assert!((far.offset - 0.5).abs() < 0.1, "{kind:?} {far:?}");
            // A different view scores lower.
            let mut other = scene(160, 120);
            other.rgb.reverse();
            assert!(t.search(&other).score < far.score, "{kind:?}");
            // Wrong size: no answer rather than a panic.
            assert_eq!(t.search(&Frame::new(80, 60)), TemplateMatch::default());
            t.clear_goal();
            assert_eq!(t.search(&goal).score, 0.0);
        }
    }

    #[test]
    fn goal_of_another_size_is_accepted() {
        for kind in [TemplateScore::Learned, TemplateScore::Ncc] {
            let mut t = GoalTemplate::with_score(160, 120, kind);
            t.set_goal(&scene(320, 240));
            assert!(t.search(&scene(160, 120)).score > 0.95, "{kind:?}");
        }
    }

    /// The embedded metric is a real fit: finite, not all zero, a positive reference
    /// distance, and the learned score stays within -1..=1 on any window.
    #[test]
    fn embedded_metric_is_a_usable_fit() {
        let m = Metric::embedded();
        assert!(m.d_ref.is_finite() && m.d_ref > 0.0);
        let energy: f32 = m.proj.iter().flatten().map(|v| v * v).sum();
        assert!(energy.is_finite() && energy > 1.0, "{energy}");
        let mut t = GoalTemplate::new(160, 120);
        t.set_goal(&scene(160, 120));
        let mut noise = Frame::new(160, 120);
        let mut x = 12345u32;
        for v in noise.rgb.iter_mut() {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            *v = (x >> 24) as u8;
        }
        let s = t.search(&noise).score;
        assert!((-1.0..=1.0).contains(&s), "{s}");
    }
}
