//! Block-sparse normal equations `N x = b` of the global adjustment: `n`
//! unknowns of `D` parameters each (D = 3 for the paper's adjustment of
//! translations, 6 for the pose graph), one dense `D × D` block per pair of
//! unknowns that an observation links. The pattern is fixed when the system
//! is made, so the fill-reducing ordering (faer's AMD) and the symbolic
//! Cholesky factorisation are computed once; every solve after that only
//! refills the values and factorises them numerically.

use std::sync::Arc;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymmetricOrdering,
};
use faer::sparse::{Pair, SparseColMat, SparseColMatRef, SymbolicSparseColMat};
use faer::{Conj, Par, Side};
use nalgebra::{SMatrix, SVector};
use rustc_hash::FxHashMap;

/// Why the system could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error("the normal equations are not positive definite (an unknown no observation fixes)")]
    NotPositiveDefinite,
    #[error("the sparse solver failed: {0}")]
    Solver(String),
    #[error("the system would take {needed_mb:.0} MB, beyond the {limit_mb:.0} MB allowed")]
    TooLarge { needed_mb: f64, limit_mb: f64 },
}

/// A factorised system: solves `N x = r` for any right-hand side.
pub struct Factor<const D: usize> {
    symbolic: Arc<SymbolicCholesky<usize>>,
    l_values: Vec<f64>,
    n: usize,
}

impl<const D: usize> Factor<D> {
    fn solve_matrix(&self, x: &mut faer::Mat<f64>) {
        let llt = LltRef::new(&self.symbolic, &self.l_values);
        let mut buffer = MemBuffer::new(
            self.symbolic
                .solve_in_place_scratch::<f64>(x.ncols(), Par::Seq),
        );
        llt.solve_in_place_with_conj(Conj::No, x.as_mut(), Par::Seq, MemStack::new(&mut buffer));
    }

    /// `x` with `N x = rhs`.
    pub fn solve(&self, rhs: &[SVector<f64, D>]) -> Result<Vec<SVector<f64, D>>, SolveError> {
        let mut x = faer::Mat::<f64>::from_fn(self.n * D, 1, |i, _| rhs[i / D][i % D]);
        self.solve_matrix(&mut x);
        let solution: Vec<SVector<f64, D>> = (0..self.n)
            .map(|i| SVector::<f64, D>::from_fn(|r, _| x[(i * D + r, 0)]))
            .collect();
        if solution.iter().any(|v| v.iter().any(|x| !x.is_finite())) {
            return Err(SolveError::NotPositiveDefinite);
        }
        Ok(solution)
    }

    /// `X` with `N X = R` for the columns of `R`, given by blocks
    /// (`columns[c][i]` is block `i` of column `c`).
    pub fn solve_columns(
        &self,
        columns: &[Vec<SVector<f64, D>>],
    ) -> Result<Vec<Vec<SVector<f64, D>>>, SolveError> {
        let mut x =
            faer::Mat::<f64>::from_fn(self.n * D, columns.len(), |i, c| columns[c][i / D][i % D]);
        self.solve_matrix(&mut x);
        let out: Vec<Vec<SVector<f64, D>>> = (0..columns.len())
            .map(|c| {
                (0..self.n)
                    .map(|i| SVector::<f64, D>::from_fn(|r, _| x[(i * D + r, c)]))
                    .collect()
            })
            .collect();
        if out
            .iter()
            .flatten()
            .any(|v| v.iter().any(|x| !x.is_finite()))
        {
            return Err(SolveError::NotPositiveDefinite);
        }
        Ok(out)
    }
}

/// `N x = b` with `N` symmetric, block-sparse; only the lower triangle is stored.
pub struct BlockSystem<const D: usize> {
    n: usize,
    /// Off-diagonal block `(row, col)` with `row > col` → its slot.
    slot: FxHashMap<(usize, usize), usize>,
    pattern: SymbolicSparseColMat<usize>,
    cholesky: Arc<SymbolicCholesky<usize>>,
    /// Position in `values` of each entry, in the order the pattern was
    /// given: the lower triangles of the `n` diagonal blocks (`D(D+1)/2`
    /// each, column by column), then the off-diagonal blocks (`D²` each,
    /// row-major).
    position: Vec<u32>,
    /// Positions of the diagonal entries (damping goes there).
    diagonal: Vec<u32>,
    /// `N`'s values in the pattern's column-compressed order.
    values: Vec<f64>,
    rhs: Vec<f64>,
}

impl<const D: usize> BlockSystem<D> {
    const DIAG: usize = D * (D + 1) / 2;

