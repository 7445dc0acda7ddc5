//! `kinectd run [--config FILE]`, the service, and its clients
//! `kinectd status|start|stop|sessions`.

use std::path::PathBuf;

use super::cli::ClientArgs;
use crate::config::Config;
use crate::daemon::protocol::Request;
use crate::error::AppError;

pub fn serve(config: Option<PathBuf>) -> Result<(), AppError> {
    let loaded = Config::load_live(config.as_deref())?;
    crate::daemon::control::run(loaded, config)
}

/// One request to the service.
pub fn ask(client: &ClientArgs, request: &Request) -> Result<(), AppError> {
    let config = super::load_config(client.config.as_deref())?;
    let socket =
        crate::daemon::client::socket_path(client.socket.as_deref(), &config.service.socket);
    crate::daemon::client::run(&socket, request, client.json)
}
