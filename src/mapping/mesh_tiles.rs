//! Meshing a map tile by tile (issue 18.4): the map's x-y extent is cut into square tiles (a
//! few metres: row segments), each tile is sampled, given normals and ball-pivoted on its own
//! points plus a band of its neighbours', in parallel, and the tiles' triangles are joined.
//!
//! Why tiles: a whole map's points visited in random order (Poisson-disk) or pivoted over (Ball
//! Pivoting) miss the cache on every step, and the working structures (trees, edge tables) grow
//! with the map. A tile's fit in cache, only the tiles in flight hold them, and tiles run on
//! every core. The map's points themselves are still read whole (the PLY is not ordered in
//! space).
//!
//! Seams, and what they cost:
//! - Poisson-disk runs per tile on the tile's own points, so two samples either side of a
//!   tile border can be closer than the radius (a slightly denser line of samples).
//! - Each tile pivots over its points plus a band of `margin` from its neighbours and keeps
//!   the triangles whose centroid is its own: a triangle is made by the one tile that owns it.
//!   Near a border two tiles' fronts can still disagree; the join keeps the first triangle of
//!   an edge (tiles in order) and drops a later one that would use the same directed edge
//!   again, so every edge stays between at most two triangles. A dropped triangle leaves a hole
//!   of one triangle at the seam.

use std::collections::HashMap;
use std::hash::BuildHasherDefault;

use rayon::prelude::*;

use super::kdtree::KdTree;
use super::mesh::{ball_pivoting_region, normals, poisson_disk_subset, CellHasher};

type P = [f32; 3];

/// Square tiles over the x-y extent of a point set.
#[derive(Debug, Clone)]
pub struct Tiling {
    x0: f32,
    y0: f32,
    size: f32,
    nx: usize,
    ny: usize,
}

/// Most tiles a mesh is cut into: beyond it the tile size is a mistake for the map's extent
/// (and the per-tile tables alone would not fit in memory).
pub const MAX_TILES: f64 = 1e6;

impl Tiling {
    /// Tiles of `size` over `points`' x-y extent; an error naming both when there would be
    /// more than [`MAX_TILES`].
    pub fn new(points: &[P], size: f32) -> Result<Tiling, String> {
        let (lo, hi) = Self::extent(points);
        let count = |a: usize| ((hi[a] - lo[a]) as f64 / size as f64).floor() + 1.0;
        let tiles = count(0) * count(1);
        if tiles.is_nan() || tiles > MAX_TILES {
            return Err(format!("tile size {size} m cuts the map's {:.1} m x {:.1} m into {tiles:.0} tiles (at most {MAX_TILES:.0}): use a larger --tile-size", hi[0] - lo[0], hi[1] - lo[1]));
        }
        Ok(Tiling { x0: lo[0], y0: lo[1], size, nx: count(0) as usize, ny: count(1) as usize })
    }

