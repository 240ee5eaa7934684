//! The simulated vineyard as geometry the cameras can see: the ground heightfield, and for each
//! row its support posts, vine trunks and cordon arms, trellis wires, the leaf canopy and grape
//! bunches; plus the headlands at both ends of the rows (bare ground where the robot turns).
//!
//! Everything is built from a [`VineyardLayout`] and a seeded [`Rng`], so a seed gives the same
//! block on every machine. Two queries serve the rest of the simulator:
//! - [`Vineyard::raycast`]: nearest surface along a ray, with its colour and 850 nm reflectance;
//! - [`Vineyard::distance_to_surface`]: unsigned distance from a point to the nearest true
//!   surface, exact for leaves, cylinders and berries and to first order in the slope for the
//!   ground, used to score reconstructed maps.
//!
//! Acceleration: one uniform 3-D grid (10 cm cells) per row, holding indices of the primitives
//! whose bounding box overlaps each cell, traversed with the Amanatides-Woo DDA. The ground is a
//! tabulated copy of the layout's heightfield (10 cm spacing, bilinear; within a fraction of a
//! millimetre of the analytic relief, see the tests) intersected by Lipschitz-bounded marching and
//! bisection.

use super::layout::VineyardLayout;
use super::rng::Rng;
use crate::geom::Vec3;

/// What a surface is made of; decides its colour family and how the depth sensor copes with it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MaterialKind {
    Soil,
    Grass,
    Post,
    Trunk,
    Wire,
    Leaf,
    Grape,
}

impl MaterialKind {
    pub fn from_index(i: u8) -> MaterialKind {
        match i {
            0 => MaterialKind::Soil,
            1 => MaterialKind::Grass,
            2 => MaterialKind::Post,
            3 => MaterialKind::Trunk,
            4 => MaterialKind::Wire,
            5 => MaterialKind::Leaf,
            _ => MaterialKind::Grape,
        }
    }
    pub fn index(self) -> u8 {
        self as u8
    }
}

/// The nearest surface along a ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit: metres along the (unit) ray direction.
    pub distance: f64,
    pub point: Vec3,
    /// Unit surface normal, turned to face the ray origin.
    pub normal: Vec3,
    /// Diffuse reflectance in the visible, linear RGB in [0, 1].
    pub albedo: [f64; 3],
    /// Diffuse reflectance at the D435 projector / imager band (850 nm), in [0, 1].
    pub ir_reflectance: f64,
    pub kind: MaterialKind,
    /// Fraction of direct sunlight reaching the point (canopy shadows), in [0, 1].
    pub sun_visibility: f64,
    /// Fraction of the sky the point sees (ambient occlusion by the canopy), in [0, 1].
    pub sky_visibility: f64,
}

/// Sun and sky; the scene owns it so shadows in the scene and shading in the cameras agree.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Unit vector from the scene towards the sun, world frame.
    pub sun_direction: Vec3,
    /// Relative irradiance of the direct sun on a surface facing it, and of the whole sky.
    pub sun_irradiance: f64,
    pub sky_irradiance: f64,
}

// ---------------------------------------------------------------------------------------------
// Primitives. Leaves and berries are stored in f32 (there are hundreds of thousands of them);
// the arithmetic is done in f64.

#[derive(Debug, Clone, Copy)]
struct Leaf {
    centre: [f32; 3],
    normal: [f32; 3],
    radius: f32,
    rgb: [u8; 3],
    /// Direct-sun visibility drawn once per leaf (sun flecks), 0..=255.
    sun: u8,
}

#[derive(Debug, Clone, Copy)]
struct Cylinder {
    base: Vec3,
    /// Unit axis from `base` towards the top; `length` along it.
    axis: Vec3,
    length: f64,
    radius: f64,
    kind: MaterialKind,
    rgb: [f32; 3],
    ir: f32,
}

#[derive(Debug, Clone, Copy)]
struct Berry {
    centre: [f32; 3],
    radius: f32,
    rgb: [u8; 3],
    _pad: u8,
}

const REF_LEAF: u32 = 0;
const REF_CYL: u32 = 1 << 30;
const REF_BERRY: u32 = 2 << 30;
const REF_MASK: u32 = (1 << 30) - 1;

fn v3(a: [f32; 3]) -> Vec3 {
    Vec3::new(a[0] as f64, a[1] as f64, a[2] as f64)
}
fn f3(v: Vec3) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// Ray parameter of a ray/disc hit in (t_min, t_max).
#[inline]
fn hit_disc(o: Vec3, d: Vec3, l: &Leaf, t_min: f64, t_max: f64) -> Option<f64> {
    let n = v3(l.normal);
    let denom = d.dot(n);
    if denom.abs() < 1e-9 {
        return None;
    }
    let c = v3(l.centre);
    let t = (c - o).dot(n) / denom;
    if t <= t_min || t >= t_max {
        return None;
    }
    let q = o + d * t - c;
    let r = l.radius as f64;
    (q.dot(q) <= r * r).then_some(t)
}

/// Capped cylinder; returns (t, normal facing outwards).
#[inline]
fn hit_cylinder(o: Vec3, d: Vec3, c: &Cylinder, t_min: f64, t_max: f64) -> Option<(f64, Vec3)> {
    let oc = o - c.base;
    let u = c.axis;
    let (du, ou) = (d.dot(u), oc.dot(u));
    let dd = d - u * du;
    let oo = oc - u * ou;
    let a = dd.dot(dd);
    let mut best: Option<(f64, Vec3)> = None;
    if a > 1e-14 {
        let b = dd.dot(oo);
        let cc = oo.dot(oo) - c.radius * c.radius;
        let disc = b * b - a * cc;
        if disc >= 0.0 {
            let s = disc.sqrt();
            for t in [(-b - s) / a, (-b + s) / a] {
                if t > t_min && t < t_max {
                    let h = ou + t * du;
                    if (0.0..=c.length).contains(&h) {
                        let n = (oo + dd * t) * (1.0 / c.radius);
                        best = Some((t, n));
                        break;
                    }
                }
            }
        }
    }
    if du.abs() > 1e-12 {
        for (h, sign) in [(0.0, -1.0), (c.length, 1.0)] {
            let t = (h - ou) / du;
            if t > t_min && t < t_max && best.is_none_or(|b| t < b.0) {
                let q = oo + dd * t;
                if q.dot(q) <= c.radius * c.radius {
                    best = Some((t, u * sign));
                }
            }
        }
    }
    best
}

#[inline]
fn hit_sphere(o: Vec3, d: Vec3, b: &Berry, t_min: f64, t_max: f64) -> Option<f64> {
    let oc = o - v3(b.centre);
    let r = b.radius as f64;
    let hb = oc.dot(d);
    let c = oc.dot(oc) - r * r;
    let disc = hb * hb - c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [-hb - s, -hb + s].into_iter().find(|&t| t > t_min && t < t_max)
}

fn dist_disc(p: Vec3, l: &Leaf) -> f64 {
    let q = p - v3(l.centre);
    let n = v3(l.normal);
    let h = q.dot(n);
    let rho = (q - n * h).norm();
    let r = l.radius as f64;
    if rho <= r {
        h.abs()
    } else {
        (h * h + (rho - r) * (rho - r)).sqrt()
    }
}

fn dist_cylinder(p: Vec3, c: &Cylinder) -> f64 {
    let q = p - c.base;
    let s = q.dot(c.axis);
    let rho = (q - c.axis * s).norm();
    if (0.0..=c.length).contains(&s) {
        if rho >= c.radius {
            rho - c.radius
        } else {
            (c.radius - rho).min(s).min(c.length - s)
        }
    } else {
        let ds = if s < 0.0 { -s } else { s - c.length };
        if rho <= c.radius {
            ds
        } else {
            (ds * ds + (rho - c.radius) * (rho - c.radius)).sqrt()
        }
    }
}

fn dist_sphere(p: Vec3, b: &Berry) -> f64 {
    ((p - v3(b.centre)).norm() - b.radius as f64).abs()
}

// ---------------------------------------------------------------------------------------------
// Ground: tabulated heightfield plus a colour / material texture.

