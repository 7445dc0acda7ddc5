//! Netpbm images as fakenect writes them: `P6` RGB (8-bit) and `P5` depth
//! with 16-bit samples.
//!
//! fakenect writes the 16-bit PGM samples in host byte order, little-endian on
//! every machine it runs on, although the PGM specification asks for
//! big-endian. We read little-endian; a file whose samples only make sense
//! big-endian (a PGM from a spec-following tool) is recognised and read as
//! such, and the caller is told.
//!
//! Headers are written on one line (`P5 640 480 65535\n`) because fakenect
//! skips exactly one line to find the samples.

use std::path::{Path, PathBuf};

use super::{DepthImage, DepthUnits, RgbImage, RAW_DISPARITY_NO_DATA};
use crate::io::{self, WriteError};

#[derive(Debug, thiserror::Error)]
pub enum PnmError {
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{} at byte {offset}: {expected}", path.display())]
    Format {
        path: PathBuf,
        offset: usize,
        expected: String,
    },
}

/// The byte order a 16-bit PGM was found in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ByteOrder {
    Little,
    Big,
}

struct Header {
    magic: [u8; 2],
    width: usize,
    height: usize,
    maxval: u32,
    /// Offset of the first sample byte.
    data_offset: usize,
}

fn format_err(path: &Path, offset: usize, expected: impl Into<String>) -> PnmError {
    PnmError::Format {
        path: path.to_owned(),
        offset,
        expected: expected.into(),
    }
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header, PnmError> {
    if bytes.len() < 2 || bytes[0] != b'P' || !(bytes[1] == b'5' || bytes[1] == b'6') {
        let found = String::from_utf8_lossy(&bytes[..bytes.len().min(2)]).into_owned();
        return Err(format_err(
            path,
            0,
            format!("expected a binary PGM/PPM header `P5` or `P6`, found {found:?}"),
        ));
    }
    let mut pos = 2;
    let mut fields = [0u64; 3];
    let names = ["width", "height", "maxval"];
    for (k, field) in fields.iter_mut().enumerate() {
        // Whitespace and comments before each field.
        loop {
            match bytes.get(pos) {
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while let Some(b) = bytes.get(pos) {
                        pos += 1;
                        if *b == b'\n' {
                            break;
                        }
                    }
                }
                _ => break,
            }
        }
        let start = pos;
        while let Some(b) = bytes.get(pos) {
            if !b.is_ascii_digit() {
                break;
            }
            pos += 1;
        }
        if start == pos {
            return Err(format_err(
                path,
                start,
                format!(
                    "expected the {} as a decimal number (header truncated?)",
                    names[k]
                ),
            ));
        }
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        *field = text
            .parse()
            .map_err(|_| format_err(path, start, format!("{} {text} is out of range", names[k])))?;
    }
    match bytes.get(pos) {
        Some(b) if b.is_ascii_whitespace() => pos += 1,
        _ => {
            return Err(format_err(
                path,
                pos,
                "expected one whitespace byte after maxval, then the samples",
            ))
        }
    }
    let [width, height, maxval] = fields;
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(format_err(
            path,
            2,
            format!("image size {width}×{height} is not plausible"),
        ));
    }
    if maxval == 0 || maxval > 65535 {
        return Err(format_err(
            path,
            2,
            format!("maxval {maxval} must be 1..=65535"),
        ));
    }
    Ok(Header {
        magic: [bytes[0], bytes[1]],
        width: width as usize,
        height: height as usize,
        maxval: maxval as u32,
        data_offset: pos,
    })
}

fn read_file(path: &Path) -> Result<Vec<u8>, PnmError> {
    std::fs::read(path).map_err(|source| PnmError::Read {
        path: path.to_owned(),
        source,
    })
}

fn check_length(
    bytes: &[u8],
    h: &Header,
    bytes_per_pixel: usize,
    path: &Path,
) -> Result<(), PnmError> {
    let expected = h.width * h.height * bytes_per_pixel;
    let found = bytes.len() - h.data_offset;
    if found < expected {
        return Err(format_err(
            path,
            bytes.len(),
            format!(
                "file truncated: the header promises {}×{} samples ({expected} bytes from byte {}), only {found} bytes follow",
                h.width, h.height, h.data_offset
            ),
        ));
    }
    Ok(())
}

