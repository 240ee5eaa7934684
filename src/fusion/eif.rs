//! The Extended Information Filter of the paper (section 4, equations (1)-(3)), in error-state
//! form: a nominal state integrated with the IMU, and a 20-dimensional error state whose
//! measurement updates are summed in information form.
//!
//! Nominal state: position `p` and velocity `v` of `sb` in `w` (ENU), orientation `q = q_{w-sb}`
//! (a unit quaternion, never part of the linear algebra), accelerometer and gyro biases, the
//! T265's scale factor and vertical drift per metre, and the GNSS receiver's slowly wandering
//! position error. Error state, in this order:
//!
//! | index | error | why it is there |
//! |---|---|---|
//! | 0..3 | δp | |
//! | 3..6 | δv | |
//! | 6..9 | δθ, local: `q = q̂ ⊗ Exp(δθ)` | multiplicative update, no norm constraint in the algebra |
//! | 9..12 | δb_a | the MTi-300's in-run accelerometer bias (15 µg, datasheet): small, but over a 30 s outage it is what remains once tilt is known |
//! | 12..15 | δb_g | the gyro's in-run bias (10 deg/h, datasheet), comparable to the Earth rate it is corrected for: it turns heading during outages |
//! | 15 | δs | T265 scale factor: VIO scale errors of 1-20 % are reported (librealsense #5004); constant within a session, so white noise would make the filter over-confident |
//! | 16 | δk_z | T265 vertical drift per metre travelled: VIO height is its worst axis (paper Table 1) |
//! | 17..20 | δb_gnss | GNSS position error correlated in time (float, no corrections): a receiver without corrections is off by a bias that wanders over minutes; treating its fixes as independent would let 300 fixes of a 30 s outage pull the estimate onto that bias |
//!
//! Prediction (equation (3), with `Exp` in place of the first-order quaternion step, exact for a
//! constant rate): `a_w = R (f - b_a) + g_w`, `p += v dt + a_w dt²/2`, `v += a_w dt`,
//! `q ← q ⊗ Exp((ω - b_g - Rᵀ ω_ie) dt)`; Earth rate `ω_ie` is removed because the MTi-300
//! senses it (15 deg/h, larger than its bias). The covariance is propagated in blocks of at
//! most `max_block_s` with the transition matrix accumulated sample by sample (first order,
//! exact for the rotation history), which costs a 20x20 product per block rather than per
//! sample.
//!
//! Update: information form. With `Ω⁻ = P⁻¹`, each measurement block i (all 3-D here) adds
//! `Hᵢᵀ Rᵢ⁻¹ Hᵢ` to `Ω` and `Hᵢᵀ Rᵢ⁻¹ rᵢ` to `ξ` (the error mean is zero after prediction), so
//! simultaneous sensors (a GNSS epoch's position and velocity) are summed; then
//! `δx = Ω⁺⁻¹ ξ`, injected (`q ← q ⊗ Exp(δθ)`), and `P = Ω⁺⁻¹`. The prediction is done on `P`
//! (moment form) because the IMU drives it hundreds of times per update; both forms give the
//! same posterior.

// Index loops are the clearest way to write small dense linear algebra.
#![allow(clippy::needless_range_loop)]

use crate::geom::{Quat, Vec3};

use super::linalg::{self, Mat, Vecn, M3, N};

pub const IP: usize = 0;
pub const IV: usize = 3;
pub const ITH: usize = 6;
pub const IBA: usize = 9;
pub const IBG: usize = 12;
pub const IS: usize = 15;
pub const IKZ: usize = 16;
pub const IGB: usize = 17;

/// The receiver's RTK regimes are the reader stage's (one rule for the regime of a fix).
pub use crate::reader::poses::GnssRegime;

/// The noise model, with the source of every default: [`super::params`].
pub use super::params::EifParams;

/// Initial state and its uncertainty.
#[derive(Debug, Clone, Copy)]
pub struct InitState {
    pub t_ns: i64,
    pub position: Vec3,
    pub velocity: Vec3,
    pub orientation: Quat,
    pub position_sigma: f64,
    pub velocity_sigma: f64,
    pub tilt_sigma: f64,
    pub yaw_sigma: f64,
}

/// One 3-D measurement block: `z - h(x̂)`, its Jacobian rows and its covariance.
#[derive(Debug, Clone)]
pub struct Meas {
    pub residual: Vec3,
    pub h: [[f64; N]; 3],
    pub cov: M3,
}

impl Meas {
    fn new(residual: Vec3, cov: M3) -> Meas {
        Meas { residual, h: [[0.0; N]; 3], cov }
    }
    fn set(&mut self, col: usize, m: &M3) {
        for (r, row) in m.iter().enumerate() {
            self.h[r][col..col + 3].copy_from_slice(row);
        }
    }
}