const GROUND_STEP: f64 = 0.1;
/// Tile of the ground's max-height / slope summary, m (a whole number of table steps).
const TILE: f64 = 1.0;
const TILE_CELLS: usize = 10;

#[derive(Debug, Clone, Copy)]
struct Tile {
    h_max: f32,
    slope: f32,
}
const TEXEL: f64 = 0.05;
/// Ground modelled beyond the rows, m: the 3 m headlands plus what a camera sees past them.
const GROUND_MARGIN: f64 = 14.0;

struct Ground {
    x0: f64,
    y0: f64,
    nx: usize,
    ny: usize,
    heights: Vec<f32>,
    /// Upper bound of |grad h| over the table (exact for the bilinear surface).
    slope_bound: f64,
    /// Highest sample of the table.
    h_max: f64,
    /// 1 m tiles: highest sample and slope bound of the bilinear surface over each.
    tiles_x: usize,
    tiles_y: usize,
    tiles: Vec<Tile>,
    tnx: usize,
    tny: usize,
    /// Per texel: linear RGB as u8 and the material index.
    texels: Vec<[u8; 4]>,
}

impl Ground {
    fn new(layout: &VineyardLayout, rng: &mut Rng) -> Ground {
        let y_max = layout.row_y(layout.rows.saturating_sub(1));
        let x0 = -GROUND_MARGIN;
        let y0 = -GROUND_MARGIN;
        let nx = ((layout.row_length + 2.0 * GROUND_MARGIN) / GROUND_STEP).ceil() as usize + 1;
        let ny = ((y_max + 2.0 * GROUND_MARGIN) / GROUND_STEP).ceil() as usize + 1;
        let mut heights = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = (x0 + i as f64 * GROUND_STEP, y0 + j as f64 * GROUND_STEP);
                heights.push(layout.ground_height(x, y) as f32);
            }
        }
        // Per-cell slope bound of the bilinear surface (the largest edge difference in each
        // direction bounds the gradient everywhere in the cell), gathered per 1 m tile.
        let tiles_x = (nx - 1) / TILE_CELLS;
        let tiles_y = (ny - 1) / TILE_CELLS;
        let mut tiles = vec![Tile { h_max: f32::MIN, slope: 0.0 }; tiles_x * tiles_y];
        let mut slope: f64 = 0.0;
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let h = |a: usize, b: usize| heights[b * nx + a] as f64;
                let gx = ((h(i + 1, j) - h(i, j)).abs()).max((h(i + 1, j + 1) - h(i, j + 1)).abs());
                let gy = ((h(i, j + 1) - h(i, j)).abs()).max((h(i + 1, j + 1) - h(i + 1, j)).abs());
                let s_cell = (gx * gx + gy * gy).sqrt() / GROUND_STEP;
                slope = slope.max(s_cell);
                let (ti, tj) = ((i / TILE_CELLS).min(tiles_x.max(1) - 1), (j / TILE_CELLS).min(tiles_y.max(1) - 1));
                if tiles_x > 0 && tiles_y > 0 {
                    let t = &mut tiles[tj * tiles_x + ti];
                    let cell_max = h(i, j).max(h(i + 1, j)).max(h(i, j + 1)).max(h(i + 1, j + 1));
                    t.h_max = t.h_max.max(cell_max as f32 + 1e-6);
                    t.slope = t.slope.max((s_cell * 1.001 + 1e-9) as f32);
                }
            }
        }
        let h_max = heights.iter().fold(f64::MIN, |m, &h| m.max(h as f64)) + 1e-6;
        let tnx = ((nx - 1) as f64 * GROUND_STEP / TEXEL) as usize + 1;
        let tny = ((ny - 1) as f64 * GROUND_STEP / TEXEL) as usize + 1;
        // Soil brightness at two scales and a grass-cover field, as bilinear value noise.
        let soil_coarse = ValueNoise::new(rng, 0.9, tnx as f64 * TEXEL, tny as f64 * TEXEL);
        let soil_fine = ValueNoise::new(rng, 0.18, tnx as f64 * TEXEL, tny as f64 * TEXEL);
        let grass_field = ValueNoise::new(rng, 1.6, tnx as f64 * TEXEL, tny as f64 * TEXEL);
        let mut texels = Vec::with_capacity(tnx * tny);
        let half_w = layout.canopy_width * 0.5;
        for j in 0..tny {
            for i in 0..tnx {
                let (u, v) = (i as f64 * TEXEL, j as f64 * TEXEL);
                let (x, y) = (x0 + u, y0 + v);
                // Distance across to the nearest row's centre line; under the rows the soil is
                // kept bare (herbicide strip), grass grows in the alleys and headlands.
                let dy_row = if layout.rows == 0 {
                    f64::INFINITY
                } else {
                    let k = (y / layout.row_spacing).round().clamp(0.0, (layout.rows - 1) as f64);
                    let in_rows = x > -0.5 && x < layout.row_length + 0.5;
                    if in_rows {
                        (y - k * layout.row_spacing).abs()
                    } else {
                        f64::INFINITY
                    }
                };
                let bare_strip = (1.0 - (dy_row - half_w) / 0.35).clamp(0.0, 1.0);
                let g = grass_field.at(u, v) + 0.25 * soil_fine.at(u, v) - 0.9 * bare_strip;
                let grain = rng.range(-0.07, 0.07);
                let (rgb, kind) = if g > 0.62 {
                    let shade = 0.85 + 0.3 * soil_fine.at(v, u) + grain;
                    let dry = rng.uniform() * 0.5;
                    (
                        [
                            (0.16 + 0.22 * dry) * shade,
                            (0.30 + 0.10 * dry) * shade,
                            (0.08 + 0.04 * dry) * shade,
                        ],
                        MaterialKind::Grass,
                    )
                } else {
                    let b = 0.78 + 0.28 * soil_coarse.at(u, v) + 0.16 * soil_fine.at(u, v) + grain;
                    ([0.40 * b, 0.30 * b, 0.20 * b], MaterialKind::Soil)
                };
                let q = |c: f64| (c.clamp(0.0, 1.0) * 255.0).round() as u8;
                texels.push([q(rgb[0]), q(rgb[1]), q(rgb[2]), kind.index()]);
            }
        }
        Ground { x0, y0, nx, ny, heights, slope_bound: slope * 1.001 + 1e-9, h_max, tiles_x, tiles_y, tiles, tnx, tny, texels }
    }

    /// Bilinear cell lookup: (h00, h10, h01, h11, ax, ay); outside the table the edge values
    /// extend.
    #[inline]
    fn cell(&self, x: f64, y: f64) -> (f64, f64, f64, f64, f64, f64) {
        const INV: f64 = 1.0 / GROUND_STEP;
        let fx = ((x - self.x0) * INV).clamp(0.0, (self.nx - 1) as f64 - 1e-9);
        let fy = ((y - self.y0) * INV).clamp(0.0, (self.ny - 1) as f64 - 1e-9);
        let (i, j) = (fx as usize, fy as usize);
        let k = j * self.nx + i;
        let row0 = &self.heights[k..k + 2];
        let row1 = &self.heights[k + self.nx..k + self.nx + 2];
        (row0[0] as f64, row0[1] as f64, row1[0] as f64, row1[1] as f64, fx - i as f64, fy - j as f64)
    }

    #[inline]
    fn height(&self, x: f64, y: f64) -> f64 {
        let (h00, h10, h01, h11, ax, ay) = self.cell(x, y);
        let h0 = h00 + (h10 - h00) * ax;
        let h1 = h01 + (h11 - h01) * ax;
        h0 + (h1 - h0) * ay
    }

    /// Gradient of the bilinear surface (exact for it; the slope changes by a few thousandths
    /// from one 10 cm cell to the next, invisible in shading).
    #[inline]
    fn gradient(&self, x: f64, y: f64) -> (f64, f64) {
        let (h00, h10, h01, h11, ax, ay) = self.cell(x, y);
        let gx = ((h10 - h00) * (1.0 - ay) + (h11 - h01) * ay) / GROUND_STEP;
        let gy = ((h01 - h00) * (1.0 - ax) + (h11 - h10) * ax) / GROUND_STEP;
        (gx, gy)
    }

    fn texel(&self, x: f64, y: f64) -> [u8; 4] {
        let i = (((x - self.x0) / TEXEL) as isize).clamp(0, self.tnx as isize - 1) as usize;
        let j = (((y - self.y0) / TEXEL) as isize).clamp(0, self.tny as isize - 1) as usize;
        self.texels[j * self.tnx + i]
    }

    /// First crossing of the ray below the ground in (0, t_max).
    ///
    /// Walks the 1 m tiles under the ray (2-D DDA): a tile whose highest sample lies below the
    /// ray's segment over it is skipped whole; otherwise the segment is marched with the tile's
    /// own slope bound. Outside the table (edge-extended ground) the global bound is used.
    fn raycast(&self, o: Vec3, d: Vec3, t_max: f64) -> Option<f64> {
        let f0 = o.z - self.height(o.x, o.y);
        if f0 <= 0.0 {
            return Some(0.0);
        }
        let (tx0, ty0) = ((o.x - self.x0) / TILE, (o.y - self.y0) / TILE);
        if tx0 < 0.0 || ty0 < 0.0 || tx0 >= self.tiles_x as f64 || ty0 >= self.tiles_y as f64 {
            return self.march(o, d, 0.0, f0, t_max, self.slope_bound);
        }
        let (mut i, mut j) = (tx0 as isize, ty0 as isize);
        let step_x: isize = if d.x > 0.0 { 1 } else { -1 };
        let step_y: isize = if d.y > 0.0 { 1 } else { -1 };
        let next_edge = |c: isize, st: isize, o: f64, org: f64, dd: f64| {
            if dd == 0.0 {
                f64::INFINITY
            } else {
                let edge = org + (if st > 0 { c + 1 } else { c }) as f64 * TILE;
                (edge - o) / dd
            }
        };
        let mut tnx = next_edge(i, step_x, o.x, self.x0, d.x);
        let mut tny = next_edge(j, step_y, o.y, self.y0, d.y);
        let (dtx, dty) = (if d.x == 0.0 { f64::INFINITY } else { TILE / d.x.abs() }, if d.y == 0.0 { f64::INFINITY } else { TILE / d.y.abs() });
        let (mut t, mut ft) = (0.0, f0);
        loop {
            let t_exit = tnx.min(tny).min(t_max);
            let tile = self.tiles[j as usize * self.tiles_x + i as usize];
            let z_low = o.z + d.z * if d.z < 0.0 { t_exit } else { t };
            if z_low <= tile.h_max as f64 {
                let f_entry = if t > 0.0 { (o.z + d.z * t) - self.height(o.x + d.x * t, o.y + d.y * t) } else { ft };
                if f_entry <= 0.0 {
                    return Some(t);
                }
                if let Some(hit) = self.march(o, d, t, f_entry, t_exit, tile.slope as f64) {
                    return Some(hit);
                }
            } else if d.z >= 0.0 && z_low > self.h_max {
                return None;
            }
            if t_exit >= t_max {
                return None;
            }
            if tnx < tny {
                i += step_x;
                tnx += dtx;
            } else {
                j += step_y;
                tny += dty;
            }
            t = t_exit;
            if i < 0 || j < 0 || i >= self.tiles_x as isize || j >= self.tiles_y as isize {
                ft = (o.z + d.z * t) - self.height(o.x + d.x * t, o.y + d.y * t);
                if ft <= 0.0 {
                    return Some(t);
                }
                return self.march(o, d, t, ft, t_max, self.slope_bound);
            }
        }
    }

    /// March from `t` (where the ray is `ft` above the ground) to `t_end` with slope bound
    /// `slope`; returns the crossing.
    fn march(&self, o: Vec3, d: Vec3, mut t: f64, mut ft: f64, t_end: f64, slope: f64) -> Option<f64> {
        let f = |t: f64| {
            let p = o + d * t;
            p.z - self.height(p.x, p.y)
        };
        let dxy = (d.x * d.x + d.y * d.y).sqrt();
        // f can fall no faster than this per metre along the ray.
        let rate = slope * dxy - d.z;
        if rate <= 0.0 {
            return None;
        }
        for _ in 0..4000 {
            // Safe step: f cannot reach zero before it. Once within a few mm of the ground,
            // take fixed small steps to bracket the crossing.
            let step = (ft / rate).max(0.003);
            let mut t_next = t + step;
            let at_end = t_next >= t_end;
            if at_end {
                t_next = t_end;
            }
            let f_next = f(t_next);
            // Within 20 µm above the surface: that is the hit (no bracketing needed).
            if (0.0..2e-5).contains(&f_next) {
                return Some(t_next);
            }
            if f_next <= 0.0 {
                // Regula falsi (Illinois variant) on the bracket: the surface is smooth and
                // nearly planar over a few mm, so this converges in a handful of evaluations.
                let (mut a, mut fa, mut b, mut fb) = (t, ft, t_next, f_next);
                let mut side = 0;
                for _ in 0..30 {
                    let c = (a * fb - b * fa) / (fb - fa);
                    let fc = f(c);
                    if fc > 0.0 {
                        a = c;
                        fa = fc;
                        if side == 1 {
                            fb *= 0.5;
                        }
                        side = 1;
                    } else {
                        b = c;
                        fb = fc;
                        if side == -1 {
                            fa *= 0.5;
                        }
                        side = -1;
                    }
                    if b - a < 1e-6 || fc.abs() < 1e-7 {
                        return Some(c);
                    }
                }
                return Some(0.5 * (a + b));
            }
            if at_end {
                return None;
            }
            t = t_next;
            ft = f_next;
        }
        None
    }

    /// Distance to the ground surface, to first order in the slope.
    fn distance(&self, p: Vec3) -> f64 {
        let dz = p.z - self.height(p.x, p.y);
        let (gx, gy) = self.gradient(p.x, p.y);
        dz.abs() / (1.0 + gx * gx + gy * gy).sqrt()
    }
}

