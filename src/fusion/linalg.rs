//! The few dense-matrix operations the filter needs, on its fixed 20-dimensional error state:
//! symmetric positive-definite factorisation (Cholesky), inverse and solve, and 3x3 helpers.
//! Written out here rather than pulling a linear-algebra crate for one fixed size.

// Index loops are the clearest way to write small dense linear algebra.
#![allow(clippy::needless_range_loop)]

use crate::geom::{Quat, Vec3};

/// Dimension of the filter's error state (see `eif.rs` for the layout).
pub const N: usize = 20;

pub type Mat = [[f64; N]; N];
pub type Vecn = [f64; N];
pub type M3 = [[f64; 3]; 3];

pub const ZERO: Mat = [[0.0; N]; N];

pub fn identity() -> Mat {
    let mut m = ZERO;
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

/// Lower-triangular Cholesky factor of a symmetric positive-definite matrix, or `None` when
/// it is not positive definite (to working precision).
pub fn cholesky(a: &Mat) -> Option<Mat> {
    let mut l = ZERO;
    for j in 0..N {
        let mut d = a[j][j];
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if !d.is_finite() || d <= 0.0 {
            return None;
        }
        let d = d.sqrt();
        l[j][j] = d;
        let inv = 1.0 / d;
        for i in j + 1..N {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            l[i][j] = s * inv;
        }
    }
    Some(l)
}

/// Solves `L L^T x = b` for a Cholesky factor `L`.
pub fn chol_solve(l: &Mat, b: &Vecn) -> Vecn {
    let mut y = [0.0; N];
    for i in 0..N {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; N];
    for i in (0..N).rev() {
        let mut s = y[i];
        for k in i + 1..N {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    x
}

/// Inverse of `L L^T` from its Cholesky factor: `(L^-1)^T L^-1`, symmetric by construction.
pub fn chol_inverse(l: &Mat) -> Mat {
    // W = L^-1 (lower triangular), by forward substitution column by column.
    let mut w = ZERO;
    for j in 0..N {
        w[j][j] = 1.0 / l[j][j];
        for i in j + 1..N {
            let mut s = 0.0;
            for k in j..i {
                s -= l[i][k] * w[k][j];
            }
            w[i][j] = s / l[i][i];
        }
    }
    let mut inv = ZERO;
    for i in 0..N {
        for j in 0..=i {
            let mut s = 0.0;
            for k in i..N {
                s += w[k][i] * w[k][j];
            }
            inv[i][j] = s;
            inv[j][i] = s;
        }
    }
    inv
}

pub fn symmetrize(a: &mut Mat) {
    for i in 0..N {
        for j in 0..i {
            let m = 0.5 * (a[i][j] + a[j][i]);
            a[i][j] = m;
            a[j][i] = m;
        }
    }
}

// --- 3x3 ---------------------------------------------------------------------------------

pub const I3: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
pub const Z3: M3 = [[0.0; 3]; 3];

pub fn skew(v: Vec3) -> M3 {
    [[0.0, -v.z, v.y], [v.z, 0.0, -v.x], [-v.y, v.x, 0.0]]
}

pub fn rot(q: Quat) -> M3 {
    q.to_matrix()
}

pub fn mul3(a: &M3, b: &M3) -> M3 {
    let mut c = Z3;
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}

pub fn transpose3(a: &M3) -> M3 {
    let mut t = Z3;
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = a[j][i];
        }
    }
    t
}

pub fn add3(a: &M3, b: &M3) -> M3 {
    let mut c = *a;
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] += b[i][j];
        }
    }
    c
}

pub fn scale3(a: &M3, s: f64) -> M3 {
    let mut c = *a;
    for row in c.iter_mut() {
        for x in row.iter_mut() {
            *x *= s;
        }
    }
    c
}

