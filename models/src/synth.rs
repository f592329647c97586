//! Procedural textured images with exactly known warps, for checking extractors.
//!
//! A [`Texture`] is a continuous function of the plane (overlapping random rectangles and
//! discs of random grey levels: lots of corners and edges). [`Texture::render`] samples it
//! through a homography with 4x4 supersampling, so an image and its warped copy have exact
//! ground-truth correspondences and no resampling artefacts.

use runtime::msg::Frame;

/// A 3x3 homography, row-major, mapping image pixel centres `(x, y, 1)` to texture coordinates.
pub type Homography = [[f64; 3]; 3];

pub const IDENTITY: Homography = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Applies `h` to `(x, y)`.
pub fn apply(h: &Homography, x: f64, y: f64) -> (f64, f64) {
    let w = h[2][0] * x + h[2][1] * y + h[2][2];
    (
        (h[0][0] * x + h[0][1] * y + h[0][2]) / w,
        (h[1][0] * x + h[1][1] * y + h[1][2]) / w,
    )
}

/// Inverse of `h` (panics on a singular matrix).
pub fn invert(h: &Homography) -> Homography {
    let m = h;
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    assert!(det.abs() > 1e-12, "singular homography");
    let c = |a: usize, b: usize, c: usize, d: usize| m[a][b] * m[c][d];
    let inv = [
        [
            c(1, 1, 2, 2) - c(1, 2, 2, 1),
            c(0, 2, 2, 1) - c(0, 1, 2, 2),
            c(0, 1, 1, 2) - c(0, 2, 1, 1),
        ],
        [
            c(1, 2, 2, 0) - c(1, 0, 2, 2),
            c(0, 0, 2, 2) - c(0, 2, 2, 0),
            c(0, 2, 1, 0) - c(0, 0, 1, 2),
        ],
        [
            c(1, 0, 2, 1) - c(1, 1, 2, 0),
            c(0, 1, 2, 0) - c(0, 0, 2, 1),
            c(0, 0, 1, 1) - c(0, 1, 1, 0),
        ],
    ];
    inv.map(|r| r.map(|v| v / det))
}

/// Product `a * b` (apply `b` first).
pub fn compose(a: &Homography, b: &Homography) -> Homography {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// Rotation by `deg` and scale `s` about `(cx, cy)`, then a shift `(tx, ty)`.
pub fn similarity(cx: f64, cy: f64, deg: f64, s: f64, tx: f64, ty: f64) -> Homography {
    let (sn, cs) = deg.to_radians().sin_cos();
    let (a, b) = (s * cs, s * sn);
    [
        [a, -b, cx - a * cx + b * cy + tx],
        [b, a, cy - b * cx - a * cy + ty],
        [0.0, 0.0, 1.0],
    ]
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    /// Rotated rectangle: centre, half sizes, angle (cos, sin).
    Rect {
        cx: f64,
        cy: f64,
        hw: f64,
        hh: f64,
        c: f64,
        s: f64,
    },
    Disc {
        cx: f64,
        cy: f64,
        r: f64,
    },
}

/// A random piecewise-constant texture over `[0, extent]^2`.
#[derive(Clone, Debug)]
pub struct Texture {
    shapes: Vec<(Shape, f32)>,
    background: f32,
    /// Uniform grid over the extent: per bin, indices of the shapes whose bounding box
    /// touches it (ascending, so the last covering one still wins).
    bins: Vec<Vec<u32>>,
    bin_size: f64,
    bins_per_side: usize,
}

const BIN: f64 = 16.0;

/// SplitMix64: small, deterministic, good enough for textures.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.unit()
    }
}

