//! A static 3-D k-d tree over f32 points (median splits on the widest axis, leaves of up to 16
//! points stored contiguously): k-nearest and radius queries for normals, Poisson-disk
//! sampling and Ball Pivoting.

#[derive(Debug, Clone, Copy)]
struct Node {
    /// Leaves: range into `pts`. Inner nodes: `start` = left child, `end` = right child.
    start: u32,
    end: u32,
    /// 0-2: split axis; 3: leaf.
    axis: u8,
    split: f32,
}

#[derive(Debug, Clone)]
pub struct KdTree {
    pts: Vec<[f32; 3]>,
    ids: Vec<u32>,
    nodes: Vec<Node>,
}

const LEAF: usize = 16;

#[inline]
fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

impl KdTree {
    pub fn new(points: &[[f32; 3]]) -> KdTree {
        let mut ids: Vec<u32> = (0..points.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * points.len() / LEAF + 1);
        if !points.is_empty() {
            build(points, &mut ids, 0, &mut nodes);
        }
        let pts = ids.iter().map(|&i| points[i as usize]).collect();
        KdTree { pts, ids, nodes }
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// The `k` nearest points to `q` as (squared distance, index), nearest first.
    pub fn knn(&self, q: &[f32; 3], k: usize, out: &mut Vec<(f32, u32)>) {
        out.clear();
        if self.nodes.is_empty() || k == 0 {
            return;
        }
        self.knn_node(0, q, k, out);
    }

    fn knn_node(&self, n: usize, q: &[f32; 3], k: usize, out: &mut Vec<(f32, u32)>) {
        let node = self.nodes[n];
        if node.axis == 3 {
            for i in node.start as usize..node.end as usize {
                let d = d2(q, &self.pts[i]);
                if out.len() < k || d < out[out.len() - 1].0 {
                    let pos = out.partition_point(|e| e.0 <= d);
                    if out.len() == k {
                        out.pop();
                    }
                    out.insert(pos, (d, self.ids[i]));
                }
            }
            return;
        }
        let diff = q[node.axis as usize] - node.split;
        let (near, far) = if diff < 0.0 { (node.start, node.end) } else { (node.end, node.start) };
        self.knn_node(near as usize, q, k, out);
        if out.len() < k || diff * diff < out[out.len() - 1].0 {
            self.knn_node(far as usize, q, k, out);
        }
    }

    /// Indices of the points within `r` of `q` (unordered).
    pub fn within(&self, q: &[f32; 3], r: f32, out: &mut Vec<u32>) {
        out.clear();
        if !self.nodes.is_empty() {
            self.within_node(0, q, r * r, r, out);
        }
    }

    /// Whether any point other than `except` lies within `r` of `q` (stops at the first).
    pub fn any_within_except(&self, q: &[f32; 3], r: f32, except: [u32; 3]) -> bool {
        !self.nodes.is_empty() && self.any_node(0, q, r * r, r, except)
    }

    fn any_node(&self, n: usize, q: &[f32; 3], r2: f32, r: f32, except: [u32; 3]) -> bool {
        let node = self.nodes[n];
        if node.axis == 3 {
            return (node.start as usize..node.end as usize).any(|i| d2(q, &self.pts[i]) <= r2 && !except.contains(&self.ids[i]));
        }
        let diff = q[node.axis as usize] - node.split;
        // The nearer side first: a point there is the likelier.
        let (near, far) = if diff < 0.0 { (node.start, node.end) } else { (node.end, node.start) };
        self.any_node(near as usize, q, r2, r, except) || (diff.abs() <= r && self.any_node(far as usize, q, r2, r, except))
    }

    fn within_node(&self, n: usize, q: &[f32; 3], r2: f32, r: f32, out: &mut Vec<u32>) {
        let node = self.nodes[n];
        if node.axis == 3 {
            for i in node.start as usize..node.end as usize {
                if d2(q, &self.pts[i]) <= r2 {
                    out.push(self.ids[i]);
                }
            }
            return;
        }
        let diff = q[node.axis as usize] - node.split;
        if diff <= r {
            self.within_node(node.start as usize, q, r2, r, out);
        }
        if diff >= -r {
            self.within_node(node.end as usize, q, r2, r, out);
        }
    }
}

fn build(points: &[[f32; 3]], ids: &mut [u32], offset: usize, nodes: &mut Vec<Node>) -> usize {
    let me = nodes.len();
    if ids.len() <= LEAF {
        nodes.push(Node { start: offset as u32, end: (offset + ids.len()) as u32, axis: 3, split: 0.0 });
        return me;
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in ids.iter() {
        let p = points[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let axis = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
    let mid = ids.len() / 2;
    ids.select_nth_unstable_by(mid, |&a, &b| points[a as usize][axis].total_cmp(&points[b as usize][axis]));
    let split = points[ids[mid] as usize][axis];
    nodes.push(Node { start: 0, end: 0, axis: axis as u8, split });
    let (l, r) = ids.split_at_mut(mid);
    let left = build(points, l, offset, nodes);
    let right = build(points, r, offset + mid, nodes);
    nodes[me].start = left as u32;
    nodes[me].end = right as u32;
    me
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_and_radius_match_brute_force() {
        let mut s = 1u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let pts: Vec<[f32; 3]> = (0..3000).map(|_| [rnd(), rnd(), rnd() * 0.1]).collect();
        let tree = KdTree::new(&pts);
        let mut out = Vec::new();
        let mut ids = Vec::new();
        for qi in 0..50 {
            let q = [rnd(), rnd(), 0.05];
            tree.knn(&q, 10, &mut out);
            let mut brute: Vec<(f32, u32)> = pts.iter().enumerate().map(|(i, p)| (d2(&q, p), i as u32)).collect();
            brute.sort_by(|a, b| a.0.total_cmp(&b.0));
            assert_eq!(out.iter().map(|e| e.0).collect::<Vec<_>>(), brute[..10].iter().map(|e| e.0).collect::<Vec<_>>(), "query {qi}");
            tree.within(&q, 0.05, &mut ids);
            ids.sort();
            let mut want: Vec<u32> = brute.iter().filter(|e| e.0 <= 0.0025).map(|e| e.1).collect();
            want.sort();
            assert_eq!(ids, want);
        }
    }
}