/// Outcome of an update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Update {
    Applied,
    /// Outside the Mahalanobis gate: squared distance.
    Gated(f64),
    /// The covariance was not positive definite (should not happen; counted).
    Singular,
}

/// Where the T265 keyframe was, as the filter saw it: the base of the next displacement.
#[derive(Debug, Clone, Copy)]
pub struct Anchor {
    pub t_ns: i64,
    pub p: Vec3,
    pub q: Quat,
}

/// First-order transition accumulated over one covariance block.
#[derive(Debug, Clone)]
struct Block {
    t: f64,
    r0: M3,
    mp_phi: M3,
    mv_phi: M3,
    mp_a: M3,
    mv_a: M3,
    mp_g: M3,
    mv_g: M3,
    mth_g: M3,
}

impl Block {
    fn new(r0: M3) -> Block {
        let z = linalg::Z3;
        Block { t: 0.0, r0, mp_phi: z, mv_phi: z, mp_a: z, mv_a: z, mp_g: z, mv_g: z, mth_g: z }
    }
}

#[derive(Debug, Clone)]
pub struct Eif {
    /// The smoother's record of the forward pass ([`Eif::record`]), `None` when not smoothing.
    pub tape: Option<super::rts::Tape>,
    pub params: EifParams,
    pub t_ns: i64,
    pub p: Vec3,
    pub v: Vec3,
    pub q: Quat,
    pub ba: Vec3,
    pub bg: Vec3,
    /// T265 scale factor (1 = exact) and vertical drift per metre.
    pub t265_scale: f64,
    pub t265_kz: f64,
    pub gnss_bias: Vec3,
    pub cov: Mat,
    gravity: f64,
    earth_rate: Vec3,
    block: Block,
    regime: Option<GnssRegime>,
    /// Stationary variance per axis of the current GNSS regime's correlated error.
    gnss_bias_var: Vec3,
    anchor: Option<Anchor>,
    /// Last bias- and Earth-rate-corrected angular rate (body), for lever-arm velocities.
    pub omega: Vec3,
}

impl Eif {
    /// `gravity`: normal gravity at the site (m/s²); `earth_rate_enu`: Earth's rotation in `w`.
    pub fn new(params: EifParams, init: InitState, gravity: f64, earth_rate_enu: Vec3) -> Eif {
        let mut cov = linalg::ZERO;
        let mut diag = |i: usize, s: f64| cov[i][i] = s * s;
        for k in 0..3 {
            diag(IP + k, init.position_sigma);
            diag(IV + k, init.velocity_sigma);
            diag(IBA + k, 2.0 * params.accel_bias);
            diag(IBG + k, 2.0 * params.gyro_bias);
            diag(IGB + k, 1e-3);
        }
        diag(ITH, init.tilt_sigma);
        diag(ITH + 1, init.tilt_sigma);
        diag(IS, params.t265_scale_prior);
        diag(IKZ, params.t265_vertical_prior);
        // The yaw uncertainty is about the world z axis; in the local error frame it is the
        // body's view of that axis.
        let r = linalg::rot(init.orientation);
        let up_b = Vec3::new(r[2][0], r[2][1], r[2][2]);
        let extra = init.yaw_sigma * init.yaw_sigma - init.tilt_sigma * init.tilt_sigma;
        for i in 0..3 {
            for j in 0..3 {
                let ui = [up_b.x, up_b.y, up_b.z][i];
                let uj = [up_b.x, up_b.y, up_b.z][j];
                cov[ITH + i][ITH + j] += extra.max(0.0) * ui * uj;
            }
        }
        cov[ITH + 2][ITH + 2] = cov[ITH + 2][ITH + 2].max(init.tilt_sigma * init.tilt_sigma);
        Eif {
            t_ns: init.t_ns,
            p: init.position,
            v: init.velocity,
            q: init.orientation.normalized(),
            ba: Vec3::ZERO,
            bg: Vec3::ZERO,
            t265_scale: 1.0,
            t265_kz: 0.0,
            gnss_bias: Vec3::ZERO,
            cov,
            gravity,
            earth_rate: earth_rate_enu,
            block: Block::new(linalg::rot(init.orientation)),
            regime: None,
            gnss_bias_var: Vec3::new(1e-6, 1e-6, 1e-6),
            anchor: None,
            omega: Vec3::ZERO,
            params,
            tape: None,
        }
    }

    /// Starts recording the forward pass for the smoother (from the present state).
    pub fn record(&mut self) {
        self.tape = Some(super::rts::Tape::new(&self.cov));
    }

    /// Tells the smoother that the error states `rows` were just reset (their correlations
    /// dropped, a new covariance set): a transition that forgets them.
    pub fn note_reset(&mut self, rows: &[usize]) {
        if let Some(t) = self.tape.as_mut() {
            t.step(super::rts::Phi::reset(rows), &self.cov);
        }
    }

