//! Ray casting for the simulator: a 2.5-D uniform grid traversed front to
//! back.
//!
//! Why not parry3d's BVH: a street world is a heightfield with vertical
//! extrusions standing on it. A 2-D grid walked by Amanatides–Woo visits
//! cells in ray order, so the first cell with a hit ends the walk, and the
//! per-cell height bounds let a ray skip everything it flies over. The
//! ground, which most beams hit, needs no triangles at all: it is sampled
//! from the height grid only in the cells where the ray dips below the
//! cell's highest ground. A BVH would need the ground as a mesh of millions
//! of triangles and separate handling of the dynamic objects; `placemap
//! bench simulate` measures what this achieves.

/// What a surface is, for labels and reflectivity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[repr(u8)]
pub enum Class {
    Ground = 0,
    Building = 1,
    Wall = 2,
    Vegetation = 3,
    Pole = 4,
    Car = 5,
    MovingCar = 6,
}

/// Surface properties.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub class: Class,
    /// Diffuse reflectivity in [0, 1].
    pub reflectivity: f32,
    /// Probability that a beam passes through (foliage, fences).
    pub porosity: f32,
}

/// The primitive shapes the world is made of. All stand upright.
#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// A box rotated by yaw about z: centre, half extents, cos/sin of yaw, z range.
    Box {
        c: [f32; 2],
        half: [f32; 2],
        cs: [f32; 2],
        z: [f32; 2],
    },
    /// A vertical cylinder with a top cap.
    Cylinder { c: [f32; 2], r: f32, z: [f32; 2] },
    /// An axis-aligned ellipsoid.
    Ellipsoid { c: [f32; 3], r: [f32; 3] },
}

#[derive(Debug, Clone, Copy)]
pub struct Primitive {
    pub shape: Shape,
    pub material: Material,
}

/// A ray hit: distance, unit normal facing the ray, and the surface.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f32,
    pub normal: [f32; 3],
    pub material: Material,
}

const EPS: f32 = 1e-4;

impl Shape {
    /// Footprint box (min x, min y, max x, max y).
    pub fn footprint(&self) -> [f32; 4] {
        match *self {
            Shape::Box { c, half, cs, .. } => {
                let ex = half[0] * cs[0].abs() + half[1] * cs[1].abs();
                let ey = half[0] * cs[1].abs() + half[1] * cs[0].abs();
                [c[0] - ex, c[1] - ey, c[0] + ex, c[1] + ey]
            }
            Shape::Cylinder { c, r, .. } => [c[0] - r, c[1] - r, c[0] + r, c[1] + r],
            Shape::Ellipsoid { c, r } => [c[0] - r[0], c[1] - r[1], c[0] + r[0], c[1] + r[1]],
        }
    }

    pub fn top(&self) -> f32 {
        match *self {
            Shape::Box { z, .. } | Shape::Cylinder { z, .. } => z[1],
            Shape::Ellipsoid { c, r } => c[2] + r[2],
        }
    }

