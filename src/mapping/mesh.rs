//! Surface reconstruction of a map (paper §5): Poisson-disk downsampling, normals from the 10
//! nearest neighbours, Ball Pivoting (Bernardini et al. 1999) over several radii.

use std::collections::{HashMap, VecDeque};

use rayon::prelude::*;

use super::kdtree::KdTree;

type P = [f32; 3];

#[inline]
fn sub(a: P, b: P) -> P {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn add(a: P, b: P) -> P {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn scale(a: P, s: f32) -> P {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
fn dot(a: P, b: P) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn cross(a: P, b: P) -> P {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
#[inline]
fn norm(a: P) -> f32 {
    dot(a, a).sqrt()
}
#[inline]
fn unit(a: P) -> P {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}

/// Poisson-disk subset of a point set: no two kept points closer than `radius`. Points are
/// visited in a fixed pseudo-random order (deterministic) and kept when no kept point lies
/// within the radius (a hash grid of cell `radius` answers that from 27 cells).
pub fn poisson_disk(points: &[P], radius: f32) -> Vec<u32> {
    let all: Vec<u32> = (0..points.len() as u32).collect();
    poisson_disk_subset(points, &all, radius, 0)
}

/// [`poisson_disk`] over the points `subset` (indices into `points`), in an order shuffled by
/// `seed`; returns the kept indices, ascending. A tile's points visited in a random order stay
/// in cache, where a whole map's do not (the untiled sampling was 60 % of `mesh`'s time).
pub fn poisson_disk_subset(points: &[P], subset: &[u32], radius: f32, seed: u64) -> Vec<u32> {
    let mut order = subset.to_vec();
    // Fisher-Yates with a fixed LCG: the output does not depend on input order artefacts
    // (scan lines) and is the same run after run.
    let mut s = 0x9E37_79B9_7F4A_7C15u64 ^ seed.wrapping_mul(0xD1B5_4A32_D192_ED03);
    for i in (1..order.len()).rev() {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        order.swap(i, ((s >> 33) % (i as u64 + 1)) as usize);
    }
    let inv = 1.0 / radius;
    let cell = |p: &P| [geom_floor(p[0] * inv), geom_floor(p[1] * inv), geom_floor(p[2] * inv)];
    // Kept points per cell as linked lists (head in the map, `next` per kept point): no
    // allocation per cell, and a multiplicative hash instead of SipHash for the 27 lookups.
    let mut heads: HashMap<u64, u32, std::hash::BuildHasherDefault<CellHasher>> = HashMap::default();
    let mut next: Vec<u32> = Vec::new();
    let mut kept: Vec<u32> = Vec::new();
    let r2 = radius * radius;
    const END: u32 = u32::MAX;
    for &i in &order {
        let p = points[i as usize];
        let c = cell(&p);
        let mut free = true;
        // The point's own cell first: most rejections happen there.
        'n: for (dx, dy, dz) in NEIGHBOUR_CELLS {
            let mut k = heads.get(&cell_key([c[0] + dx, c[1] + dy, c[2] + dz])).copied().unwrap_or(END);
            while k != END {
                let q = points[kept[k as usize] as usize];
                if dot(sub(q, p), sub(q, p)) < r2 {
                    free = false;
                    break 'n;
                }
                k = next[k as usize];
            }
        }
        if free {
            let slot = heads.entry(cell_key(c)).or_insert(END);
            next.push(*slot);
            *slot = kept.len() as u32;
            kept.push(i);
        }
    }
    kept.sort_unstable();
    kept
}

/// The 27 cells around a cell, its own first.
const NEIGHBOUR_CELLS: [(i32, i32, i32); 27] = {
    let mut out = [(0, 0, 0); 27];
    let mut n = 1;
    let mut d = 0;
    while d < 27 {
        let (dx, dy, dz) = (d % 3 - 1, (d / 3) % 3 - 1, d / 9 - 1);
        if !(dx == 0 && dy == 0 && dz == 0) {
            out[n] = (dx, dy, dz);
            n += 1;
        }
        d += 1;
    }
    out
};

/// floor() as an integer without the libm call (saturates far beyond any map's extent).
#[inline]
fn geom_floor(x: f32) -> i32 {
    let t = x as i32;
    if t as f32 > x {
        t - 1
    } else {
        t
    }
}

#[inline]
fn cell_key(c: [i32; 3]) -> u64 {
    // 21 bits an axis: +-1 M cells, +-10 km at a 1 cm radius.
    let m = |v: i32| (v as i64 as u64) & 0x1F_FFFF;
    m(c[0]) | m(c[1]) << 21 | m(c[2]) << 42
}

/// A multiplicative hash for packed cell keys (Fibonacci hashing of one u64).
#[derive(Default)]
pub(crate) struct CellHasher(u64);

impl std::hash::Hasher for CellHasher {
    fn finish(&self) -> u64 {
        // The product's high bits are the well-mixed ones; hashbrown indexes by the low ones.
        self.0 ^ (self.0 >> 32)
    }
    fn write_u32(&mut self, v: u32) {
        self.0 = (self.0.rotate_left(32) ^ v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (v ^ (v >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// Mean distance from each point to its nearest neighbour (on a sample of up to 20 000).
pub fn mean_spacing(tree: &KdTree, points: &[P]) -> f32 {
    let step = (points.len() / 20_000).max(1);
    let mut out = Vec::new();
    let (mut sum, mut n) = (0.0f64, 0usize);
    for p in points.iter().step_by(step) {
        tree.knn(p, 2, &mut out);
        if out.len() == 2 {
            sum += out[1].0.sqrt() as f64;
            n += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        (sum / n as f64) as f32
    }
}

/// Unit normals from the `k` nearest neighbours (smallest-eigenvalue eigenvector of their
/// covariance), oriented towards `viewpoint(p)` (e.g. the sensor that saw p, or straight up).
pub fn normals<F>(tree: &KdTree, points: &[P], k: usize, towards: F) -> Vec<P>
where
    F: Fn(&P) -> P + Sync,
{
    points
        .par_iter()
        .map_init(Vec::new, |nb, p| {
            tree.knn(p, k, nb);
            let mut c = [0f64; 3];
            for &(_, i) in nb.iter() {
                for (ca, qa) in c.iter_mut().zip(points[i as usize]) {
                    *ca += qa as f64;
                }
            }
            let n = nb.len().max(1) as f64;
            let c = c.map(|v| v / n);
            let mut m = [[0f64; 3]; 3];
            for &(_, i) in nb.iter() {
                let q = points[i as usize];
                let d = [q[0] as f64 - c[0], q[1] as f64 - c[1], q[2] as f64 - c[2]];
                for (row, da) in m.iter_mut().zip(d) {
                    for (mab, db) in row.iter_mut().zip(d) {
                        *mab += da * db;
                    }
                }
            }
            let v = smallest_eigenvector(m);
            let mut nrm = [v[0] as f32, v[1] as f32, v[2] as f32];
            if dot(nrm, sub(towards(p), *p)) < 0.0 {
                nrm = scale(nrm, -1.0);
            }
            nrm
        })
        .collect()
}

/// Eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix (cyclic Jacobi).
pub fn smallest_eigenvector(mut a: [[f64; 3]; 3]) -> [f64; 3] {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..12 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        if off < 1e-15 * (a[0][0].abs() + a[1][1].abs() + a[2][2].abs() + 1e-300) {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for row in a.iter_mut() {
                let (akp, akq) = (row[p], row[q]);
                row[p] = c * akp - s * akq;
                row[q] = s * akp + c * akq;
            }
            let (rp, rq) = (a[p], a[q]);
            for k in 0..3 {
                a[p][k] = c * rp[k] - s * rq[k];
                a[q][k] = s * rp[k] + c * rq[k];
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let i = (0..3).min_by(|&x, &y| a[x][x].total_cmp(&a[y][y])).unwrap_or(0);
    [v[0][i], v[1][i], v[2][i]]
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum EdgeState {
    Front,
    Boundary,
    Closed,
}

type EdgeMap = HashMap<(u32, u32), Edge, std::hash::BuildHasherDefault<CellHasher>>;

#[derive(Debug, Clone, Copy)]
struct Edge {
    opposite: u32,
    state: EdgeState,
}

/// Ball Pivoting over `radii` (ascending). Returns triangles as vertex indices, oriented so
/// their normal agrees with the point normals.
pub fn ball_pivoting(points: &[P], normals: &[P], radii: &[f32]) -> Vec<[u32; 3]> {
    ball_pivoting_region(points, normals, radii, points.len(), &vec![true; points.len()])
}

/// [`ball_pivoting`] of one tile: seeds only among the first `seeds` points (the tile's own),
/// and the front pivots only on edges whose two ends are `active` (the tile and a band around
/// it wide enough for every triangle whose centroid is the tile's); the rest of the points are
/// there for the pivots to see.
pub fn ball_pivoting_region(points: &[P], normals: &[P], radii: &[f32], seeds: usize, active: &[bool]) -> Vec<[u32; 3]> {
    let tree = KdTree::new(points);
    let mut tris: Vec<[u32; 3]> = Vec::new();
    let mut edges: EdgeMap = HashMap::default();
    let mut used = vec![false; points.len()];
    let mut front_deg = vec![0u32; points.len()];
    let mut queue: VecDeque<(u32, u32)> = VecDeque::new();
    let mut nb = Vec::new();
    let mut knn = Vec::new();
    for (ri, &r) in radii.iter().enumerate() {
        if ri > 0 {
            // A larger ball may close what the smaller one left open.
            for (&(a, b), e) in edges.iter_mut() {
                if e.state == EdgeState::Boundary {
                    e.state = EdgeState::Front;
                    front_deg[a as usize] += 1;
                    front_deg[b as usize] += 1;
                    queue.push_back((a, b));
                }
            }
        }
        let mut seed_from = 0usize;
        loop {
            while let Some((i, j)) = queue.pop_front() {
                let Some(e) = edges.get(&(i, j)).copied() else { continue };
                if e.state != EdgeState::Front {
                    continue;
                }
                let pivoted = if active[i as usize] && active[j as usize] { pivot(points, normals, &tree, i, j, e.opposite, r, &used, &front_deg, &mut nb) } else { None };
                match pivoted {
                    Some(k) if try_add(&mut edges, &mut used, &mut front_deg, &mut queue, &mut tris, [j, i, k]) => {}
                    _ => {
                        if let Some(e) = edges.get_mut(&(i, j)) {
                            if e.state == EdgeState::Front {
                                e.state = EdgeState::Boundary;
                                front_deg[i as usize] -= 1;
                                front_deg[j as usize] -= 1;
                            }
                        }
                    }
                }
            }
            // Next seed among the points no triangle uses yet.
            let mut seeded = false;
            while seed_from < seeds {
                let p = seed_from as u32;
                seed_from += 1;
                if used[p as usize] {
                    continue;
                }
                if let Some(t) = seed(points, normals, &tree, p, r, &used, &mut nb, &mut knn) {
                    if try_add(&mut edges, &mut used, &mut front_deg, &mut queue, &mut tris, t) {
                        seeded = true;
                        break;
                    }
                }
            }
            if !seeded {
                break;
            }
        }
    }
    tris
}

/// Centre of the ball of radius `r` touching a, b, c on the side of the normal of (a, b, c).
fn ball_centre(a: P, b: P, c: P, r: f32) -> Option<P> {
    let (ab, ac) = (sub(b, a), sub(c, a));
    let n = cross(ab, ac);
    let n2 = dot(n, n);
    if n2 < 1e-20 {
        return None;
    }
    // Circumcentre offset from a.
    let o = scale(add(scale(cross(n, ab), dot(ac, ac)), scale(cross(ac, n), dot(ab, ab))), 0.5 / n2);
    let rho2 = dot(o, o);
    let h2 = r * r - rho2;
    if h2 < 0.0 {
        return None;
    }
    Some(add(add(a, o), scale(unit(n), h2.sqrt())))
}

/// A pseudo-angle of the turn (x, y) in [0, 4): ordered as atan2(y, x) taken in [0, 2 pi),
/// without the libm call (an eighth of the pivoting's time); about the angle itself near 0.
#[inline]
fn turn(y: f32, x: f32) -> f32 {
    let s = x.abs() + y.abs();
    if s == 0.0 {
        return 0.0;
    }
    let d = y / s; // in [-1, 1]: sin-like
    if x >= 0.0 {
        if y >= 0.0 {
            d
        } else {
            4.0 + d
        }
    } else {
        2.0 - d
    }
}

#[allow(clippy::too_many_arguments)]
fn pivot(points: &[P], normals: &[P], tree: &KdTree, i: u32, j: u32, o: u32, r: f32, used: &[bool], front_deg: &[u32], nb: &mut Vec<u32>) -> Option<u32> {
    let (pi, pj, po) = (points[i as usize], points[j as usize], points[o as usize]);
    let c = ball_centre(pi, pj, po, r)?;
    let m = scale(add(pi, pj), 0.5);
    let axis = unit(sub(pj, pi));
    let v0 = sub(c, m);
    tree.within(&m, 2.0 * r, nb);
    let mut best: Option<(f32, u32)> = None;
    for &k in nb.iter() {
        if k == i || k == j || k == o {
            continue;
        }
        let pk = points[k as usize];
        // The new triangle (j, i, k) shares the edge reversed.
        let Some(ck) = ball_centre(pj, pi, pk, r) else { continue };
        let v1 = sub(ck, m);
        let ang = turn(dot(cross(v0, v1), axis), dot(v0, v1));
        if ang < 1e-6 {
            continue;
        }
        if best.is_none_or(|b| ang < b.0) {
            best = Some((ang, k));
        }
    }
    let (_, k) = best?;
    // The first point the rolling ball hits: usable only if free or on the front, and if the
    // triangle faces the way its points' normals do.
    if used[k as usize] && front_deg[k as usize] == 0 {
        return None;
    }
    let n = cross(sub(pi, pj), sub(points[k as usize], pj));
    if dot(n, normals[k as usize]) <= 0.0 {
        return None;
    }
    Some(k)
}

#[allow(clippy::too_many_arguments)]
fn seed(points: &[P], normals: &[P], tree: &KdTree, p: u32, r: f32, used: &[bool], nb: &mut Vec<u32>, knn: &mut Vec<(f32, u32)>) -> Option<[u32; 3]> {
    let pp = points[p as usize];
    // The 10 nearest free points within 2r, from the 24 nearest points: a k-nearest query
    // instead of every point within 2r sorted (hundreds at the largest radius), which was most
    // of the time on a noisy map where many points never seed.
    tree.knn(&pp, 24, knn);
    let reach2 = 4.0 * r * r;
    nb.clear();
    nb.extend(knn.iter().filter(|&&(d2, q)| d2 <= reach2 && q != p && !used[q as usize]).map(|&(_, q)| q).take(10));
    for x in 0..nb.len() {
        for y in x + 1..nb.len() {
            let (mut q, mut s) = (nb[x], nb[y]);
            let (pq, ps) = (points[q as usize], points[s as usize]);
            let mut n = cross(sub(pq, pp), sub(ps, pp));
            let nsum = add(add(normals[p as usize], normals[q as usize]), normals[s as usize]);
            if dot(n, nsum) < 0.0 {
                std::mem::swap(&mut q, &mut s);
                n = scale(n, -1.0);
            }
            // Every vertex normal must agree with the face.
            if [p, q, s].iter().any(|&v| dot(n, normals[v as usize]) <= 0.0) {
                continue;
            }
            let Some(c) = ball_centre(pp, points[q as usize], points[s as usize], r) else { continue };
            if !tree.any_within_except(&c, r * 0.999, [p, q, s]) {
                return Some([p, q, s]);
            }
        }
    }
    None
}

/// Adds triangle t (a, b, c) if that keeps every edge manifold; updates the front.
fn try_add(edges: &mut EdgeMap, used: &mut [bool], front_deg: &mut [u32], queue: &mut VecDeque<(u32, u32)>, tris: &mut Vec<[u32; 3]>, t: [u32; 3]) -> bool {
    let es = [(t[0], t[1], t[2]), (t[1], t[2], t[0]), (t[2], t[0], t[1])];
    // A directed edge already used by a triangle, or its reverse closed: not manifold.
    for &(a, b, _) in &es {
        if edges.contains_key(&(a, b)) {
            return false;
        }
        if edges.get(&(b, a)).is_some_and(|e| e.state == EdgeState::Closed) {
            return false;
        }
    }
    for &(a, b, opp) in &es {
        if let Some(rev) = edges.get_mut(&(b, a)) {
            // Glue: the neighbour triangle's edge is now interior.
            if rev.state != EdgeState::Closed {
                if rev.state == EdgeState::Front {
                    front_deg[a as usize] -= 1;
                    front_deg[b as usize] -= 1;
                }
                rev.state = EdgeState::Closed;
            }
            edges.insert((a, b), Edge { opposite: opp, state: EdgeState::Closed });
        } else {
            edges.insert((a, b), Edge { opposite: opp, state: EdgeState::Front });
            front_deg[a as usize] += 1;
            front_deg[b as usize] += 1;
            queue.push_back((a, b));
        }
    }
    for v in t {
        used[v as usize] = true;
    }
    tris.push(t);
    true
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A gently waving sheet of `n` x `n` points `h` apart, jittered by up to 15 % of `h`.
    pub(crate) fn grid_plane(n: usize, h: f32, jitter: bool) -> Vec<P> {
        let mut s = 3u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let mut v = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let (jx, jy) = if jitter { (rnd() * 0.3 * h, rnd() * 0.3 * h) } else { (0.0, 0.0) };
                let (x, y) = (i as f32 * h + jx, j as f32 * h + jy);
                v.push([x, y, 0.02 * (x * 3.0).sin()]);
            }
        }
        v
    }

    #[test]
    fn eigenvector_of_a_known_matrix() {
        let v = smallest_eigenvector([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 0.5]]);
        assert!((v[2].abs() - 1.0).abs() < 1e-12);
        // A rotated plane's scatter: normal (1, 1, 1)/sqrt 3.
        let n = [1.0 / 3f64.sqrt(); 3];
        let m = [0, 1, 2].map(|a| [0, 1, 2].map(|b| if a == b { 1.0 } else { 0.0 } - 0.99 * n[a] * n[b]));
        let v = smallest_eigenvector(m);
        assert!((v[0] * n[0] + v[1] * n[1] + v[2] * n[2]).abs() > 1.0 - 1e-9);
    }

    #[test]
    fn normals_of_a_plane_point_up_and_poisson_disk_keeps_its_radius() {
        let pts = grid_plane(60, 0.01, true);
        let tree = KdTree::new(&pts);
        let nrm = normals(&tree, &pts, 10, |p| [p[0], p[1], p[2] + 1.0]);
        for n in &nrm {
            assert!(n[2] > 0.9, "{n:?}");
        }
        let keep = poisson_disk(&pts, 0.025);
        assert!(keep.len() > 200 && keep.len() < 1600, "{}", keep.len());
        for (x, &a) in keep.iter().enumerate() {
            for &b in &keep[x + 1..] {
                assert!(norm(sub(pts[a as usize], pts[b as usize])) >= 0.025);
            }
        }
    }

    #[test]
    fn ball_pivoting_covers_a_sampled_surface_as_a_manifold() {
        let pts = grid_plane(40, 0.01, true);
        let nrm: Vec<P> = vec![[0.0, 0.0, 1.0]; pts.len()];
        let tris = ball_pivoting(&pts, &nrm, &[0.012, 0.024]);
        // Area of the covered region vs the square: coverage.
        let area: f32 = tris.iter().map(|t| 0.5 * norm(cross(sub(pts[t[1] as usize], pts[t[0] as usize]), sub(pts[t[2] as usize], pts[t[0] as usize])))).sum();
        let full = (39.0f32 * 0.01).powi(2);
        assert!(area > 0.9 * full && area < 1.1 * full, "area {area} of {full}");
        let mut count: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &tris {
            let n = cross(sub(pts[t[1] as usize], pts[t[0] as usize]), sub(pts[t[2] as usize], pts[t[0] as usize]));
            assert!(n[2] > 0.0, "oriented with the normals");
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                *count.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        assert!(count.values().all(|&c| c <= 2), "an edge with more than two triangles");
    }
}
