//! The `kinectd` binary: parse flags, set up logging, run one command, turn
//! the outcome into an exit code.

use std::io::IsTerminal;

use clap::Parser;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

/// Is stderr the journal? systemd sets `JOURNAL_STREAM=dev:inode` of the
/// stream it connects; a child whose stderr was redirected does not match.
fn stderr_is_journal() -> bool {
    let Some(stream) = std::env::var_os("JOURNAL_STREAM") else {
        return false;
    };
    let Some((dev, ino)) = stream.to_str().and_then(|s| s.split_once(':')) else {
        return false;
    };
    let Ok(stat) = nix::sys::stat::fstat(std::io::stderr()) else {
        return false;
    };
    dev == stat.st_dev.to_string() && ino == stat.st_ino.to_string()
}

/// The levels `KINECTD_LOG` asks for (`warn`, `debug`, `kinectd=trace,info`:
/// a default level and levels by target), `info` when unset; a value that
/// is not one says so and logs at `info`.
fn log_filter() -> Targets {
    let info = || Targets::new().with_default(tracing::Level::INFO);
    match std::env::var("KINECTD_LOG") {
        Err(std::env::VarError::NotPresent) => info(),
        Ok(text) => text.parse().unwrap_or_else(|e| {
            eprintln!(
                "kinectd: KINECTD_LOG={text:?} is not a log filter ({e}; e.g. `warn` or `kinectd=debug,info`): logging at info"
            );
            info()
        }),
        Err(e) => {
            eprintln!("kinectd: KINECTD_LOG is not text ({e}): logging at info");
            info()
        }
    }
}

/// Logs to the journal (structured fields, its own timestamps) under
/// systemd; to stderr otherwise, with colour only on a terminal.
fn init_logging() {
    let filter = log_filter();
    let registry = tracing_subscriber::registry().with(filter);
    if stderr_is_journal() {
        match tracing_journald::layer() {
            Ok(journal) => {
                registry
                    .with(journal.with_syslog_identifier("kinectd".into()))
                    .init();
                return;
            }
            Err(e) => eprintln!("kinectd: cannot log to the journal ({e}); logging to stderr"),
        }
    }
    let terminal = std::io::stderr().is_terminal();
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(terminal);
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        // Under systemd but not straight to the journal: it stamps lines itself.
        registry.with(fmt.without_time()).init();
    } else {
        registry.with(fmt).init();
    }
}

fn main() {
    let cli = match kinectd::commands::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { 64 } else { 0 };
            let _ = e.print();
            std::process::exit(code);
        }
    };
    init_logging();
    if let Err(e) = kinectd::commands::run(cli.command) {
        eprintln!("kinectd: error: {e}");
        std::process::exit(e.exit_code());
    }
}
