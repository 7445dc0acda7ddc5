//! `kinectd report DIR`: report.html again, from the directory alone.

use std::path::Path;

use crate::config::Config;
use crate::error::AppError;

pub fn run(dir: &Path) -> Result<(), AppError> {
    if !dir.is_dir() {
        return Err(AppError::NoInput(format!(
            "{} is not a directory: `kinectd report` takes an output or session directory",
            dir.display()
        )));
    }
    let written = crate::report::write(dir, super::progress_mode(&Config::default()))?;
    for note in &written.notes {
        println!("  note: {note}");
    }
    println!(
        "kinectd report: {} ({} figures, {} kB)",
        written.path.display(),
        written.figures.len(),
        written.bytes / 1024
    );
    Ok(())
}
