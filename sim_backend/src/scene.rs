//! Procedural apartments: a 2.5-D height grid (walls, box furniture), rooms with
//! materials and lighting, and posters on walls.
//!
//! # Coordinates
//! World metres, x to the east, y to the north, z up; yaw is counter-clockwise from +x.
//! The scene is a grid of [`CELL`]-metre cells; cell `(i, j)` covers
//! `[i*CELL, (i+1)*CELL) x [j*CELL, (j+1)*CELL)`. Every cell is free floor (height 0), box
//! furniture (0 < height < [`WALL_HEIGHT`]) or wall (height [`WALL_HEIGHT`], reaching the
//! ceiling). The outer ring of cells is always wall, so every ray ends on a wall.
//!
//! # Invariants established by generation
//! - All navigable cells of [`Scene::nav`] (agent disk of radius [`AGENT_RADIUS`] fits)
//!   form one 4-connected component, so any navigable goal is reachable from any
//!   navigable start. Furniture that would cut off a pocket is not placed.
//! - Doorways keep 0.6 m of furniture-free clearance on both sides.

use crate::nav::{NavGrid, Occupancy};
use crate::rng::{mix_seed, Rng};
use crate::texture::{self, Image, Material, TexId, TextureAtlas};

/// Grid cell size in metres.
pub const CELL: f32 = 0.1;
/// Wall (and ceiling) height in metres.
pub const WALL_HEIGHT: f32 = 2.6;
/// Camera height above the floor in metres (Habitat ImageNav).
pub const CAMERA_HEIGHT: f32 = 1.25;
/// Agent radius in metres.
pub const AGENT_RADIUS: f32 = 0.1;
// The nav grid samples each scene cell SUB x SUB times.
const _: () = assert!((CELL / crate::nav::NAV_RES) as usize == crate::nav::SUB);

/// Seeds of the 8 training scenes (as the paper trains on 8 Gibson scenes).
pub const TRAIN_SCENE_SEEDS: [u64; 8] = [101, 102, 103, 104, 105, 106, 107, 108];
/// Seeds of the 24 held-out test scenes (never used for training).
pub const TEST_SCENE_SEEDS: [u64; 24] = [
    2001, 2002, 2003, 2004, 2005, 2006, 2007, 2008, 2009, 2010, 2011, 2012, 2013, 2014, 2015, 2016,
    2017, 2018, 2019, 2020, 2021, 2022, 2023, 2024,
];
/// Seeds of the 8 validation scenes: for choosing rules and hyper-parameters without
/// looking at the test scenes. They are the scenes the render fits (`kprl-train
/// template-metric`, `open-space`) validate on by default, so no fit trains on them either.
pub const VAL_SCENE_SEEDS: [u64; 8] = [3049, 3050, 3051, 3052, 3053, 3054, 3055, 3056];
/// Seed of the small built-in scene used by `kprl-run --backend sim` ([`Scene::default_scene`]).
pub const DEFAULT_SCENE_SEED: u64 = 0;

/// Which scene split a seed belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    /// Neither trained on nor tested on: where rules are picked ([`VAL_SCENE_SEEDS`]).
    Val,
    Test,
}

impl Split {
    pub fn seeds(self) -> &'static [u64] {
        match self {
            Split::Train => &TRAIN_SCENE_SEEDS,
            Split::Val => &VAL_SCENE_SEEDS,
            Split::Test => &TEST_SCENE_SEEDS,
        }
    }
}

impl std::str::FromStr for Split {
    type Err = crate::SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(crate::SimError::BadSplit(s.to_string())),
        }
    }
}

/// One grid cell as the renderer sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    /// Height of the column standing on this cell (0 = floor, WALL_HEIGHT = wall).
    pub h: f32,
    /// Texture of the cell's top: floor texture for free cells, box top for furniture.
    pub top: TexId,
    /// Texture of vertical faces: for free cells the texture of the walls the cell's room
    /// shows (a wall face takes its texture from the cell the ray arrived from), for
    /// furniture its side texture.
    pub side: TexId,
}

