//! The 2.5-D raycasting renderer.
//!
//! A pinhole camera ([`HFOV_DEG`] = 90 degrees horizontal, square pixels, principal point at
//! the image centre) at [`CAMERA_HEIGHT`] looks horizontally. For each image column one
//! ray walks the scene grid front to back (DDA). The grid is a height field, so each cell
//! contributes at most a horizontal span (its floor or its box top, between the distances
//! where the ray enters and leaves it) and a vertical span (the face of a taller next
//! cell); a per-column `ybot` (topmost row drawn so far) clips everything behind, and
//! every pixel is written exactly once. The ray ends at a wall; rows above are ceiling.
//!
//! Speed: per-column ray offsets and per-row floor/ceiling distances and mip levels are
//! computed once in [`Renderer::new`]; per pixel the work is a few multiply-adds, integer
//! texel addressing with power-of-two masks and one RGB store. Mip-mapping (level from
//! texels per pixel) keeps far floors and walls from aliasing into unstable keypoints.
//! `render*` never allocates.
//!
//! Depth (optional) is the z-depth along the optical axis in metres, as Habitat's depth
//! sensor reports it.

use crate::motion::Pose;
use crate::scene::{Scene, CAMERA_HEIGHT, CELL, WALL_HEIGHT};
use crate::texture::{TexId, MIP_LEVELS, MIP_OFFSET, TEX_LOG2, TEX_STRIDE};
use runtime::Frame;

/// The renderer's camera: pinhole, HFOV [`HFOV_DEG`], principal point at the image centre,
/// [`CAMERA_HEIGHT`] above the floor, looking along the pose's yaw (pixel `u` grows to the
/// right, `v` down). For reprojection and covisibility checks against rendered depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    /// Focal length in pixels.
    pub f: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Pinhole {
    /// World point (x, y, height) seen at continuous pixel (u, v) with z-depth `z`.
    pub fn back_project(&self, pose: Pose, u: f64, v: f64, z: f64) -> [f64; 3] {
        let s = (self.cx - u) / self.f;
        let (sin, cos) = pose.yaw.sin_cos();
        [
            pose.x + z * cos - z * s * sin,
            pose.y + z * sin + z * s * cos,
            CAMERA_HEIGHT as f64 - (v - self.cy) * z / self.f,
        ]
    }

    /// Continuous pixel (u, v) and z-depth of world point `p` from `pose` (None behind).
    pub fn project(&self, pose: Pose, p: [f64; 3]) -> Option<(f64, f64, f64)> {
        let (sin, cos) = pose.yaw.sin_cos();
        let (dx, dy) = (p[0] - pose.x, p[1] - pose.y);
        let z = dx * cos + dy * sin;
        let lat = -dx * sin + dy * cos;
        if z < 0.05 {
            return None;
        }
        let u = self.cx - self.f * lat / z;
        let v = self.cy + self.f * (CAMERA_HEIGHT as f64 - p[2]) / z;
        Some((u, v, z))
    }

    /// Share of the view from `goal` (z-depth `goal_depth`, `w` x `h`) that is visible,
    /// unoccluded, from `pose` (z-depth `depth`), sampled on a 4-pixel grid: "is the goal
    /// in sight?" as ground truth for recognition checks.
    #[allow(clippy::too_many_arguments)]
    pub fn covisible(
        &self,
        w: usize,
        h: usize,
        goal: Pose,
        goal_depth: &[f32],
        pose: Pose,
        depth: &[f32],
    ) -> f64 {
        self.covisible_box(w, h, goal, goal_depth, pose, depth).0
    }

    /// [`Self::covisible`] and the pixel box `[u0, v0, u1, v1]` (in the view from `pose`)
    /// of the goal points seen there; an empty box (`u1 < u0`) when none is.
    #[allow(clippy::too_many_arguments)]
    pub fn covisible_box(
        &self,
        w: usize,
        h: usize,
        goal: Pose,
        goal_depth: &[f32],
        pose: Pose,
        depth: &[f32],
    ) -> (f64, [f32; 4]) {
        let (mut seen, mut all) = (0usize, 0usize);
        let mut b = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
        for r in (2..h.saturating_sub(2)).step_by(4) {
            for c in (2..w.saturating_sub(2)).step_by(4) {
                all += 1;
                let z_goal = goal_depth[r * w + c] as f64;
                let p = self.back_project(goal, c as f64 + 0.5, r as f64 + 0.5, z_goal);
                let Some((u, v, z)) = self.project(pose, p) else {
                    continue;
                };
                if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                    continue;
                }
                // 5 % depth slack: the surface, not something in front of it.
                if (depth[v as usize * w + u as usize] as f64) >= z * 0.95 {
                    seen += 1;
                    let (u, v) = (u as f32, v as f32);
                    b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
                }
            }
        }
        (seen as f64 / all.max(1) as f64, b)
    }
}

