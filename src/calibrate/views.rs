//! The calibration-views directory (a contract; issue 11):
//!
//! ```text
//! DIR/color/<stem>.png | .ppm   colour view, 640×480 RGB
//! DIR/ir/<stem>.png | .pgm      IR view of the same board pose, 640×488 (8- or 16-bit grey)
//! DIR/depth/<stem>.pgm          raw 11-bit disparity taken with the IR view
//!                               (fakenect's little-endian PGM); optional, for c2/c3
//! ```
//!
//! Views that share a stem are the same board pose. A camera whose folder is
//! missing is not calibrated.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::board::Grey;
use crate::frame::image::{encode_png, read_grey_png, read_rgb_image, PngSamples};
use crate::frame::pnm;
use crate::frame::DepthImage;

/// The three streams of the directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stream {
    Color,
    Ir,
    Depth,
}

impl Stream {
    pub const ALL: [Stream; 3] = [Stream::Color, Stream::Ir, Stream::Depth];

    /// The folder's name.
    pub fn folder(self) -> &'static str {
        match self {
            Stream::Color => "color",
            Stream::Ir => "ir",
            Stream::Depth => "depth",
        }
    }

    /// The file extensions the folder may hold.
    pub fn extensions(self) -> &'static [&'static str] {
        match self {
            Stream::Color => &["png", "ppm"],
            Stream::Ir => &["png", "pgm"],
            Stream::Depth => &["pgm"],
        }
    }
}

/// Why the directory cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ViewsError {
    #[error("cannot read the calibration-views directory {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{} has neither a color/ nor an ir/ folder: a calibration-views directory holds \
         color/<stem>.png|.ppm, ir/<stem>.png|.pgm and optionally depth/<stem>.pgm",
        dir.display()
    )]
    NoCameras { dir: PathBuf },
    #[error("{} holds {} and {}: one view per stem and folder", dir.display(), first, second)]
    TwoFiles {
        dir: PathBuf,
        first: String,
        second: String,
    },
}

/// One board pose: the file of each stream that has it.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFiles {
    pub stem: String,
    pub color: Option<PathBuf>,
    pub ir: Option<PathBuf>,
    pub depth: Option<PathBuf>,
}

impl ViewFiles {
    pub fn file(&self, stream: Stream) -> Option<&Path> {
        match stream {
            Stream::Color => self.color.as_deref(),
            Stream::Ir => self.ir.as_deref(),
            Stream::Depth => self.depth.as_deref(),
        }
    }
}

/// The directory's views, by stem.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewsDir {
    pub dir: PathBuf,
    /// Which folders exist.
    pub has: [bool; 3],
    pub views: Vec<ViewFiles>,
    /// Files in the folders that are not views (other extensions).
    pub ignored: Vec<PathBuf>,
}

impl ViewsDir {
    pub fn has(&self, stream: Stream) -> bool {
        self.has[stream as usize]
    }

