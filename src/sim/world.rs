//! The procedural world, built once around a whole trajectory from a seed.
//!
//! The trajectory is the road's centre line. Everything else is a function
//! of position, never of time or of the order of frames, so a loop closure
//! or a reverse revisit sees the same street: ground with slopes, camber,
//! curbs and rough lots; buildings of varied footprint, height and setback;
//! walls and fences; poles, signs and trees; parked cars; and gaps. Moving
//! cars are the one thing that depends on time: they differ between visits,
//! as they do on a real street.

use super::noise::fbm;
use super::raycast::{Class, Material, Primitive, Scene, Shape, Surface, Terrain};
use crate::rng::Rng;

/// What the world builder needs to know.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WorldConfig {
    pub seed: u64,
    /// Sensor height above the road: the ground lies this far below each pose.
    pub mount_height: f32,
    /// Cars that drive along the route (dynamic objects).
    pub moving_cars: bool,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            seed: 0,
            mount_height: 1.73,
            moving_cars: true,
        }
    }
}

/// A point of the route, resampled every metre.
#[derive(Debug, Clone, Copy)]
struct RoutePoint {
    p: [f32; 3],
    /// Unit tangent in xy.
    t: [f32; 2],
}

/// A car that drives along the route.
#[derive(Debug, Clone, Copy)]
struct Mover {
    s0: f32,
    speed: f32,
    /// +1 along the route, −1 against it.
    dir: f32,
    reflectivity: f32,
    van: bool,
}

/// The static scene plus the route for moving objects.
#[derive(Debug, Clone)]
pub struct World {
    pub config: WorldConfig,
    pub scene: Scene,
    route: Vec<RoutePoint>,
    movers: Vec<Mover>,
}

const TERRAIN_RES: f32 = 0.5;
const MARGIN: f32 = 130.0;
/// Distances to the centre line are exact up to this; beyond it is "far".
const FIELD_RADIUS: f32 = 45.0;

/// Smooth step from 0 at `a` to 1 at `b`.
fn smoothstep(a: f32, b: f32, x: f32) -> f32 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Location-dependent street layout.
#[derive(Debug, Clone, Copy)]
struct Layout {
    seed: u64,
}

impl Layout {
    /// Half-width of the carriageway.
    fn road(&self, x: f32, y: f32) -> f32 {
        3.6 + 3.0 * fbm(self.seed ^ 0x11, x / 140.0, y / 140.0, 2)
    }
    /// Width of the pavement beyond the curb.
    fn walk(&self, x: f32, y: f32) -> f32 {
        1.2 + 2.4 * fbm(self.seed ^ 0x22, x / 90.0, y / 90.0, 2)
    }
    /// How built-up the place is, in [0, 1].
    fn urban(&self, x: f32, y: f32) -> f32 {
        smoothstep(0.3, 0.7, fbm(self.seed ^ 0x33, x / 260.0, y / 260.0, 3))
    }
    fn trees(&self, x: f32, y: f32) -> f32 {
        fbm(self.seed ^ 0x44, x / 160.0, y / 160.0, 2)
    }
    fn parking(&self, x: f32, y: f32) -> f32 {
        fbm(self.seed ^ 0x55, x / 70.0, y / 70.0, 2)
    }
    fn curb(&self, x: f32, y: f32) -> f32 {
        if self.urban(x, y) > 0.25 { 0.13 } else { 0.0 }
    }
}

/// Generation-time grids over the terrain: distance to the centre line,
/// the road height there, and the footprint occupancy.
struct Fields {
    origin: [f32; 2],
    nx: usize,
    ny: usize,
    dist: Vec<f32>,
    base: Vec<f32>,
    occupied: Vec<bool>,
}

impl Fields {
    fn vertex(&self, x: f32, y: f32) -> Option<usize> {
        let gx = ((x - self.origin[0]) / TERRAIN_RES).round();
        let gy = ((y - self.origin[1]) / TERRAIN_RES).round();
        (gx >= 0.0 && gy >= 0.0 && (gx as usize) < self.nx && (gy as usize) < self.ny)
            .then(|| gy as usize * self.nx + gx as usize)
    }
}

/// An upright rectangle on the ground: centre, half length along `axis`,
/// half width across it.
#[derive(Debug, Clone, Copy)]
struct Rect {
    c: [f32; 2],
    axis: [f32; 2],
    hl: f32,
    hw: f32,
}

