//! The configuration file (`--config FILE`; the shipped `config/kinectd.toml`
//! equals [`Config::default`]). Every section is optional; every key has a
//! default; unknown keys are errors. Validated once, before any work starts.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::adjust::map::MapConfig;
use crate::adjust::mesh::MeshConfig;
use crate::adjust::AdjustConfig;
use crate::pipeline::PipelineConfig;
use crate::recording::recorder::StorageConfig;
use crate::registration::RegistrationConfig;
use crate::source::acquisition::AcquisitionConfig;
use crate::source::replay::ReplayConfig;
use crate::source::synthetic::SyntheticConfig;
use crate::view::ViewConfig;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub acquisition: AcquisitionConfig,
    pub pipeline: PipelineConfig,
    pub registration: RegistrationConfig,
    pub adjust: AdjustConfig,
    pub map: MapConfig,
    pub mesh: MeshConfig,
    pub replay: ReplayConfig,
    pub synthetic: SyntheticConfig,
    pub service: ServiceConfig,
    pub storage: StorageConfig,
    pub view: ViewConfig,
}

/// `[service]`: the control socket and how sessions start and stop (the
/// service, `daemon/`, sits above the sessions and the config, so its
/// section is defined here).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// The control socket (`kinectd status --socket` overrides it for clients).
    pub socket: PathBuf,
    /// Start a session as soon as a Kinect appears.
    pub auto_start: bool,
    /// On SIGTERM, how long the running session may take to finish its
    /// recording and its post-session stage before the service exits.
    pub stop_grace_s: f64,
    /// calibration.toml of the sensor, copied into every session; empty:
    /// the Kinect v1 defaults.
    pub calibration: String,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            socket: PathBuf::from("/run/kinectd/control.sock"),
            auto_start: false,
            stop_grace_s: 60.0,
            calibration: String::new(),
        }
    }
}

impl ServiceConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.socket.as_os_str().is_empty() {
            return Err("service.socket must name a path".into());
        }
        // sockaddr_un holds 108 bytes with the terminating NUL.
        if self.socket.as_os_str().len() > 107 {
            return Err(format!(
                "service.socket = {} is longer than a Unix socket path can be (107 bytes)",
                self.socket.display()
            ));
        }
        if !(self.stop_grace_s.is_finite() && self.stop_grace_s > 0.0) {
            return Err(format!(
                "service.stop_grace_s = {} must be positive",
                self.stop_grace_s
            ));
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {} is not valid: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("config {}: {message}", origin)]
    Invalid { origin: String, message: String },
}

impl Config {
    /// Reads and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates the text of a config file read from `path`
    /// (named in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().to_owned(),
        })?;
        config.validate().map_err(|message| ConfigError::Invalid {
            origin: path.display().to_string(),
            message,
        })?;
        Ok(config)
    }

    /// Checks every value; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        self.acquisition.validate()?;
        self.pipeline.validate()?;
        self.registration.validate()?;
        self.adjust.validate()?;
        self.map.validate()?;
        self.mesh.validate()?;
        self.view.validate()?;
        if !(self.replay.max_pair_gap_ms > 0.0 && self.replay.max_pair_gap_ms <= 1000.0) {
            return Err(format!(
                "replay.max_pair_gap_ms = {} must be in (0, 1000]",
                self.replay.max_pair_gap_ms
            ));
        }
        if !(self.replay.tum_depth_per_metre > 0.0 && self.replay.tum_depth_per_metre.is_finite()) {
            return Err(format!(
                "replay.tum_depth_per_metre = {} must be positive",
                self.replay.tum_depth_per_metre
            ));
        }
        self.service.validate()?;
        self.storage.validate()?;
        self.synthetic.validate()
    }

    /// The settings a live sensor cannot honour, refused by the commands
    /// that open one (`capture`, `run`) instead of being quietly changed.
    pub fn validate_live(&self) -> Result<(), String> {
        if self.pipeline.overflow == Some(crate::pipeline::Overflow::Block) {
            return Err(
                "pipeline.overflow = \"block\" cannot apply to a live sensor: the Kinect \
                        delivers frames whether or not registration keeps up, so a full frame \
                        queue drops its oldest frame (every frame is still recorded); remove the \
                        key or set \"drop_oldest\""
                    .into(),
            );
        }
        Ok(())
    }

    /// [`Config::load`] (or the defaults) for a command that opens the
    /// live sensor: also [`Config::validate_live`].
    pub fn load_live(path: Option<&Path>) -> Result<Self, ConfigError> {
        let config = match path {
            Some(p) => Self::load(p)?,
            None => Self::default(),
        };
        config
            .validate_live()
            .map_err(|message| ConfigError::Invalid {
                origin: path.map_or("defaults".into(), |p| p.display().to_string()),
                message,
            })?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_sensor_refuses_a_blocking_frame_queue_and_zero_buffers_are_refused() {
        let mut c = Config::default();
        assert_eq!(c.validate_live(), Ok(()), "the defaults apply live");
        c.pipeline.overflow = Some(crate::pipeline::Overflow::DropOldest);
        assert_eq!(c.validate_live(), Ok(()));
        c.pipeline.overflow = Some(crate::pipeline::Overflow::Block);
        assert_eq!(c.validate(), Ok(()), "a replay honours block");
        let e = c.validate_live().unwrap_err();
        assert!(e.starts_with("pipeline.overflow = \"block\""), "{e}");
        let mut c = Config::default();
        c.acquisition.buffer_pool = 0;
        let e = c.validate().unwrap_err();
        assert!(e.starts_with("acquisition.buffer_pool = 0"), "{e}");
    }

    #[test]
    fn shipped_config_equals_the_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/kinectd.toml");
        let shipped = Config::load(&path).unwrap();
        assert_eq!(shipped, Config::default());
        Config::default().validate().unwrap();
    }

    #[test]
    fn unknown_and_invalid_keys_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("k.toml");
        std::fs::write(&p, "[registration.icp]\ncell_size_cm = 10\n").unwrap();
        let msg = Config::load(&p).unwrap_err().to_string();
        assert!(
            msg.contains("cell_size_cm") && msg.contains("k.toml"),
            "{msg}"
        );
        std::fs::write(&p, "[registration.icp]\ncell_size_m = 10.0\n").unwrap();
        let msg = Config::load(&p).unwrap_err().to_string();
        assert!(msg.contains("cell_size_m"), "{msg}");
        std::fs::write(&p, "[map]\nvoxel_m = 0.0\n").unwrap();
        assert!(Config::load(&p)
            .unwrap_err()
            .to_string()
            .contains("map.voxel_m"));
    }
}