    /// Lists `dir`.
    pub fn scan(dir: &Path) -> Result<Self, ViewsError> {
        let read_err = |path: &Path| {
            let path = path.to_owned();
            move |source| ViewsError::Read { path, source }
        };
        std::fs::read_dir(dir).map_err(read_err(dir))?;
        let mut has = [false; 3];
        let mut by_stem: BTreeMap<String, ViewFiles> = BTreeMap::new();
        let mut ignored = Vec::new();
        for stream in Stream::ALL {
            let folder = dir.join(stream.folder());
            if !folder.is_dir() {
                continue;
            }
            has[stream as usize] = true;
            let mut entries: Vec<PathBuf> = std::fs::read_dir(&folder)
                .map_err(read_err(&folder))?
                .map(|e| e.map(|e| e.path()))
                .collect::<Result<_, _>>()
                .map_err(read_err(&folder))?;
            entries.sort();
            for path in entries {
                let ext = path
                    .extension()
                    .and_then(|e| e.to_str())
                    .map(str::to_ascii_lowercase);
                let stem = path.file_stem().and_then(|s| s.to_str()).map(str::to_owned);
                let (Some(ext), Some(stem)) = (ext, stem) else {
                    ignored.push(path);
                    continue;
                };
                if !path.is_file() || !stream.extensions().contains(&ext.as_str()) {
                    ignored.push(path);
                    continue;
                }
                let view = by_stem.entry(stem.clone()).or_insert_with(|| ViewFiles {
                    stem,
                    color: None,
                    ir: None,
                    depth: None,
                });
                let slot = match stream {
                    Stream::Color => &mut view.color,
                    Stream::Ir => &mut view.ir,
                    Stream::Depth => &mut view.depth,
                };
                if let Some(first) = slot {
                    return Err(ViewsError::TwoFiles {
                        dir: folder.clone(),
                        first: file_name(first),
                        second: file_name(&path),
                    });
                }
                *slot = Some(path);
            }
        }
        if !has[Stream::Color as usize] && !has[Stream::Ir as usize] {
            return Err(ViewsError::NoCameras {
                dir: dir.to_owned(),
            });
        }
        Ok(Self {
            dir: dir.to_owned(),
            has,
            views: by_stem.into_values().collect(),
            ignored,
        })
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn is_pgm(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("pgm"))
}

/// A colour view as grey (PNG or PPM).
pub fn read_color(path: &Path) -> Result<Grey, String> {
    let rgb = read_rgb_image(path).map_err(|e| e.to_string())?;
    Ok(Grey::from_rgb(rgb.width, rgb.height, &rgb.data))
}

/// Writes a colour (8-bit RGB) or IR (8-bit grey) view as PNG, atomically.
pub fn write_png(
    path: &Path,
    data: &[u8],
    (width, height): (usize, usize),
    grey: bool,
) -> Result<(), crate::io::WriteError> {
    let samples = if grey {
        PngSamples::Grey8(data)
    } else {
        PngSamples::Rgb8(data)
    };
    crate::io::write_atomically(path, &encode_png(samples, width, height))
}

/// An IR view (PNG or PGM, 8- or 16-bit).
pub fn read_ir(path: &Path) -> Result<Grey, String> {
    let (width, height, data) = if is_pgm(path) {
        let pgm = pnm::read_grey_pgm(path).map_err(|e| e.to_string())?;
        (pgm.width, pgm.height, pgm.data)
    } else {
        let g = read_grey_png(path).map_err(|e| e.to_string())?;
        (g.width, g.height, g.samples)
    };
    Ok(Grey::from_samples(width, height, &data))
}

/// A raw-disparity view (fakenect's PGM).
pub fn read_depth(path: &Path) -> Result<DepthImage, String> {
    pnm::read_disparity_pgm(path)
        .map(|(image, _)| image)
        .map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_views_by_stem_and_names_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let err = ViewsDir::scan(d).unwrap_err();
        assert!(matches!(err, ViewsError::NoCameras { .. }), "{err}");
        for (folder, file) in [
            ("color", "a.png"),
            ("color", "b.ppm"),
            ("color", "notes.txt"),
            ("ir", "a.pgm"),
            ("ir", "c.png"),
            ("depth", "a.pgm"),
        ] {
            std::fs::create_dir_all(d.join(folder)).unwrap();
            std::fs::write(d.join(folder).join(file), b"").unwrap();
        }
        let views = ViewsDir::scan(d).unwrap();
        assert!(views.has(Stream::Color) && views.has(Stream::Ir) && views.has(Stream::Depth));
        let stems: Vec<&str> = views.views.iter().map(|v| v.stem.as_str()).collect();
        assert_eq!(stems, ["a", "b", "c"]);
        assert!(views.views[0].color.is_some() && views.views[0].depth.is_some());
        assert!(views.views[1].ir.is_none() && views.views[2].color.is_none());
        assert_eq!(views.ignored.len(), 1);
        std::fs::write(d.join("ir").join("a.png"), b"").unwrap();
        let err = ViewsDir::scan(d).unwrap_err().to_string();
        assert!(err.contains("a.pgm") && err.contains("a.png"), "{err}");
        let err = ViewsDir::scan(&d.join("missing")).unwrap_err().to_string();
        assert!(err.contains("missing"), "{err}");
    }

    #[test]
    fn ir_views_read_as_8_and_16_bit_png() {
        let dir = tempfile::tempdir().unwrap();
        let wide = dir.path().join("w.png");
        let samples: Vec<u16> = (0..8).map(|i| (i % 4) * 300).collect();
        std::fs::write(&wide, encode_png(PngSamples::Grey16(&samples), 4, 2)).unwrap();
        assert_eq!(
            read_ir(&wide).unwrap().data,
            [0.0, 300.0, 600.0, 900.0, 0.0, 300.0, 600.0, 900.0]
        );
        let narrow = dir.path().join("n.png");
        std::fs::write(&narrow, encode_png(PngSamples::Grey8(&[0, 200]), 2, 1)).unwrap();
        assert_eq!(read_ir(&narrow).unwrap().data, [0.0, 200.0]);
    }

    #[test]
    fn a_corrupt_view_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.pgm");
        std::fs::write(&path, b"P5 640 488 255\n\x01\x02").unwrap();
        let err = read_ir(&path).unwrap_err();
        assert!(err.contains("x.pgm") && err.contains("truncated"), "{err}");
        let err = read_color(&dir.path().join("none.png")).unwrap_err();
        assert!(err.contains("none.png"), "{err}");
    }
}
