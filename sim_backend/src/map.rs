//! Top-down map pictures as RGB8 buffers (the `kprl-sim` binary writes them as PNG).
//!
//! North (+y) is up. Floors take the mean colour of their room's floor texture, walls are
//! near-black, furniture is its side material's colour with a dark outline (lighter =
//! lower), posters are short coloured bars on their wall.

use crate::motion::Pose;
use crate::scene::{Scene, CELL};
use crate::texture::TexId;

#[derive(Clone, Debug)]
pub struct MapImage {
    pub width: u32,
    pub height: u32,
    /// Row-major RGB8.
    pub rgb: Vec<u8>,
    px_per_m: f32,
    world_h: f32,
}

fn mean_color(scene: &Scene, id: TexId) -> [u8; 3] {
    // The 4x4 mip is the texture average at a glance.
    let mut acc = [0u32; 3];
    for v in 0..4 {
        for u in 0..4 {
            let t = scene.textures.sample(id, 4, u * 16, v * 16);
            for c in 0..3 {
                acc[c] += t[c] as u32;
            }
        }
    }
    acc.map(|a| (a / 16) as u8)
}

impl MapImage {
    /// Draws the scene at `px_per_m` pixels per metre.
    pub fn of_scene(scene: &Scene, px_per_m: f32) -> MapImage {
        let width = (scene.width_m() * px_per_m).ceil() as u32;
        let height = (scene.height_m() * px_per_m).ceil() as u32;
        let mut m = MapImage {
            width,
            height,
            rgb: vec![0; (width * height * 3) as usize],
            px_per_m,
            world_h: scene.height_m(),
        };
        let box_color: Vec<[u8; 3]> = scene
            .boxes
            .iter()
            .map(|b| {
                let c = mean_color(scene, b.side_tex);
                let k = 1.0 - 0.35 * (b.height / crate::scene::WALL_HEIGHT);
                c.map(|v| (v as f32 * k) as u8)
            })
            .collect();
        let mut box_of = vec![u16::MAX; scene.nx * scene.ny];
        for (bi, b) in scene.boxes.iter().enumerate() {
            for j in b.rect.y0..b.rect.y1 {
                for i in b.rect.x0..b.rect.x1 {
                    box_of[j as usize * scene.nx + i as usize] = bi as u16;
                }
            }
        }
        for py in 0..height {
            for px in 0..width {
                let x = (px as f32 + 0.5) / px_per_m;
                let y = scene.height_m() - (py as f32 + 0.5) / px_per_m;
                let i = (x / CELL).floor() as i32;
                let j = (y / CELL).floor() as i32;
                let c = match scene.cell(i, j) {
                    None => [0, 0, 0],
                    Some(cell) if cell.is_wall() => [30, 30, 34],
                    Some(cell) if cell.is_free() => {
                        let f = mean_color(scene, cell.top);
                        // lighten floors so routes drawn on them stand out
                        f.map(|v| (v as u16 / 2 + 110) as u8)
                    }
                    Some(_) => {
                        let bi = box_of[j as usize * scene.nx + i as usize];
                        let b = &scene.boxes[bi as usize];
                        let fx = x / CELL - b.rect.x0 as f32;
                        let fy = y / CELL - b.rect.y0 as f32;
                        let edge = 0.25;
                        if fx < edge
                            || fy < edge
                            || fx > b.rect.w() as f32 - edge
                            || fy > b.rect.h() as f32 - edge
                        {
                            [60, 50, 45]
                        } else {
                            box_color[bi as usize]
                        }
                    }
                };
                m.put(px as i32, py as i32, c);
            }
        }
        for p in &scene.posters {
            let c = mean_color(scene, p.tex);
            let c = [c[0].saturating_add(40), c[1], c[2].saturating_add(40)];
            // the face line is at the wall cell's edge facing the room
            let face = if p.dir > 0 {
                p.cell as f32 * CELL
            } else {
                (p.cell + 1) as f32 * CELL
            };
            let (a, b) = if p.axis == 0 {
                ((face, p.a0), (face, p.a1))
            } else {
                ((p.a0, face), (p.a1, face))
            };
            m.line(a, b, c, 2.5);
        }
        m
    }

