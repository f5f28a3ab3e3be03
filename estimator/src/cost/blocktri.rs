//! Symmetric block-tridiagonal matrices with an optional dense border, their Cholesky
//! factorisation, solves, log-determinants and selected inversion (diagonal blocks of the
//! inverse) in O(n_T·n_b³).
//!
//! Layout of
//!
//! ```text
//!     H = [ T   E ]     T block-tridiagonal, n_T blocks of n_b × n_b,
//!         [ Eᵀ  D ]     E n_T·n_b × n_e (the bias border), D n_e × n_e,
//! ```
//!
//! all blocks row-major: `diag[k]` = T_kk, `sub[k]` = T_{k+1,k}, `border[k]` = E_k (n_b × n_e).
//! With a border, H is factorised through the Schur complement D − Eᵀ T⁻¹ E.

use super::small::{backward, cholesky, chol_inverse, chol_logdet, forward};

/// A symmetric block-tridiagonal matrix with an optional dense border (see the module doc).
#[derive(Clone, Debug, PartialEq)]
pub struct BlockHessian {
    /// Number of diagonal blocks n_T.
    pub n_t: usize,
    /// Block size n_b.
    pub nb: usize,
    /// Border width n_e (0 without a border).
    pub ne: usize,
    /// T_kk, n_T·n_b² entries.
    pub diag: Vec<f64>,
    /// T_{k+1,k}, (n_T − 1)·n_b² entries.
    pub sub: Vec<f64>,
    /// E_k, n_T·n_b·n_e entries.
    pub border: Vec<f64>,
    /// D, n_e² entries.
    pub corner: Vec<f64>,
}

/// The Cholesky factorisation of H + λI (see [`BlockHessian::factor`]).
#[derive(Clone, Debug)]
pub struct BlockFactor {
    n_t: usize,
    nb: usize,
    ne: usize,
    /// L_kk (lower), n_T·n_b².
    ld: Vec<f64>,
    /// L_{k+1,k}, (n_T−1)·n_b².
    ls: Vec<f64>,
    /// X = (T+λI)⁻¹ E, n_T·n_b × n_e row-major.
    x: Vec<f64>,
    /// Cholesky factor of the Schur complement S = D + λI − Eᵀ X.
    schur: Vec<f64>,
}

impl BlockHessian {
    /// A zero matrix of the given shape.
    pub fn zeros(n_t: usize, nb: usize, ne: usize) -> BlockHessian {
        BlockHessian {
            n_t,
            nb,
            ne,
            diag: vec![0.0; n_t * nb * nb],
            sub: vec![0.0; n_t.saturating_sub(1) * nb * nb],
            border: vec![0.0; n_t * nb * ne],
            corner: vec![0.0; ne * ne],
        }
    }

    /// Total dimension n_T·n_b + n_e.
    pub fn dim(&self) -> usize {
        self.n_t * self.nb + self.ne
    }

    /// out = H x.
    pub fn matvec(&self, x: &[f64], out: &mut [f64]) {
        let (nb, ne, n_t) = (self.nb, self.ne, self.n_t);
        let b2 = nb * nb;
        let nth = n_t * nb;
        out.fill(0.0);
        for k in 0..n_t {
            let d = &self.diag[k * b2..(k + 1) * b2];
            for i in 0..nb {
                let mut s = 0.0;
                for j in 0..nb {
                    s += d[i * nb + j] * x[k * nb + j];
                }
                out[k * nb + i] += s;
            }
            if k + 1 < n_t {
                let l = &self.sub[k * b2..(k + 1) * b2];
                for i in 0..nb {
                    for j in 0..nb {
                        // T_{k+1,k}[i,j]: row k+1 gets L x_k, row k gets Lᵀ x_{k+1}.
                        out[(k + 1) * nb + i] += l[i * nb + j] * x[k * nb + j];
                        out[k * nb + j] += l[i * nb + j] * x[(k + 1) * nb + i];
                    }
                }
            }
            if ne > 0 {
                let e = &self.border[k * nb * ne..(k + 1) * nb * ne];
                for i in 0..nb {
                    for c in 0..ne {
                        out[k * nb + i] += e[i * ne + c] * x[nth + c];
                        out[nth + c] += e[i * ne + c] * x[k * nb + i];
                    }
                }
            }
        }
        for r in 0..ne {
            for c in 0..ne {
                out[nth + r] += self.corner[r * ne + c] * x[nth + c];
            }
        }
    }

    /// The dense matrix (for tests and small problems), row-major dim × dim.
    pub fn to_dense(&self) -> Vec<f64> {
        let n = self.dim();
        let mut m = vec![0.0; n * n];
        let mut e = vec![0.0; n];
        let mut col = vec![0.0; n];
        for j in 0..n {
            e.fill(0.0);
            e[j] = 1.0;
            self.matvec(&e, &mut col);
            for i in 0..n {
                m[i * n + j] = col[i];
            }
        }
        m
    }

