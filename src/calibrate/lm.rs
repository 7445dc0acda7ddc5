//! The least-squares solver of the calibration: a small dense
//! Levenberg–Marquardt (Marquardt's diagonal scaling, Nielsen's damping
//! update), with the Jacobian by central differences over blocks of
//! residuals, so that a parameter is varied only where it acts (a board
//! pose only in its own view).
//!
//! Written here rather than taken from the `levenberg-marquardt` crate,
//! which is built on an older nalgebra than the rest of kinectd: two
//! nalgebra versions would not share types and would double its build.

use nalgebra::{DMatrix, DVector};

/// A least-squares problem as blocks of residuals.
pub(crate) trait Blocks {
    /// How many blocks.
    fn blocks(&self) -> usize;
    /// Residuals in block `b`.
    fn block_len(&self, b: usize) -> usize;
    /// Whether parameter `param` enters block `b`.
    fn affects(&self, param: usize, b: usize) -> bool;
    /// Block `b`'s residuals at `x`.
    fn block_residuals(&self, x: &DVector<f64>, b: usize, out: &mut [f64]);

    /// All residuals, block after block.
    fn residuals(&self, x: &DVector<f64>) -> DVector<f64> {
        let mut r = DVector::zeros((0..self.blocks()).map(|b| self.block_len(b)).sum());
        let mut at = 0;
        for b in 0..self.blocks() {
            let n = self.block_len(b);
            self.block_residuals(x, b, &mut r.as_mut_slice()[at..at + n]);
            at += n;
        }
        r
    }

    /// The sum of squared residuals of each block.
    fn block_squares(&self, x: &DVector<f64>) -> Vec<f64> {
        (0..self.blocks())
            .map(|b| {
                let mut out = vec![0.0; self.block_len(b)];
                self.block_residuals(x, b, &mut out);
                out.iter().map(|e| e * e).sum()
            })
            .collect()
    }

    /// The Jacobian by central differences, each parameter varied only in
    /// the blocks it [affects](Self::affects).
    fn jacobian(&self, x: &DVector<f64>) -> DMatrix<f64> {
        let starts: Vec<usize> = (0..self.blocks())
            .scan(0, |at, b| {
                let start = *at;
                *at += self.block_len(b);
                Some(start)
            })
            .collect();
        let rows = (0..self.blocks()).map(|b| self.block_len(b)).sum();
        let mut j = DMatrix::zeros(rows, x.len());
        let (mut plus, mut minus) = (Vec::new(), Vec::new());
        let mut xv = x.clone();
        for col in 0..x.len() {
            let h = step(x[col]);
            for b in (0..self.blocks()).filter(|&b| self.affects(col, b)) {
                let n = self.block_len(b);
                plus.resize(n, 0.0);
                minus.resize(n, 0.0);
                xv[col] = x[col] + h;
                self.block_residuals(&xv, b, &mut plus);
                xv[col] = x[col] - h;
                self.block_residuals(&xv, b, &mut minus);
                xv[col] = x[col];
                for row in 0..n {
                    j[(starts[b] + row, col)] = (plus[row] - minus[row]) / (2.0 * h);
                }
            }
        }
        j
    }
}

/// A central-difference step for a parameter of size `x`.
fn step(x: f64) -> f64 {
    1e-6 * x.abs().max(1e-2)
}

/// The minimum [`levenberg_marquardt`] found.
pub(crate) struct Solution {
    pub x: DVector<f64>,
    /// `JᵀJ` at `x`.
    pub normal: DMatrix<f64>,
    /// Residuals less parameters.
    pub redundancy: usize,
    pub iterations: usize,
}

impl Solution {
    /// The parameters' covariance `s²·(JᵀJ)⁻¹`, `s²` the residuals' variance
    /// (`sum_of_squares` over the redundancy); `None` when `JᵀJ` is singular.
    pub fn covariance(&self, sum_of_squares: f64) -> Option<DMatrix<f64>> {
        let variance = sum_of_squares / self.redundancy.max(1) as f64;
        self.normal.clone().try_inverse().map(|inv| inv * variance)
    }
}

/// Minimises `|r(x)|²` from `x`: Levenberg–Marquardt with Marquardt's
/// scaling `(JᵀJ + μ·diag(JᵀJ))·δ = −Jᵀr` and Nielsen's update of μ (halved
/// by up to a third on a good step, doubled and doubled again on a bad one).
/// Stops when the cost falls by less than 1e-12 of itself or the step is
/// below 1e-12 of the parameters.
pub(crate) fn levenberg_marquardt(
    problem: &impl Blocks,
    mut x: DVector<f64>,
    max_iterations: usize,
) -> Solution {
    let mut r = problem.residuals(&x);
    let mut cost = r.norm_squared();
    let mut jac = problem.jacobian(&x);
    let mut normal = jac.transpose() * &jac;
    let mut gradient = jac.transpose() * &r;
    let mut mu = 1e-3;
    let mut nu = 2.0;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        let mut damped = normal.clone();
        for i in 0..x.len() {
            damped[(i, i)] += mu * normal[(i, i)].max(1e-12);
        }
        let Some(chol) = damped.cholesky() else {
            mu *= nu;
            nu *= 2.0;
            continue;
        };
        let delta = -chol.solve(&gradient);
        let candidate = &x + &delta;
        let r_new = problem.residuals(&candidate);
        let cost_new = r_new.norm_squared();
        // Gain ratio: actual against predicted decrease.
        let predicted = -(delta.dot(&gradient) * 2.0 + (&jac * &delta).norm_squared());
        if cost_new.is_finite() && cost_new < cost {
            let rho = (cost - cost_new) / predicted.max(1e-300);
            let small_step = delta.norm() <= 1e-12 * (x.norm() + 1e-12);
            let small_gain = cost - cost_new <= 1e-12 * cost;
            x = candidate;
            r = r_new;
            cost = cost_new;
            jac = problem.jacobian(&x);
            normal = jac.transpose() * &jac;
            gradient = jac.transpose() * &r;
            mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
            nu = 2.0;
            if small_step || small_gain {
                break;
            }
        } else {
            if delta.norm() <= 1e-12 * (x.norm() + 1e-12) {
                break;
            }
            mu *= nu;
            nu *= 2.0;
        }
    }
    Solution {
        redundancy: r.len().saturating_sub(x.len()),
        x,
        normal,
        iterations,
    }
}
