//! The command line: every subcommand and its flags (a contract; README.md
//! and ARCHITECTURE.md list them).

use std::path::PathBuf;

use clap::{Parser, Subcommand};

use crate::registration::weights::Weighting;

use crate::source::replay::Pace;

/// The live view's address unless one is given (`crate::view::DEFAULT_ADDR`).
const VIEW_ADDR: &str = "127.0.0.1:8077";

#[derive(Debug, Parser)]
#[command(
    name = "kinectd",
    version,
    about = "Turns a Kinect v1 into a 3D mapping instrument: registered trajectory and coloured map"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render a seeded synthetic room walk and run the whole pipeline on it (no sensor needed).
    Demo {
        /// Output directory (the recording and the outputs).
        #[arg(long, default_value = "kinectd-demo")]
        out: PathBuf,
        /// Number of frames of the walk (default: synthetic.frames, 150).
        #[arg(long)]
        frames: Option<usize>,
        /// Seed of the room and noise (default: synthetic.seed).
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Run the pipeline on a recording: fakenect directory, TUM RGB-D folder or kinectd session.
    Replay {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value_t = Pace::Fast)]
        pace: Pace,
        /// calibration.toml to use instead of the input's own or the built-in defaults.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Weights of the coarse registration (§2.2.1.6); default: registration.coarse.weights (z).
        #[arg(long, value_enum)]
        weights: Option<Weighting>,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Serve the live view while it runs (default 127.0.0.1:8077; any
        /// address not loopback needs the token printed in the URL).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = VIEW_ADDR)]
        view: Option<String>,
        /// Continue in the map of an earlier session or output directory:
        /// relocalise into its frame at the first place it saw.
        #[arg(long = "continue", value_name = "DIR")]
        continue_from: Option<PathBuf>,
    },
    /// Live: open the Kinect, record and register until Ctrl-C or a limit.
    Capture {
        /// Session directory (must not hold a recording yet).
        #[arg(long, required_unless_present = "calibration_views")]
        out: Option<PathBuf>,
        /// Instead of a session: capture checkerboard views for `kinectd
        /// calibrate` into this calibration-views directory (colour, IR and
        /// depth of each still board pose; the video mode switches between
        /// RGB and IR). Needs --board.
        #[arg(long, conflicts_with_all = ["out", "frames", "seconds", "no_register"], requires = "board")]
        calibration_views: Option<PathBuf>,
        /// The board's inner corners, COLSxROWS, for --calibration-views.
        #[arg(long, value_parser = parse_board)]
        board: Option<(usize, usize)>,
        /// Views to capture with --calibration-views.
        #[arg(long, default_value_t = 20)]
        views: usize,
        /// calibration.toml of this sensor (copied into the session).
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Stop after this many frames.
        #[arg(long)]
        frames: Option<usize>,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
        /// Record only; register later with `kinectd replay`.
        #[arg(long)]
        no_register: bool,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Serve the live view while it records (default 127.0.0.1:8077; any
        /// address not loopback needs the token printed in the URL).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = VIEW_ADDR, conflicts_with = "calibration_views")]
        view: Option<String>,
        /// Continue in the map of an earlier session or output directory:
        /// relocalise into its frame at the first place it saw.
        #[arg(long = "continue", value_name = "DIR", conflicts_with_all = ["calibration_views", "no_register"])]
        continue_from: Option<PathBuf>,
    },
    /// Serve the live view of the service's current and later sessions
    /// (read through the control socket; the service itself listens on no IP address).
    View {
        /// The service's control socket (else KINECTD_SOCKET, else service.socket).
        #[arg(long)]
        socket: Option<PathBuf>,
        /// Where the page is served; any address not loopback needs the
        /// token printed in the URL.
        #[arg(long, value_name = "ADDR", default_value = VIEW_ADDR)]
        listen: String,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// List the connected Kinects: index, serial, which subdevices open.
    Devices {
        /// Also write the first Kinect's factory calibration (its depth
        /// camera, disparity normalisation and baseline) to this calibration.toml.
        #[arg(long)]
        calibration: Option<PathBuf>,
    },
    /// Checkerboard calibration from a calibration-views directory
    /// (DIR/color, DIR/ir, DIR/depth, views paired by file stem): writes
    /// FILE (calibration.toml) and FILE's stem + .json beside it.
    Calibrate {
        dir: PathBuf,
        /// Inner corners of the board, COLSxROWS (e.g. 9x6); COLS and ROWS must differ.
        #[arg(long, value_parser = parse_board)]
        board: (usize, usize),
        /// Side of one square, millimetres.
        #[arg(long, value_parser = parse_square)]
        square_mm: f64,
        /// The calibration file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// The service: wait for a Kinect, run sessions on command, survive unplugging.
    Run {
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Ask the service for its state: device, session, frames and rates, drops, disk, last error.
    Status {
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Tell the service to start a session (its folder: `<UTC time>[-LABEL]` under storage.dir).
    Start {
        #[arg(long)]
        label: Option<String>,
        /// Video stream for this session, rgb or ir (default: acquisition.video).
        #[arg(long, value_parser = parse_video)]
        video: Option<crate::source::acquisition::VideoMode>,
        /// Continue in the map of this earlier session of the service (its
        /// folder's name under storage.dir).
        #[arg(long = "continue", value_name = "SESSION")]
        continue_from: Option<String>,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Tell the service to stop the running session (it is then adjusted and mapped).
    Stop {
        #[command(flatten)]
        client: ClientArgs,
    },
    /// List the service's sessions, each with its state and outputs.
    Sessions {
        #[command(flatten)]
        client: ClientArgs,
    },
    /// ATE and RPE of a trajectory against ground truth (TUM benchmark definitions).
    Eval {
        #[arg(long)]
        gt: PathBuf,
        #[arg(long)]
        est: PathBuf,
        /// Largest timestamp difference for associating poses (the TUM benchmark's 20 ms).
        #[arg(long, default_value_t = crate::trajectory::BENCHMARK_MAX_DT_S * 1e3)]
        max_dt_ms: f64,
    },
    /// Write DIR/report.html again from what an output or session directory holds
    /// (report.json, the trajectories, the ground truth, map.ply).
    Report { dir: PathBuf },
    /// Rerun the post-session stage on a session or output directory.
    Adjust {
        dir: PathBuf,
        #[arg(long)]
        calibration: Option<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Close the circuit between frames A and B (e.g. 0:74, the last to the first), as in the paper's experiments; repeatable.
        #[arg(long, value_name = "A:B")]
        close: Vec<String>,
    },
    /// Rebuild mesh.ply of a session or output directory from its trajectory.tum and recording.
    Mesh {
        dir: PathBuf,
        /// Voxel edge in millimetres (default: mesh.voxel_m of the config, 10 mm).
        #[arg(long, value_name = "N")]
        voxel_mm: Option<f64>,
        #[arg(long)]
        calibration: Option<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Write the map (e57, las, pcd) or the mesh (obj, ply) of a session or output directory in another format.
    Export {
        dir: PathBuf,
        /// e57, las or pcd (the map); obj or ply (the mesh).
        #[arg(long, value_name = "FORMAT")]
        format: crate::export::Format,
        /// The file to write (default: DIR/export/map.FORMAT or DIR/export/mesh.FORMAT).
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
    /// Join sessions that share places into one trajectory, graph and map, in the first session's frame.
    Merge {
        /// Session or replay output directories, the first the frame of the merge.
        #[arg(required = true, num_args = 2..)]
        sessions: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        calibration: Option<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

/// What every client of the control socket takes.
#[derive(Debug, clap::Args)]
pub struct ClientArgs {
    /// The control socket (default: $KINECTD_SOCKET, else service.socket of --config).
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Print the service's reply exactly, as one JSON line.
    #[arg(long)]
    pub json: bool,
    /// The config whose service.socket to use.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

fn parse_video(text: &str) -> Result<crate::source::acquisition::VideoMode, String> {
    crate::source::acquisition::VideoMode::try_from(text.to_owned())
}

/// `COLSxROWS` inner corners.
fn parse_board(text: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{text}` is not COLSxROWS inner corners, e.g. 9x6");
    let (c, r) = text.split_once(['x', 'X', '×']).ok_or_else(bad)?;
    let (c, r): (usize, usize) = (
        c.trim().parse().map_err(|_| bad())?,
        r.trim().parse().map_err(|_| bad())?,
    );
    if c < 3 || r < 3 {
        return Err(format!(
            "a {c}×{r} board is too small: at least 3×3 inner corners"
        ));
    }
    if c == r {
        return Err(format!(
            "a {c}×{r} board looks the same turned by 90°, so its corners cannot be ordered: use a board whose sides differ (e.g. {c}x{})",
            r - 1
        ));
    }
    Ok((c, r))
}

/// A square's side in millimetres.
fn parse_square(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 1000.0 => Ok(v),
        _ => Err(format!(
            "`{text}` is not a square side in millimetres (0 < S ≤ 1000)"
        )),
    }
}