impl Rect {
    fn samples(&self) -> Vec<[f32; 2]> {
        let nl = (2.0 * self.hl / 0.8).ceil() as usize + 1;
        let nw = (2.0 * self.hw / 0.8).ceil() as usize + 1;
        let n = [-self.axis[1], self.axis[0]];
        let mut out = Vec::with_capacity(nl * nw);
        for i in 0..nl {
            let u = -self.hl + 2.0 * self.hl * i as f32 / (nl - 1).max(1) as f32;
            for j in 0..nw {
                let v = -self.hw + 2.0 * self.hw * j as f32 / (nw - 1).max(1) as f32;
                out.push([
                    self.c[0] + self.axis[0] * u + n[0] * v,
                    self.c[1] + self.axis[1] * u + n[1] * v,
                ]);
            }
        }
        out
    }

    fn shape(&self, z0: f32, z1: f32) -> Shape {
        Shape::Box {
            c: self.c,
            half: [self.hl, self.hw],
            cs: self.axis,
            z: [z0, z1],
        }
    }
}

fn mat(class: Class, reflectivity: f32, porosity: f32) -> Material {
    Material {
        class,
        reflectivity,
        porosity,
    }
}

/// Builds the world around `positions` (LiDAR-frame, metres).
pub fn build_world(positions: &[[f64; 3]], config: WorldConfig) -> World {
    build_world_around(&[positions], config)
}

/// Builds one world around several routes (sessions driven through the
/// same place): each is resampled on its own, so no road joins the end of
/// one to the start of the next, and streets they share are one street.
pub fn build_world_around(routes: &[&[[f64; 3]]], config: WorldConfig) -> World {
    let route: Vec<RoutePoint> = routes.iter().flat_map(|p| resample(p)).collect();
    let layout = Layout { seed: config.seed };
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    for r in &route {
        for k in 0..2 {
            lo[k] = lo[k].min(r.p[k]);
            hi[k] = hi[k].max(r.p[k]);
        }
    }
    let origin = [lo[0] - MARGIN, lo[1] - MARGIN];
    let nx = ((hi[0] - lo[0] + 2.0 * MARGIN) / TERRAIN_RES) as usize + 2;
    let ny = ((hi[1] - lo[1] + 2.0 * MARGIN) / TERRAIN_RES) as usize + 2;
    let mut fields = distance_fields(&route, origin, nx, ny, config.mount_height);
    let terrain = terrain(&fields, &layout, config.seed);
    let mut rng = Rng::new(config.seed ^ 0xB0B);
    let mut prims = Vec::new();
    populate(&route, &layout, &terrain, &mut fields, &mut rng, &mut prims);
    let movers = if config.moving_cars {
        let len = route.len() as f32;
        (0..(len / 70.0).ceil() as usize)
            .map(|_| Mover {
                s0: rng.range(0.0, len),
                speed: rng.range(4.0, 12.0),
                dir: if rng.chance(0.5) { 1.0 } else { -1.0 },
                reflectivity: rng.range(0.05, 0.8),
                van: rng.chance(0.2),
            })
            .collect()
    } else {
        Vec::new()
    };
    World {
        config,
        scene: Scene::new(terrain, prims, 2.0),
        route,
        movers,
    }
}

/// The route every metre, with tangents; standstills collapse to one point.
fn resample(positions: &[[f64; 3]]) -> Vec<RoutePoint> {
    let mut pts: Vec<[f32; 3]> = Vec::new();
    for p in positions {
        let q = [p[0] as f32, p[1] as f32, p[2] as f32];
        if pts
            .last()
            .is_none_or(|l| (l[0] - q[0]).hypot(l[1] - q[1]) > 0.05)
        {
            pts.push(q);
        }
    }
    if pts.len() == 1 {
        let p = pts[0];
        pts.push([p[0] + 1.0, p[1], p[2]]);
    }
    let mut out = Vec::new();
    let mut carry = 0.0f32;
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let t = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        let mut s = carry;
        while s < len {
            let f = s / len;
            out.push(RoutePoint {
                p: [
                    a[0] + (b[0] - a[0]) * f,
                    a[1] + (b[1] - a[1]) * f,
                    a[2] + (b[2] - a[2]) * f,
                ],
                t,
            });
            s += 1.0;
        }
        carry = s - len;
    }
    out
}