    /// Integrates the nominal state from `t_ns` to `to_ns` with the IMU reading `gyro` (rad/s)
    /// and `acc` (specific force, m/s²), both in `sb`, held over the interval.
    pub fn propagate(&mut self, to_ns: i64, gyro: Vec3, acc: Vec3) {
        let dt = (to_ns - self.t_ns) as f64 * 1e-9;
        if dt <= 0.0 {
            return;
        }
        let r = linalg::rot(self.q);
        let f = acc - self.ba;
        let omega = gyro - self.bg - mt3(&r, self.earth_rate);
        self.omega = omega;
        let rf = linalg::mv3(&r, f);
        let a_w = rf + Vec3::new(0.0, 0.0, -self.gravity);
        self.p = self.p + self.v.scale(dt) + a_w.scale(0.5 * dt * dt);
        self.v += a_w.scale(dt);
        self.q = (self.q * Quat::from_rotation_vector(omega.scale(dt))).normalized();
        self.t_ns = to_ns;

        // Transition of the error over this step, accumulated into the block (world-frame
        // angular error φ = R0 δθ0 is constant under the nominal rotation).
        let b = &mut self.block;
        let sk = linalg::skew(rf);
        let h = 0.5 * dt * dt;
        let sk_g = linalg::mul3(&sk, &b.mth_g);
        b.mp_phi = linalg::add3(&linalg::add3(&b.mp_phi, &linalg::scale3(&b.mv_phi, dt)), &linalg::scale3(&sk, -h));
        b.mp_a = linalg::add3(&linalg::add3(&b.mp_a, &linalg::scale3(&b.mv_a, dt)), &linalg::scale3(&r, -h));
        b.mp_g = linalg::add3(&linalg::add3(&b.mp_g, &linalg::scale3(&b.mv_g, dt)), &linalg::scale3(&sk_g, -h));
        b.mv_phi = linalg::add3(&b.mv_phi, &linalg::scale3(&sk, -dt));
        b.mv_a = linalg::add3(&b.mv_a, &linalg::scale3(&r, -dt));
        b.mv_g = linalg::add3(&b.mv_g, &linalg::scale3(&sk_g, -dt));
        b.mth_g = linalg::add3(&b.mth_g, &linalg::scale3(&r, -dt));
        b.t += dt;
        if b.t >= self.params.max_block_s {
            self.flush_block();
        }
    }

    /// Applies the accumulated transition and process noise to the covariance.
    pub fn flush_block(&mut self) {
        let t = self.block.t;
        if t <= 0.0 {
            return;
        }
        let b = std::mem::replace(&mut self.block, Block::new(linalg::rot(self.q)));
        let re = linalg::rot(self.q);
        let ret = linalg::transpose3(&re);
        // Φ: rows 0..9 dense over columns 0..15, rows 9..20 diagonal.
        let mut phi = [[0.0f64; 15]; 9];
        let put = |phi: &mut [[f64; 15]; 9], r: usize, c: usize, m: &M3| {
            for i in 0..3 {
                phi[r + i][c..c + 3].copy_from_slice(&m[i]);
            }
        };
        put(&mut phi, IP, IP, &linalg::I3);
        put(&mut phi, IP, IV, &linalg::scale3(&linalg::I3, t));
        put(&mut phi, IP, ITH, &linalg::mul3(&b.mp_phi, &b.r0));
        put(&mut phi, IP, IBA, &b.mp_a);
        put(&mut phi, IP, IBG, &b.mp_g);
        put(&mut phi, IV, IV, &linalg::I3);
        put(&mut phi, IV, ITH, &linalg::mul3(&b.mv_phi, &b.r0));
        put(&mut phi, IV, IBA, &b.mv_a);
        put(&mut phi, IV, IBG, &b.mv_g);
        put(&mut phi, ITH, ITH, &linalg::mul3(&ret, &b.r0));
        put(&mut phi, ITH, IBG, &linalg::mul3(&ret, &b.mth_g));
        let pr = &self.params;
        let decay_b = (-t / pr.bias_tau_s).exp();
        let tau_g = self.gnss_tau();
        let decay_g = (-t / tau_g).exp();
        let mut d = [1.0f64; N];
        for k in 0..3 {
            d[IBA + k] = decay_b;
            d[IBG + k] = decay_b;
            d[IGB + k] = decay_g;
        }
        let p = &self.cov;
        let mut fp = linalg::ZERO;
        for r in 0..9 {
            for c in 0..N {
                let mut s = 0.0;
                for (k, phik) in phi[r].iter().enumerate() {
                    s += phik * p[k][c];
                }
                fp[r][c] = s;
            }
        }
        for r in 9..N {
            for c in 0..N {
                fp[r][c] = d[r] * p[r][c];
            }
        }
        let mut np = linalg::ZERO;
        for r in 0..N {
            for c in 0..9 {
                let mut s = 0.0;
                for (k, phik) in phi[c].iter().enumerate() {
                    s += fp[r][k] * phik;
                }
                np[r][c] = s;
            }
            for c in 9..N {
                np[r][c] = fp[r][c] * d[c];
            }
        }
        // Process noise.
        let (sa2, sg2) = (pr.accel_noise * pr.accel_noise, pr.gyro_noise * pr.gyro_noise);
        let sp2 = pr.position_noise * pr.position_noise;
        for k in 0..3 {
            np[IP + k][IP + k] += sa2 * t * t * t / 3.0 + sp2 * t;
            np[IP + k][IV + k] += sa2 * t * t / 2.0;
            np[IV + k][IP + k] += sa2 * t * t / 2.0;
            np[IV + k][IV + k] += sa2 * t;
            np[ITH + k][ITH + k] += sg2 * t;
            np[IBA + k][IBA + k] += pr.accel_bias.powi(2) * (1.0 - decay_b * decay_b);
            np[IBG + k][IBG + k] += pr.gyro_bias.powi(2) * (1.0 - decay_b * decay_b);
            let gv = [self.gnss_bias_var.x, self.gnss_bias_var.y, self.gnss_bias_var.z][k];
            np[IGB + k][IGB + k] += gv * (1.0 - decay_g * decay_g);
        }
        np[IS][IS] += pr.t265_scale_walk.powi(2) * t;
        np[IKZ][IKZ] += pr.t265_vertical_walk.powi(2) * t;
        self.ba = self.ba.scale(decay_b);
        self.bg = self.bg.scale(decay_b);
        self.gnss_bias = self.gnss_bias.scale(decay_g);
        linalg::symmetrize(&mut np);
        self.cov = np;
        if let Some(tape) = self.tape.as_mut() {
            let mut diag = [0.0; N - 9];
            diag.copy_from_slice(&d[9..]);
            tape.step(super::rts::Phi { dense: phi, diag }, &self.cov);
        }
    }

