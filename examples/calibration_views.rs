//! Writes synthetic calibration views of a 9×6 board with 40 mm squares:
//! a Kinect-like colour camera, its dim and speckled IR image and its raw
//! disparity, from a known calibration (written as `OUT/truth.toml`).
//!
//! ```text
//! cargo run --release --example calibration_views -- OUT [VIEWS [SEED]]
//! kinectd calibrate OUT --board 9x6 --square-mm 40 --out OUT/calibration.toml
//! python3 benches/opencv_calibrate.py OUT
//! ```

use kinectd::calibrate::render::{write_views, Renderer, Truth};
use kinectd::calibrate::zhang::Board;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first() else {
        eprintln!("usage: calibration_views OUT [VIEWS [SEED]]");
        std::process::exit(64);
    };
    let number = |k: usize, default: u64| {
        args.get(k)
            .map_or(Ok(default), |a| a.parse::<u64>())
            .unwrap_or_else(|_| {
                eprintln!("calibration_views: `{}` is not a number", args[k]);
                std::process::exit(64)
            })
    };
    let (views, seed) = (number(1, 20) as usize, number(2, 1));
    let board = Board {
        cols: 9,
        rows: 6,
        square_m: 0.04,
    };
    let renderer = Renderer::new(Truth::kinect_like(), board);
    if let Err(e) = write_views(
        &renderer,
        std::path::Path::new(out),
        views,
        (0.6, 2.0),
        seed,
    ) {
        eprintln!("calibration_views: {e}");
        std::process::exit(73);
    }
    println!("wrote {views} views, truth.toml and truth.json to {out}");
}