impl Texture {
    /// `n` shapes of 3..`max_size` px scattered over `[0, extent]^2`, seeded.
    pub fn random(seed: u64, extent: f64, n: usize, max_size: f64) -> Self {
        let mut r = Rng(seed);
        let mut shapes = Vec::with_capacity(n);
        for _ in 0..n {
            let (cx, cy) = (r.range(0.0, extent), r.range(0.0, extent));
            let grey = r.range(0.0, 1.0) as f32;
            let shape = if r.unit() < 0.7 {
                let a = r.range(0.0, std::f64::consts::PI);
                Shape::Rect {
                    cx,
                    cy,
                    hw: r.range(1.5, max_size / 2.0),
                    hh: r.range(1.5, max_size / 2.0),
                    c: a.cos(),
                    s: a.sin(),
                }
            } else {
                Shape::Disc {
                    cx,
                    cy,
                    r: r.range(1.5, max_size / 2.0),
                }
            };
            shapes.push((shape, grey));
        }
        let bins_per_side = (extent / BIN).ceil() as usize + 1;
        let mut bins = vec![Vec::new(); bins_per_side * bins_per_side];
        for (i, (shape, _)) in shapes.iter().enumerate() {
            let (cx, cy, r) = match *shape {
                Shape::Rect { cx, cy, hw, hh, .. } => (cx, cy, (hw * hw + hh * hh).sqrt()),
                Shape::Disc { cx, cy, r } => (cx, cy, r),
            };
            let lo = |v: f64| {
                ((v - r) / BIN)
                    .floor()
                    .clamp(0.0, (bins_per_side - 1) as f64) as usize
            };
            let hi = |v: f64| {
                ((v + r) / BIN)
                    .floor()
                    .clamp(0.0, (bins_per_side - 1) as f64) as usize
            };
            for by in lo(cy)..=hi(cy) {
                for bx in lo(cx)..=hi(cx) {
                    bins[by * bins_per_side + bx].push(i as u32);
                }
            }
        }
        Texture {
            shapes,
            background: 0.5,
            bins,
            bin_size: BIN,
            bins_per_side,
        }
    }

    /// Grey level in [0, 1] at texture point `(x, y)`: the last shape covering it.
    pub fn at(&self, x: f64, y: f64) -> f32 {
        if x < 0.0 || y < 0.0 {
            return self.background;
        }
        let (bx, by) = ((x / self.bin_size) as usize, (y / self.bin_size) as usize);
        if bx >= self.bins_per_side || by >= self.bins_per_side {
            return self.background;
        }
        for &i in self.bins[by * self.bins_per_side + bx].iter().rev() {
            let (shape, g) = &self.shapes[i as usize];
            let inside = match *shape {
                Shape::Rect {
                    cx,
                    cy,
                    hw,
                    hh,
                    c,
                    s,
                } => {
                    let (dx, dy) = (x - cx, y - cy);
                    (c * dx + s * dy).abs() <= hw && (-s * dx + c * dy).abs() <= hh
                }
                Shape::Disc { cx, cy, r } => (x - cx).powi(2) + (y - cy).powi(2) <= r * r,
            };
            if inside {
                return *g;
            }
        }
        self.background
    }

    /// Renders a `w x h` grey image whose pixel centre `(x, y)` shows texture point
    /// `h_img_to_tex(x, y)`, 4x4 supersampled; returned as an RGB frame (R = G = B).
    pub fn render(&self, w: u32, h: u32, h_img_to_tex: &Homography) -> Frame {
        let mut f = Frame::new(w, h);
        const SS: usize = 4;
        for y in 0..h as usize {
            for x in 0..w as usize {
                let mut acc = 0.0f32;
                for sy in 0..SS {
                    for sx in 0..SS {
                        let px = x as f64 + (sx as f64 + 0.5) / SS as f64 - 0.5;
                        let py = y as f64 + (sy as f64 + 0.5) / SS as f64 - 0.5;
                        let (tx, ty) = apply(h_img_to_tex, px, py);
                        acc += self.at(tx, ty);
                    }
                }
                let v = (acc / (SS * SS) as f32 * 255.0).round().clamp(0.0, 255.0) as u8;
                let i = (y * w as usize + x) * 3;
                f.rgb[i..i + 3].fill(v);
            }
        }
        f
    }
}

/// `n` varied textured frames (a new texture, rotation, scale and shift each), seeded; for
/// fitting data-dependent parts (VLAD centroids) until training-scene renders are used.
pub fn training_frames(n: usize, w: u32, h: u32, seed: u64) -> Vec<Frame> {
    let mut r = Rng(seed ^ 0x5EED_F00D);
    (0..n)
        .map(|i| {
            let tex = Texture::random(
                seed.wrapping_mul(1000).wrapping_add(i as u64),
                600.0,
                1400,
                r.range(10.0, 40.0),
            );
            let hm = similarity(
                0.0,
                0.0,
                r.range(-30.0, 30.0),
                r.range(0.7, 1.4),
                r.range(100.0, 300.0),
                r.range(100.0, 300.0),
            );
            tex.render(w, h, &hm)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invert_and_compose_round_trip() {
        let h = similarity(80.0, 60.0, 7.0, 1.1, 3.0, -2.0);
        let i = compose(&invert(&h), &h);
        for (r, row) in i.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-9);
            }
        }
        let (x, y) = apply(&h, 80.0, 60.0);
        assert!((x - 83.0).abs() < 1e-9 && (y - 58.0).abs() < 1e-9);
    }
}
