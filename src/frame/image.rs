//! Image files other than fakenect's PNM: PNG (TUM folders, calibration
//! views, the report's pictures) through the `png` crate and JPEG colour
//! images through `zune-jpeg`, the codecs the `image` crate itself uses,
//! without its colour management and other formats (a third of the build).

use std::path::{Path, PathBuf};

use super::pnm;
use super::{DepthImage, DepthUnits, RgbImage};

/// An image file that could not be read as the caller needs it.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a readable {format}: {problem}", path.display())]
    Decode {
        path: PathBuf,
        format: &'static str,
        problem: String,
    },
    #[error("{}: expected {expected}, found {found}", path.display())]
    Layout {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error(transparent)]
    Pnm(#[from] pnm::PnmError),
}

/// Samples as a PNG decodes them: 8- or 16-bit, 1 to 4 channels.
struct Decoded {
    width: usize,
    height: usize,
    channels: usize,
    /// 8 or 16.
    bits: u8,
    /// Row-major samples; 16-bit ones widened from big-endian.
    samples: Vec<u16>,
}

fn read(path: &Path) -> Result<Vec<u8>, ImageError> {
    std::fs::read(path).map_err(|source| ImageError::Read {
        path: path.to_owned(),
        source,
    })
}

fn decode_error(path: &Path, format: &'static str, problem: impl ToString) -> ImageError {
    ImageError::Decode {
        path: path.to_owned(),
        format,
        problem: problem.to_string(),
    }
}

/// Decodes a PNG (palette images expanded; bit depths under 8 widened to 8).
fn decode_png(bytes: &[u8], path: &Path) -> Result<Decoded, ImageError> {
    let bad = |e: png::DecodingError| decode_error(path, "PNG", e);
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(bad)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| decode_error(path, "PNG", "the image is too large"))?;
    let mut buf = vec![0; size];
    let info = reader.next_frame(&mut buf).map_err(bad)?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples();
    let (bits, samples) = match info.bit_depth {
        png::BitDepth::Sixteen => (
            16,
            buf.chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]))
                .collect(),
        ),
        _ => (8, buf.iter().map(|&b| u16::from(b)).collect()),
    };
    Ok(Decoded {
        width: info.width as usize,
        height: info.height as usize,
        channels,
        bits,
        samples,
    })
}

fn is_png(bytes: &[u8]) -> bool {
    bytes.starts_with(b"\x89PNG\r\n\x1a\n")
}

fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

fn is_pnm(bytes: &[u8]) -> bool {
    bytes.len() >= 2 && bytes[0] == b'P' && (b'1'..=b'7').contains(&bytes[1])
}

/// Reads an 8-bit colour image (PNG, JPEG or PPM, by its content) as RGB;
/// a grey PNG is spread to the three channels, alpha is dropped.
pub fn read_rgb_image(path: &Path) -> Result<RgbImage, ImageError> {
    let bytes = read(path)?;
    if is_pnm(&bytes) {
        return Ok(pnm::decode_ppm(&bytes, path)?);
    }
    if is_jpeg(&bytes) {
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut decoder =
            zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(&bytes), options);
        let data = decoder
            .decode()
            .map_err(|e| decode_error(path, "JPEG", format!("{e:?}")))?;
        let info = decoder
            .info()
            .ok_or_else(|| decode_error(path, "JPEG", "no image header"))?;
        return Ok(RgbImage {
            width: usize::from(info.width),
            height: usize::from(info.height),
            data: data.into(),
        });
    }
    if !is_png(&bytes) {
        return Err(decode_error(
            path,
            "colour image",
            "it is neither PNG, JPEG nor PPM",
        ));
    }
    Ok(to_rgb(decode_png(&bytes, path)?))
}

/// 8-bit RGB of decoded samples: grey spread to three channels, alpha
/// dropped, 16-bit samples scaled to 8 bits, rounded.
fn to_rgb(d: Decoded) -> RgbImage {
    let eight = |s: u16| {
        if d.bits == 16 {
            ((u32::from(s) + 128) / 257) as u8
        } else {
            s as u8
        }
    };
    let data: Vec<u8> = match d.channels {
        1 | 2 => d
            .samples
            .chunks_exact(d.channels)
            .flat_map(|p| [eight(p[0]); 3])
            .collect(),
        _ => d
            .samples
            .chunks_exact(d.channels)
            .flat_map(|p| [eight(p[0]), eight(p[1]), eight(p[2])])
            .collect(),
    };
    RgbImage {
        width: d.width,
        height: d.height,
        data: data.into(),
    }
}

fn layout(path: &Path, expected: &str, d: &Decoded) -> ImageError {
    ImageError::Layout {
        path: path.to_owned(),
        expected: expected.to_owned(),
        found: format!(
            "{}×{}, {} channel(s) of {} bits",
            d.width, d.height, d.channels, d.bits
        ),
    }
}

/// A grey image: 16-bit samples and the largest value its depth allows.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    pub width: usize,
    pub height: usize,
    /// 255 or 65535.
    pub maxval: u32,
    pub samples: Vec<u16>,
}