    /// A system of `n` unknowns whose off-diagonal blocks are the `links`
    /// (pairs of distinct unknowns, in any order, repeats allowed).
    pub fn new(
        n: usize,
        links: impl IntoIterator<Item = (usize, usize)>,
    ) -> Result<Self, SolveError> {
        let mut slot = FxHashMap::default();
        let mut pairs = Vec::new();
        for (a, b) in links {
            if a == b {
                continue;
            }
            let key = (a.max(b), a.min(b));
            if let std::collections::hash_map::Entry::Vacant(v) = slot.entry(key) {
                v.insert(pairs.len());
                pairs.push(key);
            }
        }
        let mut idx = Vec::with_capacity(n * Self::DIAG + pairs.len() * D * D);
        for k in 0..n {
            for c in 0..D {
                for r in c..D {
                    idx.push(Pair {
                        row: k * D + r,
                        col: k * D + c,
                    });
                }
            }
        }
        for &(i, j) in &pairs {
            for r in 0..D {
                for c in 0..D {
                    idx.push(Pair {
                        row: i * D + r,
                        col: j * D + c,
                    });
                }
            }
        }
        let dim = n * D;
        let solver = |e: String| SolveError::Solver(e);
        let (pattern, argsort) = SymbolicSparseColMat::try_new_from_indices(dim, dim, &idx)
            .map_err(|e| solver(format!("{e:?}")))?;
        // Where each entry lands in the compressed order: fill the matrix
        // with the entries' own numbers (exact in f64) and read them back.
        let numbered: Vec<f64> = (0..idx.len()).map(|k| k as f64).collect();
        let placed =
            SparseColMat::<usize, f64>::new_from_argsort(pattern.clone(), &argsort, &numbered)
                .map_err(|e| solver(format!("{e:?}")))?;
        let mut position = vec![0u32; idx.len()];
        for (p, &k) in placed.val().iter().enumerate() {
            position[k as usize] = p as u32;
        }
        let diagonal = (0..n)
            .flat_map(|k| {
                (0..D).map(move |c| {
                    let offset: usize = (0..c).map(|cc| D - cc).sum();
                    k * Self::DIAG + offset
                })
            })
            .map(|e| position[e])
            .collect();
        let cholesky = factorize_symbolic_cholesky(
            pattern.as_ref(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams::default(),
        )
        .map_err(|e| solver(format!("{e:?}")))?;
        Ok(Self {
            n,
            slot,
            pattern,
            cholesky: Arc::new(cholesky),
            values: vec![0.0; idx.len()],
            position,
            diagonal,
            rhs: vec![0.0; dim],
        })
    }

    /// Unknowns.
    pub fn len(&self) -> usize {
        self.n
    }

    /// The memory the system holds and a factorisation of it takes: its
    /// values, pattern and slots, and the Cholesky factor's values (one
    /// factor lives at a time).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        (self.values.len() + self.rhs.len() + self.cholesky.len_val()) * size_of::<f64>()
            + (self.position.len() + self.diagonal.len()) * size_of::<u32>()
            + (self.pattern.col_ptr().len() + self.pattern.row_idx().len()) * size_of::<usize>()
            + self.slot.len() * size_of::<((usize, usize), usize)>()
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Sets `N` and `b` to zero.
    pub fn clear(&mut self) {
        self.values.iter_mut().for_each(|v| *v = 0.0);
        self.rhs.iter_mut().for_each(|v| *v = 0.0);
    }

    /// `N[i][i] += block` (the block is symmetric; its lower triangle is used).
    pub fn add_diagonal(&mut self, i: usize, block: &SMatrix<f64, D, D>) {
        let mut k = i * Self::DIAG;
        for c in 0..D {
            for r in c..D {
                self.values[self.position[k] as usize] += block[(r, c)];
                k += 1;
            }
        }
    }

    /// `N[i][j] += block` and, by symmetry, `N[j][i] += blockᵀ`. Panics when
    /// `(i, j)` was not among the links the system was made with: that is a
    /// bug in the caller, not a property of the data.
    pub fn add_off_diagonal(&mut self, i: usize, j: usize, block: &SMatrix<f64, D, D>) {
        let (row, col, transposed) = if i > j { (i, j, false) } else { (j, i, true) };
        let s = self.slot[&(row, col)];
        let base = self.n * Self::DIAG + s * D * D;
        for r in 0..D {
            for c in 0..D {
                let v = if transposed {
                    block[(c, r)]
                } else {
                    block[(r, c)]
                };
                self.values[self.position[base + r * D + c] as usize] += v;
            }
        }
    }

    /// `b[i] += v`.
    pub fn add_rhs(&mut self, i: usize, v: &SVector<f64, D>) {
        for r in 0..D {
            self.rhs[i * D + r] += v[r];
        }
    }

    /// Diagonal entry `r` of block `i`.
    pub fn diagonal(&self, i: usize, r: usize) -> f64 {
        self.values[self.diagonal[i * D + r] as usize]
    }

    /// The Cholesky factor of `N + λ·diag(N) + μ·I`: λ is Levenberg–
    /// Marquardt's damping scaled by the diagonal (Marquardt), μ a floor for
    /// unknowns the observations hardly fix. `N` itself is left as it was.
    pub fn factor(&self, lambda: f64, mu: f64) -> Result<Factor<D>, SolveError> {
        let mut values = self.values.clone();
        if lambda != 0.0 || mu != 0.0 {
            for &p in &self.diagonal {
                let v = &mut values[p as usize];
                *v += lambda * *v + mu;
            }
        }
        let matrix = SparseColMatRef::new(self.pattern.as_ref(), &values);
        let mut l_values = vec![0.0; self.cholesky.len_val()];
        let mut buffer = MemBuffer::new(
            self.cholesky
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
        );
        self.cholesky
            .factorize_numeric_llt::<f64>(
                &mut l_values,
                matrix,
                Side::Lower,
                LltRegularization::default(),
                Par::Seq,
                MemStack::new(&mut buffer),
                Default::default(),
            )
            .map_err(|_| SolveError::NotPositiveDefinite)?;
        Ok(Factor {
            symbolic: Arc::clone(&self.cholesky),
            l_values,
            n: self.n,
        })
    }

    /// `x` with `(N + λ·diag(N) + μ·I) x = b` (see [`Self::factor`]).
    pub fn solve_damped(&self, lambda: f64, mu: f64) -> Result<Vec<SVector<f64, D>>, SolveError> {
        self.factor(lambda, mu)?.solve(&self.rhs_blocks())
    }

    /// `b` by blocks.
    pub fn rhs_blocks(&self) -> Vec<SVector<f64, D>> {
        (0..self.n)
            .map(|i| SVector::<f64, D>::from_fn(|r, _| self.rhs[i * D + r]))
            .collect()
    }

    /// `x` with `N x = b`.
    pub fn solve(&self) -> Result<Vec<SVector<f64, D>>, SolveError> {
        self.solve_damped(0.0, 0.0)
    }

    /// `N x` for the current values (for tests and residual checks).
    pub fn multiply(&self, x: &[SVector<f64, D>]) -> Vec<SVector<f64, D>> {
        let mut out = vec![SVector::<f64, D>::zeros(); self.n];
        for i in 0..self.n {
            let mut k = i * Self::DIAG;
            for c in 0..D {
                for r in c..D {
                    let v = self.values[self.position[k] as usize];
                    out[i][r] += v * x[i][c];
                    if r != c {
                        out[i][c] += v * x[i][r];
                    }
                    k += 1;
                }
            }
        }
        for (&(i, j), &s) in &self.slot {
            let base = self.n * Self::DIAG + s * D * D;
            for r in 0..D {
                for c in 0..D {
                    let v = self.values[self.position[base + r * D + c] as usize];
                    out[i][r] += v * x[j][c];
                    out[j][c] += v * x[i][r];
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};

    #[test]
    fn block_system_solves_a_chain_with_a_loop_like_a_dense_solver() {
        // A ring of 6 unknowns (chain plus the link 5–0) and a prior on 0.
        let n = 6;
        let links: Vec<(usize, usize)> = (0..n).map(|i| (i, (i + 1) % n)).collect();
        let mut sys = BlockSystem::<3>::new(n, links.iter().copied()).unwrap();
        let mut dense = nalgebra::DMatrix::<f64>::zeros(3 * n, 3 * n);
        let mut b = nalgebra::DVector::<f64>::zeros(3 * n);
        let w =
            |k: usize| Matrix3::new(2.0, 0.3, 0.1, 0.3, 1.5, 0.2, 0.1, 0.2, 1.0) * (1.0 + k as f64);
        for (k, &(i, j)) in links.iter().enumerate() {
            let m = w(k);
            sys.add_diagonal(i, &m);
            sys.add_diagonal(j, &m);
            sys.add_off_diagonal(i, j, &(-m));
            for r in 0..3 {
                for c in 0..3 {
                    dense[(3 * i + r, 3 * i + c)] += m[(r, c)];
                    dense[(3 * j + r, 3 * j + c)] += m[(r, c)];
                    dense[(3 * i + r, 3 * j + c)] -= m[(r, c)];
                    dense[(3 * j + r, 3 * i + c)] -= m[(c, r)];
                }
            }
        }
        sys.add_diagonal(0, &Matrix3::identity());
        for r in 0..3 {
            dense[(r, r)] += 1.0;
        }
        for i in 0..n {
            let v = Vector3::new(i as f64, 1.0 - i as f64, 0.5);
            sys.add_rhs(i, &v);
            b.fixed_rows_mut::<3>(3 * i).copy_from(&v);
        }
        let x = sys.solve().unwrap();
        let expected = dense.clone().cholesky().unwrap().solve(&b);
        for i in 0..n {
            for r in 0..3 {
                assert!((x[i][r] - expected[3 * i + r]).abs() < 1e-9);
            }
        }
        let nx = sys.multiply(&x);
        for (i, v) in nx.iter().enumerate() {
            assert!((v - b.fixed_rows::<3>(3 * i)).norm() < 1e-9);
        }
    }
}