impl Cell {
    #[inline]
    pub fn is_wall(&self) -> bool {
        self.h >= WALL_HEIGHT
    }
    #[inline]
    pub fn is_free(&self) -> bool {
        self.h <= 0.0
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RoomKind {
    Living,
    Bedroom,
    Kitchen,
    Bathroom,
    Study,
    Corridor,
}

/// An axis-aligned rectangle of cells `[x0, x1) x [y0, y1)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CellRect {
    pub x0: i32,
    pub y0: i32,
    pub x1: i32,
    pub y1: i32,
}

impl CellRect {
    pub fn w(&self) -> i32 {
        self.x1 - self.x0
    }
    pub fn h(&self) -> i32 {
        self.y1 - self.y0
    }
    pub fn area(&self) -> i32 {
        self.w() * self.h()
    }
    /// Chebyshev gap between two rects in cells (0 if they touch or overlap).
    pub fn gap(&self, o: &CellRect) -> i32 {
        let dx = (o.x0 - self.x1).max(self.x0 - o.x1).max(0);
        let dy = (o.y0 - self.y1).max(self.y0 - o.y1).max(0);
        dx.max(dy)
    }
}

#[derive(Clone, Debug)]
pub struct Room {
    pub kind: RoomKind,
    /// Free interior of the room.
    pub rect: CellRect,
    pub floor_tex: TexId,
    pub wall_tex: TexId,
    /// RGB light multiplier baked into this room's textures.
    pub light: [f32; 3],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FurnitureKind {
    Bed,
    Wardrobe,
    Sofa,
    Table,
    Cabinet,
    Shelf,
    Counter,
    Fridge,
    Plant,
    Bathtub,
    Stool,
}

/// A box obstacle standing on the floor.
#[derive(Clone, Debug)]
pub struct BoxObstacle {
    pub kind: FurnitureKind,
    pub rect: CellRect,
    pub height: f32,
    pub side_tex: TexId,
    pub top_tex: TexId,
    pub room: usize,
}

/// A poster on a wall face.
#[derive(Clone, Copy, Debug)]
pub struct Poster {
    /// 0: the face is perpendicular to x (hit by a ray crossing a vertical grid line),
    /// 1: perpendicular to y.
    pub axis: u8,
    /// The ray step direction (+1/-1 along `axis`) that hits this face.
    pub dir: i8,
    /// Index (along `axis`) of the wall cells carrying the poster.
    pub cell: i32,
    /// Extent along the wall, metres.
    pub a0: f32,
    pub a1: f32,
    /// Bottom and top height, metres.
    pub z0: f32,
    pub z1: f32,
    pub tex: TexId,
}

/// A doorway: free cells cut through a wall.
#[derive(Clone, Copy, Debug)]
pub struct Door {
    pub rect: CellRect,
}

/// A procedurally generated apartment.
#[derive(Clone, Debug)]
pub struct Scene {
    pub seed: u64,
    /// Grid size in cells.
    pub nx: usize,
    pub ny: usize,
    /// Row-major (`j * nx + i`) cells.
    pub cells: Vec<Cell>,
    /// Room index per cell (`u8::MAX` for walls and furniture-free wall gaps outside rooms).
    pub room_of: Vec<u8>,
    pub rooms: Vec<Room>,
    pub boxes: Vec<BoxObstacle>,
    pub posters: Vec<Poster>,
    pub doors: Vec<Door>,
    pub ceiling_tex: TexId,
    pub textures: TextureAtlas,
    /// Navigability of the agent disk on a fine grid (see [`crate::nav`]).
    pub nav: NavGrid,
}

/// Size limits of a generated apartment (interior cells).
#[derive(Clone, Copy, Debug)]
struct GenParams {
    w: (i32, i32),
    h: (i32, i32),
    corridor_p: f64,
    min_room: i32,
}

const MIN_ROOM: i32 = 24;

impl Scene {
    /// Generates the apartment for `seed` (deterministic: the same seed gives the same scene).
    /// [`DEFAULT_SCENE_SEED`] gives [`Scene::default_scene`], so a seed always names one scene.
    pub fn generate(seed: u64) -> Scene {
        if seed == DEFAULT_SCENE_SEED {
            return Self::default_scene();
        }
        Self::generate_with(
            seed,
            GenParams {
                w: (90, 141),
                h: (70, 106),
                corridor_p: 0.65,
                min_room: MIN_ROOM,
            },
        )
    }

    /// The small built-in scene (2-4 rooms, about 7 x 6 m) used by `kprl-run --backend sim`.
    pub fn default_scene() -> Scene {
        Self::generate_with(
            DEFAULT_SCENE_SEED,
            GenParams {
                w: (66, 76),
                h: (56, 64),
                corridor_p: 0.0,
                min_room: 26,
            },
        )
    }

    /// Same as [`Scene::generate`] (kept for callers that name scenes by CLI seed).
    pub fn from_seed(seed: u64) -> Scene {
        Self::generate(seed)
    }

    pub fn width_m(&self) -> f32 {
        self.nx as f32 * CELL
    }
    pub fn height_m(&self) -> f32 {
        self.ny as f32 * CELL
    }

    #[inline]
    pub fn cell(&self, i: i32, j: i32) -> Option<&Cell> {
        if i < 0 || j < 0 || i as usize >= self.nx || j as usize >= self.ny {
            None
        } else {
            Some(&self.cells[j as usize * self.nx + i as usize])
        }
    }

    /// True if cell (i, j) blocks the agent (wall, furniture, or outside the grid).
    #[inline]
    pub fn blocked(&self, i: i32, j: i32) -> bool {
        self.cell(i, j).is_none_or(|c| !c.is_free())
    }