/// Bilinear value noise on a lattice of spacing `cell`, values in [-1, 1].
struct ValueNoise {
    cell: f64,
    nx: usize,
    ny: usize,
    values: Vec<f32>,
}

impl ValueNoise {
    fn new(rng: &mut Rng, cell: f64, width: f64, height: f64) -> ValueNoise {
        let nx = (width / cell).ceil() as usize + 2;
        let ny = (height / cell).ceil() as usize + 2;
        let values = (0..nx * ny).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        ValueNoise { cell, nx, ny, values }
    }
    fn at(&self, u: f64, v: f64) -> f64 {
        let fx = (u / self.cell).clamp(0.0, (self.nx - 1) as f64 - 1e-9);
        let fy = (v / self.cell).clamp(0.0, (self.ny - 1) as f64 - 1e-9);
        let (i, j) = (fx as usize, fy as usize);
        // Smoothstep weights: no visible lattice creases.
        let s = |a: f64| a * a * (3.0 - 2.0 * a);
        let (ax, ay) = (s(fx - i as f64), s(fy - j as f64));
        let g = |a: usize, b: usize| self.values[b * self.nx + a] as f64;
        let h0 = g(i, j) + (g(i + 1, j) - g(i, j)) * ax;
        let h1 = g(i, j + 1) + (g(i + 1, j + 1) - g(i, j + 1)) * ax;
        h0 + (h1 - h0) * ay
    }
}

// ---------------------------------------------------------------------------------------------
// Per-row uniform grid.

const CELL: f64 = 0.1;

struct RowGrid {
    lo: Vec3,
    hi: Vec3,
    dims: [usize; 3],
    /// CSR: refs of cell c are refs[offsets[c]..offsets[c+1]].
    offsets: Vec<u32>,
    refs: Vec<u32>,
    /// Per cell: Chebyshev distance (in cells, capped) to the nearest non-empty cell; 0 for a
    /// non-empty cell. Lets the walk jump across empty space.
    empty_radius: Vec<u8>,
}

impl RowGrid {
    #[inline]
    fn cell_index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    fn cell_range(&self, lo: Vec3, hi: Vec3) -> [(usize, usize); 3] {
        let c = |v: f64, l: f64, n: usize| (((v - l) / CELL).floor().max(0.0) as usize).min(n - 1);
        [
            (c(lo.x, self.lo.x, self.dims[0]), c(hi.x, self.lo.x, self.dims[0])),
            (c(lo.y, self.lo.y, self.dims[1]), c(hi.y, self.lo.y, self.dims[1])),
            (c(lo.z, self.lo.z, self.dims[2]), c(hi.z, self.lo.z, self.dims[2])),
        ]
    }