    fn extent(points: &[P]) -> ([f32; 2], [f32; 2]) {
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for p in points {
            for a in 0..2 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if points.is_empty() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        (lo, hi)
    }

    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn coords(&self, p: &P) -> (usize, usize) {
        let c = |v: f32, o: f32, n: usize| (((v - o) / self.size).max(0.0) as usize).min(n - 1);
        (c(p[0], self.x0, self.nx), c(p[1], self.y0, self.ny))
    }

    /// The tile holding `p`.
    pub fn tile_of(&self, p: &P) -> usize {
        let (i, j) = self.coords(p);
        j * self.nx + i
    }

    /// Tile `t`'s own square, (min, max) in x-y.
    fn square(&self, t: usize) -> ([f32; 2], [f32; 2]) {
        let (i, j) = ((t % self.nx) as f32, (t / self.nx) as f32);
        let lo = [self.x0 + i * self.size, self.y0 + j * self.size];
        (lo, [lo[0] + self.size, lo[1] + self.size])
    }

    /// Distance in x-y from `p` to the outside of tile `t`'s square (0 outside it): how deep
    /// inside its tile a point lies.
    pub fn depth_inside(&self, t: usize, p: &P) -> f32 {
        let (lo, hi) = self.square(t);
        let d = (p[0] - lo[0]).min(hi[0] - p[0]).min(p[1] - lo[1]).min(hi[1] - p[1]);
        d.max(0.0)
    }

    /// Whether `p` lies within `margin` (x-y) of tile `t`'s square.
    fn near(&self, t: usize, p: &P, margin: f32) -> bool {
        let (lo, hi) = self.square(t);
        p[0] >= lo[0] - margin && p[0] < hi[0] + margin && p[1] >= lo[1] - margin && p[1] < hi[1] + margin
    }

    /// Tiles whose squares come within `margin` of tile `t`'s (itself included, first).
    fn around(&self, t: usize, margin: f32) -> Vec<usize> {
        let reach = (margin / self.size).ceil() as isize;
        let (i, j) = ((t % self.nx) as isize, (t / self.nx) as isize);
        let mut out = vec![t];
        for dj in -reach..=reach {
            for di in -reach..=reach {
                let (a, b) = (i + di, j + dj);
                if (di, dj) != (0, 0) && a >= 0 && b >= 0 && (a as usize) < self.nx && (b as usize) < self.ny {
                    out.push(b as usize * self.nx + a as usize);
                }
            }
        }
        out
    }
}

/// Point indices grouped by tile (a counting sort): tile `t`'s are `of(t)`.
#[derive(Debug, Clone)]
pub struct Buckets {
    order: Vec<u32>,
    starts: Vec<usize>,
}

impl Buckets {
    pub fn new(tiling: &Tiling, points: &[P]) -> Buckets {
        let tile: Vec<u32> = points.iter().map(|p| tiling.tile_of(p) as u32).collect();
        let mut starts = vec![0usize; tiling.len() + 1];
        for &t in &tile {
            starts[t as usize + 1] += 1;
        }
        for t in 0..tiling.len() {
            starts[t + 1] += starts[t];
        }
        let mut fill = starts.clone();
        let mut order = vec![0u32; points.len()];
        for (i, &t) in tile.iter().enumerate() {
            order[fill[t as usize]] = i as u32;
            fill[t as usize] += 1;
        }
        Buckets { order, starts }
    }

    /// Buckets of a point set already laid out tile after tile (`starts[t]..starts[t + 1]`).
    fn contiguous(starts: Vec<usize>) -> Buckets {
        Buckets { order: (0..*starts.last().unwrap_or(&0) as u32).collect(), starts }
    }

    pub fn of(&self, t: usize) -> &[u32] {
        &self.order[self.starts[t]..self.starts[t + 1]]
    }