    /// Cholesky factorisation of H + λI; `None` when it is not positive definite.
    pub fn factor(&self, lambda: f64) -> Option<BlockFactor> {
        self.factor_damped(lambda, None)
    }

    /// Cholesky factorisation of H + λD, D = diag(`scale`) (one entry per unknown, in the
    /// order of [`BlockHessian::matvec`]; `None` = I): Marquardt's scaled damping. `None`
    /// when it is not positive definite.
    pub fn factor_damped(&self, lambda: f64, scale: Option<&[f64]>) -> Option<BlockFactor> {
        let (nb, ne, n_t) = (self.nb, self.ne, self.n_t);
        let b2 = nb * nb;
        let nth = n_t * nb;
        let d = |i: usize| scale.map_or(1.0, |s| s[i]);
        let mut ld = self.diag.clone();
        let mut ls = self.sub.clone();
        for k in 0..n_t {
            for i in 0..nb {
                ld[k * b2 + i * nb + i] += lambda * d(k * nb + i);
            }
        }
        for k in 0..n_t {
            if k > 0 {
                // T'_kk = T_kk − B_{k−1} B_{k−1}ᵀ.
                let (prev, cur) = (&ls[(k - 1) * b2..k * b2], k * b2);
                for i in 0..nb {
                    for j in 0..=i {
                        let mut s = 0.0;
                        for l in 0..nb {
                            s += prev[i * nb + l] * prev[j * nb + l];
                        }
                        ld[cur + i * nb + j] -= s;
                    }
                }
            }
            if !cholesky(&mut ld[k * b2..(k + 1) * b2], nb) {
                return None;
            }
            if k + 1 < n_t {
                // B_k = T_{k+1,k} D_k⁻ᵀ: each row r solves D_k bᵣᵀ = T_{k+1,k}[r,:]ᵀ.
                let d = &ld[k * b2..(k + 1) * b2];
                let s = &mut ls[k * b2..(k + 1) * b2];
                for r in 0..nb {
                    forward(d, nb, &mut s[r * nb..(r + 1) * nb]);
                }
            }
        }
        let mut f = BlockFactor { n_t, nb, ne, ld, ls, x: Vec::new(), schur: Vec::new() };
        if ne > 0 {
            // X = T⁻¹ E column by column; S = D + λI − Eᵀ X.
            let mut x = vec![0.0; nth * ne];
            let mut col = vec![0.0; nth];
            for c in 0..ne {
                for r in 0..nth {
                    col[r] = self.border[r * ne + c];
                }
                f.solve_t(&mut col);
                for r in 0..nth {
                    x[r * ne + c] = col[r];
                }
            }
            let mut s = self.corner.clone();
            for i in 0..ne {
                s[i * ne + i] += lambda * d(nth + i);
            }
            for i in 0..ne {
                for j in 0..ne {
                    let mut acc = 0.0;
                    for r in 0..nth {
                        acc += self.border[r * ne + i] * x[r * ne + j];
                    }
                    s[i * ne + j] -= acc;
                }
            }
            super::small::symmetrize(&mut s, ne);
            if !cholesky(&mut s, ne) {
                return None;
            }
            f.x = x;
            f.schur = s;
        }
        Some(f)
    }
}

impl BlockFactor {
    /// Solve (T + λI) v = rhs in place (the block-tridiagonal part only).
    fn solve_t(&self, v: &mut [f64]) {
        let (nb, n_t) = (self.nb, self.n_t);
        let b2 = nb * nb;
        for k in 0..n_t {
            if k > 0 {
                let b = &self.ls[(k - 1) * b2..k * b2];
                for i in 0..nb {
                    let mut s = 0.0;
                    for j in 0..nb {
                        s += b[i * nb + j] * v[(k - 1) * nb + j];
                    }
                    v[k * nb + i] -= s;
                }
            }
            forward(&self.ld[k * b2..(k + 1) * b2], nb, &mut v[k * nb..(k + 1) * nb]);
        }
        for k in (0..n_t).rev() {
            if k + 1 < n_t {
                let b = &self.ls[k * b2..(k + 1) * b2];
                for j in 0..nb {
                    let mut s = 0.0;
                    for i in 0..nb {
                        s += b[i * nb + j] * v[(k + 1) * nb + i];
                    }
                    v[k * nb + j] -= s;
                }
            }
            backward(&self.ld[k * b2..(k + 1) * b2], nb, &mut v[k * nb..(k + 1) * nb]);
        }
    }