/// Distance to the centre line (exact within `FIELD_RADIUS`) and the road
/// surface height (inverse-distance weighted pose height minus the mount
/// height), at every terrain vertex.
fn distance_fields(
    route: &[RoutePoint],
    origin: [f32; 2],
    nx: usize,
    ny: usize,
    mount: f32,
) -> Fields {
    let mut dist = vec![f32::INFINITY; nx * ny];
    let mut zsum = vec![0.0f32; nx * ny];
    let mut wsum = vec![0.0f32; nx * ny];
    let rad = (FIELD_RADIUS / TERRAIN_RES).ceil() as isize;
    for r in route {
        let cx = ((r.p[0] - origin[0]) / TERRAIN_RES).round() as isize;
        let cy = ((r.p[1] - origin[1]) / TERRAIN_RES).round() as isize;
        for gy in (cy - rad).max(0)..=(cy + rad).min(ny as isize - 1) {
            let y = origin[1] + gy as f32 * TERRAIN_RES - r.p[1];
            let row = gy as usize * nx;
            for gx in (cx - rad).max(0)..=(cx + rad).min(nx as isize - 1) {
                let x = origin[0] + gx as f32 * TERRAIN_RES - r.p[0];
                let d2 = x * x + y * y;
                let k = row + gx as usize;
                if d2 < dist[k] {
                    dist[k] = d2;
                }
                let w = 1.0 / ((d2 + 4.0) * (d2 + 4.0));
                zsum[k] += w * r.p[2];
                wsum[k] += w;
            }
        }
    }
    let mut base: Vec<f32> = zsum
        .iter()
        .zip(&wsum)
        .map(|(z, w)| if *w > 0.0 { z / w - mount } else { f32::NAN })
        .collect();
    fill_nan(&mut base, nx, ny);
    for d in &mut dist {
        *d = d.sqrt();
    }
    Fields {
        origin,
        nx,
        ny,
        dist,
        base,
        occupied: vec![false; nx * ny],
    }
}

/// Fills NaN cells from their nearest filled neighbour along rows, then
/// columns (far from the route, where nobody looks closely).
fn fill_nan(v: &mut [f32], nx: usize, ny: usize) {
    let global = v.iter().copied().find(|x| !x.is_nan()).unwrap_or(0.0);
    for y in 0..ny {
        let row = &mut v[y * nx..(y + 1) * nx];
        let mut last = f32::NAN;
        for x in row.iter_mut() {
            if x.is_nan() { *x = last } else { last = *x }
        }
        let mut last = f32::NAN;
        for x in row.iter_mut().rev() {
            if x.is_nan() { *x = last } else { last = *x }
        }
    }
    for x in 0..nx {
        let mut last = f32::NAN;
        for y in 0..ny {
            let k = y * nx + x;
            if v[k].is_nan() {
                v[k] = last
            } else {
                last = v[k]
            }
        }
        let mut last = f32::NAN;
        for y in (0..ny).rev() {
            let k = y * nx + x;
            if v[k].is_nan() {
                v[k] = last
            } else {
                last = v[k]
            }
        }
    }
    for x in v.iter_mut() {
        if x.is_nan() {
            *x = global;
        }
    }
}

/// Ground height and surface at every vertex: cambered road, curb,
/// pavement, then lots that roll away in gentle slopes with rough patches.
fn terrain(f: &Fields, layout: &Layout, seed: u64) -> Terrain {
    let mut height = vec![0.0f32; f.nx * f.ny];
    let mut surface = vec![0u8; f.nx * f.ny];
    for gy in 0..f.ny {
        for gx in 0..f.nx {
            let k = gy * f.nx + gx;
            let (x, y) = (
                f.origin[0] + gx as f32 * TERRAIN_RES,
                f.origin[1] + gy as f32 * TERRAIN_RES,
            );
            let d = f.dist[k].min(1e4);
            let (wr, ws, curb) = (layout.road(x, y), layout.walk(x, y), layout.curb(x, y));
            let camber = -0.02 * d.min(wr) * d.min(wr) / wr;
            let (h, s) = if d < wr {
                let marking = (wr - 0.5..wr - 0.35).contains(&d);
                (
                    camber,
                    if marking {
                        Surface::Marking
                    } else {
                        Surface::Asphalt
                    },
                )
            } else if d < wr + ws {
                let s = if curb > 0.0 {
                    Surface::Pavement
                } else {
                    Surface::Grass
                };
                (
                    camber + curb * smoothstep(wr, wr + 0.25, d) + 0.02 * (d - wr),
                    s,
                )
            } else {
                let edge = camber + curb + 0.02 * ws;
                let away = smoothstep(0.0, 18.0, d - wr - ws);
                let amp = 3.0 * fbm(seed ^ 0x66, x / 300.0, y / 300.0, 2).powi(2);
                let roll = amp * (fbm(seed ^ 0x77, x / 45.0, y / 45.0, 3) - 0.5);
                let rough_patch = fbm(seed ^ 0x88, x / 12.0, y / 12.0, 2);
                let rough = if rough_patch > 0.55 {
                    0.12 * (fbm(seed ^ 0x99, x / 1.3, y / 1.3, 2) - 0.5)
                } else {
                    0.0
                };
                let s = if rough_patch > 0.55 || layout.urban(x, y) < 0.5 {
                    Surface::Grass
                } else {
                    Surface::Gravel
                };
                (edge + away * roll + rough, s)
            };
            height[k] = f.base[k] + h;
            surface[k] = s as u8;
        }
    }
    Terrain {
        origin: f.origin,
        res: TERRAIN_RES,
        nx: f.nx,
        ny: f.ny,
        height,
        surface,
    }
}

