//! `kinectd eval --gt GT --est EST [--max-dt-ms MS]`: ATE and RPE in the
//! TUM benchmark's definitions; the last line is machine readable.

use std::path::Path;

use crate::error::AppError;
use crate::eval;

pub fn run(gt: &Path, est: &Path, max_dt_ms: f64) -> Result<(), AppError> {
    if !(max_dt_ms > 0.0 && max_dt_ms.is_finite()) {
        return Err(AppError::Usage(format!(
            "--max-dt-ms {max_dt_ms} must be positive"
        )));
    }
    let ev = eval::evaluate_files(gt, est, max_dt_ms * 1e-3)?;
    println!("{}", ev.render());
    Ok(())
}