    /// First intersection with t in (EPS, t_max), with the outward normal.
    #[inline]
    pub fn intersect(&self, o: [f32; 3], d: [f32; 3], t_max: f32) -> Option<(f32, [f32; 3])> {
        match *self {
            Shape::Box { c, half, cs, z } => {
                let (px, py) = (o[0] - c[0], o[1] - c[1]);
                let lp = [px * cs[0] + py * cs[1], -px * cs[1] + py * cs[0], o[2]];
                let ld = [
                    d[0] * cs[0] + d[1] * cs[1],
                    -d[0] * cs[1] + d[1] * cs[0],
                    d[2],
                ];
                let lo = [-half[0], -half[1], z[0]];
                let hi = [half[0], half[1], z[1]];
                let (mut tn, mut tf, mut axis, mut sign) = (f32::NEG_INFINITY, t_max, 0, 0.0);
                for a in 0..3 {
                    if ld[a].abs() < 1e-9 {
                        if lp[a] < lo[a] || lp[a] > hi[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[a];
                    let (t1, t2) = ((lo[a] - lp[a]) * inv, (hi[a] - lp[a]) * inv);
                    let (t_in, t_out) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
                    if t_in > tn {
                        tn = t_in;
                        axis = a;
                        sign = -ld[a].signum();
                    }
                    tf = tf.min(t_out);
                    if tn > tf {
                        return None;
                    }
                }
                if tn < EPS {
                    return None;
                }
                let n = match axis {
                    0 => [cs[0] * sign, cs[1] * sign, 0.0],
                    1 => [-cs[1] * sign, cs[0] * sign, 0.0],
                    _ => [0.0, 0.0, sign],
                };
                Some((tn, n))
            }
            Shape::Cylinder { c, r, z } => {
                let (px, py) = (o[0] - c[0], o[1] - c[1]);
                let a = d[0] * d[0] + d[1] * d[1];
                let mut best: Option<(f32, [f32; 3])> = None;
                if a > 1e-12 {
                    let b = px * d[0] + py * d[1];
                    let cc = px * px + py * py - r * r;
                    let disc = b * b - a * cc;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let hz = o[2] + d[2] * t;
                        if t > EPS && t < t_max && hz >= z[0] && hz <= z[1] {
                            let (nx, ny) = ((px + d[0] * t) / r, (py + d[1] * t) / r);
                            best = Some((t, [nx, ny, 0.0]));
                        }
                    }
                }
                if d[2] < -1e-9 {
                    let t = (z[1] - o[2]) / d[2];
                    let (qx, qy) = (px + d[0] * t, py + d[1] * t);
                    if t > EPS && t < best.map_or(t_max, |b| b.0) && qx * qx + qy * qy <= r * r {
                        best = Some((t, [0.0, 0.0, 1.0]));
                    }
                }
                best
            }
            Shape::Ellipsoid { c, r } => {
                let p = [
                    (o[0] - c[0]) / r[0],
                    (o[1] - c[1]) / r[1],
                    (o[2] - c[2]) / r[2],
                ];
                let q = [d[0] / r[0], d[1] / r[1], d[2] / r[2]];
                let a = q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
                let b = p[0] * q[0] + p[1] * q[1] + p[2] * q[2];
                let cc = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - 1.0;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= EPS || t >= t_max {
                    return None;
                }
                let h = [p[0] + q[0] * t, p[1] + q[1] * t, p[2] + q[2] * t];
                let n = normalize([h[0] / r[0], h[1] / r[1], h[2] / r[2]]);
                Some((t, n))
            }
        }
    }
}

#[inline]
pub fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// Ground surface kinds, with their reflectivity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Surface {
    Asphalt = 0,
    Marking = 1,
    Pavement = 2,
    Grass = 3,
    Gravel = 4,
}

impl Surface {
    pub fn reflectivity(self) -> f32 {
        match self {
            Surface::Asphalt => 0.22,
            Surface::Marking => 0.75,
            Surface::Pavement => 0.33,
            Surface::Grass => 0.42,
            Surface::Gravel => 0.28,
        }
    }

    fn from_u8(v: u8) -> Surface {
        match v {
            0 => Surface::Asphalt,
            1 => Surface::Marking,
            2 => Surface::Pavement,
            3 => Surface::Grass,
            _ => Surface::Gravel,
        }
    }
}

/// The ground as a height grid: bilinear between vertices `res` apart.
#[derive(Debug, Clone)]
pub struct Terrain {
    pub origin: [f32; 2],
    pub res: f32,
    pub nx: usize,
    pub ny: usize,
    pub height: Vec<f32>,
    pub surface: Vec<u8>,
}

impl Terrain {
    #[inline]
    fn idx(&self, x: f32, y: f32) -> (usize, usize, f32, f32) {
        let gx = ((x - self.origin[0]) / self.res).clamp(0.0, (self.nx - 2) as f32);
        let gy = ((y - self.origin[1]) / self.res).clamp(0.0, (self.ny - 2) as f32);
        let (ix, iy) = (gx as usize, gy as usize);
        (ix, iy, gx - ix as f32, gy - iy as f32)
    }

    /// Ground height at (x, y).
    #[inline]
    pub fn height_at(&self, x: f32, y: f32) -> f32 {
        let (ix, iy, fx, fy) = self.idx(x, y);
        let k = iy * self.nx + ix;
        let h = &self.height;
        let a = h[k] + (h[k + 1] - h[k]) * fx;
        let b = h[k + self.nx] + (h[k + self.nx + 1] - h[k + self.nx]) * fx;
        a + (b - a) * fy
    }