/// Places objects along both sides of the route. A candidate is kept only
/// where its footprint is clear of the street and of earlier objects, so a
/// second pass along a street (a loop) fills gaps without stacking objects.
fn populate(
    route: &[RoutePoint],
    layout: &Layout,
    terrain: &Terrain,
    f: &mut Fields,
    rng: &mut Rng,
    prims: &mut Vec<Primitive>,
) {
    // next arc length at which each kind of object is tried, per side
    let mut next_lot = [0.0f32; 2];
    let mut next_pole = [0.0f32; 2];
    let mut next_tree = [0.0f32; 2];
    let mut next_car = [0.0f32; 2];
    for (s, r) in route.iter().enumerate() {
        let s = s as f32;
        let (x, y) = (r.p[0], r.p[1]);
        let (wr, ws) = (layout.road(x, y), layout.walk(x, y));
        let urban = layout.urban(x, y);
        for side in 0..2 {
            let sg = if side == 0 { 1.0 } else { -1.0 };
            let n = [-r.t[1] * sg, r.t[0] * sg];
            let at = |along: f32, off: f32| {
                [
                    x + r.t[0] * along + n[0] * off,
                    y + r.t[1] * along + n[1] * off,
                ]
            };
            if s >= next_lot[side] {
                let frontage = rng.range(8.0, 28.0);
                let placed = if rng.chance(0.55 + 0.4 * urban) {
                    let depth = rng.range(8.0, 22.0);
                    let setback = rng.range(0.5, 2.0 + 5.0 * (1.0 - urban));
                    let off = wr + ws + setback + depth / 2.0;
                    let rect = Rect {
                        c: at(frontage / 2.0, off),
                        axis: rotate(r.t, rng.range(-0.06, 0.06)),
                        hl: frontage / 2.0,
                        hw: depth / 2.0,
                    };
                    let height = rng.range(4.0, 9.0) + urban * rng.range(0.0, 14.0);
                    let front = claim(f, layout, terrain, rect, 0.3).map(|z0| {
                        building(rng, rect, z0, height, prims);
                    });
                    if front.is_some() && setback > 1.5 {
                        garden(
                            rng,
                            layout,
                            terrain,
                            f,
                            r,
                            at,
                            frontage,
                            wr + ws,
                            setback,
                            prims,
                        );
                    }
                    if rng.chance(0.7) {
                        // a second row behind, which the upper beams see over gaps
                        let back_depth = rng.range(8.0, 20.0);
                        let back = Rect {
                            c: at(
                                frontage / 2.0 + rng.range(-4.0, 4.0),
                                off + depth / 2.0 + rng.range(3.0, 12.0) + back_depth / 2.0,
                            ),
                            hw: back_depth / 2.0,
                            hl: rng.range(5.0, 14.0),
                            ..rect
                        };
                        let h = rng.range(5.0, 12.0) + urban * rng.range(0.0, 16.0);
                        if let Some(z0) = claim(f, layout, terrain, back, 2.0) {
                            building(rng, back, z0, h, prims);
                        }
                    }
                    front
                } else {
                    lot(rng, layout, terrain, f, r, at, frontage, wr, ws, prims);
                    Some(())
                };
                next_lot[side] = s + match placed {
                    Some(()) => {
                        frontage
                            + if rng.chance(0.6) {
                                rng.range(0.5, 3.0)
                            } else {
                                rng.range(3.0, 10.0)
                            }
                    }
                    None => 3.0,
                };
            }
            if s >= next_pole[side] {
                let c = at(0.0, wr + 0.6);
                if let Some(z0) = claim(f, layout, terrain, square(c, 0.3), -ws) {
                    street_furniture(rng, c, n, z0, prims);
                }
                next_pole[side] = s + rng.range(12.0, 45.0);
            }
            if s >= next_tree[side] {
                if rng.chance(0.2 + 0.7 * layout.trees(x, y)) {
                    let off = if ws > 2.2 {
                        wr + ws - 0.8
                    } else {
                        wr + ws + 1.5
                    };
                    let c = at(0.0, off);
                    if let Some(z0) = claim(f, layout, terrain, square(c, 0.4), -ws) {
                        tree(rng, c, z0, prims);
                    }
                }
                next_tree[side] = s + rng.range(6.0, 16.0);
            }
            if s >= next_car[side] {
                if rng.chance(layout.parking(x, y)) {
                    let rect = Rect {
                        c: at(2.4, wr - 1.15),
                        axis: rotate(r.t, rng.range(-0.04, 0.04)),
                        hl: 2.3,
                        hw: 1.0,
                    };
                    if rect.samples().iter().all(|p| {
                        f.vertex(p[0], p[1]).is_some_and(|k| {
                            f.dist[k] > 1.6 && f.dist[k] < layout.road(p[0], p[1]) && !f.occupied[k]
                        })
                    }) {
                        mark(f, rect);
                        let z0 = terrain.height_at(rect.c[0], rect.c[1]);
                        car(
                            rect.c,
                            rect.axis,
                            z0,
                            rng.range(0.05, 0.8),
                            rng.chance(0.15),
                            Class::Car,
                            prims,
                        );
                    }
                }
                next_car[side] = s + rng.range(5.5, 9.0);
            }
        }
    }
}