    fn build(boxes: &[(Vec3, Vec3, u32)]) -> Option<RowGrid> {
        if boxes.is_empty() {
            return None;
        }
        let mut lo = Vec3::new(f64::MAX, f64::MAX, f64::MAX);
        let mut hi = Vec3::new(f64::MIN, f64::MIN, f64::MIN);
        for (a, b, _) in boxes {
            lo = Vec3::new(lo.x.min(a.x), lo.y.min(a.y), lo.z.min(a.z));
            hi = Vec3::new(hi.x.max(b.x), hi.y.max(b.y), hi.z.max(b.z));
        }
        let pad = Vec3::new(1e-3, 1e-3, 1e-3);
        let lo = lo - pad;
        let hi = hi + pad;
        let dims = [
            ((hi.x - lo.x) / CELL).ceil() as usize,
            ((hi.y - lo.y) / CELL).ceil() as usize,
            ((hi.z - lo.z) / CELL).ceil() as usize,
        ];
        let hi = lo + Vec3::new(dims[0] as f64 * CELL, dims[1] as f64 * CELL, dims[2] as f64 * CELL);
        let mut g = RowGrid {
            lo,
            hi,
            dims,
            offsets: vec![0; dims[0] * dims[1] * dims[2] + 1],
            refs: Vec::new(),
            empty_radius: Vec::new(),
        };
        for pass in 0..2 {
            let mut cursor = if pass == 1 { g.offsets.clone() } else { Vec::new() };
            if pass == 1 {
                g.refs = vec![0; *g.offsets.last().unwrap() as usize];
            }
            for &(a, b, r) in boxes {
                let [(i0, i1), (j0, j1), (k0, k1)] = g.cell_range(a, b);
                for k in k0..=k1 {
                    for j in j0..=j1 {
                        for i in i0..=i1 {
                            let c = g.cell_index(i, j, k);
                            if pass == 0 {
                                g.offsets[c + 1] += 1;
                            } else {
                                g.refs[cursor[c] as usize] = r;
                                cursor[c] += 1;
                            }
                        }
                    }
                }
            }
            if pass == 0 {
                for c in 0..g.offsets.len() - 1 {
                    g.offsets[c + 1] += g.offsets[c];
                }
            }
        }
        g.empty_radius = g.chebyshev_empty_radius();
        Some(g)
    }

    /// Separable min-max transform: d(c) = min over non-empty o of max(|dx|, |dy|, |dz|).
    fn chebyshev_empty_radius(&self) -> Vec<u8> {
        const CAP: i32 = 12;
        let [nx, ny, nz] = self.dims;
        let n = nx * ny * nz;
        let mut d: Vec<i32> = (0..n).map(|c| if self.offsets[c + 1] > self.offsets[c] { 0 } else { CAP }).collect();
        let strides = [1usize, nx, nx * ny];
        for (axis, &len) in self.dims.iter().enumerate() {
            let stride = strides[axis];
            let mut line = vec![0i32; len];
            for base in 0..n {
                // Visit each line once, from its first cell.
                if !(base / stride).is_multiple_of(len) {
                    continue;
                }
                for (i, v) in line.iter_mut().enumerate() {
                    *v = d[base + i * stride];
                }
                for i in 0..len {
                    let mut m = line[i];
                    let r = CAP.min(m) as usize;
                    for k in 1..=r {
                        if i >= k {
                            m = m.min((k as i32).max(line[i - k]));
                        }
                        if i + k < len {
                            m = m.min((k as i32).max(line[i + k]));
                        }
                    }
                    d[base + i * stride] = m;
                }
            }
        }
        d.into_iter().map(|v| v as u8).collect()
    }

    /// Entry and exit ray parameters of the grid box, clipped to [t_min, t_max].
    fn clip(&self, o: Vec3, inv: Vec3, t_min: f64, t_max: f64) -> Option<(f64, f64)> {
        let mut t0 = t_min;
        let mut t1 = t_max;
        for (oa, ia, la, ha) in [(o.x, inv.x, self.lo.x, self.hi.x), (o.y, inv.y, self.lo.y, self.hi.y), (o.z, inv.z, self.lo.z, self.hi.z)] {
            let (mut a, mut b) = ((la - oa) * ia, (ha - oa) * ia);
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            // NaN (0 * inf) means the ray lies in the slab's boundary plane: keep the interval.
            if a.is_nan() || b.is_nan() {
                continue;
            }
            t0 = t0.max(a);
            t1 = t1.min(b);
        }
        (t0 <= t1).then_some((t0, t1))
    }
}

// ---------------------------------------------------------------------------------------------

/// Extinction coefficient of the canopy for sunlight, 1/m: leaf area density (~2-3 m2/m3 in a
/// trained vine canopy) times the projection factor G ~ 0.5 plus clumping; gives the familiar
/// dark interior a decimetre or two in from the sunny face.
const CANOPY_EXTINCTION: f64 = 7.0;

/// The simulated vineyard block. See the module documentation.
pub struct Vineyard {
    pub layout: VineyardLayout,
    pub lighting: Lighting,
    ground: Ground,
    leaves: Vec<Leaf>,
    cylinders: Vec<Cylinder>,
    berries: Vec<Berry>,
    grids: Vec<RowGrid>,
}

/// Counts of what a built scene holds (for logs and tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneStats {
    pub leaves: usize,
    pub cylinders: usize,
    pub berries: usize,
    pub grid_refs: usize,
}

#[derive(Clone, Copy)]
enum Prim {
    Leaf(usize),
    Cyl(usize, Vec3),
    Berry(usize),
}

impl Vineyard {
    pub fn new(layout: &VineyardLayout, rng: &mut Rng) -> Vineyard {
        let mut rng_light = rng.fork("scene/lighting");
        // Sun between 35 and 60 degrees elevation, any azimuth: a working day in Apulia.
        let el = rng_light.range(35f64.to_radians(), 60f64.to_radians());
        let az = rng_light.range(0.0, std::f64::consts::TAU);
        let lighting = Lighting {
            sun_direction: Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
            sun_irradiance: 1.0,
            sky_irradiance: 0.32,
        };
        let ground = Ground::new(layout, &mut rng.fork("scene/ground"));
        let mut v = Vineyard {
            layout: layout.clone(),
            lighting,
            ground,
            leaves: Vec::new(),
            cylinders: Vec::new(),
            berries: Vec::new(),
            grids: Vec::new(),
        };
        for row in 0..layout.rows {
            let mut r = rng.fork(&format!("scene/row{row}"));
            let (l0, c0, b0) = (v.leaves.len(), v.cylinders.len(), v.berries.len());
            v.build_row(row, &mut r);
            let mut boxes = Vec::new();
            for (i, l) in v.leaves.iter().enumerate().skip(l0) {
                let n = v3(l.normal);
                let r = l.radius as f64;
                let e = Vec3::new(r * (1.0 - n.x * n.x).max(0.0).sqrt(), r * (1.0 - n.y * n.y).max(0.0).sqrt(), r * (1.0 - n.z * n.z).max(0.0).sqrt());
                boxes.push((v3(l.centre) - e, v3(l.centre) + e, REF_LEAF | i as u32));
            }
            for (i, c) in v.cylinders.iter().enumerate().skip(c0) {
                let top = c.base + c.axis * c.length;
                let u = c.axis;
                let e = Vec3::new(
                    c.radius * (1.0 - u.x * u.x).max(0.0).sqrt(),
                    c.radius * (1.0 - u.y * u.y).max(0.0).sqrt(),
                    c.radius * (1.0 - u.z * u.z).max(0.0).sqrt(),
                );
                let lo = Vec3::new(c.base.x.min(top.x), c.base.y.min(top.y), c.base.z.min(top.z)) - e;
                let hi = Vec3::new(c.base.x.max(top.x), c.base.y.max(top.y), c.base.z.max(top.z)) + e;
                boxes.push((lo, hi, REF_CYL | i as u32));
            }
            for (i, b) in v.berries.iter().enumerate().skip(b0) {
                let r = b.radius as f64;
                let e = Vec3::new(r, r, r);
                boxes.push((v3(b.centre) - e, v3(b.centre) + e, REF_BERRY | i as u32));
            }
            if let Some(g) = RowGrid::build(&boxes) {
                v.grids.push(g);
            }
        }
        tracing::debug!(stats = ?v.stats(), "vineyard scene built");
        v
    }