/// Reads a grey PNG, 8- or 16-bit (an alpha channel is dropped).
pub fn read_grey_png(path: &Path) -> Result<GreyImage, ImageError> {
    let bytes = read(path)?;
    let d = decode_png(&bytes, path)?;
    if d.channels > 2 {
        return Err(layout(path, "a grey image", &d));
    }
    Ok(GreyImage {
        width: d.width,
        height: d.height,
        maxval: if d.bits == 16 { 65535 } else { 255 },
        samples: d.samples.iter().step_by(d.channels).copied().collect(),
    })
}

/// Reads a 16-bit greyscale depth PNG in units of `1/per_metre` m.
pub fn read_depth_png(path: &Path, per_metre: f64) -> Result<DepthImage, ImageError> {
    let d = decode_png(&read(path)?, path)?;
    if d.bits != 16 || d.channels != 1 {
        return Err(layout(
            path,
            &format!("a 16-bit greyscale depth PNG (depth_m × {per_metre})"),
            &d,
        ));
    }
    Ok(DepthImage {
        width: d.width,
        height: d.height,
        data: d.samples.into(),
        units: DepthUnits::Scaled { per_metre },
    })
}

/// Samples to encode as PNG, row-major.
#[derive(Debug, Clone, Copy)]
pub enum PngSamples<'a> {
    Grey8(&'a [u8]),
    Rgb8(&'a [u8]),
    Grey16(&'a [u16]),
}

/// `samples` as PNG bytes; empty when they do not fill `width × height`.
pub fn encode_png(samples: PngSamples<'_>, width: usize, height: usize) -> Vec<u8> {
    let mut bytes = Vec::new();
    let (Ok(w), Ok(h)) = (u32::try_from(width), u32::try_from(height)) else {
        return bytes;
    };
    let (colour, depth, data) = match samples {
        PngSamples::Grey8(d) => (png::ColorType::Grayscale, png::BitDepth::Eight, d.to_vec()),
        PngSamples::Rgb8(d) => (png::ColorType::Rgb, png::BitDepth::Eight, d.to_vec()),
        PngSamples::Grey16(d) => (
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            d.iter().flat_map(|s| s.to_be_bytes()).collect(),
        ),
    };
    let mut encoder = png::Encoder::new(&mut bytes, w, h);
    encoder.set_color(colour);
    encoder.set_depth(depth);
    // Writing into memory fails only when the samples do not fill the
    // image; the empty result says so.
    let written = encoder
        .write_header()
        .and_then(|mut w| w.write_image_data(&data).and_then(|()| w.finish()));
    if written.is_err() {
        bytes.clear();
    }
    bytes
}

/// Decodes PNG bytes in memory (the report's pictures, a browser's
/// screenshot) as 8-bit RGB.
pub fn decode_png_rgb(bytes: &[u8]) -> Result<RgbImage, ImageError> {
    Ok(to_rgb(decode_png(bytes, Path::new("PNG in memory"))?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips_in_both_colours() {
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let bytes = encode_png(PngSamples::Rgb8(&rgb), 4, 3);
        assert_eq!(&decode_png_rgb(&bytes).unwrap().data[..], &rgb[..]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        std::fs::write(&path, &bytes).unwrap();
        let back = read_rgb_image(&path).unwrap();
        assert_eq!((back.width, back.height), (4, 3));
        assert_eq!(&back.data[..], &rgb[..]);
        let grey: Vec<u8> = (0..6).map(|i| i * 40).collect();
        std::fs::write(&path, encode_png(PngSamples::Grey8(&grey), 3, 2)).unwrap();
        let g = read_grey_png(&path).unwrap();
        assert_eq!(g.maxval, 255);
        assert_eq!(
            g.samples,
            grey.iter().map(|&v| u16::from(v)).collect::<Vec<_>>()
        );
        let c = read_rgb_image(&path).unwrap();
        assert_eq!(c.pixel(1, 0), [40; 3]);
        let wide = [0u16, 300, 65535];
        std::fs::write(&path, encode_png(PngSamples::Grey16(&wide), 3, 1)).unwrap();
        let g = read_grey_png(&path).unwrap();
        assert_eq!((g.maxval, &g.samples[..]), (65535, &wide[..]));
        assert_eq!(read_rgb_image(&path).unwrap().pixel(2, 0), [255; 3]);
        assert!(encode_png(PngSamples::Rgb8(&rgb), 5, 3).is_empty());
    }

    #[test]
    fn a_depth_png_must_be_16_bit_grey() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        std::fs::write(&path, encode_png(PngSamples::Grey8(&[1, 2, 3, 4]), 2, 2)).unwrap();
        let e = read_depth_png(&path, 5000.0).unwrap_err().to_string();
        assert!(e.contains("d.png") && e.contains("16-bit"), "{e}");
        std::fs::write(&path, b"not an image").unwrap();
        let e = read_rgb_image(&path).unwrap_err().to_string();
        assert!(e.contains("d.png") && e.contains("neither PNG"), "{e}");
    }
}
