//! Where a session's calibration comes from, one rule for every command
//! and the service: the file named (`--calibration FILE`, or the service's
//! `service.calibration`), else the input directory's own
//! `calibration.toml`, else the built-in defaults for the kind of input
//! (TUM fr1 for a TUM folder, the Kinect v1's otherwise), with a warning.

use std::path::Path;

use tracing::warn;

use crate::calibration::{Calibration, CalibrationError};
use crate::recording::layout::CALIBRATION_FILE;
use crate::source::SourceKind;

/// The calibration for frames of `kind`, from `explicit`, else `input`'s
/// own file.
pub fn resolve(
    explicit: Option<&Path>,
    input: Option<&Path>,
    kind: SourceKind,
) -> Result<Calibration, CalibrationError> {
    if let Some(p) = explicit {
        return Calibration::load(p);
    }
    if let Some(own) = input
        .map(|d| d.join(CALIBRATION_FILE))
        .filter(|p| p.is_file())
    {
        return Calibration::load(&own);
    }
    let c = match kind {
        SourceKind::Tum => Calibration::tum_fr1(),
        _ => Calibration::kinect_default(),
    };
    if kind == SourceKind::Device {
        warn!(
            "no calibration given: using {} (`kinectd devices --calibration FILE` writes this \
             Kinect's factory calibration, `kinectd calibrate` a measured one)",
            c.origin
        );
    } else {
        warn!(
            "no calibration given and none in the input directory: using {}",
            c.origin
        );
    }
    Ok(c)
}
