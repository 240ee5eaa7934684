//! The offline fixed-interval Rauch-Tung-Striebel smoother over the error-state filter
//! ([`super::eif`]): the forward pass is the causal filter as it runs; each of its steps is
//! spilled to a scratch file of fixed-size records; the backward pass reads the file from its
//! end in blocks, so memory does not grow with the drive. Equations and their source:
//! `docs/fusion.md`, "Smoother".
//!
//! A *node* is the filter at one instant once its updates are in: the transition `Φ` from the
//! previous node, the predicted error covariance `P⁻`, the correction `δx` injected into the
//! nominal state at this instant (all updates of the instant composed), the filtered `P⁺` and,
//! at the output instants (the 50 Hz grid), the nominal state the causal track wrote. Resets
//! (a new GNSS regime, the heading from motion, a position re-initialised from GNSS) are nodes
//! too: `Φ` is the identity with the reset rows zeroed, so nothing after a reset explains the
//! reset states before it.
//!
//! Backward, with `e` the smoothed error about the filtered nominal state (`e_N = 0`,
//! `Pˢ_N = P⁺_N`):
//!
//! ```text
//! ε     = δx_{k+1} ⊞ e_{k+1}                     (about the predicted nominal state at k+1)
//! C_k   = P⁺_k Φ_{k+1}ᵀ (P⁻_{k+1})⁻¹
//! e_k   = C_k ε                                   (the predicted error mean is zero)
//! Pˢ_k  = P⁺_k + C_k (Pˢ_{k+1} - P⁻_{k+1}) C_kᵀ
//! x̂ˢ_k = x̂⁺_k ⊞ e_k
//! ```
//!
//! `⊞` adds every component but the attitude, which composes: `Exp(a) Exp(b)` (the local
//! error `q = q̂ ⊗ Exp(δθ)` of the filter).

// Index loops are the clearest way to write small dense linear algebra.
#![allow(clippy::needless_range_loop)]

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;

use crate::geom::{Pose, Quat, Vec3};
use crate::reader::trajectory::TrajectorySample;

use super::eif::{IBG, IP, ITH, IV};
use super::linalg::{self, Mat, Vecn, N};

/// Rows of `Φ` that are dense (position, velocity, attitude), over its first columns (up to the
/// gyro bias); the other rows are diagonal (first-order Markov states and constants).
pub const DENSE_ROWS: usize = 9;
pub const DENSE_COLS: usize = 15;

/// A transition of the error state in the filter's structure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Phi {
    pub dense: [[f64; DENSE_COLS]; DENSE_ROWS],
    pub diag: [f64; N - DENSE_ROWS],
}

impl Phi {
    pub fn identity() -> Phi {
        let mut dense = [[0.0; DENSE_COLS]; DENSE_ROWS];
        for (i, row) in dense.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        Phi { dense, diag: [1.0; N - DENSE_ROWS] }
    }

    /// The identity with `rows` zeroed: a reset of those states.
    pub fn reset(rows: &[usize]) -> Phi {
        let mut p = Phi::identity();
        for &r in rows {
            if r < DENSE_ROWS {
                p.dense[r] = [0.0; DENSE_COLS];
            } else {
                p.diag[r - DENSE_ROWS] = 0.0;
            }
        }
        p
    }

    /// `Φ M`.
    pub fn mul(&self, m: &Mat) -> Mat {
        let mut out = linalg::ZERO;
        for r in 0..DENSE_ROWS {
            for c in 0..N {
                let mut s = 0.0;
                for k in 0..DENSE_COLS {
                    s += self.dense[r][k] * m[k][c];
                }
                out[r][c] = s;
            }
        }
        for r in DENSE_ROWS..N {
            let d = self.diag[r - DENSE_ROWS];
            for c in 0..N {
                out[r][c] = d * m[r][c];
            }
        }
        out
    }

    pub fn to_mat(&self) -> Mat {
        let mut m = linalg::ZERO;
        for r in 0..DENSE_ROWS {
            m[r][..DENSE_COLS].copy_from_slice(&self.dense[r]);
        }
        for r in DENSE_ROWS..N {
            m[r][r] = self.diag[r - DENSE_ROWS];
        }
        m
    }
}