    fn gnss_tau(&self) -> f64 {
        match self.regime {
            Some(GnssRegime::Fixed) | None => self.params.gnss_tau_fixed_s,
            Some(GnssRegime::Float) => self.params.gnss_tau_float_s,
            Some(GnssRegime::Standalone) => self.params.gnss_tau_standalone_s,
        }
    }

    /// Mahalanobis test and information-form update with the blocks that pass the gate.
    /// Returns one outcome per block.
    pub fn update(&mut self, blocks: &[Meas]) -> Vec<Update> {
        self.flush_block();
        let mut out = Vec::with_capacity(blocks.len());
        let mut accepted = Vec::with_capacity(blocks.len());
        for m in blocks {
            match self.mahalanobis(m) {
                Some(d2) if d2 <= self.params.gate_chi2_3 => {
                    out.push(Update::Applied);
                    accepted.push(m);
                }
                Some(d2) => out.push(Update::Gated(d2)),
                None => out.push(Update::Singular),
            }
        }
        if accepted.is_empty() {
            return out;
        }
        let lp = match linalg::cholesky(&self.cov) {
            Some(l) => l,
            None => {
                // Rounding can leave a nearly singular covariance indefinite: symmetrise and add
                // a relative jitter once; if that fails too the update is skipped (counted).
                linalg::symmetrize(&mut self.cov);
                let tr: f64 = (0..N).map(|i| self.cov[i][i].abs()).sum::<f64>() / N as f64;
                for i in 0..N {
                    self.cov[i][i] += 1e-12 * tr.max(1e-12);
                }
                if let Some(t) = self.tape.as_mut() {
                    t.update(&[0.0; N], &self.cov);
                }
                match linalg::cholesky(&self.cov) {
                    Some(l) => l,
                    None => return out.iter().map(|_| Update::Singular).collect(),
                }
            }
        };
        let mut omega = linalg::chol_inverse(&lp);
        let mut xi: Vecn = [0.0; N];
        for m in accepted {
            let Some(ri) = linalg::inv3(&m.cov) else { continue };
            // W = R⁻¹ H (3 x N)
            let mut w = [[0.0; N]; 3];
            for i in 0..3 {
                for c in 0..N {
                    w[i][c] = ri[i][0] * m.h[0][c] + ri[i][1] * m.h[1][c] + ri[i][2] * m.h[2][c];
                }
            }
            let r = [m.residual.x, m.residual.y, m.residual.z];
            for a in 0..N {
                if m.h[0][a] == 0.0 && m.h[1][a] == 0.0 && m.h[2][a] == 0.0 {
                    continue;
                }
                for b in 0..N {
                    omega[a][b] += m.h[0][a] * w[0][b] + m.h[1][a] * w[1][b] + m.h[2][a] * w[2][b];
                }
                xi[a] += w[0][a] * r[0] + w[1][a] * r[1] + w[2][a] * r[2];
            }
        }
        linalg::symmetrize(&mut omega);
        let Some(lo) = linalg::cholesky(&omega) else {
            return out.iter().map(|_| Update::Singular).collect();
        };
        let dx = linalg::chol_solve(&lo, &xi);
        self.cov = linalg::chol_inverse(&lo);
        self.inject(&dx);
        if let Some(t) = self.tape.as_mut() {
            t.update(&dx, &self.cov);
        }
        out
    }

