//! ASPRS LAS 1.2 through the `las` crate, point format 2: x y z as integers
//! at 0.1 mm from an offset at the map's lowest corner, colour as 16-bit
//! (each 8-bit value × 257, so 255 is 65535). No creation date, so the same
//! map gives the same file. LAS has no coordinate system here: the map's
//! world frame is the first depth camera's (metres, y down).

use std::path::Path;

use las::point::Format as PointFormat;
use las::{Builder, Color, Point, Transform, Vector, Writer};

use super::io_error;
use super::ply::Ply;
use crate::io::{write_file_atomically, WriteError};

/// The coordinates' resolution, metres.
pub const SCALE_M: f64 = 1e-4;

pub fn write(path: &Path, cloud: &Ply) -> Result<(), WriteError> {
    let lowest = |k: usize| {
        let m = cloud
            .positions
            .iter()
            .map(|p| f64::from(p[k]))
            .fold(f64::INFINITY, f64::min);
        // A round offset (whole metres) keeps the integers readable.
        if m.is_finite() {
            m.floor()
        } else {
            0.0
        }
    };
    let transform = |k: usize| Transform {
        scale: SCALE_M,
        offset: lowest(k),
    };
    write_file_atomically(path, |file| {
        let mut builder = Builder::from((1, 2));
        builder.point_format = PointFormat::new(2).map_err(io_error)?;
        builder.transforms = Vector {
            x: transform(0),
            y: transform(1),
            z: transform(2),
        };
        builder.date = None;
        builder.generating_software = format!("kinectd {}", env!("CARGO_PKG_VERSION"));
        builder.system_identifier = "Microsoft Kinect v1".into();
        let header = builder.into_header().map_err(io_error)?;
        let sink = std::io::BufWriter::with_capacity(1 << 16, file.try_clone()?);
        let mut writer = Writer::new(sink, header).map_err(io_error)?;
        for (p, c) in cloud.positions.iter().zip(&cloud.colors) {
            let [red, green, blue] = c.map(|v| u16::from(v) * 257);
            writer
                .write_point(Point {
                    x: p[0].into(),
                    y: p[1].into(),
                    z: p[2].into(),
                    color: Some(Color { red, green, blue }),
                    ..Default::default()
                })
                .map_err(io_error)?;
        }
        let mut sink = writer.into_inner().map_err(io_error)?;
        std::io::Write::flush(&mut sink)
    })
}