fn rotate(t: [f32; 2], a: f32) -> [f32; 2] {
    let (s, c) = a.sin_cos();
    [t[0] * c - t[1] * s, t[0] * s + t[1] * c]
}

fn square(c: [f32; 2], h: f32) -> Rect {
    Rect {
        c,
        axis: [1.0, 0.0],
        hl: h,
        hw: h,
    }
}

/// Claims a footprint when every sample is at least `clear` beyond the
/// pavement's outer edge (a negative `clear` allows the pavement) and
/// unoccupied. Returns the lowest ground height under it.
fn claim(
    f: &mut Fields,
    layout: &Layout,
    terrain: &Terrain,
    rect: Rect,
    clear: f32,
) -> Option<f32> {
    let samples = rect.samples();
    let ok = samples.iter().all(|p| {
        f.vertex(p[0], p[1]).is_some_and(|k| {
            let edge = layout.road(p[0], p[1]) + layout.walk(p[0], p[1]);
            f.dist[k] >= (edge + clear).max(layout.road(p[0], p[1]) + 0.2) && !f.occupied[k]
        })
    });
    if !ok {
        return None;
    }
    mark(f, rect);
    Some(
        samples
            .iter()
            .map(|p| terrain.height_at(p[0], p[1]))
            .fold(f32::INFINITY, f32::min),
    )
}

fn mark(f: &mut Fields, rect: Rect) {
    let grown = Rect {
        hl: rect.hl + 0.5,
        hw: rect.hw + 0.5,
        ..rect
    };
    for p in grown.samples() {
        if let Some(k) = f.vertex(p[0], p[1]) {
            f.occupied[k] = true;
        }
    }
}

/// A building: a main block, sometimes a wing or a set-back upper storey,
/// sometimes roof structures.
fn building(rng: &mut Rng, rect: Rect, z0: f32, height: f32, prims: &mut Vec<Primitive>) {
    let m = mat(Class::Building, rng.range(0.15, 0.6), 0.0);
    let z0 = z0 - 0.4;
    prims.push(Primitive {
        shape: rect.shape(z0, z0 + 0.4 + height),
        material: m,
    });
    let n = [-rect.axis[1], rect.axis[0]];
    if rng.chance(0.3) {
        // a wing towards the street, making an L
        let hl = rect.hl * rng.range(0.25, 0.5);
        let hw = rng.range(1.5, 3.5);
        let u = if rng.chance(0.5) {
            rect.hl - hl
        } else {
            hl - rect.hl
        };
        let c = [
            rect.c[0] + rect.axis[0] * u - n[0] * (rect.hw + hw - 0.1),
            rect.c[1] + rect.axis[1] * u - n[1] * (rect.hw + hw - 0.1),
        ];
        let wing = Rect {
            c,
            axis: rect.axis,
            hl,
            hw,
        };
        prims.push(Primitive {
            shape: wing.shape(z0, z0 + 0.4 + height * rng.range(0.4, 0.9)),
            material: m,
        });
    }
    if height > 10.0 && rng.chance(0.4) {
        let upper = Rect {
            hl: rect.hl * rng.range(0.5, 0.85),
            hw: rect.hw * rng.range(0.5, 0.85),
            ..rect
        };
        prims.push(Primitive {
            shape: upper.shape(z0, z0 + 0.4 + height + rng.range(3.0, 8.0)),
            material: m,
        });
    }
    if rng.chance(0.4) {
        let c = [
            rect.c[0] + rect.axis[0] * rng.range(-0.5, 0.5) * rect.hl,
            rect.c[1] + rect.axis[1] * rng.range(-0.5, 0.5) * rect.hl,
        ];
        let roof = Rect {
            c,
            axis: rect.axis,
            hl: rng.range(0.8, 2.5),
            hw: rng.range(0.8, 2.0),
        };
        let top = z0 + 0.4 + height;
        prims.push(Primitive {
            shape: roof.shape(top - 0.1, top + rng.range(1.0, 3.0)),
            material: mat(Class::Building, rng.range(0.2, 0.7), 0.0),
        });
    }
}

