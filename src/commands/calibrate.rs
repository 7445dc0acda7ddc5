//! `kinectd calibrate DIR --board COLSxROWS --square-mm S --out FILE`.

use std::path::Path;

use crate::calibrate::zhang::Board;
use crate::error::AppError;

pub fn run(dir: &Path, board: (usize, usize), square_mm: f64, out: &Path) -> Result<(), AppError> {
    let board = Board {
        cols: board.0,
        rows: board.1,
        square_m: square_mm / 1000.0,
    };
    let report = crate::calibrate::calibrate(dir, &board, out)?;
    print!("{}", crate::calibrate::report::summary(&report));
    Ok(())
}