/// The nominal state the causal track wrote at an output instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutState {
    pub t_ns: i64,
    pub p: Vec3,
    pub v: Vec3,
    pub q: Quat,
    /// Bias- and Earth-rate-corrected angular rate in `sb`.
    pub omega: Vec3,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Transition from the previous node (unused on the first).
    pub phi: Phi,
    pub p_pred: Mat,
    /// The correction injected at this node, about the predicted nominal state.
    pub dx: Vecn,
    pub p_filt: Mat,
    pub out: Option<OutState>,
}

/// `a ⊞ b` of two error-state corrections: sums, the attitude composed.
pub fn compose(a: &Vecn, b: &Vecn) -> Vecn {
    let mut c = [0.0; N];
    for i in 0..N {
        c[i] = a[i] + b[i];
    }
    let v3 = |x: &Vecn| Vec3::new(x[ITH], x[ITH + 1], x[ITH + 2]);
    let r = (Quat::from_rotation_vector(v3(a)) * Quat::from_rotation_vector(v3(b))).to_rotation_vector();
    c[ITH] = r.x;
    c[ITH + 1] = r.y;
    c[ITH + 2] = r.z;
    c
}

/// The forward pass's record of the filter, kept by [`super::eif::Eif`] while recording: the
/// node being built and the finished ones not yet spilled (the run drains them after every
/// event, so a handful at most).
#[derive(Debug, Clone)]
pub struct Tape {
    current: Node,
    /// The current node's nominal state was written out: any later change is a new node.
    sealed: bool,
    pub(crate) done: Vec<Node>,
}

impl Tape {
    pub fn new(p0: &Mat) -> Tape {
        Tape { current: Node { phi: Phi::identity(), p_pred: *p0, dx: [0.0; N], p_filt: *p0, out: None }, sealed: false, done: Vec::new() }
    }

    /// A prediction or a reset: a new node with this transition and covariance.
    pub fn step(&mut self, phi: Phi, p_pred: &Mat) {
        let next = Node { phi, p_pred: *p_pred, dx: [0.0; N], p_filt: *p_pred, out: None };
        self.done.push(std::mem::replace(&mut self.current, next));
        self.sealed = false;
    }

    fn unseal(&mut self) {
        if self.sealed {
            let p = self.current.p_filt;
            self.step(Phi::identity(), &p);
        }
    }

    /// A measurement update at the current instant: `dx` injected, covariance now `p_filt`.
    pub fn update(&mut self, dx: &Vecn, p_filt: &Mat) {
        self.unseal();
        self.current.dx = compose(&self.current.dx, dx);
        self.current.p_filt = *p_filt;
    }

    /// The nominal state written out at the current instant.
    pub fn emit(&mut self, out: OutState) {
        self.unseal();
        self.current.out = Some(out);
        self.sealed = true;
    }

    /// Nodes held in memory now.
    pub fn live(&self) -> usize {
        self.done.len() + 1
    }