    pub fn stats(&self) -> SceneStats {
        SceneStats {
            leaves: self.leaves.len(),
            cylinders: self.cylinders.len(),
            berries: self.berries.len(),
            grid_refs: self.grids.iter().map(|g| g.refs.len()).sum(),
        }
    }

    /// Height of the modelled ground at (x, y): the layout's relief as tabulated by the scene.
    pub fn ground_height(&self, x: f64, y: f64) -> f64 {
        self.ground.height(x, y)
    }

    fn push_cylinder(&mut self, base: Vec3, top: Vec3, radius: f64, kind: MaterialKind, rgb: [f64; 3], ir: f64) {
        let axis = top - base;
        let length = axis.norm();
        self.cylinders.push(Cylinder {
            base,
            axis: axis * (1.0 / length),
            length,
            radius,
            kind,
            rgb: [rgb[0] as f32, rgb[1] as f32, rgb[2] as f32],
            ir: ir as f32,
        });
    }

    fn build_row(&mut self, row: usize, rng: &mut Rng) {
        let l = self.layout.clone();
        let y_row = l.row_y(row);
        let g = |x: f64, y: f64| l.ground_height(x, y);

        // Support posts: weathered wood, ~8 cm, 2 m above ground, sunk 0.5 m.
        let n_posts = (l.row_length / l.post_spacing).round().max(1.0) as usize;
        let mut post_x: Vec<f64> = (0..=n_posts).map(|j| j as f64 * l.row_length / n_posts as f64).collect();
        post_x.dedup();
        for &x in &post_x {
            let ground = g(x, y_row);
            let tone = rng.range(0.8, 1.15);
            let end_post = x == 0.0 || x == l.row_length;
            let radius = if end_post { 0.05 } else { rng.range(0.037, 0.045) };
            self.push_cylinder(
                Vec3::new(x, y_row, ground - 0.5),
                Vec3::new(x + rng.normal(0.01), y_row + rng.normal(0.01), ground + rng.range(1.95, 2.05)),
                radius,
                MaterialKind::Post,
                [0.46 * tone, 0.41 * tone, 0.34 * tone],
                0.45,
            );
        }
        // Trellis wires, 3 mm galvanised steel, post to post (straight; sag ignored).
        for w in post_x.windows(2) {
            for &h in &l.wire_heights {
                let (xa, xb) = (w[0], w[1]);
                self.push_cylinder(
                    Vec3::new(xa, y_row, g(xa, y_row) + h),
                    Vec3::new(xb, y_row, g(xb, y_row) + h),
                    0.0015,
                    MaterialKind::Wire,
                    [0.55, 0.56, 0.57],
                    0.5,
                );
            }
        }

        let half_w = 0.5 * l.canopy_width;
        let cordon_h = (l.canopy_bottom - 0.08).max(0.1);
        let band = (l.canopy_top - l.canopy_bottom).max(0.05);
        // Ragged outer surface and gaps: low-frequency fields along the row (x) and up (z).
        let envelope = ValueNoise::new(rng, 0.45, l.row_length + 2.0, 2.0 * band + 1.0);
        let gaps = ValueNoise::new(rng, 0.3, l.row_length + 2.0, 2.0 * band + 1.0);
        let n_vines = (l.row_length / l.vine_spacing).floor() as usize;
        let sun = self.lighting.sun_direction;
        // Leaves per metre of row: about three leaf layers across the band as seen from the side.
        let leaves_per_m = 4.0 * band / (std::f64::consts::PI * 0.045 * 0.045 * 0.5);
        for k in 0..n_vines {
            let x_v = (k as f64 + 0.5) * l.vine_spacing + rng.range(-0.06, 0.06);
            let ground = g(x_v, y_row);
            let top = Vec3::new(x_v + rng.range(-0.06, 0.06), y_row + rng.range(-0.05, 0.05), ground + cordon_h);
            let bark = rng.range(0.8, 1.1);
            let bark_rgb = [0.28 * bark, 0.21 * bark, 0.15 * bark];
            self.push_cylinder(
                Vec3::new(x_v + rng.range(-0.02, 0.02), y_row + rng.range(-0.03, 0.03), ground - 0.15),
                top,
                rng.range(0.025, 0.04),
                MaterialKind::Trunk,
                bark_rgb,
                0.35,
            );
            // Cordon arms along the fruiting wire, each half a vine spacing long.
            for side in [-1.0, 1.0] {
                let xe = x_v + side * 0.48 * l.vine_spacing;
                let end = Vec3::new(xe, y_row + rng.range(-0.02, 0.02), g(xe, y_row) + cordon_h + rng.range(-0.03, 0.02));
                self.push_cylinder(top, end, rng.range(0.014, 0.02), MaterialKind::Trunk, bark_rgb, 0.35);
            }
            // Grape bunches hanging below the canopy bottom, near the cordon.
            let n_bunches = 3 + (rng.uniform() * 3.0) as usize;
            for _ in 0..n_bunches {
                let bx = x_v + rng.range(-0.45, 0.45) * l.vine_spacing;
                let by = y_row + rng.range(-0.12, 0.12);
                let bz = g(bx, by) + cordon_h + rng.range(0.0, 0.12);
                let length = rng.range(0.10, 0.17);
                let ripe = rng.range(0.8, 1.2);
                let rgb = [(0.13 * ripe * 255.0) as u8, (0.07 * ripe * 255.0) as u8, (0.17 * ripe * 255.0) as u8];
                for _ in 0..35 {
                    let s = rng.uniform();
                    let spread = 0.045 * (1.0 - 0.7 * s);
                    let (ang, rr) = (rng.range(0.0, std::f64::consts::TAU), spread * rng.uniform().sqrt());
                    let c = Vec3::new(bx + rr * ang.cos(), by + rr * ang.sin(), bz - s * length);
                    self.berries.push(Berry { centre: f3(c), radius: rng.range(0.007, 0.009) as f32, rgb, _pad: 0 });
                }
            }
            // Shoots rise from the cordon through the band; leaves cluster around them.
            let shoots = if half_w > 0.0 { (12.0 * l.vine_spacing).round().max(1.0) as usize } else { 0 };
            let per_shoot = (leaves_per_m * l.vine_spacing / shoots as f64).round() as usize;
            for _ in 0..shoots {
                let sx = x_v + rng.range(-0.5, 0.5) * l.vine_spacing;
                let sg = g(sx, y_row);
                let base = Vec3::new(sx, y_row + rng.normal(0.03), sg + l.canopy_bottom);
                let tip = Vec3::new(sx + rng.normal(0.08), y_row + rng.normal(0.07), sg + l.canopy_top - rng.normal(0.12).abs());
                for _ in 0..per_shoot {
                    let s = rng.uniform();
                    let spine = base + (tip - base) * s;
                    let xl = spine.x + rng.normal(0.07);
                    let zl = spine.z + rng.normal(0.04);
                    let u_env = xl + 1.0;
                    let v_env = (zl - sg - l.canopy_bottom) + 0.5 * band;
                    // Keep the leaf if it falls inside the local (ragged) envelope and outside gaps.
                    let hw_here = half_w * (0.82 + 0.35 * envelope.at(u_env, v_env));
                    let dy = rng.normal(0.5 * half_w);
                    if dy.abs() > hw_here || zl > sg + l.canopy_top + 0.05 {
                        continue;
                    }
                    let density = gaps.at(u_env, 2.0 * band + 0.5 - v_env);
                    if rng.uniform() > ((density + 0.8) / 0.45).clamp(0.0, 1.0) {
                        continue;
                    }
                    let centre = Vec3::new(xl, spine.y + dy, zl);
                    let side = if dy >= 0.0 { 1.0 } else { -1.0 };
                    let normal =
                        Vec3::new(rng.normal(0.5), side * rng.range(0.2, 1.0), rng.range(-0.3, 0.9)).normalized();
                    let radius = rng.range(0.03, 0.06);
                    // Colour: healthy greens; some yellowing leaves, older (lower) leaves darker.
                    let tone = rng.range(0.75, 1.2) * (0.85 + 0.15 * s);
                    let rgb = if rng.chance(0.07) {
                        [0.48 * tone, 0.45 * tone, 0.12 * tone]
                    } else {
                        let hue = rng.range(-0.04, 0.04);
                        [(0.15 + hue) * tone, 0.34 * tone, (0.07 - 0.5 * hue).max(0.0) * tone]
                    };
                    // Sun fleck or shade: Beer-Lambert on the path to the sun inside the band.
                    let path = canopy_path_to_sun(centre, sun, y_row, half_w, sg + l.canopy_bottom, sg + l.canopy_top);
                    let lit = rng.uniform() < (-CANOPY_EXTINCTION * path).exp();
                    let q = |c: f64| (c.clamp(0.0, 1.0) * 255.0).round() as u8;
                    self.leaves.push(Leaf {
                        centre: f3(centre),
                        normal: f3(normal),
                        radius: radius as f32,
                        rgb: [q(rgb[0]), q(rgb[1]), q(rgb[2])],
                        sun: if lit { 255 } else { 30 },
                    });
                }
            }
        }
    }

