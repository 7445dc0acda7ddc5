//! PCD 0.7 (the Point Cloud Library's format), binary: `x y z` as 4-byte
//! floats and `rgb` as one unsigned 4-byte integer `0x00RRGGBB`, the packing
//! PCL, Open3D and CloudCompare read; an unorganised cloud (`HEIGHT 1`).

use std::path::Path;

use super::ply::Ply;
use crate::io::{write_atomically_with, WriteError};

/// The packed colour.
pub fn pack_rgb(c: [u8; 3]) -> u32 {
    (u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2])
}

pub fn write(path: &Path, cloud: &Ply) -> Result<(), WriteError> {
    let n = cloud.positions.len();
    write_atomically_with(path, |w| {
        write!(
            w,
            "# .PCD v0.7 - Point Cloud Data file format (kinectd map, metres, world = first depth camera frame)\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
        )?;
        let mut bytes = Vec::with_capacity(n * 16);
        for (p, c) in cloud.positions.iter().zip(&cloud.colors) {
            for v in p {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(&pack_rgb(*c).to_le_bytes());
        }
        w.write_all(&bytes)
    })
}
