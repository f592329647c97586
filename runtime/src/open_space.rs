//! How far can the robot drive straight ahead? An estimate from the current view alone.
//!
//! The scan heads for the heading where the goal template scored best. Where the goal is
//! not in view that heading is arbitrary, and often a wall a few centimetres away: failed
//! episodes of the scan averaged 28.5 blocked forward steps. A close wall
//! looks different from an open corridor in coarse image statistics (no floor or ceiling
//! band, one texture top to bottom, larger texels), so a linear model on them predicts the
//! free distance ahead: `free = exp(w . f + b)` metres, clamped to
//! [`MIN_FREE_M`]..=[`MAX_FREE_M`].
//!
//! The features `f` are, for each cell of a [`GRID_W`] x [`GRID_H`] grid over the frame, in
//! the centre columns [`BAND`] (the robot's path), the mean R, G, B and the mean absolute
//! horizontal and vertical luma step: [`FEATURES`] values in 0..=1. `w` and `b` are fitted
//! by ridge regression on renders of non-test scenes, labelled by marching the agent's
//! disk through the scene's map (`kprl-train open-space`, `runtime/data/README.md`), and
//! embedded from `runtime/data/open_space.bin`. The luma steps are per pixel, so the model
//! holds for frames of the size it was fitted on (the extractor's 160 x 120).
//!
//! No allocation: fixed arrays only.

use crate::msg::Frame;

/// Grid columns over the frame.
pub const GRID_W: usize = 16;
/// Grid rows over the frame.
pub const GRID_H: usize = 12;
/// Grid columns the features come from (the middle six of sixteen, ~34 degrees of the
/// 90-degree view: the path of a 0.2 m robot over the first metres).
pub const BAND: std::ops::Range<usize> = 5..11;
/// Values per cell: mean R, G, B, mean |horizontal luma step|, mean |vertical luma step|.
pub const PER_CELL: usize = 5;
/// Length of the feature vector.
pub const FEATURES: usize = GRID_H * (BAND.end - BAND.start) * PER_CELL;
/// Smallest and largest estimate, metres (the fit's labels are clamped to these).
pub const MIN_FREE_M: f32 = 0.05;
pub const MAX_FREE_M: f32 = 4.0;

/// The fitted model, little-endian: `b"KPOS"`, version 1, feature count (u32), then the
/// `FEATURES` weights and the bias (f32).
const EMBEDDED: &[u8] = include_bytes!("../data/open_space.bin");
const HEADER: usize = 12;
// Checked at compile time, so parsing cannot fail at run time.
const _: () = assert!(EMBEDDED.len() == HEADER + 4 * (FEATURES + 1));

/// Writes the features of `frame` into `out` (see the module docs).
pub fn features(frame: &Frame, out: &mut [f32; FEATURES]) {
    let (w, h) = (frame.width as usize, frame.height as usize);
    out.fill(0.0);
    if w < GRID_W || h < GRID_H || frame.rgb.len() < w * h * 3 {
        return;
    }
    let px = |x: usize, y: usize| -> [f32; 3] {
        let i = (y * w + x) * 3;
        let p = &frame.rgb[i..i + 3];
        [p[0] as f32, p[1] as f32, p[2] as f32]
    };
    let luma = |p: [f32; 3]| (p[0] + p[1] + p[2]) / 3.0;
    let (cw, ch) = (w / GRID_W, h / GRID_H);
    let band_w = BAND.end - BAND.start;
    for gy in 0..GRID_H {
        for (bx, gx) in BAND.enumerate() {
            let mut s = [0f32; PER_CELL];
            for y in gy * ch..(gy + 1) * ch {
                for x in gx * cw..(gx + 1) * cw {
                    let p = px(x, y);
                    let l = luma(p);
                    s[0] += p[0];
                    s[1] += p[1];
                    s[2] += p[2];
                    if x + 1 < w {
                        s[3] += (luma(px(x + 1, y)) - l).abs();
                    }
                    if y + 1 < h {
                        s[4] += (luma(px(x, y + 1)) - l).abs();
                    }
                }
            }
            let n = (cw * ch) as f32 * 255.0;
            let cell = &mut out[(gy * band_w + bx) * PER_CELL..][..PER_CELL];
            for (o, v) in cell.iter_mut().zip(s) {
                *o = v / n;
            }
        }
    }
}

