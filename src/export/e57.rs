//! ASTM E57 through the `e57` crate: one unstructured point cloud, Cartesian
//! float x y z (metres) and 8-bit red green blue, in the map's world frame
//! (the first depth camera's; no pose of its own). The GUIDs come from the
//! contents, so the same map gives the same file.

use std::path::Path;

use e57::{E57Writer, Record, RecordValue};

use super::ply::Ply;
use super::{content_guid, io_error};
use crate::io::{write_file_atomically, WriteError};

pub fn write(path: &Path, cloud: &Ply, name: &str) -> Result<(), WriteError> {
    let guid = content_guid(cloud);
    write_file_atomically(path, |file| {
        let mut e57 = E57Writer::new(file, &guid).map_err(io_error)?;
        let prototype = vec![
            Record::CARTESIAN_X_F32,
            Record::CARTESIAN_Y_F32,
            Record::CARTESIAN_Z_F32,
            Record::COLOR_RED_U8,
            Record::COLOR_GREEN_U8,
            Record::COLOR_BLUE_U8,
        ];
        // The point cloud's own GUID differs from the file's in its last digit.
        let cloud_guid = format!("{}1}}", &guid[..guid.len() - 2]);
        let mut pc = e57
            .add_pointcloud(&cloud_guid, prototype)
            .map_err(io_error)?;
        pc.set_name(Some(format!("kinectd map of {name}")));
        pc.set_sensor_model(Some("Microsoft Kinect v1".into()));
        pc.set_sensor_sw_version(Some(format!("kinectd {}", env!("CARGO_PKG_VERSION"))));
        for (p, c) in cloud.positions.iter().zip(&cloud.colors) {
            pc.add_point(vec![
                RecordValue::Single(p[0]),
                RecordValue::Single(p[1]),
                RecordValue::Single(p[2]),
                RecordValue::Integer(c[0].into()),
                RecordValue::Integer(c[1].into()),
                RecordValue::Integer(c[2].into()),
            ])
            .map_err(io_error)?;
        }
        pc.finalize().map_err(io_error)?;
        e57.finalize().map_err(io_error)
    })
}