    pub fn finish(mut self) -> Vec<Node> {
        self.done.push(self.current);
        self.done
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SmootherError {
    #[error("{path}: {what}: {source}", path = .path.display())]
    Io {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: the scratch file holds {bytes} bytes, not a whole number of {RECORD_BYTES}-byte records", path = .path.display())]
    Torn { path: PathBuf, bytes: u64 },
}

/// What the smoother did, for the report.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SmootherStats {
    /// Nodes of the forward pass (filter instants).
    pub nodes: u64,
    /// Size of the scratch file (deleted at the end).
    pub scratch_bytes: u64,
    /// Most nodes held in memory at once (forward: the filter's unspilled ones and the write
    /// buffer; backward: the read block and the two nodes of a step): constant in the drive.
    pub max_nodes_in_memory: usize,
    /// Backward steps whose `P⁻` was not positive definite: the smoothed error restarts at zero
    /// there (should not happen; counted).
    pub singular: u64,
}

/// f64 slots of one record: Φ, P⁻ (upper triangle), δx, P⁺ (upper triangle), output flag and
/// time, p, v, q, ω.
const SLOTS: usize = DENSE_ROWS * DENSE_COLS + (N - DENSE_ROWS) + TRI + N + TRI + 2 + 13;
const TRI: usize = N * (N + 1) / 2;
pub const RECORD_BYTES: usize = SLOTS * 8;
/// Records the forward pass buffers before writing, and the backward pass reads at once.
pub const WRITE_BUFFER_RECORDS: usize = 16;
pub const READ_BLOCK_RECORDS: usize = 256;

fn encode(n: &Node, buf: &mut Vec<u8>) {
    let mut put = |x: f64| buf.extend_from_slice(&x.to_le_bytes());
    n.phi.dense.iter().flatten().for_each(|&x| put(x));
    n.phi.diag.iter().for_each(|&x| put(x));
    let tri = |m: &Mat, put: &mut dyn FnMut(f64)| {
        for i in 0..N {
            for j in i..N {
                put(m[i][j]);
            }
        }
    };
    tri(&n.p_pred, &mut put);
    n.dx.iter().for_each(|&x| put(x));
    tri(&n.p_filt, &mut put);
    let o = n.out.unwrap_or(OutState { t_ns: 0, p: Vec3::ZERO, v: Vec3::ZERO, q: Quat::IDENTITY, omega: Vec3::ZERO });
    put(if n.out.is_some() { 1.0 } else { 0.0 });
    put(f64::from_bits(o.t_ns as u64));
    for x in [o.p.x, o.p.y, o.p.z, o.v.x, o.v.y, o.v.z, o.q.w, o.q.x, o.q.y, o.q.z, o.omega.x, o.omega.y, o.omega.z] {
        put(x);
    }
}

fn decode(rec: &[u8]) -> Node {
    let mut it = rec.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")));
    let mut next = || it.next().expect("record length");
    let mut phi = Phi::identity();
    phi.dense.iter_mut().flatten().for_each(|x| *x = next());
    phi.diag.iter_mut().for_each(|x| *x = next());
    let tri = |next: &mut dyn FnMut() -> f64| {
        let mut m = linalg::ZERO;
        for i in 0..N {
            for j in i..N {
                m[i][j] = next();
                m[j][i] = m[i][j];
            }
        }
        m
    };
    let p_pred = tri(&mut next);
    let mut dx = [0.0; N];
    dx.iter_mut().for_each(|x| *x = next());
    let p_filt = tri(&mut next);
    let has = next() != 0.0;
    let t_ns = next().to_bits() as i64;
    let mut v = [0.0; 13];
    v.iter_mut().for_each(|x| *x = next());
    let out = has.then(|| OutState {
        t_ns,
        p: Vec3::new(v[0], v[1], v[2]),
        v: Vec3::new(v[3], v[4], v[5]),
        q: Quat { w: v[6], x: v[7], y: v[8], z: v[9] },
        omega: Vec3::new(v[10], v[11], v[12]),
    });
    Node { phi, p_pred, dx, p_filt, out }
}

static SCRATCH_COUNTER: AtomicU64 = AtomicU64::new(0);

/// The scratch file of the forward pass: fixed-size records appended in time order, removed
/// when dropped (also on error or panic).
pub struct Spill {
    path: PathBuf,
    file: Option<BufWriter<File>>,
    nodes: u64,
    max_live: usize,
}

impl std::fmt::Debug for Spill {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Spill").field("path", &self.path).field("nodes", &self.nodes).finish()
    }
}

impl Spill {
    /// A new scratch file in `dir` (a hidden name of its own; never an existing file).
    pub fn create(dir: &Path) -> Result<Spill, SmootherError> {
        let k = SCRATCH_COUNTER.fetch_add(1, Ordering::Relaxed);
        let path = dir.join(format!(".rts-{}-{k}.scratch", std::process::id()));
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|source| SmootherError::Io { path: path.clone(), what: "creating the smoother's scratch file", source })?;
        Ok(Spill { path, file: Some(BufWriter::with_capacity(WRITE_BUFFER_RECORDS * RECORD_BYTES, file)), nodes: 0, max_live: 0 })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends the tape's finished nodes (it keeps the one being built).
    pub fn drain(&mut self, tape: &mut Tape) -> Result<(), SmootherError> {
        self.max_live = self.max_live.max(tape.live() + WRITE_BUFFER_RECORDS);
        let nodes = std::mem::take(&mut tape.done);
        self.push_all(&nodes)
    }

    pub fn push_all(&mut self, nodes: &[Node]) -> Result<(), SmootherError> {
        let w = self.file.as_mut().expect("spill open until the backward pass");
        let mut buf = Vec::with_capacity(RECORD_BYTES);
        for n in nodes {
            buf.clear();
            encode(n, &mut buf);
            w.write_all(&buf).map_err(|source| SmootherError::Io { path: self.path.clone(), what: "writing the smoother's scratch file", source })?;
            self.nodes += 1;
        }
        Ok(())
    }

