//! `report.html`: the session on one page a person would rather look at
//! than read (the paper's figures, drawn from the session's own files).
//!
//! - [`data`] reads an output directory back: `report.json`, the
//!   trajectories, the ground truth when there is one, `map.ply`.
//! - [`figures`] holds one function per figure; [`plot`] the small chart
//!   they are drawn on (the `svg` crate); [`map_view`] renders the map.
//! - [`page`] lays the figures out in one self-contained HTML file: inline
//!   SVG, the map pictures as embedded PNG, no script, no external file.
//!
//! Every command that writes `report.json` writes `report.html` after it,
//! from the directory alone, as `kinectd report DIR` does.

pub mod data;
pub mod figures;
pub mod json;
pub mod map_view;
pub mod page;
pub mod plot;

use std::path::{Path, PathBuf};

use crate::progress::ProgressMode;
use crate::recording::layout::OutputDir;

pub use data::SessionData;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{} has no report.json: run `kinectd replay`, `capture`, `demo` or `adjust` into it first", dir.display())]
    NoReport { dir: PathBuf },
    #[error(transparent)]
    Read(#[from] json::ReadError),
    #[error("{}: {problem}", path.display())]
    Map { path: PathBuf, problem: String },
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
}

/// What [`write()`] made.
#[derive(Debug, Clone)]
pub struct Written {
    pub path: PathBuf,
    /// Figure ids drawn, in page order.
    pub figures: Vec<&'static str>,
    pub bytes: usize,
    /// Parts left out and why.
    pub notes: Vec<String>,
}

/// Writes `dir/report.html` from what `dir` holds (atomically), showing
/// its progress figure by figure as `progress` says.
pub fn write(dir: &Path, progress: ProgressMode) -> Result<Written, ReportError> {
    let bar = progress.start("report", page::FIGURES + 1, "steps");
    let data = SessionData::load(dir)?;
    bar.inc(1);
    let (html, figures) = page::render(&data, &bar);
    bar.finish();
    let path = OutputDir::new(dir).report_html();
    crate::io::write_atomically(&path, html.as_bytes())?;
    Ok(Written {
        path,
        figures,
        bytes: html.len(),
        notes: data.notes,
    })
}
