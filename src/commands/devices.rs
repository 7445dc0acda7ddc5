//! `kinectd devices [--calibration FILE]`: the connected Kinects, and the
//! first one's factory calibration.

use std::path::Path;

use crate::error::AppError;
use crate::source::freenect::driver::{self, DriverError};

pub fn run(calibration: Option<&Path>) -> Result<(), AppError> {
    let list = driver::list_devices()?;
    if list.is_empty() {
        return Err(DriverError::NoDevice { index: 0, found: 0 }.into());
    }
    for d in &list {
        let serial = match &d.serial {
            Ok(s) => s.clone(),
            Err(why) => format!("unknown ({why})"),
        };
        let opened = match (&d.opened, &d.subdevices) {
            (Err(why), _) => format!("could not open: {why}"),
            (Ok(()), Ok(sub)) => {
                let names: Vec<&str> = [
                    (sub.camera, "camera"),
                    (sub.motor, "motor"),
                    (sub.audio, "audio"),
                ]
                .into_iter()
                .filter_map(|(on, n)| on.then_some(n))
                .collect();
                format!(
                    "opened: {}",
                    if names.is_empty() {
                        "nothing".into()
                    } else {
                        names.join(", ")
                    }
                )
            }
            (Ok(()), Err(why)) => format!(
                "opened (camera and motor requested; which subdevices opened is unknown: {why})"
            ),
        };
        println!("#{}  serial {serial}  {opened}", d.index);
    }
    if let Some(out) = calibration {
        let (serial, data) = driver::factory_data(0)?;
        let c = crate::calibration::factory::calibration(&data, &serial)?;
        crate::io::write_atomically(out, c.to_toml().as_bytes())?;
        println!(
            "wrote {} from the factory data of Kinect #0 (serial {serial}): depth camera f = {:.1} px, c2 = {:.8}, c3 = {:.6}; the colour camera keeps the Kinect defaults",
            out.display(),
            c.depth.fx,
            c.disparity.c2,
            c.disparity.c3
        );
    }
    Ok(())
}