/// The embedded free-distance model ([`OpenSpace::estimate`]).
#[derive(Clone, Debug)]
pub struct OpenSpace {
    weights: [f32; FEATURES],
    bias: f32,
    scratch: [f32; FEATURES],
}

impl Default for OpenSpace {
    fn default() -> Self {
        Self::embedded()
    }
}

impl OpenSpace {
    /// The model in `runtime/data/open_space.bin`.
    pub fn embedded() -> Self {
        let f = |k: usize| {
            f32::from_le_bytes([
                EMBEDDED[k],
                EMBEDDED[k + 1],
                EMBEDDED[k + 2],
                EMBEDDED[k + 3],
            ])
        };
        OpenSpace {
            weights: std::array::from_fn(|i| f(HEADER + 4 * i)),
            bias: f(HEADER + 4 * FEATURES),
            scratch: [0.0; FEATURES],
        }
    }

    /// A model from fitted weights (`kprl-train open-space` checks its fit through this).
    pub fn from_weights(weights: [f32; FEATURES], bias: f32) -> Self {
        OpenSpace {
            weights,
            bias,
            scratch: [0.0; FEATURES],
        }
    }

    /// Estimated free distance straight ahead, metres.
    pub fn estimate(&mut self, frame: &Frame) -> f32 {
        features(frame, &mut self.scratch);
        self.estimate_features(&self.scratch)
    }

    /// The same from precomputed [`features`].
    pub fn estimate_features(&self, f: &[f32; FEATURES]) -> f32 {
        let z: f32 = self.bias + self.weights.iter().zip(f).map(|(w, x)| w * x).sum::<f32>();
        z.exp().clamp(MIN_FREE_M, MAX_FREE_M)
    }

    /// Serialises weights the way [`OpenSpace::embedded`] reads them.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = b"KPOS".to_vec();
        b.extend_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&(FEATURES as u32).to_le_bytes());
        for v in self.weights.iter().chain(std::iter::once(&self.bias)) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn features_are_cell_means_of_the_centre_band() {
        let mut f = Frame::new(160, 120);
        // Left half red, right half black: the band's columns 5..8 are red, 8..11 black.
        for y in 0..120 {
            for x in 0..80 {
                f.rgb[(y * 160 + x) * 3] = 255;
            }
        }
        let mut out = [0f32; FEATURES];
        features(&f, &mut out);
        let cell = |gy: usize, bx: usize| &out[(gy * 6 + bx) * PER_CELL..][..PER_CELL];
        assert_eq!(cell(3, 0)[0], 1.0);
        assert_eq!(cell(3, 5)[0], 0.0);
        assert_eq!(cell(3, 0)[4], 0.0, "no vertical steps");
        // The edge at x = 80 lies in band column 2 (cells 70..80 hold x = 79 -> 80).
        assert!(cell(3, 2)[3] > 0.0 && cell(3, 1)[3] == 0.0);
    }

    #[test]
    fn embedded_model_tells_a_wall_from_an_open_view() {
        // A flat, untextured frame (a wall filling the view) against one with a
        // ceiling band, a wall band and a floor band (an open room).
        let mut m = OpenSpace::embedded();
        let mut wall = Frame::new(160, 120);
        wall.rgb.fill(120);
        let mut room = Frame::new(160, 120);
        for y in 0..120 {
            let v = match y {
                0..40 => 235,
                40..80 => 120,
                _ => 70,
            };
            for x in 0..160 {
                let k = (y * 160 + x) * 3;
                room.rgb[k..k + 3].fill(v + ((x / 4 + y / 4) % 2 * 20) as u8);
            }
        }
        let (w, r) = (m.estimate(&wall), m.estimate(&room));
        assert!((MIN_FREE_M..=MAX_FREE_M).contains(&w));
        assert!(r > w, "room {r} m, wall {w} m");
    }
}