/// Decodes an RGB PPM (`P6`, maxval 255).
pub fn decode_ppm(bytes: &[u8], path: &Path) -> Result<RgbImage, PnmError> {
    let h = parse_header(bytes, path)?;
    if &h.magic != b"P6" {
        return Err(format_err(
            path,
            0,
            "expected an RGB PPM (`P6`), found a PGM (`P5`)",
        ));
    }
    if h.maxval != 255 {
        return Err(format_err(
            path,
            2,
            format!(
                "expected 8-bit samples (maxval 255), found maxval {}",
                h.maxval
            ),
        ));
    }
    check_length(bytes, &h, 3, path)?;
    let n = h.width * h.height * 3;
    Ok(RgbImage {
        width: h.width,
        height: h.height,
        data: bytes[h.data_offset..h.data_offset + n].to_vec().into(),
    })
}

/// Reads an RGB PPM file.
pub fn read_ppm(path: &Path) -> Result<RgbImage, PnmError> {
    decode_ppm(&read_file(path)?, path)
}

/// Decodes a 16-bit PGM of raw 11-bit Kinect disparity (fakenect `d-` files).
/// Samples are little-endian unless only big-endian gives valid disparities.
pub fn decode_disparity_pgm(
    bytes: &[u8],
    path: &Path,
) -> Result<(DepthImage, ByteOrder), PnmError> {
    let h = parse_header(bytes, path)?;
    if &h.magic != b"P5" {
        return Err(format_err(
            path,
            0,
            "expected a depth PGM (`P5`), found a PPM (`P6`)",
        ));
    }
    if h.maxval < 256 {
        return Err(format_err(
            path,
            2,
            format!(
                "expected 16-bit samples (maxval > 255), found maxval {}",
                h.maxval
            ),
        ));
    }
    check_length(bytes, &h, 2, path)?;
    let raw = &bytes[h.data_offset..h.data_offset + h.width * h.height * 2];
    let little: Vec<u16> = raw
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    let valid = |d: &u16| *d <= RAW_DISPARITY_NO_DATA;
    let (data, order) = if little.iter().all(valid) {
        (little, ByteOrder::Little)
    } else {
        let big: Vec<u16> = raw
            .chunks_exact(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect();
        if !big.iter().all(valid) {
            let (i, d) = little
                .iter()
                .enumerate()
                .find(|(_, d)| !valid(d))
                .map(|(i, d)| (i, *d))
                .unwrap_or((0, 0));
            return Err(format_err(
                path,
                h.data_offset + 2 * i,
                format!("expected raw 11-bit disparity (0..=2047) in either byte order, found {d} at pixel {i}"),
            ));
        }
        (big, ByteOrder::Big)
    };
    Ok((
        DepthImage {
            width: h.width,
            height: h.height,
            data: data.into(),
            units: DepthUnits::RawDisparity,
        },
        order,
    ))
}

/// Reads a fakenect depth PGM.
pub fn read_disparity_pgm(path: &Path) -> Result<(DepthImage, ByteOrder), PnmError> {
    decode_disparity_pgm(&read_file(path)?, path)
}

/// A grey image from a PGM: its size and samples, and the largest value
/// the header allows.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyPgm {
    pub width: usize,
    pub height: usize,
    pub maxval: u32,
    pub data: Vec<u16>,
}