    /// The backward pass: `visit(node, e, Pˢ)` for every node from the last to the first, with
    /// the smoothed error `e` about the node's filtered nominal state and its covariance.
    /// `compose` is `⊞` ([`compose`] for the filter).
    pub fn backward(&mut self, block_records: usize, compose: fn(&Vecn, &Vecn) -> Vecn, mut visit: impl FnMut(&Node, &Vecn, &Mat)) -> Result<SmootherStats, SmootherError> {
        let io = |what: &'static str, path: &Path| {
            let path = path.to_path_buf();
            move |source| SmootherError::Io { path, what, source }
        };
        let mut file = self.file.take().expect("backward runs once").into_inner().map_err(|e| e.into_error()).map_err(io("writing the smoother's scratch file", &self.path))?;
        let bytes = file.seek(SeekFrom::End(0)).map_err(io("seeking in the smoother's scratch file", &self.path))?;
        if bytes % RECORD_BYTES as u64 != 0 || bytes / RECORD_BYTES as u64 != self.nodes {
            return Err(SmootherError::Torn { path: self.path.clone(), bytes });
        }
        let block_records = block_records.max(1);
        let mut stats = SmootherStats { nodes: self.nodes, scratch_bytes: bytes, max_nodes_in_memory: self.max_live.max(block_records + 2), singular: 0 };
        let mut block = vec![0u8; block_records * RECORD_BYTES];
        let mut end = self.nodes;
        // (node k+1, e_{k+1}, Pˢ_{k+1})
        let mut later: Option<(Node, Vecn, Mat)> = None;
        while end > 0 {
            let start = end.saturating_sub(block_records as u64);
            let len = ((end - start) as usize) * RECORD_BYTES;
            file.seek(SeekFrom::Start(start * RECORD_BYTES as u64)).map_err(io("seeking in the smoother's scratch file", &self.path))?;
            file.read_exact(&mut block[..len]).map_err(io("reading the smoother's scratch file", &self.path))?;
            for rec in block[..len].chunks_exact(RECORD_BYTES).rev() {
                let node = decode(rec);
                let (e, ps) = match &later {
                    None => ([0.0; N], node.p_filt),
                    Some((next, e_next, ps_next)) => match rts_step(&node, next, e_next, ps_next, compose) {
                        Some(x) => x,
                        None => {
                            stats.singular += 1;
                            ([0.0; N], node.p_filt)
                        }
                    },
                };
                visit(&node, &e, &ps);
                later = Some((node, e, ps));
            }
            end = start;
        }
        Ok(stats)
    }
}

impl Drop for Spill {
    fn drop(&mut self) {
        self.file = None;
        if let Err(e) = std::fs::remove_file(&self.path) {
            tracing::warn!(path = %self.path.display(), error = %e, "could not remove the smoother's scratch file");
        }
    }
}

/// One backward step: node `k` (`filt`) from node `k + 1` (`next`) and its smoothed error
/// and covariance. `None` when `P⁻_{k+1}` is not positive definite.
pub fn rts_step(filt: &Node, next: &Node, e_next: &Vecn, ps_next: &Mat, compose: fn(&Vecn, &Vecn) -> Vecn) -> Option<(Vecn, Mat)> {
    let eps = compose(&next.dx, e_next);
    let l = linalg::cholesky(&next.p_pred).or_else(|| {
        // As the filter's update does: rounding can leave a nearly singular covariance
        // indefinite; a relative jitter once.
        let mut p = next.p_pred;
        linalg::symmetrize(&mut p);
        let tr: f64 = (0..N).map(|i| p[i][i].abs()).sum::<f64>() / N as f64;
        for i in 0..N {
            p[i][i] += 1e-12 * tr.max(1e-12);
        }
        linalg::cholesky(&p)
    })?;
    // Cᵀ = (P⁻)⁻¹ Φ P⁺, column by column.
    let m = next.phi.mul(&filt.p_filt);
    let mut ct = linalg::ZERO;
    for c in 0..N {
        let col: Vecn = std::array::from_fn(|r| m[r][c]);
        let x = linalg::chol_solve(&l, &col);
        for r in 0..N {
            ct[r][c] = x[r];
        }
    }
    let mut e = [0.0; N];
    for i in 0..N {
        let mut s = 0.0;
        for j in 0..N {
            s += ct[j][i] * eps[j];
        }
        e[i] = s;
    }
    let mut d = linalg::ZERO;
    for i in 0..N {
        for j in 0..N {
            d[i][j] = ps_next[i][j] - next.p_pred[i][j];
        }
    }
    // C D, then (C D) Cᵀ.
    let mut cd = linalg::ZERO;
    for i in 0..N {
        for j in 0..N {
            let mut s = 0.0;
            for a in 0..N {
                s += ct[a][i] * d[a][j];
            }
            cd[i][j] = s;
        }
    }
    let mut ps = filt.p_filt;
    for i in 0..N {
        for j in 0..N {
            let mut s = 0.0;
            for b in 0..N {
                s += cd[i][b] * ct[b][j];
            }
            ps[i][j] += s;
        }
    }
    linalg::symmetrize(&mut ps);
    Some((e, ps))
}