/// An open lot: a wall or a fence along the frontage, hedges, trees, maybe
/// cars parked off the street.
#[allow(clippy::too_many_arguments)]
fn lot(
    rng: &mut Rng,
    layout: &Layout,
    terrain: &Terrain,
    f: &mut Fields,
    r: &RoutePoint,
    at: impl Fn(f32, f32) -> [f32; 2],
    frontage: f32,
    wr: f32,
    ws: f32,
    prims: &mut Vec<Primitive>,
) {
    let edge = wr + ws + rng.range(0.2, 1.2);
    let front = Rect {
        c: at(frontage / 2.0, edge + 0.15),
        axis: r.t,
        hl: frontage / 2.0 - 0.5,
        hw: 0.12,
    };
    let kind = rng.range(0.0, 1.0);
    if kind < 0.35 {
        if let Some(z0) = claim(f, layout, terrain, front, 0.0) {
            let h = rng.range(0.8, 2.6);
            prims.push(Primitive {
                shape: front.shape(z0 - 0.2, z0 + h),
                material: mat(Class::Wall, rng.range(0.2, 0.5), 0.0),
            });
        }
    } else if kind < 0.6 {
        if let Some(z0) = claim(f, layout, terrain, front, 0.0) {
            let h = rng.range(1.0, 2.0);
            prims.push(Primitive {
                shape: Rect { hw: 0.03, ..front }.shape(z0, z0 + h),
                material: mat(Class::Wall, rng.range(0.3, 0.6), rng.range(0.5, 0.85)),
            });
            let posts = (front.hl / 1.25).ceil() as usize;
            for i in 0..=posts {
                let u = -front.hl + 2.0 * front.hl * i as f32 / posts.max(1) as f32;
                prims.push(Primitive {
                    shape: Shape::Cylinder {
                        c: [front.c[0] + r.t[0] * u, front.c[1] + r.t[1] * u],
                        r: 0.04,
                        z: [z0 - 0.1, z0 + h + 0.05],
                    },
                    material: mat(Class::Pole, 0.5, 0.0),
                });
            }
        }
    } else if kind < 0.8 {
        hedge(
            rng,
            layout,
            terrain,
            f,
            front,
            (0.4, 0.8),
            (0.7, 1.8),
            prims,
        );
    }
    for _ in 0..rng.range(2.0, 9.0) as usize {
        let c = at(rng.range(1.0, frontage - 1.0), edge + rng.range(2.5, 16.0));
        if rng.chance(0.6) {
            if let Some(z0) = claim(f, layout, terrain, square(c, 0.5), 0.5) {
                tree(rng, c, z0, prims);
            }
        } else {
            let rx = rng.range(0.5, 1.6);
            if let Some(z0) = claim(f, layout, terrain, square(c, rx), 0.5) {
                shrub(rng, c, rx, z0, (0.4, 1.1), prims);
            }
        }
    }
    if rng.chance(0.15) {
        for i in 0..rng.range(1.0, 4.0) as usize {
            let rect = Rect {
                c: at(2.5 + 2.4 * i as f32, edge + rng.range(3.0, 8.0)),
                axis: [-r.t[1], r.t[0]],
                hl: 2.3,
                hw: 1.0,
            };
            if let Some(z0) = claim(f, layout, terrain, rect, 0.5) {
                car(
                    rect.c,
                    rect.axis,
                    z0,
                    rng.range(0.05, 0.8),
                    rng.chance(0.15),
                    Class::Car,
                    prims,
                );
            }
        }
    }
}