pub fn mv3(a: &M3, v: Vec3) -> Vec3 {
    Vec3::new(
        a[0][0] * v.x + a[0][1] * v.y + a[0][2] * v.z,
        a[1][0] * v.x + a[1][1] * v.y + a[1][2] * v.z,
        a[2][0] * v.x + a[2][1] * v.y + a[2][2] * v.z,
    )
}

/// Inverse of a symmetric positive-definite 3x3 (a covariance), `None` if singular.
pub fn inv3(a: &M3) -> Option<M3> {
    let c00 = a[1][1] * a[2][2] - a[1][2] * a[2][1];
    let c01 = a[1][2] * a[2][0] - a[1][0] * a[2][2];
    let c02 = a[1][0] * a[2][1] - a[1][1] * a[2][0];
    let det = a[0][0] * c00 + a[0][1] * c01 + a[0][2] * c02;
    if !det.is_finite() || det.abs() <= 1e-300 {
        return None;
    }
    let d = 1.0 / det;
    Some([
        [c00 * d, (a[0][2] * a[2][1] - a[0][1] * a[2][2]) * d, (a[0][1] * a[1][2] - a[0][2] * a[1][1]) * d],
        [c01 * d, (a[0][0] * a[2][2] - a[0][2] * a[2][0]) * d, (a[0][2] * a[1][0] - a[0][0] * a[1][2]) * d],
        [c02 * d, (a[0][1] * a[2][0] - a[0][0] * a[2][1]) * d, (a[0][0] * a[1][1] - a[0][1] * a[1][0]) * d],
    ])
}

/// A row-major 9-element covariance as a 3x3 matrix.
pub fn m3_from_row_major(c: &[f64]) -> M3 {
    [[c[0], c[1], c[2]], [c[3], c[4], c[5]], [c[6], c[7], c[8]]]
}

/// The 3x3 block of `a` at rows `r..r+3`, columns `c..c+3`.
pub fn block3(a: &Mat, r: usize, c: usize) -> M3 {
    let mut b = Z3;
    for i in 0..3 {
        for j in 0..3 {
            b[i][j] = a[r + i][c + j];
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd() -> Mat {
        // A = B B^T + I with a deterministic B.
        let mut b = ZERO;
        for (i, row) in b.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = ((i * 7 + j * 3) % 11) as f64 / 11.0 - 0.4;
            }
        }
        let mut a = identity();
        for i in 0..N {
            for j in 0..N {
                for k in 0..N {
                    a[i][j] += b[i][k] * b[j][k];
                }
            }
        }
        a
    }

    #[test]
    fn cholesky_inverse_and_solve_agree_with_the_matrix() {
        let a = spd();
        let l = cholesky(&a).unwrap();
        let inv = chol_inverse(&l);
        for i in 0..N {
            for j in 0..N {
                let s: f64 = (0..N).map(|k| a[i][k] * inv[k][j]).sum();
                assert!((s - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9, "A A^-1 [{i}][{j}] = {s}");
            }
        }
        let b: Vecn = std::array::from_fn(|i| i as f64 - 3.0);
        let x = chol_solve(&l, &b);
        for i in 0..N {
            let s: f64 = (0..N).map(|k| a[i][k] * x[k]).sum();
            assert!((s - b[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn cholesky_refuses_an_indefinite_matrix() {
        let mut a = identity();
        a[5][5] = -1.0;
        assert!(cholesky(&a).is_none());
        a[5][5] = f64::NAN;
        assert!(cholesky(&a).is_none());
    }

    #[test]
    fn inv3_inverts_and_skew_is_the_cross_product() {
        let a = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        let i = inv3(&a).unwrap();
        let p = mul3(&a, &i);
        for r in 0..3 {
            for c in 0..3 {
                assert!((p[r][c] - I3[r][c]).abs() < 1e-12);
            }
        }
        let (u, v) = (Vec3::new(1.0, -2.0, 0.5), Vec3::new(0.3, 0.7, -1.1));
        let w = mv3(&skew(u), v);
        assert!((w - u.cross(v)).norm() < 1e-15);
        assert!(inv3(&Z3).is_none());
    }
}