/// The smoothed pose at an output node: the causal nominal state with the smoothed error
/// injected, its covariance in the causal track's convention; and the angular rate with the
/// gyro bias correction and the velocity covariance in `w` (for the Odometry twist).
pub fn smoothed_sample(o: &OutState, e: &Vecn, ps: &Mat) -> (TrajectorySample, Vec3, [f64; 9]) {
    let v3 = |i: usize| Vec3::new(e[i], e[i + 1], e[i + 2]);
    let p = o.p + v3(IP);
    let v = o.v + v3(IV);
    let q = (o.q * Quat::from_rotation_vector(v3(ITH))).normalized();
    let omega = o.omega - v3(IBG);
    let mut pose_cov = [0.0; 36];
    let idx = [IP, IP + 1, IP + 2, ITH, ITH + 1, ITH + 2];
    for (i, &a) in idx.iter().enumerate() {
        for (j, &b) in idx.iter().enumerate() {
            pose_cov[i * 6 + j] = ps[a][b];
        }
    }
    let mut vc = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            vc[i * 3 + j] = ps[IV + i][IV + j];
        }
    }
    (TrajectorySample { t_ns: o.t_ns, pose: Pose::new(p, q), velocity: q.conj().rotate(v), pose_cov }, omega, vc)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::eif::{Eif, EifParams, GnssRegime, InitState};

    const G: f64 = 9.80665;

    fn mm(a: &Mat, b: &Mat) -> Mat {
        let mut c = linalg::ZERO;
        for i in 0..N {
            for j in 0..N {
                c[i][j] = (0..N).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        c
    }

    fn tr(a: &Mat) -> Mat {
        let mut t = linalg::ZERO;
        for i in 0..N {
            for j in 0..N {
                t[j][i] = a[i][j];
            }
        }
        t
    }

    fn mv(a: &Mat, v: &Vecn) -> Vecn {
        std::array::from_fn(|i| (0..N).map(|k| a[i][k] * v[k]).sum())
    }

    fn add(a: &Vecn, b: &Vecn) -> Vecn {
        std::array::from_fn(|i| a[i] + b[i])
    }

    /// Uniform in [-1, 1), reproducible.
    fn rng(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        }
    }

    /// Dense Gaussian elimination with partial pivoting (the batch reference only).
    fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
        let n = b.len();
        for c in 0..n {
            let p = (c..n).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs())).unwrap();
            a.swap(c, p);
            b.swap(c, p);
            for r in c + 1..n {
                let f = a[r][c] / a[c][c];
                for k in c..n {
                    a[r][k] -= f * a[c][k];
                }
                b[r] -= f * b[c];
            }
        }
        let mut x = vec![0.0; n];
        for r in (0..n).rev() {
            let s: f64 = (r + 1..n).map(|k| a[r][k] * x[k]).sum();
            x[r] = (b[r] - s) / a[r][r];
        }
        x
    }

    #[test]
    fn on_a_linear_gaussian_system_the_smoother_is_the_batch_least_squares_solution() {
        // x_{k+1} = Φ x_k + w (Q), z_k = H_k x_k + v (R), x_0 ~ N(m0, P0): the smoothed means are
        // the minimiser of the whole problem's cost, and the smoothed covariances the diagonal
        // blocks of the inverse of its information matrix.
        let mut r = rng(7);
        let k_n = 6;
        let mut phi = Phi::identity();
        for row in phi.dense.iter_mut() {
            for x in row.iter_mut() {
                *x += 0.15 * r();
            }
        }
        for d in phi.diag.iter_mut() {
            *d = 0.9 + 0.05 * r();
        }
        let phim = phi.to_mat();
        let mut q = linalg::ZERO;
        for i in 0..N {
            q[i][i] = 0.01 * (1.5 + r());
        }
        let mut p0 = linalg::ZERO;
        let a: Mat = std::array::from_fn(|_| std::array::from_fn(|_| r()));
        let aat = mm(&a, &tr(&a));
        for i in 0..N {
            for j in 0..N {
                p0[i][j] = 0.05 * aat[i][j] + if i == j { 0.2 } else { 0.0 };
            }
        }
        let m0: Vecn = std::array::from_fn(|_| r());
        let rv = 0.05;
        let hs: Vec<[[f64; N]; 3]> = (0..k_n).map(|_| std::array::from_fn(|_| std::array::from_fn(|_| r()))).collect();
        let zs: Vec<[f64; 3]> = (0..k_n).map(|_| std::array::from_fn(|_| 2.0 * r())).collect();
        let hth = |h: &[[f64; N]; 3]| -> Mat { std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| h[m][i] * h[m][j]).sum::<f64>() / rv)) };
        let htz = |h: &[[f64; N]; 3], z: &[f64; 3]| -> Vecn { std::array::from_fn(|i| (0..3).map(|m| h[m][i] * z[m]).sum::<f64>() / rv) };

        // The filter, in the error-state form of the EIF: the nominal state is propagated, each
        // update's correction injected.
        let mut nodes = Vec::new();
        let mut nominal = Vec::new();
        let (mut x, mut p) = (m0, p0);
        for k in 0..k_n {
            let phi_k = if k == 0 { Phi::identity() } else { phi };
            if k > 0 {
                x = mv(&phim, &x);
                p = mm(&mm(&phim, &p), &tr(&phim));
                for i in 0..N {
                    p[i][i] += q[i][i];
                }
            }
            let p_pred = p;
            let mut omega = linalg::chol_inverse(&linalg::cholesky(&p).unwrap());
            let info = hth(&hs[k]);
            for i in 0..N {
                for j in 0..N {
                    omega[i][j] += info[i][j];
                }
            }
            let hx: [f64; 3] = std::array::from_fn(|m| (0..N).map(|j| hs[k][m][j] * x[j]).sum());
            let res: [f64; 3] = std::array::from_fn(|m| zs[k][m] - hx[m]);
            let lo = linalg::cholesky(&omega).unwrap();
            let dx = linalg::chol_solve(&lo, &htz(&hs[k], &res));
            p = linalg::chol_inverse(&lo);
            x = add(&x, &dx);
            nodes.push(Node { phi: phi_k, p_pred, dx, p_filt: p, out: None });
            nominal.push(x);
        }
        let dir = tempfile::tempdir().unwrap();
        let mut spill = Spill::create(dir.path()).unwrap();
        spill.push_all(&nodes).unwrap();
        let mut got = Vec::new();
        let additive = |a: &Vecn, b: &Vecn| add(a, b);
        spill.backward(4, additive, |_, e, ps| got.push((*e, *ps))).unwrap();
        got.reverse();

        let n = k_n * N;
        let mut j = vec![vec![0.0; n]; n];
        let mut b = vec![0.0; n];
        let addb = |j: &mut Vec<Vec<f64>>, r0: usize, c0: usize, m: &Mat| {
            for i in 0..N {
                for k in 0..N {
                    j[r0 * N + i][c0 * N + k] += m[i][k];
                }
            }
        };
        let p0i = linalg::chol_inverse(&linalg::cholesky(&p0).unwrap());
        addb(&mut j, 0, 0, &p0i);
        let p0m = mv(&p0i, &m0);
        let qi: Mat = std::array::from_fn(|i| std::array::from_fn(|k| if i == k { 1.0 / q[i][i] } else { 0.0 }));
        let ftq = mm(&tr(&phim), &qi);
        let ftqf = mm(&ftq, &phim);
        let neg = |m: &Mat| -> Mat { std::array::from_fn(|i| std::array::from_fn(|k| -m[i][k])) };
        for k in 0..k_n {
            addb(&mut j, k, k, &hth(&hs[k]));
            let hz = htz(&hs[k], &zs[k]);
            for i in 0..N {
                b[k * N + i] += hz[i] + if k == 0 { p0m[i] } else { 0.0 };
            }
            if k + 1 < k_n {
                addb(&mut j, k, k, &ftqf);
                addb(&mut j, k + 1, k + 1, &qi);
                addb(&mut j, k, k + 1, &neg(&ftq));
                addb(&mut j, k + 1, k, &neg(&tr(&ftq)));
            }
        }
        let xs = solve(j.clone(), b);
        for k in 0..k_n {
            let smoothed = add(&nominal[k], &got[k].0);
            for i in 0..N {
                assert!((smoothed[i] - xs[k * N + i]).abs() < 1e-9, "node {k} state {i}: {} vs batch {}", smoothed[i], xs[k * N + i]);
            }
            // Column i of the inverse information, rows of block k.
            for i in (0..N).step_by(7) {
                let mut e = vec![0.0; n];
                e[k * N + i] = 1.0;
                let col = solve(j.clone(), e);
                for m in 0..N {
                    assert!((got[k].1[m][i] - col[k * N + m]).abs() < 1e-9, "node {k} covariance ({m}, {i}): {} vs batch {}", got[k].1[m][i], col[k * N + m]);
                }
            }
        }
    }

    /// A drive of `secs` on a circle at 1 m/s with a 400 Hz IMU, a GNSS fix every 0.1 s (an
    /// AHRS orientation at the same instant every second), the RTK regime changing half-way,
    /// output every 20 ms: the filter's record spilled to `spill` (and kept in `keep`).
    fn drive(secs: f64, spill: &mut Spill, mut keep: Option<&mut Vec<Node>>) {
        let init = InitState { t_ns: 0, position: Vec3::ZERO, velocity: Vec3::new(1.0, 0.0, 0.0), orientation: Quat::IDENTITY, position_sigma: 0.05, velocity_sigma: 0.05, tilt_sigma: 0.01, yaw_sigma: 0.02 };
        let mut f = Eif::new(EifParams::default(), init, G, Vec3::ZERO);
        f.record();
        let (speed, rate) = (1.0, 0.2);
        let gyro = Vec3::new(0.0, 0.0, rate);
        let dt_ns = 2_500_000i64;
        let mut noise = rng(3);
        let fixed = linalg::scale3(&linalg::I3, 0.02f64.powi(2));
        let float = linalg::scale3(&linalg::I3, 0.3f64.powi(2));
        let steps = (secs * 400.0) as i64;
        for k in 1..=steps {
            let t = k * dt_ns;
            let half = Quat::from_rotation_vector(gyro.scale(dt_ns as f64 * 0.5e-9));
            f.propagate(t, gyro, half.rotate(Vec3::new(0.0, speed * rate, G)));
            let ts = t as f64 * 1e-9;
            if k % 40 == 0 {
                let rad = speed / rate;
                let truth = Vec3::new(rad * (rate * ts).sin(), rad * (1.0 - (rate * ts).cos()), 0.0);
                let (regime, cov) = if ts < secs / 2.0 { (GnssRegime::Fixed, fixed) } else { (GnssRegime::Float, float) };
                f.set_gnss_regime(regime, &cov);
                let z = truth + Vec3::new(noise(), noise(), noise()).scale(cov[0][0].sqrt());
                let m = f.gnss_position(z, &cov, Vec3::new(-0.1, 0.0, 0.35));
                f.update(&[m]);
                if k % 400 == 0 {
                    let m = f.orientation(Quat::from_euler(0.0, 0.0, rate * ts + 0.002 * noise()), &linalg::scale3(&linalg::I3, 1e-4));
                    f.update(&[m]);
                }
            }
            if k % 8 == 0 {
                f.flush_block();
                let o = OutState { t_ns: f.t_ns, p: f.p, v: f.v, q: f.q, omega: f.omega };
                f.tape.as_mut().unwrap().emit(o);
            }
            let tape = f.tape.as_mut().unwrap();
            if let Some(keep) = keep.as_deref_mut() {
                keep.extend(tape.done.iter().cloned());
            }
            spill.drain(tape).unwrap();
        }
        let last = f.tape.take().unwrap().finish();
        if let Some(keep) = keep {
            keep.extend(last.iter().cloned());
        }
        spill.push_all(&last).unwrap();
    }

    /// The textbook RTS over nodes in memory, with explicit inverses.
    fn reference(nodes: &[Node]) -> Vec<(Vecn, Mat)> {
        let n = nodes.len();
        let mut out = vec![([0.0; N], linalg::ZERO); n];
        out[n - 1].1 = nodes[n - 1].p_filt;
        for k in (0..n - 1).rev() {
            let next = &nodes[k + 1];
            let phi = next.phi.to_mat();
            let pinv = linalg::chol_inverse(&linalg::cholesky(&next.p_pred).unwrap());
            let c = mm(&mm(&nodes[k].p_filt, &tr(&phi)), &pinv);
            let eps = compose(&next.dx, &out[k + 1].0);
            let mut d = out[k + 1].1;
            for i in 0..N {
                for j in 0..N {
                    d[i][j] -= next.p_pred[i][j];
                }
            }
            let cdc = mm(&mm(&c, &d), &tr(&c));
            let mut ps = nodes[k].p_filt;
            for i in 0..N {
                for j in 0..N {
                    ps[i][j] += cdc[i][j];
                }
            }
            out[k] = (mv(&c, &eps), ps);
        }
        out
    }

    #[test]
    fn the_spilled_smoother_equals_an_in_memory_rts_on_the_filter() {
        let dir = tempfile::tempdir().unwrap();
        let mut spill = Spill::create(dir.path()).unwrap();
        let mut nodes = Vec::new();
        drive(6.0, &mut spill, Some(&mut nodes));
        assert!(nodes.len() > 300, "{} nodes", nodes.len());
        assert!(nodes.iter().any(|n| n.phi.diag[IGB_DIAG] == 0.0), "the regime change is a reset node");
        let mut got = Vec::new();
        // A small read block: the reverse reading crosses many block boundaries.
        spill.backward(7, compose, |n, e, ps| got.push((n.clone(), *e, *ps))).unwrap();
        got.reverse();
        let want = reference(&nodes);
        assert_eq!(got.len(), nodes.len());
        let max = |m: &Mat| m.iter().flatten().fold(0.0f64, |a, x| a.max(x.abs()));
        for (k, ((n, e, ps), (we, wps))) in got.iter().zip(&want).enumerate() {
            assert_eq!(n, &nodes[k], "node {k} read back as written");
            let scale = we.iter().fold(1e-9f64, |a, x| a.max(x.abs()));
            for i in 0..N {
                assert!((e[i] - we[i]).abs() <= 1e-9 * scale, "node {k} error {i}: {} vs {}", e[i], we[i]);
            }
            let s = max(wps);
            for i in 0..N {
                for j in 0..N {
                    assert!((ps[i][j] - wps[i][j]).abs() <= 1e-9 * s, "node {k} covariance ({i}, {j})");
                }
            }
        }
        // The smoother moved the past: the first output is corrected by later fixes, and it is
        // more certain than the filter was.
        let first = got.iter().find(|(n, _, _)| n.out.is_some()).unwrap();
        assert!(first.1.iter().any(|x| x.abs() > 1e-6));
        assert!(first.2[0][0] < first.0.p_filt[0][0]);
    }

    const IGB_DIAG: usize = crate::fusion::eif::IGB - DENSE_ROWS;

    #[test]
    fn memory_does_not_grow_with_the_drive_and_the_scratch_file_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let mut stats = Vec::new();
        for secs in [10.0, 100.0] {
            let mut spill = Spill::create(dir.path()).unwrap();
            let path = spill.path().to_path_buf();
            drive(secs, &mut spill, None);
            let mut outputs = 0;
            let s = spill.backward(READ_BLOCK_RECORDS, compose, |n, _, _| outputs += n.out.is_some() as usize).unwrap();
            assert!(path.exists());
            drop(spill);
            assert!(!path.exists(), "scratch file left behind");
            assert_eq!(s.scratch_bytes, s.nodes * RECORD_BYTES as u64, "every node on disk");
            assert_eq!(outputs as f64, secs * 50.0);
            assert_eq!(s.singular, 0);
            stats.push(s);
        }
        assert!(stats[1].nodes > 9 * stats[0].nodes, "{} vs {} nodes", stats[1].nodes, stats[0].nodes);
        assert_eq!(stats[0].max_nodes_in_memory, stats[1].max_nodes_in_memory);
        assert!(stats[1].max_nodes_in_memory <= READ_BLOCK_RECORDS + 2, "{}", stats[1].max_nodes_in_memory);
        assert!((stats[1].max_nodes_in_memory as u64) < stats[0].nodes);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