    /// `rᵀ (H P Hᵀ + R)⁻¹ r`.
    pub fn mahalanobis(&self, m: &Meas) -> Option<f64> {
        let mut ph = [[0.0; 3]; N];
        for (a, row) in ph.iter_mut().enumerate() {
            for (i, x) in row.iter_mut().enumerate() {
                let mut s = 0.0;
                for b in 0..N {
                    s += self.cov[a][b] * m.h[i][b];
                }
                *x = s;
            }
        }
        let mut s = m.cov;
        for i in 0..3 {
            for j in 0..3 {
                let mut acc = 0.0;
                for a in 0..N {
                    acc += m.h[i][a] * ph[a][j];
                }
                s[i][j] += acc;
            }
        }
        let si = linalg::inv3(&s)?;
        let r = m.residual;
        Some(r.dot(linalg::mv3(&si, r)))
    }

    fn inject(&mut self, dx: &Vecn) {
        let v3 = |i: usize| Vec3::new(dx[i], dx[i + 1], dx[i + 2]);
        let (dp, dv, dth) = (v3(IP), v3(IV), v3(ITH));
        self.p += dp;
        self.v += dv;
        self.q = (self.q * Quat::from_rotation_vector(dth)).normalized();
        self.ba += v3(IBA);
        self.bg += v3(IBG);
        self.t265_scale += dx[IS];
        self.t265_kz += dx[IKZ];
        self.gnss_bias += v3(IGB);
        if let Some(a) = self.anchor.as_mut() {
            // The displacement since the keyframe is modelled as δv·Δt: a correction moves
            // the keyframe with the present position, less what the velocity correction
            // says about the time between.
            let since = (self.t_ns - a.t_ns) as f64 * 1e-9;
            a.p = a.p + dp - dv.scale(since);
            a.q = (a.q * Quat::from_rotation_vector(dth)).normalized();
        }
        self.block.r0 = linalg::rot(self.q);
    }

    // --- measurements ------------------------------------------------------------------------

    /// Tells the filter which GNSS regime the next fixes come from. A change starts a new
    /// correlated error (regimes' errors are independent): its mean is reset to zero and its
    /// covariance to the stationary variance `cov_enu` x (1 - white share).
    pub fn set_gnss_regime(&mut self, regime: GnssRegime, cov_enu: &M3) {
        let share = 1.0 - self.params.gnss_white_fraction;
        let var = Vec3::new(cov_enu[0][0] * share, cov_enu[1][1] * share, cov_enu[2][2] * share);
        if self.regime == Some(regime) {
            self.gnss_bias_var = var;
            return;
        }
        self.flush_block();
        self.regime = Some(regime);
        self.gnss_bias_var = var;
        self.gnss_bias = Vec3::ZERO;
        for k in 0..3 {
            for j in 0..N {
                self.cov[IGB + k][j] = 0.0;
                self.cov[j][IGB + k] = 0.0;
            }
        }
        self.cov[IGB][IGB] = var.x.max(1e-8);
        self.cov[IGB + 1][IGB + 1] = var.y.max(1e-8);
        self.cov[IGB + 2][IGB + 2] = var.z.max(1e-8);
        self.note_reset(&[IGB, IGB + 1, IGB + 2]);
    }

    /// GNSS antenna position in `w` with its ENU covariance; `lever` = antenna in `sb`
    /// (equation (1): `p_w-s = p_w-sb + q_w-sb [p_sb-s]`).
    pub fn gnss_position(&self, z: Vec3, cov: &M3, lever: Vec3) -> Meas {
        let r = linalg::rot(self.q);
        let h = self.p + linalg::mv3(&r, lever) + self.gnss_bias;
        let white = linalg::scale3(cov, self.params.gnss_white_fraction);
        let mut m = Meas::new(z - h, white);
        m.set(IP, &linalg::I3);
        m.set(ITH, &linalg::scale3(&linalg::mul3(&r, &linalg::skew(lever)), -1.0));
        m.set(IGB, &linalg::I3);
        m
    }

    /// GNSS antenna velocity in `w`: `v + R (ω × lever)`.
    pub fn gnss_velocity(&self, z: Vec3, cov: &M3, lever: Vec3) -> Meas {
        let r = linalg::rot(self.q);
        let wl = self.omega.cross(lever);
        let h = self.v + linalg::mv3(&r, wl);
        let mut m = Meas::new(z - h, *cov);
        m.set(IV, &linalg::I3);
        m.set(ITH, &linalg::scale3(&linalg::mul3(&r, &linalg::skew(wl)), -1.0));
        m
    }