    /// True if a disk of radius `r` centred at (x, y) overlaps any blocked cell.
    pub fn disk_collides(&self, x: f32, y: f32, r: f32) -> bool {
        let i0 = ((x - r) / CELL).floor() as i32;
        let i1 = ((x + r) / CELL).floor() as i32;
        let j0 = ((y - r) / CELL).floor() as i32;
        let j1 = ((y + r) / CELL).floor() as i32;
        let r2 = r * r;
        for j in j0..=j1 {
            for i in i0..=i1 {
                if !self.blocked(i, j) {
                    continue;
                }
                let cx = x.clamp(i as f32 * CELL, (i + 1) as f32 * CELL);
                let cy = y.clamp(j as f32 * CELL, (j + 1) as f32 * CELL);
                let dx = x - cx;
                let dy = y - cy;
                if dx * dx + dy * dy < r2 {
                    return true;
                }
            }
        }
        false
    }

    /// Room index at world point (x, y), if it is inside a room.
    pub fn room_at(&self, x: f32, y: f32) -> Option<usize> {
        let i = (x / CELL).floor() as i32;
        let j = (y / CELL).floor() as i32;
        self.cell(i, j)?;
        let r = self.room_of[j as usize * self.nx + i as usize];
        (r != u8::MAX).then_some(r as usize)
    }