    /// Nearest surface along the ray from `origin` in direction `dir` (need not be unit length)
    /// within `max_range` metres.
    pub fn raycast(&self, origin: Vec3, dir: Vec3, max_range: f64) -> Option<Hit> {
        let d = dir.normalized();
        let (t_obj, prim) = match self.raycast_objects(origin, d, max_range) {
            Some((t, p)) => (t, Some(p)),
            None => (max_range, None),
        };
        let t_ground = self.ground.raycast(origin, d, t_obj);
        if let Some(t) = t_ground {
            return Some(self.ground_hit(origin, d, t));
        }
        let p = prim?;
        Some(self.object_hit(origin, d, t_obj, p))
    }

    fn raycast_objects(&self, o: Vec3, d: Vec3, t_max: f64) -> Option<(f64, Prim)> {
        let inv = Vec3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        // Row boxes the ray crosses, nearest entry first (a ray crosses few rows).
        let mut spans = [(0.0f64, 0.0f64, 0usize); 16];
        let mut n = 0;
        let mut overflow: Vec<(f64, f64, usize)> = Vec::new();
        for (gi, g) in self.grids.iter().enumerate() {
            if let Some((a, b)) = g.clip(o, inv, 1e-9, t_max) {
                if n < spans.len() {
                    spans[n] = (a, b, gi);
                    n += 1;
                } else {
                    overflow.push((a, b, gi));
                }
            }
        }
        let spans: &mut [(f64, f64, usize)] = if overflow.is_empty() {
            &mut spans[..n]
        } else {
            overflow.extend_from_slice(&spans[..n]);
            &mut overflow[..]
        };
        spans.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let mut best: Option<(f64, Prim)> = None;
        for &mut (a, b, gi) in spans {
            if best.is_some_and(|(t, _)| t <= a) {
                break;
            }
            let t_lim = best.map_or(b, |(t, _)| t.min(b));
            if let Some(h) = self.traverse(&self.grids[gi], o, d, inv, a, t_lim) {
                best = Some(h);
            }
        }
        best
    }

    /// Amanatides-Woo walk through one row grid between ray parameters t0 and t1.
    fn traverse(&self, g: &RowGrid, o: Vec3, d: Vec3, inv: Vec3, t0: f64, t1: f64) -> Option<(f64, Prim)> {
        let oa = [o.x, o.y, o.z];
        let da = [d.x, d.y, d.z];
        let ia = [inv.x, inv.y, inv.z];
        let lo = [g.lo.x, g.lo.y, g.lo.z];
        let mut cell = [0isize; 3];
        let mut step = [0isize; 3];
        let mut t_next = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        for a in 0..3 {
            if da[a] > 0.0 {
                step[a] = 1;
                t_delta[a] = CELL * ia[a];
            } else if da[a] < 0.0 {
                step[a] = -1;
                t_delta[a] = -CELL * ia[a];
            }
        }
        // (Re)start the walk at ray parameter t: cell indices and next boundary crossings.
        let enter = |t: f64, cell: &mut [isize; 3], t_next: &mut [f64; 3]| {
            for a in 0..3 {
                let pa = oa[a] + da[a] * t;
                let c = (((pa - lo[a]) * (1.0 / CELL)).max(0.0) as isize).min(g.dims[a] as isize - 1);
                cell[a] = c;
                t_next[a] = match step[a] {
                    1 => (lo[a] + (c + 1) as f64 * CELL - oa[a]) * ia[a],
                    -1 => (lo[a] + c as f64 * CELL - oa[a]) * ia[a],
                    _ => f64::INFINITY,
                };
            }
        };
        enter(t0, &mut cell, &mut t_next);
        let mut best: Option<(f64, Prim)> = None;
        let mut best_t = t1;
        let t_start = t0 - 1e-9;
        loop {
            let ci = g.cell_index(cell[0] as usize, cell[1] as usize, cell[2] as usize);
            let radius = g.empty_radius[ci];
            if radius >= 2 {
                // Every cell within radius-1 of this one is empty: leave that cube at once.
                let k = (radius - 1) as isize;
                let mut t_exit = f64::INFINITY;
                for a in 0..3 {
                    let t = match step[a] {
                        1 => (lo[a] + (cell[a] + 1 + k) as f64 * CELL - oa[a]) * ia[a],
                        -1 => (lo[a] + (cell[a] - k) as f64 * CELL - oa[a]) * ia[a],
                        _ => f64::INFINITY,
                    };
                    t_exit = t_exit.min(t);
                }
                if best.is_some() && best_t <= t_exit {
                    return best;
                }
                if t_exit > t1 {
                    return best;
                }
                // Just past the cube's face; outside the grid means the walk is over.
                let tj = t_exit + 1e-9;
                for a in 0..3 {
                    let pa = oa[a] + da[a] * tj;
                    if pa < lo[a] || pa >= lo[a] + g.dims[a] as f64 * CELL {
                        return best;
                    }
                }
                enter(tj, &mut cell, &mut t_next);
                continue;
            }
            let (s, e) = (g.offsets[ci] as usize, g.offsets[ci + 1] as usize);
            for &r in &g.refs[s..e] {
                let idx = (r & REF_MASK) as usize;
                match r & !REF_MASK {
                    REF_LEAF => {
                        if let Some(t) = hit_disc(o, d, &self.leaves[idx], t_start, best_t) {
                            best_t = t;
                            best = Some((t, Prim::Leaf(idx)));
                        }
                    }
                    REF_CYL => {
                        if let Some((t, n)) = hit_cylinder(o, d, &self.cylinders[idx], t_start, best_t) {
                            best_t = t;
                            best = Some((t, Prim::Cyl(idx, n)));
                        }
                    }
                    _ => {
                        if let Some(t) = hit_sphere(o, d, &self.berries[idx], t_start, best_t) {
                            best_t = t;
                            best = Some((t, Prim::Berry(idx)));
                        }
                    }
                }
            }
            // Next cell along the axis whose boundary comes first.
            let a = if t_next[0] < t_next[1] {
                if t_next[0] < t_next[2] { 0 } else { 2 }
            } else if t_next[1] < t_next[2] {
                1
            } else {
                2
            };
            let t_exit = t_next[a];
            // A hit inside this cell (or before) cannot be beaten by later cells.
            if best.is_some() && best_t <= t_exit {
                return best;
            }
            if t_exit > t1 {
                return best;
            }
            cell[a] += step[a];
            if cell[a] < 0 || cell[a] >= g.dims[a] as isize {
                return best;
            }
            t_next[a] += t_delta[a];
        }
    }