/// Horizontal field of view in degrees.
pub const HFOV_DEG: f32 = 90.0;
/// Texels per metre of tiled materials at mip level 0.
const TEXELS_PER_M: f32 = 64.0;

/// Precomputed camera tables for one resolution. Immutable; share it freely.
#[derive(Clone, Debug)]
pub struct Renderer {
    width: usize,
    height: usize,
    focal: f32,
    cy: f32,
    /// Lateral ray offset per column (positive = left of the optical axis).
    col_s: Vec<f32>,
    /// Floor depth per row (rows at or above the horizon: infinity).
    floor_dist: Vec<f32>,
    floor_lod: Vec<u8>,
    /// Ceiling depth per row (rows at or below the horizon: infinity).
    ceil_dist: Vec<f32>,
    ceil_lod: Vec<u8>,
}

#[inline]
fn lod_of(texels_per_px: f32) -> u32 {
    if texels_per_px <= 1.0 {
        0
    } else {
        (texels_per_px.log2() as u32).min(MIP_LEVELS as u32 - 1)
    }
}

/// Rows whose centres lie in [y_top, y_bottom): first row and one past the last.
#[inline]
fn row_of(y: f32) -> i32 {
    let r = (y - 0.5).ceil();
    if r < -1.0e6 {
        -1_000_000
    } else if r > 1.0e6 {
        1_000_000
    } else {
        r as i32
    }
}

/// Mip level view of one texture: base index, size log2 and level shift.
#[derive(Clone, Copy)]
struct TexLevel {
    base: usize,
    log2: u32,
    shift: u32,
    mask: i32,
}

impl TexLevel {
    #[inline]
    fn new(id: TexId, lod: u32) -> Self {
        let log2 = TEX_LOG2 - lod;
        TexLevel {
            base: id as usize * TEX_STRIDE + MIP_OFFSET[lod as usize],
            log2,
            shift: lod,
            mask: (1 << log2) - 1,
        }
    }
    #[inline(always)]
    fn index(&self, u: i32, v: i32) -> usize {
        let col = (u >> self.shift) & self.mask;
        let row = (v >> self.shift) & self.mask;
        self.base + ((row as usize) << self.log2) + col as usize
    }
}

/// Output targets of one column.
struct Target<'a> {
    rgb: &'a mut [u8],
    depth: Option<&'a mut [f32]>,
    stride: usize,
    col: usize,
}

impl Target<'_> {
    #[inline(always)]
    fn put(&mut self, r: usize, t: [u8; 4], shade: u32, d: f32) {
        let i = (r * self.stride + self.col) * 3;
        let px = &mut self.rgb[i..i + 3];
        px[0] = ((t[0] as u32 * shade) >> 8) as u8;
        px[1] = ((t[1] as u32 * shade) >> 8) as u8;
        px[2] = ((t[2] as u32 * shade) >> 8) as u8;
        if let Some(depth) = self.depth.as_deref_mut() {
            depth[r * self.stride + self.col] = d;
        }
    }
}