    #[inline]
    fn put(&mut self, px: i32, py: i32, c: [u8; 3]) {
        if px < 0 || py < 0 || px >= self.width as i32 || py >= self.height as i32 {
            return;
        }
        let i = (py as usize * self.width as usize + px as usize) * 3;
        self.rgb[i..i + 3].copy_from_slice(&c);
    }

    /// World metres to pixel coordinates.
    pub fn to_px(&self, x: f32, y: f32) -> (f32, f32) {
        (x * self.px_per_m, (self.world_h - y) * self.px_per_m)
    }

    /// A filled disc of radius `r_px` pixels at world (x, y).
    pub fn disc(&mut self, x: f32, y: f32, r_px: f32, c: [u8; 3]) {
        let (cx, cy) = self.to_px(x, y);
        let r = r_px.ceil() as i32;
        for dy in -r..=r {
            for dx in -r..=r {
                let (qx, qy) = (cx.floor() as i32 + dx, cy.floor() as i32 + dy);
                let ddx = qx as f32 + 0.5 - cx;
                let ddy = qy as f32 + 0.5 - cy;
                if ddx * ddx + ddy * ddy <= r_px * r_px {
                    self.put(qx, qy, c);
                }
            }
        }
    }

    /// A line between world points, `w_px` pixels wide.
    pub fn line(&mut self, a: (f32, f32), b: (f32, f32), c: [u8; 3], w_px: f32) {
        let (ax, ay) = self.to_px(a.0, a.1);
        let (bx, by) = self.to_px(b.0, b.1);
        let len = (bx - ax).hypot(by - ay);
        let n = (len * 2.0).ceil().max(1.0) as usize;
        let r = w_px / 2.0;
        for k in 0..=n {
            let t = k as f32 / n as f32;
            let (x, y) = (ax + (bx - ax) * t, ay + (by - ay) * t);
            let ri = r.ceil() as i32;
            for dy in -ri..=ri {
                for dx in -ri..=ri {
                    let (qx, qy) = (x.floor() as i32 + dx, y.floor() as i32 + dy);
                    let ddx = qx as f32 + 0.5 - x;
                    let ddy = qy as f32 + 0.5 - y;
                    if ddx * ddx + ddy * ddy <= r * r + 0.25 {
                        self.put(qx, qy, c);
                    }
                }
            }
        }
    }

    /// A polyline through world points; `dashed` leaves gaps every other 0.15 m.
    pub fn path(&mut self, pts: &[(f32, f32)], c: [u8; 3], w_px: f32, dashed: bool) {
        let mut acc = 0.0f32;
        for w in pts.windows(2) {
            let seg = (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1);
            if !dashed || ((acc / 0.15) as i32) % 2 == 0 {
                self.line(w[0], w[1], c, w_px);
            }
            acc += seg;
        }
    }

    /// An agent pose: disc of the agent radius (at least 4 px) and a heading tick 0.4 m long.
    pub fn pose(&mut self, p: Pose, c: [u8; 3]) {
        let (x, y) = (p.x as f32, p.y as f32);
        let tip = (x + 0.4 * p.yaw.cos() as f32, y + 0.4 * p.yaw.sin() as f32);
        self.line((x, y), tip, [20, 20, 20], 3.0);
        self.disc(
            x,
            y,
            (crate::scene::AGENT_RADIUS * self.px_per_m).max(4.0),
            [20, 20, 20],
        );
        self.disc(
            x,
            y,
            (crate::scene::AGENT_RADIUS * self.px_per_m).max(4.0) - 1.5,
            c,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_has_walls_floors_and_drawn_poses() {
        let s = Scene::default_scene();
        let mut m = MapImage::of_scene(&s, 40.0);
        assert_eq!(m.rgb.len(), (m.width * m.height * 3) as usize);
        // the top-left pixel is outer wall
        assert_eq!(&m.rgb[0..3], &[30, 30, 34]);
        let r = s.rooms[0].rect;
        let (x, y) = ((r.x0 + r.x1) as f32 * 0.05, (r.y0 + r.y1) as f32 * 0.05);
        m.pose(Pose::new(x as f64, y as f64, 0.0), [200, 0, 0]);
        let (px, py) = m.to_px(x, y);
        let i = (py as usize * m.width as usize + px as usize) * 3;
        assert_eq!(&m.rgb[i..i + 3], &[200, 0, 0]);
    }
}