    fn ground_hit(&self, o: Vec3, d: Vec3, t: f64) -> Hit {
        let p = o + d * t;
        let (gx, gy) = self.ground.gradient(p.x, p.y);
        let mut n = Vec3::new(-gx, -gy, 1.0).normalized();
        if n.dot(d) > 0.0 {
            n = -n;
        }
        let tex = self.ground.texel(p.x, p.y);
        let kind = MaterialKind::from_index(tex[3]);
        let ir = match kind {
            // Dry loam ~0.3 at 850 nm; green grass sits on the NIR plateau.
            MaterialKind::Grass => 0.45,
            _ => 0.3 + 0.15 * (tex[0] as f64 / 255.0 - 0.4),
        };
        Hit {
            distance: t,
            point: p,
            normal: n,
            albedo: [tex[0] as f64 / 255.0, tex[1] as f64 / 255.0, tex[2] as f64 / 255.0],
            ir_reflectance: ir,
            kind,
            sun_visibility: self.sun_visibility_outside_leaves(p, Some(p.z)),
            sky_visibility: self.sky_visibility(p, false),
        }
    }

    fn object_hit(&self, o: Vec3, d: Vec3, t: f64, prim: Prim) -> Hit {
        let p = o + d * t;
        let (mut n, albedo, ir, kind, sun) = match prim {
            Prim::Leaf(i) => {
                let l = &self.leaves[i];
                let rgb = [l.rgb[0] as f64 / 255.0, l.rgb[1] as f64 / 255.0, l.rgb[2] as f64 / 255.0];
                // NIR plateau of green leaves ~0.5 at 850 nm.
                (v3(l.normal), rgb, 0.5, MaterialKind::Leaf, l.sun as f64 / 255.0)
            }
            Prim::Cyl(i, n) => {
                let c = &self.cylinders[i];
                let rgb = [c.rgb[0] as f64, c.rgb[1] as f64, c.rgb[2] as f64];
                (n, rgb, c.ir as f64, c.kind, self.sun_visibility_outside_leaves(p, None))
            }
            Prim::Berry(i) => {
                let b = &self.berries[i];
                let rgb = [b.rgb[0] as f64 / 255.0, b.rgb[1] as f64 / 255.0, b.rgb[2] as f64 / 255.0];
                ((p - v3(b.centre)).normalized(), rgb, 0.3, MaterialKind::Grape, self.sun_visibility_outside_leaves(p, None))
            }
        };
        if n.dot(d) > 0.0 {
            n = -n;
        }
        Hit {
            distance: t,
            point: p,
            normal: n,
            albedo,
            ir_reflectance: ir,
            kind,
            sun_visibility: sun,
            sky_visibility: self.sky_visibility(p, kind == MaterialKind::Leaf),
        }
    }

    /// Direct-sun visibility of a point that is not a leaf: attenuation by every canopy band the
    /// sun ray crosses, with a leafy (hashed 4 cm) pattern instead of a smooth penumbra.
    fn sun_visibility_outside_leaves(&self, p: Vec3, ground_z: Option<f64>) -> f64 {
        let l = &self.layout;
        let s = self.lighting.sun_direction;
        if s.z <= 0.0 {
            return 0.0;
        }
        if l.rows == 0 {
            return 1.0;
        }
        let g0 = ground_z.unwrap_or_else(|| self.ground.height(p.x, p.y));
        let mut vis = 1.0;
        // Horizontal reach across the rows of a sun ray before it climbs above the canopy top.
        let reach = 0.5 * l.canopy_width + ((g0 + l.canopy_top - p.z).max(0.0) * s.y.abs() / s.z);
        for row in 0..l.rows {
            let y_row = l.row_y(row);
            let dy = y_row - p.y;
            if dy.abs() > reach + 0.5 * l.canopy_width || dy * s.y < -0.5 * l.canopy_width {
                continue;
            }
            let mut path = canopy_path_to_sun(p, s, y_row, 0.5 * l.canopy_width, g0 + l.canopy_bottom, g0 + l.canopy_top);
            // Clip to the row's length.
            if path > 0.0 && s.x.abs() > 1e-9 {
                let ta = (0.0 - p.x) / s.x;
                let tb = (l.row_length - p.x) / s.x;
                let (ta, tb) = (ta.min(tb), ta.max(tb));
                if tb < 0.0 {
                    path = 0.0;
                } else if ta > 0.0 || p.x < 0.0 || p.x > l.row_length {
                    path = path.min((tb - ta.max(0.0)).max(0.0));
                }
            }
            if path > 0.0 {
                // Leafy shadow: smooth noise sampled where the sun ray crosses the row's mid
                // plane (so the pattern belongs to the canopy), against the Beer-Lambert
                // transmission, with a soft edge.
                let t_mid = if s.y.abs() > 1e-9 { (y_row - p.y) / s.y } else { 0.0 };
                let q = p + s * t_mid;
                let n = 0.5 + 0.5 * value_noise2(q.x / 0.05, q.z / 0.05, row as u64 + 17);
                let a = ((n - (-CANOPY_EXTINCTION * path).exp()) / 0.12 + 0.5).clamp(0.0, 1.0);
                vis *= 1.0 - 0.88 * a;
            }
        }
        vis
    }

    /// Sky visibility: open ground sees the whole sky; near and under the rows, and inside the
    /// canopy, the band hides part of it.
    fn sky_visibility(&self, p: Vec3, leaf: bool) -> f64 {
        let l = &self.layout;
        if l.rows == 0 || p.x < -0.3 || p.x > l.row_length + 0.3 {
            return 1.0;
        }
        let k = ((p.y / l.row_spacing + 0.5).max(0.0) as usize).min(l.rows - 1) as f64;
        let dy = (p.y - k * l.row_spacing).abs();
        let hw = 0.5 * l.canopy_width;
        if leaf {
            0.45 + 0.55 * (dy / hw).clamp(0.0, 1.0)
        } else {
            1.0 - 0.55 * (-((dy - hw).max(0.0)) / 0.5).exp()
        }
    }

    /// Unsigned distance from `p` to the nearest true surface of the scene.
    pub fn distance_to_surface(&self, p: Vec3) -> f64 {
        let mut best = self.ground.distance(p);
        for g in &self.grids {
            // Distance from p to the grid box: nothing in it can be closer than that.
            let dx = (g.lo.x - p.x).max(p.x - g.hi.x).max(0.0);
            let dy = (g.lo.y - p.y).max(p.y - g.hi.y).max(0.0);
            let dz = (g.lo.z - p.z).max(p.z - g.hi.z).max(0.0);
            if (dx * dx + dy * dy + dz * dz).sqrt() >= best {
                continue;
            }
            // Growing cubes around p: an object within distance r has a surface point in the
            // cube of half-size r, hence is referenced by one of the cube's cells.
            let mut r = CELL;
            loop {
                let rr = r.min(best);
                let [(i0, i1), (j0, j1), (k0, k1)] = g.cell_range(p - Vec3::new(rr, rr, rr), p + Vec3::new(rr, rr, rr));
                let mut found = f64::INFINITY;
                for k in k0..=k1 {
                    for j in j0..=j1 {
                        for i in i0..=i1 {
                            let c = g.cell_index(i, j, k);
                            for &rf in &g.refs[g.offsets[c] as usize..g.offsets[c + 1] as usize] {
                                let idx = (rf & REF_MASK) as usize;
                                let dd = match rf & !REF_MASK {
                                    REF_LEAF => dist_disc(p, &self.leaves[idx]),
                                    REF_CYL => dist_cylinder(p, &self.cylinders[idx]),
                                    _ => dist_sphere(p, &self.berries[idx]),
                                };
                                found = found.min(dd);
                            }
                        }
                    }
                }
                best = best.min(found);
                if found <= rr || rr >= best {
                    break;
                }
                r *= 2.0;
            }
        }
        best
    }

    #[cfg(test)]
    fn brute_force_distance(&self, p: Vec3) -> f64 {
        let mut best = self.ground.distance(p);
        for l in &self.leaves {
            best = best.min(dist_disc(p, l));
        }
        for c in &self.cylinders {
            best = best.min(dist_cylinder(p, c));
        }
        for b in &self.berries {
            best = best.min(dist_sphere(p, b));
        }
        best
    }