/// Decodes a grey PGM (`P5`) with 8- or 16-bit samples, such as an IR view.
/// 16-bit samples are read in the byte order that gives the smaller largest
/// value: an IR image holds 10 bits, which the other order spreads over all
/// 16 (fakenect writes little-endian, the PGM specification big-endian).
pub fn decode_grey_pgm(bytes: &[u8], path: &Path) -> Result<GreyPgm, PnmError> {
    let h = parse_header(bytes, path)?;
    if &h.magic != b"P5" {
        return Err(format_err(
            path,
            0,
            "expected a grey PGM (`P5`), found a PPM (`P6`)",
        ));
    }
    let wide = h.maxval > 255;
    check_length(bytes, &h, if wide { 2 } else { 1 }, path)?;
    let n = h.width * h.height;
    let raw = &bytes[h.data_offset..];
    let data = if wide {
        let pairs = raw[..2 * n].chunks_exact(2);
        let little: Vec<u16> = pairs
            .clone()
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        let big: Vec<u16> = pairs.map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
        let max = |v: &[u16]| v.iter().copied().max().unwrap_or(0);
        if max(&little) <= max(&big) {
            little
        } else {
            big
        }
    } else {
        raw[..n].iter().map(|b| u16::from(*b)).collect()
    };
    Ok(GreyPgm {
        width: h.width,
        height: h.height,
        maxval: h.maxval,
        data,
    })
}

/// Reads a grey PGM file ([`decode_grey_pgm`]).
pub fn read_grey_pgm(path: &Path) -> Result<GreyPgm, PnmError> {
    decode_grey_pgm(&read_file(path)?, path)
}

/// Encodes an RGB PPM exactly as fakenect-record does.
pub fn encode_ppm(image: &RgbImage) -> Vec<u8> {
    let mut out = format!("P6 {} {} 255\n", image.width, image.height).into_bytes();
    out.extend_from_slice(&image.data);
    out
}

/// Encodes a depth PGM exactly as fakenect-record does: little-endian samples.
pub fn encode_disparity_pgm(image: &DepthImage) -> Vec<u8> {
    let mut out = format!("P5 {} {} 65535\n", image.width, image.height).into_bytes();
    out.reserve(image.data.len() * 2);
    for d in &image.data {
        out.extend_from_slice(&d.to_le_bytes());
    }
    out
}

/// Writes an RGB PPM as fakenect-record does, atomically.
pub fn write_ppm(path: &Path, image: &RgbImage) -> Result<(), WriteError> {
    write_ppm_with(path, image, io::Sync::Data)
}

/// [`write_ppm`], synced to disk before its rename only with [`io::Sync::Data`].
pub fn write_ppm_with(path: &Path, image: &RgbImage, sync: io::Sync) -> Result<(), WriteError> {
    io::write_through_part(path, sync, |w| {
        writeln!(w, "P6 {} {} 255", image.width, image.height)?;
        w.write_all(&image.data)
    })
}

/// Writes a depth PGM as fakenect-record does (little-endian samples), atomically.
pub fn write_disparity_pgm(path: &Path, image: &DepthImage) -> Result<(), WriteError> {
    write_disparity_pgm_with(path, image, io::Sync::Data)
}