    /// Orientation `q_w-sb` measured by the AHRS, its error covariance given as a rotation
    /// vector in `w` (roll, pitch, heading), already inflated for its correlation.
    pub fn orientation(&self, z: Quat, cov_world: &M3) -> Meas {
        let r = linalg::rot(self.q);
        let res = (self.q.conj() * z).to_rotation_vector();
        let cov = linalg::mul3(&linalg::mul3(&linalg::transpose3(&r), cov_world), &r);
        let mut m = Meas::new(res, cov);
        m.set(ITH, &linalg::I3);
        m
    }

    pub fn anchor(&self) -> Option<Anchor> {
        self.anchor
    }

    /// Makes the present pose the base of the next T265 displacement.
    pub fn set_anchor(&mut self) {
        self.anchor = Some(Anchor { t_ns: self.t_ns, p: self.p, q: self.q });
    }

    pub fn clear_anchor(&mut self) {
        self.anchor = None;
    }

    /// The T265's displacement since the anchor, in its own frame at the anchor
    /// (`dp_t = R_T(c)ᵀ (p_T(k) - p_T(c))`, invariant to its heading drift), with its
    /// gravity-up direction at the anchor `up_t`; `mount` = `T_sb-t265`.
    ///
    /// Model: `dp_t = s · R_btᵀ (R_cᵀ(p_k - p_c) + (R_cᵀ R_k - I) t_bt) + k_z |dp_t| up_t + n`.
    /// Error Jacobian: the displacement error over the keyframe interval is `δv Δt` (no pose
    /// clone in the state; see `docs/fusion.md`).
    pub fn t265_displacement(&self, dp_t: Vec3, up_t: Vec3, mount_t: Vec3, mount_q: Quat, sigma: f64) -> Option<Meas> {
        let a = self.anchor?;
        let dt = (self.t_ns - a.t_ns) as f64 * 1e-9;
        let rc = linalg::rot(a.q);
        let rct = linalg::transpose3(&rc);
        let rk = linalg::rot(self.q);
        let rbt = linalg::rot(mount_q);
        let rbtt = linalg::transpose3(&rbt);
        let dp_b = linalg::mv3(&rct, self.p - a.p);
        let dr = linalg::mul3(&rct, &rk);
        let lever = linalg::mv3(&dr, mount_t) - mount_t;
        let pred_t = linalg::mv3(&rbtt, dp_b + lever);
        let d = dp_t.norm();
        let h = pred_t.scale(self.t265_scale) + up_t.scale(self.t265_kz * d);
        let cov = linalg::scale3(&linalg::I3, sigma * sigma);
        let mut m = Meas::new(dp_t - h, cov);
        let s = self.t265_scale;
        m.set(IV, &linalg::scale3(&linalg::mul3(&rbtt, &rct), s * dt));
        m.set(ITH, &linalg::scale3(&linalg::mul3(&rbtt, &linalg::skew(dp_b)), s));
        for i in 0..3 {
            m.h[i][IS] = [pred_t.x, pred_t.y, pred_t.z][i];
            m.h[i][IKZ] = [up_t.x, up_t.y, up_t.z][i] * d;
        }
        Some(m)
    }

    /// Sets the heading (yaw about `w` z) when it was unknown, keeping roll and pitch, and
    /// gives it `sigma`; its correlations are dropped (a reset, not an update).
    pub fn reset_yaw(&mut self, yaw: f64, sigma: f64) {
        self.flush_block();
        let (roll, pitch, _) = self.q.to_euler();
        self.q = Quat::from_euler(roll, pitch, yaw);
        let r = linalg::rot(self.q);
        let up_b = [r[2][0], r[2][1], r[2][2]];
        let tilt = self.cov[ITH][ITH].min(self.cov[ITH + 1][ITH + 1]);
        for k in 0..3 {
            for j in 0..N {
                self.cov[ITH + k][j] = 0.0;
                self.cov[j][ITH + k] = 0.0;
            }
        }
        for i in 0..3 {
            for j in 0..3 {
                self.cov[ITH + i][ITH + j] = (sigma * sigma - tilt) * up_b[i] * up_b[j] + if i == j { tilt } else { 0.0 };
            }
        }
        self.block.r0 = r;
        self.note_reset(&[ITH, ITH + 1, ITH + 2]);
    }

    /// Position, velocity and orientation 3x3 covariance blocks (orientation local).
    pub fn pose_cov6(&self) -> [f64; 36] {
        let mut c = [0.0; 36];
        let idx = [IP, IP + 1, IP + 2, ITH, ITH + 1, ITH + 2];
        for (i, &a) in idx.iter().enumerate() {
            for (j, &b) in idx.iter().enumerate() {
                c[i * 6 + j] = self.cov[a][b];
            }
        }
        c
    }
}