/// A front garden between the pavement and a building: a hedge or a fence
/// along the frontage, and shrubs.
#[allow(clippy::too_many_arguments)]
fn garden(
    rng: &mut Rng,
    layout: &Layout,
    terrain: &Terrain,
    f: &mut Fields,
    r: &RoutePoint,
    at: impl Fn(f32, f32) -> [f32; 2],
    frontage: f32,
    edge: f32,
    depth: f32,
    prims: &mut Vec<Primitive>,
) {
    let front = Rect {
        c: at(frontage / 2.0, edge + 0.3),
        axis: r.t,
        hl: frontage / 2.0 - rng.range(0.5, 2.5),
        hw: 0.1,
    };
    if rng.chance(0.45) {
        hedge(
            rng,
            layout,
            terrain,
            f,
            front,
            (0.3, 0.6),
            (0.6, 1.6),
            prims,
        );
    } else if rng.chance(0.4)
        && let Some(z0) = claim(f, layout, terrain, front, 0.0)
    {
        prims.push(Primitive {
            shape: Rect { hw: 0.03, ..front }.shape(z0, z0 + rng.range(0.8, 1.4)),
            material: mat(Class::Wall, rng.range(0.3, 0.6), rng.range(0.4, 0.8)),
        });
    }
    for _ in 0..rng.range(0.0, 4.0) as usize {
        let rx = rng.range(0.4, (depth / 2.0).clamp(0.5, 1.4));
        let c = at(
            rng.range(1.0, frontage - 1.0),
            edge + 0.8 + rng.range(0.0, (depth - 1.0).max(0.1)),
        );
        if let Some(z0) = claim(f, layout, terrain, square(c, rx), 0.2) {
            shrub(rng, c, rx, z0, (0.4, 1.3), prims);
        }
    }
}

/// A hedge along `front`, of half-width and height drawn from the ranges.
#[allow(clippy::too_many_arguments)]
fn hedge(
    rng: &mut Rng,
    layout: &Layout,
    terrain: &Terrain,
    f: &mut Fields,
    front: Rect,
    half_width: (f32, f32),
    height: (f32, f32),
    prims: &mut Vec<Primitive>,
) {
    let hedge = Rect {
        hw: rng.range(half_width.0, half_width.1),
        ..front
    };
    if let Some(z0) = claim(f, layout, terrain, hedge, 0.0) {
        prims.push(Primitive {
            shape: hedge.shape(z0 - 0.1, z0 + rng.range(height.0, height.1)),
            material: mat(Class::Vegetation, rng.range(0.35, 0.55), 0.25),
        });
    }
}

/// A shrub of radius `rx` standing at `c`, its height drawn from `rz`.
fn shrub(rng: &mut Rng, c: [f32; 2], rx: f32, z0: f32, rz: (f32, f32), prims: &mut Vec<Primitive>) {
    let rz = rng.range(rz.0, rz.1);
    prims.push(Primitive {
        shape: Shape::Ellipsoid {
            c: [c[0], c[1], z0 + 0.6 * rz],
            r: [rx, rx * rng.range(0.7, 1.3), rz],
        },
        material: mat(Class::Vegetation, rng.range(0.35, 0.55), 0.2),
    });
}

fn tree(rng: &mut Rng, c: [f32; 2], z0: f32, prims: &mut Vec<Primitive>) {
    let trunk_h = rng.range(1.6, 3.8);
    prims.push(Primitive {
        shape: Shape::Cylinder {
            c,
            r: rng.range(0.1, 0.3),
            z: [z0 - 0.2, z0 + trunk_h + 0.5],
        },
        material: mat(Class::Vegetation, rng.range(0.3, 0.5), 0.0),
    });
    let rh = rng.range(1.4, 3.6);
    let rz = rng.range(1.3, 3.2);
    prims.push(Primitive {
        shape: Shape::Ellipsoid {
            c: [c[0], c[1], z0 + trunk_h + 0.8 * rz],
            r: [rh, rh * rng.range(0.8, 1.2), rz],
        },
        material: mat(
            Class::Vegetation,
            rng.range(0.35, 0.6),
            rng.range(0.25, 0.5),
        ),
    });
}