    #[cfg(test)]
    fn brute_force_raycast_objects(&self, o: Vec3, d: Vec3, t_max: f64) -> Option<f64> {
        let d = d.normalized();
        let mut best: Option<f64> = None;
        let lim = |b: Option<f64>| b.unwrap_or(t_max);
        for l in &self.leaves {
            if let Some(t) = hit_disc(o, d, l, 1e-9, lim(best)) {
                best = Some(t);
            }
        }
        for c in &self.cylinders {
            if let Some((t, _)) = hit_cylinder(o, d, c, 1e-9, lim(best)) {
                best = Some(t);
            }
        }
        for b in &self.berries {
            if let Some(t) = hit_sphere(o, d, b, 1e-9, lim(best)) {
                best = Some(t);
            }
        }
        best
    }
}

/// Length of the path from `p` towards the sun `s` inside the canopy slab of one row
/// (|y - y_row| <= half_w, z_lo <= z <= z_hi; unbounded along x).
fn canopy_path_to_sun(p: Vec3, s: Vec3, y_row: f64, half_w: f64, z_lo: f64, z_hi: f64) -> f64 {
    let mut t0: f64 = 0.0;
    let mut t1 = f64::INFINITY;
    if s.y.abs() > 1e-12 {
        let a = (y_row - half_w - p.y) / s.y;
        let b = (y_row + half_w - p.y) / s.y;
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    } else if (p.y - y_row).abs() > half_w {
        return 0.0;
    }
    if s.z.abs() > 1e-12 {
        let a = (z_lo - p.z) / s.z;
        let b = (z_hi - p.z) / s.z;
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    } else if p.z < z_lo || p.z > z_hi {
        return 0.0;
    }
    (t1 - t0).max(0.0)
}

/// floor by integer conversion (no SSE4.1 `roundsd` on the baseline target); |x| < 2^62.
#[inline]
pub(crate) fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// Smooth value noise in [-1, 1] on the integer lattice, from hashed lattice values.
pub(crate) fn value_noise2(x: f64, y: f64, salt: u64) -> f64 {
    let (fx, fy) = (ffloor(x), ffloor(y));
    let s = |a: f64| a * a * (3.0 - 2.0 * a);
    let (ax, ay) = (s(x - fx), s(y - fy));
    let (i, j) = (fx as i64, fy as i64);
    let g = |a: i64, b: i64| (hash3(a, b, salt) >> 11) as f64 / (1u64 << 52) as f64 - 1.0;
    let h0 = g(i, j) + (g(i + 1, j) - g(i, j)) * ax;
    let h1 = g(i, j + 1) + (g(i + 1, j + 1) - g(i, j + 1)) * ax;
    h0 + (h1 - h0) * ay
}

/// Stateless 64-bit hash of integer coordinates (SplitMix64 finaliser).
pub(crate) fn hash3(a: i64, b: i64, c: u64) -> u64 {
    let mut z = (a as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (b as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F).rotate_left(31)
        ^ c.wrapping_mul(0x1656_67B1_9E37_79F9).rotate_left(17);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_layout(seed: u64) -> VineyardLayout {
        let mut l = VineyardLayout::paper_block(&mut Rng::new(seed));
        l.rows = 2;
        l.row_length = 12.0;
        l
    }

    #[test]
    fn tabulated_ground_follows_the_layout_relief() {
        let l = VineyardLayout::paper_block(&mut Rng::new(5));
        let v = Vineyard::new(&{ let mut s = l.clone(); s.row_length = 20.0; s }, &mut Rng::new(5));
        let mut r = Rng::new(9);
        let mut worst: f64 = 0.0;
        for _ in 0..5000 {
            let (x, y) = (r.range(-5.0, 25.0), r.range(-3.0, 10.0));
            worst = worst.max((v.ground_height(x, y) - l.ground_height(x, y)).abs());
        }
        assert!(worst < 5e-4, "tabulation error {worst} m");
    }

    #[test]
    fn grid_raycast_matches_brute_force() {
        let v = Vineyard::new(&small_layout(1), &mut Rng::new(1));
        let mut r = Rng::new(2);
        let mut hits = 0;
        for _ in 0..3000 {
            let o = Vec3::new(r.range(-1.0, 13.0), r.range(-1.2, 3.7), r.range(0.2, 2.2));
            let d = Vec3::new(r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-0.6, 0.4));
            let grid = v.raycast_objects(o, d.normalized(), 15.0).map(|h| h.0);
            let brute = v.brute_force_raycast_objects(o, d, 15.0);
            match (grid, brute) {
                (Some(a), Some(b)) => {
                    assert!((a - b).abs() < 1e-9, "grid {a} brute {b}");
                    hits += 1;
                }
                (None, None) => {}
                other => panic!("grid and brute force disagree: {other:?} from {o:?} dir {d:?}"),
            }
        }
        assert!(hits > 500, "only {hits} object hits");
    }

    #[test]
    fn distance_is_zero_on_hits_and_matches_brute_force_away_from_surfaces() {
        let v = Vineyard::new(&small_layout(3), &mut Rng::new(3));
        let mut r = Rng::new(4);
        let mut kinds = std::collections::HashSet::new();
        for _ in 0..1500 {
            let o = Vec3::new(r.range(0.0, 12.0), r.range(0.6, 1.9), r.range(0.3, 1.8));
            let d = Vec3::new(r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-0.8, 0.3));
            if let Some(h) = v.raycast(o, d, 20.0) {
                kinds.insert(h.kind);
                let dist = v.distance_to_surface(h.point);
                let tol = if matches!(h.kind, MaterialKind::Soil | MaterialKind::Grass) { 1e-4 } else { 1e-6 };
                assert!(dist < tol, "{:?} hit at {:?}: distance {dist}", h.kind, h.point);
                // Back off along the ray: strictly positive, at most the back-off.
                let q = h.point - d.normalized() * 0.03;
                let dq = v.distance_to_surface(q);
                // (The ground distance is first-order in the slope: allow it tens of microns.)
                assert!(dq > 0.0 && dq <= 0.03 + 5e-5, "backed-off distance {dq}");
            }
        }
        for k in [MaterialKind::Leaf, MaterialKind::Trunk, MaterialKind::Post, MaterialKind::Soil] {
            assert!(kinds.contains(&k), "no {k:?} among the hits: {kinds:?}");
        }
        for _ in 0..400 {
            let p = Vec3::new(r.range(-1.0, 13.0), r.range(-1.5, 4.0), r.range(-0.2, 2.5));
            let (a, b) = (v.distance_to_surface(p), v.brute_force_distance(p));
            assert!((a - b).abs() < 1e-12, "grid {a} brute {b} at {p:?}");
        }
    }

    #[test]
    fn same_seed_same_scene_other_seed_other_scene() {
        let l = small_layout(7);
        let a = Vineyard::new(&l, &mut Rng::new(11));
        let b = Vineyard::new(&l, &mut Rng::new(11));
        let c = Vineyard::new(&l, &mut Rng::new(12));
        assert_eq!(a.stats(), b.stats());
        assert_ne!(a.stats(), c.stats());
        let o = Vec3::new(3.0, 1.25, 1.1);
        for i in 0..50 {
            let d = Vec3::new((i as f64 * 0.37).cos(), (i as f64 * 0.37).sin(), -0.2);
            assert_eq!(a.raycast(o, d, 20.0), b.raycast(o, d, 20.0));
        }
    }

    #[test]
    fn canopy_is_dense_from_the_side() {
        // Rays across the row through the middle of the band: most are stopped by the canopy
        // (leaves, with a few trunks / posts), some pass through the gaps.
        let v = Vineyard::new(&small_layout(8), &mut Rng::new(8));
        let l = &v.layout;
        let (mut blocked, mut n) = (0, 0);
        for i in 0..400 {
            let x = 1.0 + i as f64 * 0.025;
            let z = v.ground_height(x, 0.0) + l.canopy_bottom + 0.5 * (l.canopy_top - l.canopy_bottom);
            let o = Vec3::new(x, -1.2, z);
            n += 1;
            if v.raycast_objects(o, Vec3::new(0.0, 1.0, 0.0), 2.4).is_some() {
                blocked += 1;
            }
        }
        let share = blocked as f64 / n as f64;
        assert!(share > 0.8 && share < 0.995, "blocked share {share}");
    }
}
