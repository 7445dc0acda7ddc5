//! The `kinectd` binary: parse flags, set up logging, run one command, turn
//! the outcome into an exit code.

use clap::Parser;
use tracing_subscriber::EnvFilter;

fn main() {
    let cli = match kinectd::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { 64 } else { 0 };
            let _ = e.print();
            std::process::exit(code);
        }
    };
    let filter = EnvFilter::try_from_env("KINECTD_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    if let Err(e) = kinectd::app::run(cli.command) {
        eprintln!("kinectd: error: {e}");
        std::process::exit(e.exit_code());
    }
}