impl Renderer {
    /// Tables for a `width` x `height` image (both > 0).
    pub fn new(width: u32, height: u32) -> Renderer {
        let (w, h) = (width.max(1) as usize, height.max(1) as usize);
        let focal = (w as f32 / 2.0) / (HFOV_DEG.to_radians() / 2.0).tan();
        let cx = w as f32 / 2.0;
        let cy = h as f32 / 2.0;
        let col_s = (0..w).map(|c| (cx - (c as f32 + 0.5)) / focal).collect();
        let mut floor_dist = vec![f32::INFINITY; h];
        let mut floor_lod = vec![(MIP_LEVELS - 1) as u8; h];
        let mut ceil_dist = vec![f32::INFINITY; h];
        let mut ceil_lod = vec![(MIP_LEVELS - 1) as u8; h];
        for r in 0..h {
            let dy = r as f32 + 0.5 - cy;
            let lod = |dz: f32, d: f32| {
                // geometric mean of the across- and along-depth texel footprints
                let across = d / focal * TEXELS_PER_M;
                let along = d * d / (focal * dz) * TEXELS_PER_M;
                lod_of((across * along).sqrt()) as u8
            };
            if dy > 0.0 {
                let d = focal * CAMERA_HEIGHT / dy;
                floor_dist[r] = d;
                floor_lod[r] = lod(CAMERA_HEIGHT, d);
            } else if dy < 0.0 {
                let dz = WALL_HEIGHT - CAMERA_HEIGHT;
                let d = focal * dz / -dy;
                ceil_dist[r] = d;
                ceil_lod[r] = lod(dz, d);
            }
        }
        Renderer {
            width: w,
            height: h,
            focal,
            cy,
            col_s,
            floor_dist,
            floor_lod,
            ceil_dist,
            ceil_lod,
        }
    }

    pub fn resolution(&self) -> (u32, u32) {
        (self.width as u32, self.height as u32)
    }

    /// Focal length in pixels.
    pub fn focal_px(&self) -> f32 {
        self.focal
    }

    /// This renderer's camera as a pinhole model in world terms.
    pub fn pinhole(&self) -> Pinhole {
        Pinhole {
            f: self.focal as f64,
            cx: self.width as f64 / 2.0,
            cy: self.height as f64 / 2.0,
        }
    }

    /// Renders the view from `pose` into `out` (which must be `resolution()`; returns
    /// false and leaves it untouched otherwise). Does not allocate.
    pub fn render(&self, scene: &Scene, pose: Pose, out: &mut Frame) -> bool {
        if out.width as usize != self.width || out.height as usize != self.height {
            return false;
        }
        self.render_into(scene, pose, &mut out.rgb, None);
        true
    }

    /// Renders RGB and z-depth (metres, row-major, `width*height` values). Returns false if
    /// either buffer has the wrong size.
    pub fn render_with_depth(
        &self,
        scene: &Scene,
        pose: Pose,
        out: &mut Frame,
        depth: &mut [f32],
    ) -> bool {
        if out.width as usize != self.width
            || out.height as usize != self.height
            || depth.len() != self.width * self.height
        {
            return false;
        }
        self.render_into(scene, pose, &mut out.rgb, Some(depth));
        true
    }