    pub fn surface_at(&self, x: f32, y: f32) -> Surface {
        let (ix, iy, fx, fy) = self.idx(x, y);
        let k = (iy + (fy > 0.5) as usize) * self.nx + ix + (fx > 0.5) as usize;
        Surface::from_u8(self.surface[k])
    }

    pub fn normal_at(&self, x: f32, y: f32) -> [f32; 3] {
        let e = self.res;
        let dx = self.height_at(x + e, y) - self.height_at(x - e, y);
        let dy = self.height_at(x, y + e) - self.height_at(x, y - e);
        normalize([-dx / (2.0 * e), -dy / (2.0 * e), 1.0])
    }
}

/// The static world, indexed for ray casting.
#[derive(Debug, Clone)]
pub struct Scene {
    pub terrain: Terrain,
    pub prims: Vec<Primitive>,
    cell: f32,
    origin: [f32; 2],
    gx: usize,
    gy: usize,
    start: Vec<u32>,
    items: Vec<u32>,
    /// Highest object top in each cell.
    top: Vec<f32>,
    /// Highest ground in each cell.
    gmax: Vec<f32>,
}

/// Objects that exist only for one scan (moving cars), tested by brute force.
pub type Dynamic<'a> = &'a [Primitive];

impl Scene {
    /// Indexes `prims` over the terrain's extent in cells of `cell` metres.
    pub fn new(terrain: Terrain, prims: Vec<Primitive>, cell: f32) -> Scene {
        let origin = terrain.origin;
        let w = (terrain.nx - 1) as f32 * terrain.res;
        let h = (terrain.ny - 1) as f32 * terrain.res;
        let gx = (w / cell).floor().max(1.0) as usize;
        let gy = (h / cell).floor().max(1.0) as usize;
        let cell_of = |x: f32, y: f32| {
            let cx = (((x - origin[0]) / cell).floor() as isize).clamp(0, gx as isize - 1) as usize;
            let cy = (((y - origin[1]) / cell).floor() as isize).clamp(0, gy as isize - 1) as usize;
            (cx, cy)
        };
        let mut count = vec![0u32; gx * gy];
        let mut top = vec![f32::NEG_INFINITY; gx * gy];
        let ranges: Vec<(usize, usize, usize, usize)> = prims
            .iter()
            .map(|p| {
                let f = p.shape.footprint();
                let (x0, y0) = cell_of(f[0], f[1]);
                let (x1, y1) = cell_of(f[2], f[3]);
                (x0, y0, x1, y1)
            })
            .collect();
        for (p, &(x0, y0, x1, y1)) in prims.iter().zip(&ranges) {
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    count[cy * gx + cx] += 1;
                    top[cy * gx + cx] = top[cy * gx + cx].max(p.shape.top());
                }
            }
        }
        let mut start = Vec::with_capacity(gx * gy + 1);
        let mut acc = 0u32;
        start.push(0);
        for c in &count {
            acc += c;
            start.push(acc);
        }
        let mut fill = start.clone();
        let mut items = vec![0u32; acc as usize];
        for (i, &(x0, y0, x1, y1)) in ranges.iter().enumerate() {
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    let c = cy * gx + cx;
                    items[fill[c] as usize] = i as u32;
                    fill[c] += 1;
                }
            }
        }
        let mut gmax = vec![f32::NEG_INFINITY; gx * gy];
        let per = (cell / terrain.res).round() as usize;
        for cy in 0..gy {
            for cx in 0..gx {
                let mut m = f32::NEG_INFINITY;
                for vy in cy * per..=((cy + 1) * per).min(terrain.ny - 1) {
                    for vx in cx * per..=((cx + 1) * per).min(terrain.nx - 1) {
                        m = m.max(terrain.height[vy * terrain.nx + vx]);
                    }
                }
                gmax[cy * gx + cx] = m + 1e-3;
            }
        }
        Scene {
            terrain,
            prims,
            cell,
            origin,
            gx,
            gy,
            start,
            items,
            top,
            gmax,
        }
    }

    /// Casts a unit-direction ray. `passes(id, porosity)` says whether a
    /// porous primitive lets this ray through; `dynamic` objects are tested too.
    pub fn cast(
        &self,
        o: [f32; 3],
        d: [f32; 3],
        t_max: f32,
        dynamic: Dynamic<'_>,
        passes: impl Fn(u32, f32) -> bool,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut best_t = t_max;
        for (k, p) in dynamic.iter().enumerate() {
            if let Some((t, n)) = p.shape.intersect(o, d, best_t)
                && !(p.material.porosity > 0.0 && passes(u32::MAX - k as u32, p.material.porosity))
            {
                best_t = t;
                best = Some(Hit {
                    t,
                    normal: n,
                    material: p.material,
                });
            }
        }
        let inv = 1.0 / self.cell;
        let gx0 = (o[0] - self.origin[0]) * inv;
        let gy0 = (o[1] - self.origin[1]) * inv;
        let (mut ix, mut iy) = (gx0.floor() as isize, gy0.floor() as isize);
        let inside = |ix: isize, iy: isize| {
            ix >= 0 && iy >= 0 && (ix as usize) < self.gx && (iy as usize) < self.gy
        };
        if !inside(ix, iy) {
            return best;
        }
        let step = |dv: f32| if dv > 0.0 { 1isize } else { -1 };
        let (sx, sy) = (step(d[0]), step(d[1]));
        let delta = |dv: f32| {
            if dv.abs() < 1e-12 {
                f32::INFINITY
            } else {
                self.cell / dv.abs()
            }
        };
        let (tdx, tdy) = (delta(d[0]), delta(d[1]));
        let first = |g: f32, i: isize, dv: f32, td: f32| {
            if dv > 0.0 {
                ((i + 1) as f32 - g) * td
            } else if dv < 0.0 {
                (g - i as f32) * td
            } else {
                f32::INFINITY
            }
        };
        let mut tnx = first(gx0, ix, d[0], tdx);
        let mut tny = first(gy0, iy, d[1], tdy);
        let mut t_in = 0.0f32;
        loop {
            let t_out = tnx.min(tny).min(best_t);
            let c = iy as usize * self.gx + ix as usize;
            let (za, zb) = (o[2] + d[2] * t_in, o[2] + d[2] * t_out);
            let zlo = za.min(zb);
            if zlo <= self.gmax[c]
                && let Some(t) = self.ground_in(o, d, t_in, t_out)
                && t < best_t
            {
                best_t = t;
                let (x, y) = (o[0] + d[0] * t, o[1] + d[1] * t);
                best = Some(Hit {
                    t,
                    normal: self.terrain.normal_at(x, y),
                    material: Material {
                        class: Class::Ground,
                        reflectivity: self.terrain.surface_at(x, y).reflectivity(),
                        porosity: 0.0,
                    },
                });
            }
            if zlo <= self.top[c] {
                for &id in &self.items[self.start[c] as usize..self.start[c + 1] as usize] {
                    let p = &self.prims[id as usize];
                    if let Some((t, n)) = p.shape.intersect(o, d, best_t)
                        && !(p.material.porosity > 0.0 && passes(id, p.material.porosity))
                    {
                        best_t = t;
                        best = Some(Hit {
                            t,
                            normal: n,
                            material: p.material,
                        });
                    }
                }
            }
            if best_t <= tnx.min(tny) {
                return best;
            }
            if tnx < tny {
                ix += sx;
                t_in = tnx;
                tnx += tdx;
            } else {
                iy += sy;
                t_in = tny;
                tny += tdy;
            }
            if t_in >= best_t || !inside(ix, iy) {
                return best;
            }
        }
    }

    /// The first ground crossing in [t0, t1], marched at a quarter of a
    /// metre and refined by bisection to a millimetre.
    #[inline]
    fn ground_in(&self, o: [f32; 3], d: [f32; 3], t0: f32, t1: f32) -> Option<f32> {
        let f = |t: f32| o[2] + d[2] * t - self.terrain.height_at(o[0] + d[0] * t, o[1] + d[1] * t);
        let hs = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let n = (((t1 - t0) * hs / 0.25).ceil() as usize).clamp(1, 64);
        let dt = (t1 - t0) / n as f32;
        let (mut a, mut fa) = (t0, f(t0));
        if fa <= 0.0 {
            return (t0 > EPS).then_some(t0);
        }
        for k in 1..=n {
            let b = t0 + dt * k as f32;
            let fb = f(b);
            if fb <= 0.0 {
                let (mut lo, mut hi, mut flo, mut fhi) = (a, b, fa, fb);
                for _ in 0..6 {
                    let m = 0.5 * (lo + hi);
                    let fm = f(m);
                    if fm > 0.0 {
                        (lo, flo) = (m, fm);
                    } else {
                        (hi, fhi) = (m, fm);
                    }
                }
                return Some(lo + (hi - lo) * flo / (flo - fhi).max(1e-9));
            }
            (a, fa) = (b, fb);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(h: f32) -> Terrain {
        Terrain {
            origin: [-50.0, -50.0],
            res: 0.5,
            nx: 201,
            ny: 201,
            height: vec![h; 201 * 201],
            surface: vec![0; 201 * 201],
        }
    }

    fn mat(class: Class) -> Material {
        Material {
            class,
            reflectivity: 0.5,
            porosity: 0.0,
        }
    }

    #[test]
    fn ground_hit_matches_geometry() {
        let scene = Scene::new(flat(-1.73), vec![], 2.0);
        // 10° down from 0 height: hits at 1.73 / sin(10°)
        let el = -10f32.to_radians();
        let d = [el.cos(), 0.0, el.sin()];
        let hit = scene
            .cast([0.3, 0.2, 0.0], d, 120.0, &[], |_, _| false)
            .unwrap();
        assert!(
            (hit.t - 1.73 / 10f32.to_radians().sin()).abs() < 2e-3,
            "{}",
            hit.t
        );
        assert_eq!(hit.material.class, Class::Ground);
        assert!(hit.normal[2] > 0.999);
    }

    #[test]
    fn nearest_object_wins_across_cells() {
        let wall = Primitive {
            shape: Shape::Box {
                c: [20.0, 0.0],
                half: [0.5, 10.0],
                cs: [1.0, 0.0],
                z: [-2.0, 10.0],
            },
            material: mat(Class::Building),
        };
        let pole = Primitive {
            shape: Shape::Cylinder {
                c: [10.0, 0.0],
                r: 0.2,
                z: [-2.0, 5.0],
            },
            material: mat(Class::Pole),
        };
        let scene = Scene::new(flat(-1.73), vec![wall, pole], 2.0);
        let hit = scene
            .cast([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 120.0, &[], |_, _| false)
            .unwrap();
        assert!((hit.t - 9.8).abs() < 1e-3);
        assert_eq!(hit.material.class, Class::Pole);
        let d = normalize([1.0, 0.1, 0.0]);
        let hit = scene
            .cast([0.0, 0.0, 0.0], d, 120.0, &[], |_, _| false)
            .unwrap();
        assert_eq!(hit.material.class, Class::Building);
        assert!((hit.t * d[0] - 19.5).abs() < 1e-3);
        assert!((hit.normal[0] + 1.0).abs() < 1e-5);
        // a rotated box, hit on its face
        let rot = Primitive {
            shape: Shape::Box {
                c: [0.0, 10.0],
                half: [1.0, 1.0],
                cs: [
                    std::f32::consts::FRAC_1_SQRT_2,
                    std::f32::consts::FRAC_1_SQRT_2,
                ],
                z: [-2.0, 2.0],
            },
            material: mat(Class::Car),
        };
        let scene = Scene::new(flat(-1.73), vec![rot], 2.0);
        let hit = scene
            .cast([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 120.0, &[], |_, _| false)
            .unwrap();
        assert!((hit.t - (10.0 - 2f32.sqrt())).abs() < 1e-3);
    }

    #[test]
    fn ellipsoid_and_porosity() {
        let crown = Primitive {
            shape: Shape::Ellipsoid {
                c: [10.0, 0.0, 3.0],
                r: [2.0, 2.0, 1.5],
            },
            material: Material {
                class: Class::Vegetation,
                reflectivity: 0.4,
                porosity: 0.5,
            },
        };
        let scene = Scene::new(flat(-1.73), vec![crown], 2.0);
        let d = normalize([10.0, 0.0, 3.0]);
        let hit = scene
            .cast([0.0, 0.0, 0.0], d, 120.0, &[], |_, _| false)
            .unwrap();
        assert_eq!(hit.material.class, Class::Vegetation);
        let through = scene.cast([0.0, 0.0, 0.0], d, 120.0, &[], |_, _| true);
        assert!(through.is_none());
        // nothing up in the sky
        assert!(
            scene
                .cast([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 120.0, &[], |_, _| false)
                .is_none()
        );
    }
}