/// `Rᵀ v`.
fn mt3(r: &M3, v: Vec3) -> Vec3 {
    Vec3::new(
        r[0][0] * v.x + r[1][0] * v.y + r[2][0] * v.z,
        r[0][1] * v.x + r[1][1] * v.y + r[2][1] * v.z,
        r[0][2] * v.x + r[1][2] * v.y + r[2][2] * v.z,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.80665;

    fn filter(q: Quat, v: Vec3) -> Eif {
        let init = InitState {
            t_ns: 0,
            position: Vec3::ZERO,
            velocity: v,
            orientation: q,
            position_sigma: 0.01,
            velocity_sigma: 0.01,
            tilt_sigma: 0.001,
            yaw_sigma: 0.001,
        };
        Eif::new(EifParams::default(), init, G, Vec3::ZERO)
    }

    /// Specific force and rate an ideal IMU reads on a trajectory with world acceleration
    /// `a_w` and body rate `w_b`.
    fn imu(f: &Eif, a_w: Vec3) -> Vec3 {
        f.q.conj().rotate(a_w + Vec3::new(0.0, 0.0, G))
    }

    #[test]
    fn at_rest_the_prediction_stays_put_and_its_uncertainty_grows() {
        let q = Quat::from_euler(0.1, -0.05, 1.0);
        let mut f = filter(q, Vec3::ZERO);
        let p0 = f.cov[IP][IP];
        let acc = imu(&f, Vec3::ZERO);
        for k in 1..=4000 {
            f.propagate(k * 2_500_000, Vec3::ZERO, acc);
        }
        assert!(f.p.norm() < 1e-9, "{:?}", f.p);
        assert!(f.v.norm() < 1e-9);
        assert!((f.q.dot(q)).abs() > 1.0 - 1e-12);
        f.flush_block();
        assert!(f.cov[IP][IP] > p0);
        // Velocity variance grows by at least the accelerometer noise over 10 s, and tilt
        // error feeds position (no measurement).
        assert!(f.cov[IV][IV] > 0.01f64.powi(2) + 10.0 * f.params.accel_noise.powi(2));
    }

    #[test]
    fn a_straight_line_at_constant_speed_and_a_ramp_of_acceleration_integrate_exactly() {
        let mut f = filter(Quat::IDENTITY, Vec3::new(1.0, 0.0, 0.0));
        let acc = imu(&f, Vec3::ZERO);
        for k in 1..=400 {
            f.propagate(k * 2_500_000, Vec3::ZERO, acc);
        }
        assert!((f.p - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-9, "{:?}", f.p);
        // Ramp: constant acceleration 0.5 m/s² along north-east-up from rest.
        let mut f = filter(Quat::from_euler(0.0, 0.0, 0.7), Vec3::ZERO);
        let a = Vec3::new(0.3, 0.4, 0.1);
        let acc = imu(&f, a);
        for k in 1..=800 {
            f.propagate(k * 2_500_000, Vec3::ZERO, acc);
        }
        let t = 2.0;
        assert!((f.p - a.scale(0.5 * t * t)).norm() < 1e-9, "{:?}", f.p);
        assert!((f.v - a.scale(t)).norm() < 1e-9);
    }

    #[test]
    fn a_circle_at_constant_rate_closes_on_itself() {
        // Speed 1 m/s, yaw rate 0.5 rad/s: radius 2 m, period 4 pi s. Body x forward, the
        // centripetal acceleration points to body +y.
        let (speed, rate) = (1.0, 0.5);
        let mut f = filter(Quat::IDENTITY, Vec3::new(speed, 0.0, 0.0));
        let gyro = Vec3::new(0.0, 0.0, rate);
        let steps = 40_000;
        let period = 4.0 * std::f64::consts::PI;
        let dt_ns = (period / steps as f64 * 1e9) as i64;
        let mut t = 0;
        for _ in 0..steps {
            // Specific force held over a step: the mean over it of the centripetal force in
            // the body frame (first order in the step's rotation).
            let acc = Vec3::new(0.0, speed * rate, G);
            let half = Quat::from_rotation_vector(gyro.scale(dt_ns as f64 * 0.5e-9));
            t += dt_ns;
            f.propagate(t, gyro, half.rotate(acc));
        }
        let err = f.p.norm();
        assert!(err < 2e-3, "circle did not close: {:?} after {} s", f.p, t as f64 * 1e-9);
        assert!((f.q.to_euler().2).abs() < 1e-3);
    }

    #[test]
    fn a_gnss_fix_pulls_the_position_by_the_information_weights() {
        // Prior 1 cm per axis, fix 2 cm per axis without lever arm: posterior = prior +
        // 0.2 of the residual... with the white share 0.25 of the fix variance plus the
        // correlated share in the bias state, the total weight is the receiver's variance.
        let mut f = filter(Quat::IDENTITY, Vec3::ZERO);
        let cov = linalg::scale3(&linalg::I3, 0.02f64.powi(2));
        f.set_gnss_regime(GnssRegime::Fixed, &cov);
        let m = f.gnss_position(Vec3::new(0.05, 0.0, 0.0), &cov, Vec3::ZERO);
        assert_eq!(f.update(&[m]), vec![Update::Applied]);
        let (pp, pf) = (0.01f64.powi(2), 0.02f64.powi(2));
        let expect = 0.05 * pp / (pp + pf);
        assert!((f.p.x - expect).abs() < 1e-4, "{} vs {expect}", f.p.x);
        assert!((f.cov[IP][IP] - pp * pf / (pp + pf)).abs() < 1e-7);
    }

    #[test]
    fn the_lever_arm_turns_with_the_box() {
        // Antenna 1 m forward; box turned 90 deg left: the antenna is 1 m north of the box.
        let mut f = filter(Quat::from_euler(0.0, 0.0, std::f64::consts::FRAC_PI_2), Vec3::ZERO);
        let cov = linalg::scale3(&linalg::I3, 1e-6);
        f.set_gnss_regime(GnssRegime::Fixed, &cov);
        let m = f.gnss_position(Vec3::new(0.0, 1.0, 0.0), &cov, Vec3::new(1.0, 0.0, 0.0));
        assert!(m.residual.norm() < 1e-12, "{:?}", m.residual);
        // Velocity of the antenna while turning at 1 rad/s: 1 m/s to the west.
        f.omega = Vec3::new(0.0, 0.0, 1.0);
        let m = f.gnss_velocity(Vec3::new(-1.0, 0.0, 0.0), &cov, Vec3::new(1.0, 0.0, 0.0));
        assert!(m.residual.norm() < 1e-12, "{:?}", m.residual);
    }

    #[test]
    fn an_orientation_measurement_rotates_the_estimate_multiplicatively() {
        let q0 = Quat::from_euler(0.0, 0.0, 0.3);
        let mut f = filter(q0, Vec3::ZERO);
        f.cov[ITH + 2][ITH + 2] = 0.1;
        let target = Quat::from_euler(0.0, 0.0, 0.35);
        let m = f.orientation(target, &linalg::scale3(&linalg::I3, 0.1));
        assert_eq!(f.update(&[m]), vec![Update::Applied]);
        let yaw = f.q.to_euler().2;
        assert!((yaw - 0.325).abs() < 1e-3, "{yaw}");
        assert!((f.q.norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_t265_displacement_of_a_straight_drive_estimates_velocity_and_scale() {
        // The box drives east at 1 m/s (known to the filter only roughly); the T265, mounted
        // turned 90 deg, reports its displacement in its own frame with a 2 % scale error.
        let mount_q = Quat::from_euler(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let mount_t = Vec3::new(0.1, 0.0, 0.2);
        let mut f = filter(Quat::IDENTITY, Vec3::new(1.05, 0.0, 0.0));
        f.cov[IV][IV] = 0.1;
        let acc = imu(&f, Vec3::ZERO);
        let mut t = 0;
        f.set_anchor();
        for _ in 0..50 {
            for _ in 0..80 {
                t += 2_500_000;
                f.propagate(t, Vec3::ZERO, acc);
            }
            // True displacement over 0.2 s: 0.2 m east = body x; in the T265 frame -y.
            let dp_t = mount_q.conj().rotate(Vec3::new(0.2, 0.0, 0.0)).scale(1.02);
            let up_t = mount_q.conj().rotate(Vec3::new(0.0, 0.0, 1.0));
            let m = f.t265_displacement(dp_t, up_t, mount_t, mount_q, 0.005).unwrap();
            f.update(&[m]);
            f.set_anchor();
        }
        // Scale and speed trade off (the filter's velocity is not otherwise known) but their
        // product is the measured 1.02 x 1 m/s.
        assert!((f.v.x * f.t265_scale - 1.02).abs() < 0.01, "v {} s {}", f.v.x, f.t265_scale);
        assert!(f.v.y.abs() < 0.01 && f.v.z.abs() < 0.01);
    }

    #[test]
    fn a_new_gnss_regime_resets_its_correlated_error() {
        let mut f = filter(Quat::IDENTITY, Vec3::ZERO);
        let fixed = linalg::scale3(&linalg::I3, 0.02f64.powi(2));
        let none = linalg::scale3(&linalg::I3, 1.3f64.powi(2));
        f.set_gnss_regime(GnssRegime::Fixed, &fixed);
        f.set_gnss_regime(GnssRegime::Standalone, &none);
        assert!((f.cov[IGB][IGB] - 0.75 * 1.69).abs() < 1e-9);
        // A 1 m offset fix in the standalone regime moves the position much less than 1 m:
        // most of it is explained by the receiver's own error.
        let m = f.gnss_position(Vec3::new(1.0, 0.0, 0.0), &none, Vec3::ZERO);
        f.update(&[m]);
        assert!(f.p.x < 0.01, "{}", f.p.x);
    }
}