    /// Tile `t`'s points, then those of its neighbours within `margin` of its square.
    fn gather(&self, tiling: &Tiling, points: &[P], t: usize, margin: f32) -> Vec<u32> {
        let mut out = self.of(t).to_vec();
        for n in tiling.around(t, margin).into_iter().skip(1) {
            out.extend(self.of(n).iter().copied().filter(|&i| tiling.near(t, &points[i as usize], margin)));
        }
        out
    }
}

/// Mean nearest-neighbour distance over about 20 000 points, each searched among its tile's
/// points and a band of `margin` around the tile.
pub fn tiled_mean_spacing(tiling: &Tiling, buckets: &Buckets, points: &[P], margin: f32) -> f32 {
    let step = (points.len() / 20_000).max(1);
    let (sum, n) = (0..tiling.len())
        .into_par_iter()
        .map(|t| {
            let own = buckets.of(t);
            if own.is_empty() {
                return (0.0f64, 0usize);
            }
            let ids = buckets.gather(tiling, points, t, margin);
            let local: Vec<P> = ids.iter().map(|&i| points[i as usize]).collect();
            let tree = KdTree::new(&local);
            let mut out = Vec::new();
            let (mut sum, mut n) = (0.0f64, 0usize);
            for k in (0..own.len()).step_by(step) {
                tree.knn(&local[k], 2, &mut out);
                if out.len() == 2 {
                    sum += out[1].0.sqrt() as f64;
                    n += 1;
                }
            }
            (sum, n)
        })
        .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    if n == 0 {
        0.0
    } else {
        (sum / n as f64) as f32
    }
}

/// Poisson-disk samples of every tile, tile after tile: (sample indices into `points`, the
/// samples grouped by tile, as positions in that list).
pub fn tiled_poisson_disk(tiling: &Tiling, buckets: &Buckets, points: &[P], radius: f32) -> (Vec<u32>, Buckets) {
    let per_tile: Vec<Vec<u32>> = (0..tiling.len()).into_par_iter().map(|t| poisson_disk_subset(points, buckets.of(t), radius, t as u64)).collect();
    let mut starts = vec![0usize];
    let mut kept = Vec::with_capacity(per_tile.iter().map(Vec::len).sum());
    for v in per_tile {
        kept.extend(v);
        starts.push(kept.len());
    }
    (kept, Buckets::contiguous(starts))
}

/// What meshing the tiles gives: a normal per vertex, and the triangles (vertex indices).
pub struct TiledSurface {
    pub normals: Vec<P>,
    pub triangles: Vec<[u32; 3]>,
    /// Triangles a tile made that the join dropped (their edge was already taken at a seam).
    pub seam_dropped: usize,
}

/// Normals (k = 10, oriented towards `towards(p)`) and Ball Pivoting over `radii`, tile by
/// tile. `vertices` lie tile after tile as `buckets` says (as [`tiled_poisson_disk`] leaves
/// them); `progress` is called once per finished tile.
pub fn tiled_surface<F, G>(tiling: &Tiling, vertices: &[P], buckets: &Buckets, radii: &[f32], spacing: f32, towards: F, progress: G) -> TiledSurface
where
    F: Fn(&P) -> P + Sync,
    G: Fn() + Sync,
{
    let r_max = radii.iter().copied().fold(0.0f32, f32::max);
    // A triangle of a ball of radius r has edges up to 2r and its centroid within 2r of each
    // vertex; a pivot looks 2r around an edge; 10 neighbours reach about 3 spacings.
    let active_band = 2.0 * r_max;
    let margin = 4.0 * r_max + 3.0 * spacing;
    let tiles: Vec<(Vec<P>, Vec<[u32; 3]>)> = (0..tiling.len())
        .into_par_iter()
        .map(|t| {
            let ids = buckets.gather(tiling, vertices, t, margin);
            let own = buckets.of(t).len();
            if own == 0 {
                progress();
                return (Vec::new(), Vec::new());
            }
            let local: Vec<P> = ids.iter().map(|&i| vertices[i as usize]).collect();
            let tree = KdTree::new(&local);
            let nrm = normals(&tree, &local, 10, &towards);
            drop(tree);
            let active: Vec<bool> = local.iter().map(|p| tiling.near(t, p, active_band)).collect();
            let tris = ball_pivoting_region(&local, &nrm, radii, own, &active);
            let kept: Vec<[u32; 3]> = tris
                .into_iter()
                .filter(|tri| {
                    let c = [0, 1, 2].map(|a| (local[tri[0] as usize][a] + local[tri[1] as usize][a] + local[tri[2] as usize][a]) / 3.0);
                    tiling.tile_of(&c) == t
                })
                .map(|tri| tri.map(|v| ids[v as usize]))
                .collect();
            progress();
            (nrm[..own].to_vec(), kept)
        })
        .collect();
    // Join, tiles in order. Only an edge with both ends near their tiles' borders can be
    // shared by two tiles' triangles (each triangle lies within 2 r of its owner's square), so
    // only those edges are remembered: the table grows with the seams, not with the map.
    let seam_band = 2.5 * r_max;
    let vertex_tile = |v: u32| buckets.starts.partition_point(|&s| s <= v as usize) - 1;
    let near_border = |v: u32| tiling.depth_inside(vertex_tile(v), &vertices[v as usize]) < seam_band;
    let mut seam_edges: HashMap<(u32, u32), (), BuildHasherDefault<CellHasher>> = HashMap::default();
    let mut out = TiledSurface { normals: Vec::with_capacity(vertices.len()), triangles: Vec::new(), seam_dropped: 0 };
    for (nrm, tris) in tiles {
        out.normals.extend(nrm);
        for tri in tris {
            let edges = [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])];
            let seam: Vec<(u32, u32)> = edges.into_iter().filter(|&(a, b)| near_border(a) && near_border(b)).collect();
            if seam.iter().any(|e| seam_edges.contains_key(e)) {
                out.seam_dropped += 1;
                continue;
            }
            for e in seam {
                seam_edges.insert(e, ());
            }
            out.triangles.push(tri);
        }
    }
    out
}