/// A street light, a sign or a bare pole at the curb; `n` points away from
/// the road.
fn street_furniture(rng: &mut Rng, c: [f32; 2], n: [f32; 2], z0: f32, prims: &mut Vec<Primitive>) {
    let kind = rng.range(0.0, 1.0);
    let metal = mat(Class::Pole, rng.range(0.3, 0.6), 0.0);
    if kind < 0.5 {
        let h = rng.range(6.0, 9.5);
        prims.push(Primitive {
            shape: Shape::Cylinder {
                c,
                r: rng.range(0.08, 0.15),
                z: [z0 - 0.2, z0 + h],
            },
            material: metal,
        });
        let arm = Rect {
            c: [c[0] - n[0] * 0.9, c[1] - n[1] * 0.9],
            axis: n,
            hl: 0.9,
            hw: 0.06,
        };
        prims.push(Primitive {
            shape: arm.shape(z0 + h - 0.15, z0 + h),
            material: metal,
        });
        let head = Rect {
            c: [c[0] - n[0] * 1.7, c[1] - n[1] * 1.7],
            axis: n,
            hl: 0.35,
            hw: 0.2,
        };
        prims.push(Primitive {
            shape: head.shape(z0 + h - 0.35, z0 + h - 0.05),
            material: metal,
        });
    } else if kind < 0.85 {
        prims.push(Primitive {
            shape: Shape::Cylinder {
                c,
                r: 0.04,
                z: [z0 - 0.2, z0 + 2.6],
            },
            material: metal,
        });
        let plate = Rect {
            c,
            axis: n,
            hl: rng.range(0.3, 0.45),
            hw: 0.03,
        };
        prims.push(Primitive {
            shape: plate.shape(z0 + 1.9, z0 + 2.6),
            material: mat(Class::Pole, 0.95, 0.0),
        });
    } else {
        prims.push(Primitive {
            shape: Shape::Cylinder {
                c,
                r: rng.range(0.1, 0.2),
                z: [z0 - 0.2, z0 + rng.range(3.0, 11.0)],
            },
            material: metal,
        });
    }
}

/// A car (body, cabin, wheels) or a van, centred at `c`, facing `axis`.
fn car(
    c: [f32; 2],
    axis: [f32; 2],
    z0: f32,
    refl: f32,
    van: bool,
    class: Class,
    prims: &mut Vec<Primitive>,
) {
    let body = mat(class, refl, 0.0);
    let n = [-axis[1], axis[0]];
    let at = |u: f32, v: f32| [c[0] + axis[0] * u + n[0] * v, c[1] + axis[1] * u + n[1] * v];
    if van {
        let r = Rect {
            c,
            axis,
            hl: 2.5,
            hw: 1.0,
        };
        prims.push(Primitive {
            shape: r.shape(z0 + 0.3, z0 + 2.1),
            material: body,
        });
    } else {
        let r = Rect {
            c,
            axis,
            hl: 2.2,
            hw: 0.9,
        };
        prims.push(Primitive {
            shape: r.shape(z0 + 0.3, z0 + 1.0),
            material: body,
        });
        let cabin = Rect {
            c: at(-0.3, 0.0),
            axis,
            hl: 1.2,
            hw: 0.8,
        };
        prims.push(Primitive {
            shape: cabin.shape(z0 + 1.0, z0 + 1.48),
            material: mat(class, refl * 0.5, 0.0),
        });
    }
    let tyre = mat(class, 0.05, 0.0);
    for (u, v) in [(1.4, 0.8), (1.4, -0.8), (-1.4, 0.8), (-1.4, -0.8)] {
        let w = Rect {
            c: at(u, v),
            axis,
            hl: 0.32,
            hw: 0.12,
        };
        prims.push(Primitive {
            shape: w.shape(z0 - 0.05, z0 + 0.62),
            material: tyre,
        });
    }
}

impl World {
    /// Total route length in metres.
    pub fn route_length(&self) -> f32 {
        self.route.len() as f32
    }

    /// The moving cars at time `t` near `sensor` (but never on top of it).
    pub fn dynamic_objects(&self, t: f64, sensor: [f32; 3]) -> Vec<Primitive> {
        let len = self.route.len();
        let mut out = Vec::new();
        if len < 2 {
            return out;
        }
        for m in &self.movers {
            let s = (m.s0 as f64 + m.dir as f64 * m.speed as f64 * t).rem_euclid(len as f64);
            let r = &self.route[(s as usize).min(len - 1)];
            let lane = 2.6 * -m.dir;
            let n = [-r.t[1], r.t[0]];
            let c = [r.p[0] + n[0] * lane, r.p[1] + n[1] * lane];
            let d = (c[0] - sensor[0]).hypot(c[1] - sensor[1]);
            if !(7.0..90.0).contains(&d) {
                continue;
            }
            let z0 = self.scene.terrain.height_at(c[0], c[1]);
            let axis = [r.t[0] * m.dir, r.t[1] * m.dir];
            car(
                c,
                axis,
                z0,
                m.reflectivity,
                m.van,
                Class::MovingCar,
                &mut out,
            );
        }
        out
    }
}
