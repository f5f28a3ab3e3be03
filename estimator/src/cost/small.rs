//! Plain-loop linear algebra on small row-major matrices stored in slices (n ≤ ~20).
//!
//! For the per-step work of the structured evaluators these beat general dense calls (no
//! allocation, no dispatch). Matrices are row-major: `a[i*n + j]`.

/// In-place Cholesky factorisation of the symmetric n×n matrix `a` (only the lower triangle is
/// read). On success the lower triangle holds L with A = L Lᵀ and the strict upper triangle is
/// zeroed. Returns `false` if `a` is not (numerically) positive definite.
#[inline]
pub fn cholesky(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if !(d > 0.0) || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
        for i in 0..j {
            a[i * n + j] = 0.0;
        }
    }
    true
}

/// log det A from its Cholesky factor L: 2 Σ log L_ii.
#[inline]
pub fn chol_logdet(l: &[f64], n: usize) -> f64 {
    let mut s = 0.0;
    for i in 0..n {
        s += l[i * n + i].ln();
    }
    2.0 * s
}

/// Solve L y = b in place (forward substitution).
#[inline]
pub fn forward(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Solve Lᵀ x = y in place (back substitution).
#[inline]
pub fn backward(l: &[f64], n: usize, b: &mut [f64]) {
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Solve A x = b in place given the Cholesky factor L of A.
#[inline]
pub fn chol_solve(l: &[f64], n: usize, b: &mut [f64]) {
    forward(l, n, b);
    backward(l, n, b);
}

/// A⁻¹ (full, symmetric) from the Cholesky factor L of A, written to `out` (n×n).
/// `col` is scratch of length n.
#[inline]
pub fn chol_inverse(l: &[f64], n: usize, out: &mut [f64], col: &mut [f64]) {
    for j in 0..n {
        col[..n].fill(0.0);
        col[j] = 1.0;
        chol_solve(l, n, &mut col[..n]);
        for i in 0..n {
            out[i * n + j] = col[i];
        }
    }
    // Exact symmetry.
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (out[i * n + j] + out[j * n + i]);
            out[i * n + j] = v;
            out[j * n + i] = v;
        }
    }
}

/// C = A B with A r×m, B m×c (all row-major).
#[inline]
pub fn matmul(a: &[f64], b: &[f64], r: usize, m: usize, c: usize, out: &mut [f64]) {
    for i in 0..r {
        for j in 0..c {
            let mut s = 0.0;
            for k in 0..m {
                s += a[i * m + k] * b[k * c + j];
            }
            out[i * c + j] = s;
        }
    }
}

/// C = A Bᵀ with A r×m, B c×m.
#[inline]
pub fn matmul_nt(a: &[f64], b: &[f64], r: usize, m: usize, c: usize, out: &mut [f64]) {
    for i in 0..r {
        for j in 0..c {
            let mut s = 0.0;
            for k in 0..m {
                s += a[i * m + k] * b[j * m + k];
            }
            out[i * c + j] = s;
        }
    }
}

/// Symmetrise an n×n matrix in place: A ← ½(A + Aᵀ).
#[inline]
pub fn symmetrize(a: &mut [f64], n: usize) {
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (a[i * n + j] + a[j * n + i]);
            a[i * n + j] = v;
            a[j * n + i] = v;
        }
    }
}

/// Copy a faer matrix into a row-major vector.
pub fn to_row_major(m: &faer::Mat<f64>) -> Vec<f64> {
    let (r, c) = (m.nrows(), m.ncols());
    let mut v = Vec::with_capacity(r * c);
    for i in 0..r {
        for j in 0..c {
            v.push(m[(i, j)]);
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solve_inverse() {
        let a = [4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0];
        let mut l = a;
        assert!(cholesky(&mut l, 3));
        let mut llt = [0.0; 9];
        matmul_nt(&l, &l, 3, 3, 3, &mut llt);
        for i in 0..9 {
            assert!((llt[i] - a[i]).abs() < 1e-14);
        }
        let mut inv = [0.0; 9];
        let mut col = [0.0; 3];
        chol_inverse(&l, 3, &mut inv, &mut col);
        let mut id = [0.0; 9];
        matmul(&a, &inv, 3, 3, 3, &mut id);
        for i in 0..3 {
            for j in 0..3 {
                assert!((id[i * 3 + j] - if i == j { 1.0 } else { 0.0 }).abs() < 1e-14);
            }
        }
        // det = 4(6 - 0.04) - 1(2 - 0.1) + 0.5(0.2 - 1.5)
        let det: f64 = 4.0 * (6.0 - 0.04) - (2.0 - 0.1) + 0.5 * (0.2 - 1.5);
        assert!((chol_logdet(&l, 3) - det.ln()).abs() < 1e-13);
        let mut not_pd = [1.0, 2.0, 2.0, 1.0];
        assert!(!cholesky(&mut not_pd, 2));
    }
}