/// [`write_disparity_pgm`], synced to disk before its rename only with [`io::Sync::Data`].
pub fn write_disparity_pgm_with(
    path: &Path,
    image: &DepthImage,
    sync: io::Sync,
) -> Result<(), WriteError> {
    io::write_through_part(path, sync, |w| {
        writeln!(w, "P5 {} {} 65535", image.width, image.height)?;
        for d in &image.data {
            w.write_all(&d.to_le_bytes())?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("rec/d-1.000000-0.pgm")
    }

    fn depth(w: usize, h: usize) -> DepthImage {
        let data = (0..w * h).map(|i| (i * 37 % 2048) as u16).collect();
        DepthImage {
            width: w,
            height: h,
            data,
            units: DepthUnits::RawDisparity,
        }
    }

    #[test]
    fn grey_pgm_reads_8_bit_and_16_bit_in_either_byte_order() {
        let eight = [b"P5 3 1 255\n".as_slice(), &[0, 128, 255]].concat();
        let g = decode_grey_pgm(&eight, p()).unwrap();
        assert_eq!((g.width, g.height, g.maxval), (3, 1, 255));
        assert_eq!(g.data, [0, 128, 255]);
        // A 10-bit IR image: little-endian as fakenect writes, big-endian
        // as the PGM specification asks; both read back the same.
        let values = [3u16, 512, 1023];
        for big in [false, true] {
            let mut bytes = b"P5 3 1 1023\n".to_vec();
            for v in values {
                bytes.extend_from_slice(&if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                });
            }
            assert_eq!(
                decode_grey_pgm(&bytes, p()).unwrap().data,
                values,
                "big-endian {big}"
            );
        }
        let e = decode_grey_pgm(b"P6 3 1 255\n\0\0\0\0\0\0\0\0\0", p()).unwrap_err();
        assert!(e.to_string().contains("grey PGM"), "{e}");
    }

    #[test]
    fn depth_round_trip_little_endian() {
        let d = depth(7, 5);
        let bytes = encode_disparity_pgm(&d);
        assert!(bytes.starts_with(b"P5 7 5 65535\n"));
        let (back, order) = decode_disparity_pgm(&bytes, p()).unwrap();
        assert_eq!(order, ByteOrder::Little);
        assert_eq!(back, d);
    }

    #[test]
    fn big_endian_pgm_is_recognised() {
        let d = depth(4, 3);
        let mut bytes = b"P5\n# a comment\n4 3\n65535\n".to_vec();
        for v in &d.data {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        // Sample 37 read little-endian is 0x2500 > 2047, so only big-endian is valid.
        let (back, order) = decode_disparity_pgm(&bytes, p()).unwrap();
        assert_eq!(order, ByteOrder::Big);
        assert_eq!(back.data, d.data);
    }

    #[test]
    fn written_files_equal_the_encodings() {
        let dir = tempfile::tempdir().unwrap();
        let d = depth(9, 4);
        let r = RgbImage {
            width: 2,
            height: 2,
            data: (0..12).collect::<Vec<u8>>().into(),
        };
        write_disparity_pgm(&dir.path().join("d.pgm"), &d).unwrap();
        write_ppm(&dir.path().join("r.ppm"), &r).unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("d.pgm")).unwrap(),
            encode_disparity_pgm(&d)
        );
        assert_eq!(
            std::fs::read(dir.path().join("r.ppm")).unwrap(),
            encode_ppm(&r)
        );
        // Nothing else: no `.part` file left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }

    #[test]
    fn rgb_round_trip() {
        let img = RgbImage {
            width: 3,
            height: 2,
            data: (0..18).collect::<Vec<u8>>().into(),
        };
        let back = decode_ppm(&encode_ppm(&img), Path::new("r.ppm")).unwrap();
        assert_eq!(back, img);
    }

    #[test]
    fn truncated_pgm_names_file_and_sizes() {
        let mut bytes = encode_disparity_pgm(&depth(8, 8));
        bytes.truncate(bytes.len() - 10);
        let msg = decode_disparity_pgm(&bytes, p()).unwrap_err().to_string();
        assert!(msg.contains("rec/d-1.000000-0.pgm"), "{msg}");
        assert!(
            msg.contains("truncated") && msg.contains("128 bytes"),
            "{msg}"
        );
    }

    #[test]
    fn wrong_headers_are_explained() {
        let cases: [(&[u8], &str); 5] = [
            (b"P2 4 4 65535\n", "`P5` or `P6`"),
            (b"P5 4", "height"),
            (b"P5 4 4 255\n0000000000000000", "16-bit"),
            (b"P6 1 1 255\nabc", "PPM"),
            (b"P5 0 4 65535\n", "not plausible"),
        ];
        for (bytes, needle) in cases {
            let msg = decode_disparity_pgm(bytes, p()).unwrap_err().to_string();
            assert!(msg.contains(needle) && msg.contains("rec/d-1"), "{msg}");
        }
        let msg = decode_ppm(b"P5 1 1 65535\n00", Path::new("r.ppm"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("P6"), "{msg}");
    }

    #[test]
    fn garbage_samples_are_rejected_with_offset() {
        let mut bytes = b"P5 2 1 65535\n".to_vec();
        bytes.extend_from_slice(&[0xff, 0xff, 0xff, 0x7f]);
        let msg = decode_disparity_pgm(&bytes, p()).unwrap_err().to_string();
        assert!(msg.contains("byte 13") && msg.contains("0..=2047"), "{msg}");
    }
}