/// Each vertex's colour: the mean of its 6 nearest dense points' (the map's), searched in its
/// tile's points and a band of `margin`.
pub fn tiled_colours(tiling: &Tiling, dense: &Buckets, points: &[P], rgb: &[[u8; 3]], vertices: &[P], by_tile: &Buckets, margin: f32) -> Vec<[u8; 3]> {
    let per_tile: Vec<Vec<(u32, [u8; 3])>> = (0..tiling.len())
        .into_par_iter()
        .map(|t| {
            let own = by_tile.of(t);
            if own.is_empty() {
                return Vec::new();
            }
            let ids = dense.gather(tiling, points, t, margin);
            let local: Vec<P> = ids.iter().map(|&i| points[i as usize]).collect();
            let tree = KdTree::new(&local);
            let mut out = Vec::new();
            own.iter()
                .map(|&v| {
                    tree.knn(&vertices[v as usize], 6, &mut out);
                    let mut s = [0u32; 3];
                    for &(_, i) in out.iter() {
                        let c = rgb[ids[i as usize] as usize];
                        for k in 0..3 {
                            s[k] += c[k] as u32;
                        }
                    }
                    let n = out.len().max(1) as u32;
                    (v, s.map(|c| ((c + n / 2) / n) as u8))
                })
                .collect()
        })
        .collect();
    let mut colours = vec![[180, 180, 180]; vertices.len()];
    for (v, c) in per_tile.into_iter().flatten() {
        colours[v as usize] = c;
    }
    colours
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::mesh::ball_pivoting;

    fn sheet(n: usize, h: f32) -> Vec<P> {
        crate::mapping::mesh::tests::grid_plane(n, h, true)
    }

    fn area(v: &[P], tris: &[[u32; 3]]) -> f32 {
        tris.iter()
            .map(|t| {
                let (a, b, c) = (v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
                let (u, w) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
                let n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
                0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
            })
            .sum()
    }

    #[test]
    fn buckets_hold_every_point_once_in_its_tile() {
        let pts = sheet(50, 0.01);
        let tiling = Tiling::new(&pts, 0.12).unwrap();
        assert!(Tiling::new(&pts, 1e-5).unwrap_err().contains("use a larger --tile-size"));
        assert!(tiling.len() >= 16, "{} tiles", tiling.len());
        let b = Buckets::new(&tiling, &pts);
        let mut seen = vec![0u8; pts.len()];
        for t in 0..tiling.len() {
            for &i in b.of(t) {
                assert_eq!(tiling.tile_of(&pts[i as usize]), t);
                seen[i as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 1));
    }

    #[test]
    fn tiled_mesh_covers_the_sheet_as_one_manifold_like_the_whole_one() {
        // 1.2 m x 1.2 m at 1 cm, cut into 0.3 m tiles: 16 tiles, many seams.
        let pts = sheet(120, 0.01);
        let up = |p: &P| [p[0], p[1], p[2] + 1.0];
        let tiling = Tiling::new(&pts, 0.3).unwrap();
        let buckets = Buckets::new(&tiling, &pts);
        let spacing = tiled_mean_spacing(&tiling, &buckets, &pts, 0.05);
        assert!(spacing > 0.005 && spacing < 0.012, "spacing {spacing}");
        let (keep, samples) = tiled_poisson_disk(&tiling, &buckets, &pts, 0.015);
        let verts: Vec<P> = keep.iter().map(|&i| pts[i as usize]).collect();
        let s_spacing = 0.017;
        let radii = [1.5 * s_spacing, 3.0 * s_spacing];
        let tiled = tiled_surface(&tiling, &verts, &samples, &radii, s_spacing, up, || {});
        assert_eq!(tiled.normals.len(), verts.len());
        assert!(tiled.normals.iter().all(|n| n[2] > 0.9));
        // Against one whole-sheet Ball Pivoting of the same samples.
        let whole = ball_pivoting(&verts, &tiled.normals, &radii);
        let (a_tiled, a_whole) = (area(&verts, &tiled.triangles), area(&verts, &whole));
        let full = 1.19f32 * 1.19;
        assert!(a_whole > 0.9 * full, "whole {a_whole} of {full}");
        assert!((a_tiled - a_whole).abs() < 0.02 * a_whole, "tiled {a_tiled} vs whole {a_whole}");
        assert!(tiled.seam_dropped < tiled.triangles.len() / 100, "{} dropped at seams", tiled.seam_dropped);
        // Every edge between at most two triangles, and no directed edge twice.
        let mut undirected: HashMap<(u32, u32), u32> = HashMap::new();
        let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &tiled.triangles {
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                *undirected.entry((a.min(b), a.max(b))).or_default() += 1;
                *directed.entry((a, b)).or_default() += 1;
            }
        }
        assert!(undirected.values().all(|&c| c <= 2), "an edge with more than two triangles");
        assert!(directed.values().all(|&c| c == 1), "a directed edge used twice (flipped triangles)");
    }
}