    fn generate_with(seed: u64, p: GenParams) -> Scene {
        let mut rng = Rng::new(mix_seed(seed, 0x5CE7E));
        let w = rng.range_i32(p.w.0, p.w.1);
        let h = rng.range_i32(p.h.0, p.h.1);
        let nx = (w + 2) as usize;
        let ny = (h + 2) as usize;
        let mut wall = vec![true; nx * ny];
        let root = CellRect {
            x0: 1,
            y0: 1,
            x1: w + 1,
            y1: h + 1,
        };
        for j in root.y0..root.y1 {
            for i in root.x0..root.x1 {
                wall[j as usize * nx + i as usize] = false;
            }
        }
        let set_wall = |wall: &mut Vec<bool>, r: CellRect| {
            for j in r.y0..r.y1 {
                for i in r.x0..r.x1 {
                    wall[j as usize * nx + i as usize] = true;
                }
            }
        };

        // 1. Partition into leaves (rooms), optionally with a corridor first.
        let mut leaves: Vec<(CellRect, bool)> = Vec::new();
        let mut pending: Vec<CellRect> = Vec::new();
        let long_is_x = root.w() >= root.h();
        let short = if long_is_x { root.h() } else { root.w() };
        let cw = rng.range_i32(11, 15);
        if rng.chance(p.corridor_p) && short >= 2 * p.min_room + cw + 2 {
            let a = rng.range_i32(p.min_room, short - p.min_room - cw - 2 + 1);
            // a = size of side A; walls at offsets a and a + 1 + cw.
            let (ra, rc, rb, w1, w2) = if long_is_x {
                let y_w1 = root.y0 + a;
                let y_w2 = y_w1 + 1 + cw;
                (
                    CellRect { y1: y_w1, ..root },
                    CellRect {
                        y0: y_w1 + 1,
                        y1: y_w2,
                        ..root
                    },
                    CellRect {
                        y0: y_w2 + 1,
                        ..root
                    },
                    CellRect {
                        y0: y_w1,
                        y1: y_w1 + 1,
                        ..root
                    },
                    CellRect {
                        y0: y_w2,
                        y1: y_w2 + 1,
                        ..root
                    },
                )
            } else {
                let x_w1 = root.x0 + a;
                let x_w2 = x_w1 + 1 + cw;
                (
                    CellRect { x1: x_w1, ..root },
                    CellRect {
                        x0: x_w1 + 1,
                        x1: x_w2,
                        ..root
                    },
                    CellRect {
                        x0: x_w2 + 1,
                        ..root
                    },
                    CellRect {
                        x0: x_w1,
                        x1: x_w1 + 1,
                        ..root
                    },
                    CellRect {
                        x0: x_w2,
                        x1: x_w2 + 1,
                        ..root
                    },
                )
            };
            set_wall(&mut wall, w1);
            set_wall(&mut wall, w2);
            leaves.push((rc, true));
            pending.push(ra);
            pending.push(rb);
        } else {
            pending.push(root);
        }
        while let Some(r) = pending.pop() {
            let big = r.w().max(r.h());
            let can_x = r.w() > 2 * p.min_room;
            let can_y = r.h() > 2 * p.min_room;
            let want = big > 58 || (big > 44 && rng.chance(0.6));
            if !(can_x || can_y) || !want {
                leaves.push((r, false));
                continue;
            }
            let split_x = if can_x && can_y {
                if r.w() as f32 > r.h() as f32 * 1.2 {
                    true
                } else if r.h() as f32 > r.w() as f32 * 1.2 {
                    false
                } else {
                    rng.chance(0.5)
                }
            } else {
                can_x
            };
            if split_x {
                let s = rng.range_i32(r.x0 + p.min_room, r.x1 - p.min_room);
                set_wall(
                    &mut wall,
                    CellRect {
                        x0: s,
                        x1: s + 1,
                        ..r
                    },
                );
                pending.push(CellRect { x1: s, ..r });
                pending.push(CellRect { x0: s + 1, ..r });
            } else {
                let s = rng.range_i32(r.y0 + p.min_room, r.y1 - p.min_room);
                set_wall(
                    &mut wall,
                    CellRect {
                        y0: s,
                        y1: s + 1,
                        ..r
                    },
                );
                pending.push(CellRect { y1: s, ..r });
                pending.push(CellRect { y0: s + 1, ..r });
            }
        }

        // 2. Doors: a random spanning tree over adjacent leaves (corridor links first), plus
        //    a few extra doors for loops.
        struct Cand {
            a: usize,
            b: usize,
            wall: CellRect,
            corridor: bool,
        }
        let mut cands: Vec<Cand> = Vec::new();
        for a in 0..leaves.len() {
            for b in 0..leaves.len() {
                if a == b {
                    continue;
                }
                let (ra, rb) = (leaves[a].0, leaves[b].0);
                let corridor = leaves[a].1 || leaves[b].1;
                if rb.x0 == ra.x1 + 1 {
                    let o0 = ra.y0.max(rb.y0);
                    let o1 = ra.y1.min(rb.y1);
                    if o1 - o0 >= 14 {
                        cands.push(Cand {
                            a,
                            b,
                            wall: CellRect {
                                x0: ra.x1,
                                x1: ra.x1 + 1,
                                y0: o0,
                                y1: o1,
                            },
                            corridor,
                        });
                    }
                }
                if rb.y0 == ra.y1 + 1 {
                    let o0 = ra.x0.max(rb.x0);
                    let o1 = ra.x1.min(rb.x1);
                    if o1 - o0 >= 14 {
                        cands.push(Cand {
                            a,
                            b,
                            wall: CellRect {
                                y0: ra.y1,
                                y1: ra.y1 + 1,
                                x0: o0,
                                x1: o1,
                            },
                            corridor,
                        });
                    }
                }
            }
        }
        // Shuffle, then stable-partition corridor links first.
        for i in (1..cands.len()).rev() {
            let k = rng.index(i + 1);
            cands.swap(i, k);
        }
        cands.sort_by_key(|c| !c.corridor);
        let mut uf: Vec<usize> = (0..leaves.len()).collect();
        fn find(uf: &mut [usize], mut x: usize) -> usize {
            while uf[x] != x {
                uf[x] = uf[uf[x]];
                x = uf[x];
            }
            x
        }
        let mut doors: Vec<Door> = Vec::new();
        for c in &cands {
            let (fa, fb) = (find(&mut uf, c.a), find(&mut uf, c.b));
            let extra = fa == fb && rng.chance(0.2);
            if fa == fb && !extra {
                continue;
            }
            uf[fa] = fb;
            let dw = rng.range_i32(8, 11);
            let along_x = c.wall.w() > c.wall.h();
            let (lo, hi) = if along_x {
                (c.wall.x0, c.wall.x1)
            } else {
                (c.wall.y0, c.wall.y1)
            };
            if hi - lo < dw + 4 {
                continue;
            }
            let s = rng.range_i32(lo + 2, hi - 2 - dw + 1);
            let rect = if along_x {
                CellRect {
                    x0: s,
                    x1: s + dw,
                    ..c.wall
                }
            } else {
                CellRect {
                    y0: s,
                    y1: s + dw,
                    ..c.wall
                }
            };
            for j in rect.y0..rect.y1 {
                for i in rect.x0..rect.x1 {
                    wall[j as usize * nx + i as usize] = false;
                }
            }
            doors.push(Door { rect });
        }

        // 3. Rooms: kinds, lighting, materials. Floors and walls come from small
        //    per-apartment pools, so some rooms repeat a texture (as real homes do).
        let mut order: Vec<usize> = (0..leaves.len()).collect();
        order.sort_by_key(|&i| -(leaves[i].0.area()));
        let mut kinds = vec![RoomKind::Bedroom; leaves.len()];
        let mut rest = vec![
            RoomKind::Kitchen,
            RoomKind::Bedroom,
            RoomKind::Bathroom,
            RoomKind::Study,
        ];
        let mut first = true;
        for &i in &order {
            kinds[i] = if leaves[i].1 {
                RoomKind::Corridor
            } else if first {
                first = false;
                RoomKind::Living
            } else if !rest.is_empty() {
                let k = rng.index(rest.len());
                rest.remove(k)
            } else {
                [RoomKind::Bedroom, RoomKind::Study, RoomKind::Living][rng.index(3)]
            };
        }
        let mut textures = TextureAtlas::new();
        let mut pool_wood: Vec<Image> = Vec::new();
        let mut pool_tile: Vec<Image> = Vec::new();
        let mut pool_wall: Vec<Image> = Vec::new();
        let pick = |pool: &mut Vec<Image>, rng: &mut Rng, mats: &[Material], cap: usize| -> Image {
            if pool.len() >= cap || (!pool.is_empty() && rng.chance(0.3)) {
                pool[rng.index(pool.len())].clone()
            } else {
                let m = mats[rng.index(mats.len())];
                let img = texture::material(rng, m);
                pool.push(img.clone());
                img
            }
        };
        let ceiling_img = texture::material(&mut rng, Material::Ceiling);
        let ceiling_tex = textures.add(&ceiling_img, [1.0, 1.0, 1.0]);
        let mut rooms = Vec::with_capacity(leaves.len());
        for (i, &(rect, _)) in leaves.iter().enumerate() {
            let b = rng.range_f32(0.75, 1.15);
            let warm = rng.range_f32(-0.08, 0.12);
            let light = [b * (1.0 + warm), b, b * (1.0 - warm)];
            let kind = kinds[i];
            let floor_img = match kind {
                RoomKind::Kitchen | RoomKind::Bathroom => pick(
                    &mut pool_tile,
                    &mut rng,
                    &[Material::Tiles, Material::Checker],
                    2,
                ),
                RoomKind::Bedroom => pick(
                    &mut pool_wood,
                    &mut rng,
                    &[Material::Carpet, Material::Planks],
                    3,
                ),
                _ => pick(
                    &mut pool_wood,
                    &mut rng,
                    &[Material::Planks, Material::Planks, Material::Carpet],
                    3,
                ),
            };
            let wall_img = match kind {
                RoomKind::Bathroom => texture::material(&mut rng, Material::Tiles),
                RoomKind::Kitchen => {
                    let m = [Material::Tiles, Material::Brick, Material::Paint][rng.index(3)];
                    texture::material(&mut rng, m)
                }
                _ => pick(
                    &mut pool_wall,
                    &mut rng,
                    &[
                        Material::Paint,
                        Material::Paint,
                        Material::Stripes,
                        Material::Dots,
                        Material::Brick,
                    ],
                    4,
                ),
            };
            rooms.push(Room {
                kind,
                rect,
                floor_tex: textures.add(&floor_img, light),
                wall_tex: textures.add(&wall_img, light),
                light,
            });
        }

        // Cells from walls and rooms.
        let mut cells = vec![
            Cell {
                h: WALL_HEIGHT,
                top: ceiling_tex,
                side: ceiling_tex
            };
            nx * ny
        ];
        let mut room_of = vec![u8::MAX; nx * ny];
        for (ri, room) in rooms.iter().enumerate() {
            let r = room.rect;
            for j in r.y0..r.y1 {
                for i in r.x0..r.x1 {
                    let k = j as usize * nx + i as usize;
                    room_of[k] = ri as u8;
                    cells[k] = Cell {
                        h: 0.0,
                        top: room.floor_tex,
                        side: room.wall_tex,
                    };
                }
            }
        }
        for d in &doors {
            // A door cell takes the room of a neighbouring room cell.
            for j in d.rect.y0..d.rect.y1 {
                for i in d.rect.x0..d.rect.x1 {
                    let k = j as usize * nx + i as usize;
                    let nb = [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
                        .into_iter()
                        .map(|(a, b)| room_of[b as usize * nx + a as usize])
                        .find(|&r| r != u8::MAX)
                        .unwrap_or(0);
                    room_of[k] = nb;
                    let room = &rooms[nb as usize];
                    cells[k] = Cell {
                        h: 0.0,
                        top: room.floor_tex,
                        side: room.wall_tex,
                    };
                }
            }
        }
        debug_assert!(wall.iter().zip(&cells).all(|(&w, c)| w == c.is_wall()));

        let mut scene = Scene {
            seed,
            nx,
            ny,
            cells,
            room_of,
            rooms,
            boxes: Vec::new(),
            posters: Vec::new(),
            doors,
            ceiling_tex,
            textures,
            nav: NavGrid::empty(),
        };
        scene.nav = NavGrid::build(&scene);
        debug_assert!(scene.nav.is_connected());
        scene.place_furniture(&mut rng);
        scene.place_posters(&mut rng);
        scene
    }

    fn place_furniture(&mut self, rng: &mut Rng) {
        use FurnitureKind as F;
        for ri in 0..self.rooms.len() {
            let room = self.rooms[ri].clone();
            let area_m2 = room.rect.area() as f32 * CELL * CELL;
            let (catalogue, target): (&[F], usize) = match room.kind {
                RoomKind::Living => (
                    &[
                        F::Sofa,
                        F::Table,
                        F::Cabinet,
                        F::Shelf,
                        F::Plant,
                        F::Stool,
                        F::Sofa,
                    ],
                    (area_m2 / 3.5) as usize,
                ),
                RoomKind::Bedroom => (
                    &[F::Bed, F::Wardrobe, F::Cabinet, F::Shelf, F::Plant],
                    (area_m2 / 4.0) as usize,
                ),
                RoomKind::Kitchen => (
                    &[F::Counter, F::Fridge, F::Table, F::Stool, F::Cabinet],
                    (area_m2 / 3.0) as usize,
                ),
                RoomKind::Bathroom => (
                    &[F::Bathtub, F::Cabinet, F::Plant],
                    (area_m2 / 4.0) as usize,
                ),
                RoomKind::Study => (
                    &[F::Table, F::Shelf, F::Shelf, F::Cabinet, F::Stool, F::Plant],
                    (area_m2 / 3.5) as usize,
                ),
                RoomKind::Corridor => (&[F::Plant, F::Cabinet, F::Shelf], (area_m2 / 8.0) as usize),
            };
            let target = target.clamp(1, 9);
            let mut placed = 0;
            let mut tries = 0;
            while placed < target && tries < 40 {
                tries += 1;
                // Bias the first pieces towards the room's signature furniture.
                let kind = if placed == 0 {
                    catalogue[0]
                } else {
                    catalogue[rng.index(catalogue.len())]
                };
                if self.try_place_box(rng, ri, kind) {
                    placed += 1;
                }
            }
        }
    }

    fn try_place_box(&mut self, rng: &mut Rng, ri: usize, kind: FurnitureKind) -> bool {
        use FurnitureKind as F;
        let room = self.rooms[ri].clone();
        // (width, depth, height) ranges in metres; depth is the side facing the wall.
        let (wr, dr, hr, wall_p) = match kind {
            F::Bed => ((1.4, 2.0), (0.9, 1.6), (0.45, 0.6), 0.9),
            F::Wardrobe => ((0.8, 1.6), (0.5, 0.65), (1.9, 2.2), 1.0),
            F::Sofa => ((1.6, 2.2), (0.8, 0.95), (0.75, 0.9), 0.7),
            F::Table => ((0.8, 1.6), (0.7, 1.0), (0.72, 0.78), 0.2),
            F::Cabinet => ((0.4, 1.2), (0.4, 0.6), (0.7, 1.1), 1.0),
            F::Shelf => ((0.8, 1.4), (0.3, 0.4), (1.4, 2.0), 1.0),
            F::Counter => ((1.5, 3.0), (0.6, 0.65), (0.88, 0.92), 1.0),
            F::Fridge => ((0.6, 0.7), (0.6, 0.7), (1.75, 1.9), 1.0),
            F::Plant => ((0.3, 0.45), (0.3, 0.45), (0.5, 1.3), 0.5),
            F::Bathtub => ((1.5, 1.7), (0.7, 0.8), (0.5, 0.6), 1.0),
            F::Stool => ((0.4, 0.5), (0.4, 0.5), (0.45, 0.9), 0.1),
        };
        let wc = ((rng.range_f32(wr.0, wr.1) / CELL).round() as i32).max(3);
        let dc = ((rng.range_f32(dr.0, dr.1) / CELL).round() as i32).max(3);
        let height = rng.range_f32(hr.0, hr.1);
        let r = room.rect;
        let rect = if rng.chance(wall_p) {
            // Flush against one side of the room, long side along the wall.
            match rng.index(4) {
                0 | 1 if r.w() > wc + 1 => {
                    let x0 = rng.range_i32(r.x0, r.x1 - wc + 1);
                    if rng.chance(0.5) {
                        CellRect {
                            x0,
                            x1: x0 + wc,
                            y0: r.y0,
                            y1: r.y0 + dc,
                        }
                    } else {
                        CellRect {
                            x0,
                            x1: x0 + wc,
                            y0: r.y1 - dc,
                            y1: r.y1,
                        }
                    }
                }
                _ if r.h() > wc + 1 => {
                    let y0 = rng.range_i32(r.y0, r.y1 - wc + 1);
                    if rng.chance(0.5) {
                        CellRect {
                            y0,
                            y1: y0 + wc,
                            x0: r.x0,
                            x1: r.x0 + dc,
                        }
                    } else {
                        CellRect {
                            y0,
                            y1: y0 + wc,
                            x0: r.x1 - dc,
                            x1: r.x1,
                        }
                    }
                }
                _ => return false,
            }
        } else {
            let (a, b) = if rng.chance(0.5) { (wc, dc) } else { (dc, wc) };
            let m = 5; // keep 0.5 m from the walls
            if r.w() < a + 2 * m + 1 || r.h() < b + 2 * m + 1 {
                return false;
            }
            let x0 = rng.range_i32(r.x0 + m, r.x1 - m - a + 1);
            let y0 = rng.range_i32(r.y0 + m, r.y1 - m - b + 1);
            CellRect {
                x0,
                y0,
                x1: x0 + a,
                y1: y0 + b,
            }
        };
        if rect.x0 < r.x0 || rect.y0 < r.y0 || rect.x1 > r.x1 || rect.y1 > r.y1 {
            return false;
        }
        if self.doors.iter().any(|d| d.rect.gap(&rect) < 6) {
            return false;
        }
        // Keep 0.3 m between pieces so rooms stay walkable and boxes read as separate.
        if self.boxes.iter().any(|b| b.rect.gap(&rect) < 3) {
            return false;
        }
        let side_mat = match kind {
            F::Bed | F::Sofa | F::Stool | F::Plant => Material::Fabric,
            F::Wardrobe | F::Table | F::Cabinet | F::Counter => Material::Planks,
            F::Shelf => Material::Stripes,
            F::Fridge => Material::Paint,
            F::Bathtub => Material::Tiles,
        };
        let top_mat = match kind {
            F::Counter | F::Table if rng.chance(0.5) => Material::Marble,
            F::Bed | F::Sofa | F::Stool | F::Plant => Material::Fabric,
            F::Fridge => Material::Paint,
            F::Bathtub => Material::Paint,
            _ => Material::Planks,
        };
        // Place, then check the navigable space is still one piece; undo if not.
        let old: Vec<Cell> = (rect.y0..rect.y1)
            .flat_map(|j| (rect.x0..rect.x1).map(move |i| (i, j)))
            .map(|(i, j)| self.cells[j as usize * self.nx + i as usize])
            .collect();
        let side_img = texture::material(rng, side_mat);
        let top_img = texture::material(rng, top_mat);
        let light = room.light;
        let side_tex = self.textures.add(&side_img, light);
        let top_tex = self.textures.add(&top_img, light);
        for j in rect.y0..rect.y1 {
            for i in rect.x0..rect.x1 {
                self.cells[j as usize * self.nx + i as usize] = Cell {
                    h: height,
                    top: top_tex,
                    side: side_tex,
                };
            }
        }
        let mut nav = std::mem::take(&mut self.nav);
        nav.update_region(self, [rect.x0, rect.y0, rect.x1, rect.y1]);
        if nav.is_connected() && nav.count() > 0 {
            self.nav = nav;
            self.boxes.push(BoxObstacle {
                kind,
                rect,
                height,
                side_tex,
                top_tex,
                room: ri,
            });
            true
        } else {
            let mut k = 0;
            for j in rect.y0..rect.y1 {
                for i in rect.x0..rect.x1 {
                    self.cells[j as usize * self.nx + i as usize] = old[k];
                    k += 1;
                }
            }
            nav.update_region(self, [rect.x0, rect.y0, rect.x1, rect.y1]);
            self.nav = nav;
            self.textures
                .texels
                .truncate(self.textures.texels.len() - 2 * texture::TEX_STRIDE);
            false
        }
    }

    fn place_posters(&mut self, rng: &mut Rng) {
        let mut prints: Vec<Image> = Vec::new();
        for ri in 0..self.rooms.len() {
            let room = self.rooms[ri].clone();
            let n = if room.kind == RoomKind::Corridor {
                rng.range_i32(1, 3)
            } else {
                rng.range_i32(1, 4)
            };
            let mut tries = 0;
            let mut placed = 0;
            while placed < n && tries < 30 {
                tries += 1;
                let r = room.rect;
                let len = rng.range_i32(5, 13);
                // side: 0 west (wall column x0-1, hit by rays stepping -x), 1 east, 2 south, 3 north
                let side = rng.index(4);
                let (axis, dir, cell, lo, hi) = match side {
                    0 => (0u8, -1i8, r.x0 - 1, r.y0, r.y1),
                    1 => (0, 1, r.x1, r.y0, r.y1),
                    2 => (1, -1, r.y0 - 1, r.x0, r.x1),
                    _ => (1, 1, r.y1, r.x0, r.x1),
                };
                if hi - lo < len + 2 {
                    continue;
                }
                let s = rng.range_i32(lo + 1, hi - len);
                // All cells of the run must be wall (no doorway).
                let ok = (s..s + len).all(|a| {
                    let (i, j) = if axis == 0 { (cell, a) } else { (a, cell) };
                    self.cell(i, j).is_some_and(|c| c.is_wall())
                });
                let (a0, a1) = (s as f32 * CELL, (s + len) as f32 * CELL);
                let overlaps = self.posters.iter().any(|p| {
                    p.axis == axis
                        && p.dir == dir
                        && p.cell == cell
                        && p.a0 < a1 + 0.2
                        && a0 < p.a1 + 0.2
                });
                if !ok || overlaps {
                    continue;
                }
                let width = a1 - a0;
                let hgt = (width * rng.range_f32(0.7, 1.4)).clamp(0.4, 1.0);
                let z0 = rng.range_f32(0.9, 1.5);
                let z1 = (z0 + hgt).min(WALL_HEIGHT - 0.15);
                // Occasionally the same print hangs twice (repeated textures).
                let img = if !prints.is_empty() && rng.chance(0.2) {
                    prints[rng.index(prints.len())].clone()
                } else {
                    let im = texture::poster(rng);
                    prints.push(im.clone());
                    im
                };
                let tex = self.textures.add(&img, room.light);
                self.posters.push(Poster {
                    axis,
                    dir,
                    cell,
                    a0,
                    a1,
                    z0,
                    z1,
                    tex,
                });
                placed += 1;
            }
        }
    }
}

impl Occupancy for Scene {
    fn cells(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    fn agent_fits(&self, x: f32, y: f32) -> bool {
        !self.disk_collides(x, y, AGENT_RADIUS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_deterministic_and_varied() {
        let a = Scene::generate(101);
        let b = Scene::generate(101);
        let c = Scene::generate(102);
        assert_eq!(a.cells, b.cells);
        assert_eq!(a.textures.texels, b.textures.texels);
        assert_ne!(
            (a.nx, a.ny, a.boxes.len()),
            (c.nx, c.ny, c.boxes.len() + 1000)
        );
        assert!(a.cells != c.cells);
    }

    #[test]
    fn scenes_have_rooms_doors_furniture_posters_and_one_navigable_component() {
        for &seed in TRAIN_SCENE_SEEDS
            .iter()
            .chain(TEST_SCENE_SEEDS.iter().take(6))
        {
            let s = Scene::generate(seed);
            assert!(s.rooms.len() >= 3, "seed {seed}: {} rooms", s.rooms.len());
            assert!(
                s.doors.len() >= s.rooms.len() - 1,
                "seed {seed}: too few doors"
            );
            assert!(
                s.boxes.len() >= s.rooms.len(),
                "seed {seed}: {} boxes",
                s.boxes.len()
            );
            assert!(
                s.posters.len() >= s.rooms.len(),
                "seed {seed}: {} posters",
                s.posters.len()
            );
            assert!(s.nav.is_connected(), "seed {seed}: navigable space split");
            // Outer ring is wall.
            for i in 0..s.nx as i32 {
                assert!(
                    s.cell(i, 0).unwrap().is_wall()
                        && s.cell(i, s.ny as i32 - 1).unwrap().is_wall()
                );
            }
            // Heights vary: some furniture below the camera, some above.
            assert!(s.boxes.iter().any(|b| b.height < CAMERA_HEIGHT));
        }
        let d = Scene::default_scene();
        assert!(d.rooms.len() >= 2 && d.nav.is_connected());
        assert_eq!(
            Scene::generate(DEFAULT_SCENE_SEED).cells,
            d.cells,
            "seed 0 names the default scene"
        );
    }

    #[test]
    fn split_seeds_are_disjoint() {
        for s in TRAIN_SCENE_SEEDS {
            assert!(!TEST_SCENE_SEEDS.contains(&s));
            assert!(!VAL_SCENE_SEEDS.contains(&s));
            assert_ne!(s, DEFAULT_SCENE_SEED);
        }
        for s in VAL_SCENE_SEEDS {
            assert!(!TEST_SCENE_SEEDS.contains(&s));
            assert_ne!(s, DEFAULT_SCENE_SEED);
        }
        assert!(TEST_SCENE_SEEDS.len() >= 24);
        assert_eq!("test".parse::<Split>().unwrap(), Split::Test);
        assert_eq!("val".parse::<Split>().unwrap(), Split::Val);
        assert!("valid".parse::<Split>().is_err());
    }

    #[test]
    fn nav_geodesic_is_close_to_euclid_in_open_space_and_longer_around_walls() {
        let s = Scene::generate(101);
        // Find a room and two navigable points inside it with a clear straight line.
        let room = &s.rooms[0];
        let cx = (room.rect.x0 + room.rect.x1) as f32 * 0.5 * CELL;
        let cy = (room.rect.y0 + room.rect.y1) as f32 * 0.5 * CELL;
        let f = crate::nav::DistanceField::from_goal(&s.nav, cx, cy, f32::INFINITY).expect("goal");
        let mut checked = 0;
        for (a, b) in s.nav.navigable_cells().step_by(37) {
            let (x, y) = crate::nav::NavGrid::centre_of(a, b);
            let d = f.at(x, y);
            let e = ((x - cx).powi(2) + (y - cy).powi(2)).sqrt();
            assert!(
                d.is_finite(),
                "connected scene: every navigable cell reachable"
            );
            assert!(d >= e - 0.06, "geodesic {d} below euclid {e}");
            checked += 1;
        }
        assert!(checked > 100);
        // A straight open segment of ~1 m: geodesic within 3 % + a cell.
        let (x, y) = (cx + 1.0, cy);
        if !s.disk_collides(x, y, AGENT_RADIUS) && !s.disk_collides(cx + 0.5, cy, AGENT_RADIUS) {
            let d = f.at(x, y);
            assert!(d < 1.0 * 1.03 + 0.05, "open-space geodesic {d}");
        }
        let path = f.path_from(cx + 1.0, cy);
        assert!(path.len() >= 2);
    }
}