    fn render_into(
        &self,
        scene: &Scene,
        pose: Pose,
        rgb: &mut [u8],
        mut depth: Option<&mut [f32]>,
    ) {
        let px = pose.x as f32;
        let py = pose.y as f32;
        let (sin, cos) = (pose.yaw as f32).sin_cos();
        let (fx, fy, lx, ly) = (cos, sin, -sin, cos);
        let ix0 = (px / CELL).floor() as i32;
        let iy0 = (py / CELL).floor() as i32;
        if scene.cell(ix0, iy0).is_none() {
            rgb.fill(0);
            if let Some(d) = depth {
                d.fill(0.0);
            }
            return;
        }
        let nx = scene.nx as i32;
        let tex = &scene.textures.texels[..];
        let h = self.height;
        let f = self.focal;
        let cy = self.cy;
        let camh = CAMERA_HEIGHT;
        for col in 0..self.width {
            let s = self.col_s[col];
            let dx = fx + s * lx;
            let dy = fy + s * ly;
            let mut tg = Target {
                rgb: &mut *rgb,
                depth: depth.as_deref_mut(),
                stride: self.width,
                col,
            };
            // DDA setup: t is z-depth because the ray's forward component is 1.
            let (step_x, inv_dx) = if dx > 0.0 {
                (1, 1.0 / dx)
            } else {
                (-1, -1.0 / dx)
            };
            let (step_y, inv_dy) = if dy > 0.0 {
                (1, 1.0 / dy)
            } else {
                (-1, -1.0 / dy)
            };
            let inv_dx = if inv_dx.is_finite() { inv_dx } else { f32::MAX };
            let inv_dy = if inv_dy.is_finite() { inv_dy } else { f32::MAX };
            let (mut ix, mut iy) = (ix0, iy0);
            let mut t_max_x = if step_x > 0 {
                ((ix + 1) as f32 * CELL - px) * inv_dx
            } else {
                (px - ix as f32 * CELL) * inv_dx
            };
            let mut t_max_y = if step_y > 0 {
                ((iy + 1) as f32 * CELL - py) * inv_dy
            } else {
                (py - iy as f32 * CELL) * inv_dy
            };
            let t_dx = CELL * inv_dx;
            let t_dy = CELL * inv_dy;
            let mut ybot = h as i32;
            let mut t_prev = 0.0f32;
            let mut cur = scene.cells[(iy * nx + ix) as usize];
            let mut wall_tex = cur.side;
            loop {
                let (t, side) = if t_max_x < t_max_y {
                    (t_max_x, 0u8)
                } else {
                    (t_max_y, 1u8)
                };
                // Horizontal span: this cell's floor or box top between t_prev and t.
                if cur.h < camh {
                    let dz = camh - cur.h;
                    let r0 = row_of(cy + f * dz / t).max(0);
                    let r1 = if t_prev > 1e-6 {
                        row_of(cy + f * dz / t_prev).min(ybot)
                    } else {
                        ybot
                    };
                    if r0 < r1 {
                        self.floor_span(
                            tex,
                            &mut tg,
                            r0 as usize,
                            r1 as usize,
                            cur.top,
                            dz,
                            px,
                            py,
                            dx,
                            dy,
                        );
                        ybot = r0;
                    }
                }
                if side == 0 {
                    ix += step_x;
                    t_max_x += t_dx;
                } else {
                    iy += step_y;
                    t_max_y += t_dy;
                }
                let next = scene.cells[(iy * nx + ix) as usize];
                let is_wall = next.h >= WALL_HEIGHT;
                if next.h > cur.h && ybot > 0 {
                    // Vertical face of the taller next cell at depth t.
                    let z_lo = cur.h.max(0.0);
                    let r0 = row_of(cy + f * (camh - next.h) / t).max(0);
                    let r1 = row_of(cy + f * (camh - z_lo) / t).min(ybot);
                    if r0 < r1 {
                        let along = if side == 0 { py + t * dy } else { px + t * dx };
                        let shade = if side == 0 { 208 } else { 256 };
                        if is_wall {
                            let cell = if side == 0 { ix } else { iy };
                            let dir = if side == 0 { step_x } else { step_y } as i8;
                            let poster = scene.posters.iter().find(|p| {
                                p.axis == side
                                    && p.dir == dir
                                    && p.cell == cell
                                    && along >= p.a0
                                    && along < p.a1
                            });
                            match poster {
                                Some(p) => {
                                    // wall above, poster, wall below
                                    let pr0 = row_of(cy + f * (camh - p.z1) / t).clamp(r0, r1);
                                    let pr1 = row_of(cy + f * (camh - p.z0) / t).clamp(r0, r1);
                                    self.face_span(
                                        tex,
                                        &mut tg,
                                        r0,
                                        pr0,
                                        wall_tex,
                                        along,
                                        WALL_HEIGHT,
                                        TEXELS_PER_M,
                                        t,
                                        shade,
                                    );
                                    let k = TEXELS_PER_M / (p.z1 - p.z0);
                                    let u = (along - p.a0) / (p.a1 - p.a0) * TEXELS_PER_M;
                                    self.face_span_uv(
                                        tex, &mut tg, pr0, pr1, p.tex, u, p.z1, k, t, shade,
                                    );
                                    self.face_span(
                                        tex,
                                        &mut tg,
                                        pr1,
                                        r1,
                                        wall_tex,
                                        along,
                                        WALL_HEIGHT,
                                        TEXELS_PER_M,
                                        t,
                                        shade,
                                    );
                                }
                                None => self.face_span(
                                    tex,
                                    &mut tg,
                                    r0,
                                    r1,
                                    wall_tex,
                                    along,
                                    WALL_HEIGHT,
                                    TEXELS_PER_M,
                                    t,
                                    shade,
                                ),
                            }
                        } else {
                            self.face_span(
                                tex,
                                &mut tg,
                                r0,
                                r1,
                                next.side,
                                along,
                                next.h,
                                TEXELS_PER_M,
                                t,
                                shade,
                            );
                        }
                        ybot = r0;
                    }
                }
                if is_wall {
                    if ybot > 0 {
                        let r1 = row_of(cy + f * (camh - WALL_HEIGHT) / t).clamp(0, ybot);
                        self.ceiling_span(
                            tex,
                            &mut tg,
                            r1 as usize,
                            scene.ceiling_tex,
                            px,
                            py,
                            dx,
                            dy,
                        );
                    }
                    break;
                }
                if ybot <= 0 {
                    break;
                }
                if next.h <= 0.0 {
                    wall_tex = next.side;
                }
                cur = next;
                t_prev = t;
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn floor_span(
        &self,
        tex: &[[u8; 4]],
        tg: &mut Target,
        r0: usize,
        r1: usize,
        id: TexId,
        dz: f32,
        px: f32,
        py: f32,
        dx: f32,
        dy: f32,
    ) {
        let scale = dz / CAMERA_HEIGHT;
        let floor = scale == 1.0;
        // Box tops: one mip level per span (they cover few rows).
        let span_lod = if floor {
            0
        } else {
            let d = self.floor_dist[(r0 + r1) / 2] * scale;
            let across = d / self.focal * TEXELS_PER_M;
            let along = d * d / (self.focal * dz) * TEXELS_PER_M;
            lod_of((across * along).sqrt())
        };
        let (ux, uy) = (px * TEXELS_PER_M, py * TEXELS_PER_M);
        let (vx, vy) = (dx * TEXELS_PER_M, dy * TEXELS_PER_M);
        let mut lvl = TexLevel::new(
            id,
            if floor {
                self.floor_lod[r0] as u32
            } else {
                span_lod
            },
        );
        let mut cur_lod = lvl.shift;
        for r in r0..r1 {
            let d = self.floor_dist[r] * scale;
            if floor {
                let l = self.floor_lod[r] as u32;
                if l != cur_lod {
                    lvl = TexLevel::new(id, l);
                    cur_lod = l;
                }
            }
            let u = (ux + vx * d) as i32;
            let v = (uy + vy * d) as i32;
            tg.put(r, tex[lvl.index(u, v)], 256, d);
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn ceiling_span(
        &self,
        tex: &[[u8; 4]],
        tg: &mut Target,
        r1: usize,
        id: TexId,
        px: f32,
        py: f32,
        dx: f32,
        dy: f32,
    ) {
        let (ux, uy) = (px * TEXELS_PER_M, py * TEXELS_PER_M);
        let (vx, vy) = (dx * TEXELS_PER_M, dy * TEXELS_PER_M);
        let mut cur_lod = u32::MAX;
        let mut lvl = TexLevel::new(id, 0);
        for r in 0..r1 {
            let d = self.ceil_dist[r];
            let l = self.ceil_lod[r] as u32;
            if l != cur_lod {
                lvl = TexLevel::new(id, l);
                cur_lod = l;
            }
            let u = (ux + vx * d) as i32;
            let v = (uy + vy * d) as i32;
            tg.put(r, tex[lvl.index(u, v)], 240, d);
        }
    }

    /// A vertical face at depth `t`, texture u from the world coordinate along the face,
    /// v measured down from height `z_top` at `k` texels per metre.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn face_span(
        &self,
        tex: &[[u8; 4]],
        tg: &mut Target,
        r0: i32,
        r1: i32,
        id: TexId,
        along: f32,
        z_top: f32,
        k: f32,
        t: f32,
        shade: u32,
    ) {
        self.face_span_uv(
            tex,
            tg,
            r0,
            r1,
            id,
            along * TEXELS_PER_M,
            z_top,
            k,
            t,
            shade,
        );
    }

    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn face_span_uv(
        &self,
        tex: &[[u8; 4]],
        tg: &mut Target,
        r0: i32,
        r1: i32,
        id: TexId,
        u: f32,
        z_top: f32,
        k: f32,
        t: f32,
        shade: u32,
    ) {
        if r0 >= r1 {
            return;
        }
        let dv = t / self.focal * k;
        let lvl = TexLevel::new(id, lod_of(dv.max(t / self.focal * TEXELS_PER_M)));
        // z at row r: camh - (r + 0.5 - cy) * t / f; v = (z_top - z) * k
        let mut v = (z_top - CAMERA_HEIGHT + (r0 as f32 + 0.5 - self.cy) * t / self.focal) * k;
        let u = u as i32;
        for r in r0 as usize..r1 as usize {
            tg.put(r, tex[lvl.index(u, v as i32)], shade, t);
            v += dv;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Scene;

    fn centre_pose(s: &Scene) -> Pose {
        // The first navigable cell near the middle of the first room.
        let r = s.rooms[0].rect;
        let (cx, cy) = (
            (r.x0 + r.x1) as f32 * 0.5 * CELL,
            (r.y0 + r.y1) as f32 * 0.5 * CELL,
        );
        let mut best = None;
        for (a, b) in s.nav.navigable_cells() {
            let (x, y) = crate::nav::NavGrid::centre_of(a, b);
            let d = (x - cx).powi(2) + (y - cy).powi(2);
            if best.is_none_or(|(bd, _, _)| d < bd) {
                best = Some((d, x, y));
            }
        }
        let (_, x, y) = best.unwrap();
        Pose::new(x as f64, y as f64, 0.3)
    }

    #[test]
    fn render_is_deterministic_and_depth_is_sane() {
        let s = Scene::generate(103);
        let r = Renderer::new(160, 120);
        let p = centre_pose(&s);
        let mut a = Frame::new(160, 120);
        let mut b = Frame::new(160, 120);
        let mut d = vec![0.0f32; 160 * 120];
        assert!(r.render(&s, p, &mut a));
        assert!(r.render_with_depth(&s, p, &mut b, &mut d));
        assert_eq!(a.rgb, b.rgb);
        assert!(
            d.iter().all(|&z| z > 0.0 && z < 30.0),
            "every pixel got a finite depth"
        );
        // Floor below the horizon: bottom row depth = f * camh / (h/2 - 0.5) or nearer (furniture).
        let bottom = d[119 * 160 + 80];
        assert!(bottom <= 80.0 * CAMERA_HEIGHT / 59.5 + 1e-3);
        // Wrong-size frame is refused, untouched.
        let mut small = Frame::new(10, 10);
        assert!(!r.render(&s, p, &mut small));
        assert!(small.rgb.iter().all(|&v| v == 0));
        // A turn changes the image.
        let mut c = Frame::new(160, 120);
        r.render(
            &s,
            Pose {
                yaw: p.yaw + 0.5,
                ..p
            },
            &mut c,
        );
        assert_ne!(a.rgb, c.rgb);
    }

    #[test]
    fn rendered_views_are_textured() {
        // Mean absolute luma gradient over the image: flat-shaded images score < 2.
        for seed in [101, 2005] {
            let s = Scene::generate(seed);
            let r = Renderer::new(160, 120);
            let mut f = Frame::new(160, 120);
            let p = centre_pose(&s);
            let mut total = 0.0;
            for k in 0..8 {
                r.render(
                    &s,
                    Pose {
                        yaw: k as f64 * 0.785,
                        ..p
                    },
                    &mut f,
                );
                let mut g = 0.0;
                for y in 0..119 {
                    for x in 0..159 {
                        let l = f.luma(x, y);
                        g += (f.luma(x + 1, y) - l).abs() + (f.luma(x, y + 1) - l).abs();
                    }
                }
                total += g / (159.0 * 119.0);
            }
            let mean = total / 8.0;
            assert!(mean > 6.0, "seed {seed}: mean gradient {mean}");
        }
    }
}