    /// Solve (H + λI) v = rhs in place (full bordered system).
    pub fn solve(&self, v: &mut [f64]) {
        let (nb, ne, n_t) = (self.nb, self.ne, self.n_t);
        let nth = n_t * nb;
        if ne == 0 {
            self.solve_t(v);
            return;
        }
        // T p_θ + E p_b = r_θ, Eᵀ p_θ + D p_b = r_b  ⇒  (D − Eᵀ X) p_b = r_b − Xᵀ r_θ,
        // p_θ = T⁻¹ r_θ − X p_b (X = T⁻¹ E, so Eᵀ T⁻¹ r_θ = Xᵀ r_θ).
        let (vt, vb) = v.split_at_mut(nth);
        for c in 0..ne {
            let mut s = 0.0;
            for r in 0..nth {
                s += self.x[r * ne + c] * vt[r];
            }
            vb[c] -= s;
        }
        self.solve_t(vt);
        forward(&self.schur, ne, vb);
        backward(&self.schur, ne, vb);
        // p_θ = u − X p_b.
        for r in 0..nth {
            let mut s = 0.0;
            for c in 0..ne {
                s += self.x[r * ne + c] * vb[c];
            }
            vt[r] -= s;
        }
    }

    /// log det (H + λI).
    pub fn logdet(&self) -> f64 {
        let (nb, b2) = (self.nb, self.nb * self.nb);
        let mut s = 0.0;
        for k in 0..self.n_t {
            s += chol_logdet(&self.ld[k * b2..(k + 1) * b2], nb);
        }
        if self.ne > 0 {
            s += chol_logdet(&self.schur, self.ne);
        }
        s
    }

    /// Selected inverse of H + λI: the diagonal θ-blocks (n_T·n_b², row-major blocks), the
    /// θ_k–border cross blocks (n_T·n_b·n_e) and the border block (n_e²) of the inverse,
    /// by the backward (RTS-like) recursion Σ_kk = (D_k D_kᵀ)⁻¹ + M_kᵀ Σ_{k+1,k+1} M_k,
    /// M_k = B_k D_k⁻¹, then the border correction X S⁻¹ Xᵀ.
    pub fn marginal_blocks(&self) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (nb, ne, n_t) = (self.nb, self.ne, self.n_t);
        let b2 = nb * nb;
        let mut sig = vec![0.0; n_t * b2];
        let mut col = vec![0.0; nb.max(ne)];
        let mut m = vec![0.0; b2];
        let mut tmp = vec![0.0; b2];
        for k in (0..n_t).rev() {
            let d = &self.ld[k * b2..(k + 1) * b2];
            let (head, tail) = sig.split_at_mut((k + 1) * b2);
            let cur = &mut head[k * b2..];
            chol_inverse(d, nb, cur, &mut col);
            if k + 1 < n_t {
                let next = &tail[..b2];
                // M = B_k D_k⁻¹: row r solves D_kᵀ mᵣᵀ = bᵣᵀ.
                m.copy_from_slice(&self.ls[k * b2..(k + 1) * b2]);
                for r in 0..nb {
                    backward(d, nb, &mut m[r * nb..(r + 1) * nb]);
                }
                // cur += Mᵀ next M.
                super::small::matmul(next, &m, nb, nb, nb, &mut tmp);
                for i in 0..nb {
                    for j in 0..nb {
                        let mut s = 0.0;
                        for l in 0..nb {
                            s += m[l * nb + i] * tmp[l * nb + j];
                        }
                        cur[i * nb + j] += s;
                    }
                }
                super::small::symmetrize(cur, nb);
            }
        }
        if ne == 0 {
            return (sig, Vec::new(), Vec::new());
        }
        // Border: H⁻¹_bb = S⁻¹, H⁻¹_θb = −X S⁻¹, H⁻¹_θθ = T⁻¹ + X S⁻¹ Xᵀ.
        let mut sinv = vec![0.0; ne * ne];
        chol_inverse(&self.schur, ne, &mut sinv, &mut col);
        let nth = n_t * nb;
        let mut cross = vec![0.0; nth * ne];
        for r in 0..nth {
            for c in 0..ne {
                let mut s = 0.0;
                for l in 0..ne {
                    s += self.x[r * ne + l] * sinv[l * ne + c];
                }
                cross[r * ne + c] = -s;
            }
        }
        for k in 0..n_t {
            for i in 0..nb {
                for j in 0..nb {
                    let (ri, rj) = (k * nb + i, k * nb + j);
                    let mut s = 0.0;
                    for l in 0..ne {
                        s -= cross[ri * ne + l] * self.x[rj * ne + l];
                    }
                    sig[k * b2 + i * nb + j] += s;
                }
            }
        }
        (sig, cross, sinv)
    }
}
