//! Synthetic calibration views: a checkerboard seen by a Kinect-like colour
//! camera, its IR camera (640 × 488, dim and speckled, as with the projector
//! covered and an IR lamp) and its raw disparity (640 × 480, offset from the
//! IR image as the sensor's is), from known intrinsics, distortion, stereo
//! extrinsics and eq. 14.
//!
//! The tests calibrate these images and compare with the truth they were
//! made from; `examples/calibration_views.rs` writes them as a
//! calibration-views directory for `kinectd calibrate` and OpenCV alike.
//!
//! The board's print: `(cols + 1) × (rows + 1)` squares around the inner
//! corners, the square at board `(x, y)` dark when
//! `⌊x/s⌋ + ⌊y/s⌋` is even (so the squares diagonal to corner 0 are dark:
//! [`super::board`] orders corners by this), on white paper with half a
//! square's margin, in front of a plain wall.

use nalgebra::{Point3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Gamma, Normal};

use super::board::Grey;
use super::zhang::Board;
use crate::calibration::{Calibration, CalibrationOrigin, DisparityModel};
use crate::frame::RAW_DISPARITY_NO_DATA;
use crate::frame::{DepthImage, DepthUnits, RgbImage};
use crate::geometry::camera::{Distortion, Intrinsics};
use crate::geometry::Pose;

/// Image sizes of the Kinect's streams.
pub const COLOR_SIZE: (usize, usize) = (640, 480);
pub const IR_SIZE: (usize, usize) = (640, 488);
pub const DEPTH_SIZE: (usize, usize) = (640, 480);

/// The sensor the views are rendered with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub color: Intrinsics,
    pub ir: Intrinsics,
    /// `X_color = color_from_ir · X_ir`.
    pub color_from_ir: Pose,
    /// Depth pixel (u, v) sees what IR pixel (u + du, v + dv) sees.
    pub depth_offset_px: [f64; 2],
    pub disparity: DisparityModel,
}

impl Truth {
    /// A Kinect v1 as calibrations of real ones come out (none of the
    /// built-in defaults, so that a result equal to them fails).
    pub fn kinect_like() -> Self {
        Self {
            color: Intrinsics {
                fx: 524.3,
                fy: 521.9,
                cx: 316.2,
                cy: 243.7,
                distortion: Distortion::from_opencv([0.21, -0.55, 0.0012, -0.0021, 0.45]),
            },
            ir: Intrinsics {
                fx: 583.1,
                fy: 580.6,
                cx: 321.4,
                cy: 248.2,
                distortion: Distortion::from_opencv([-0.11, 0.32, 0.0008, 0.0011, -0.25]),
            },
            color_from_ir: Pose::from_parts(
                nalgebra::Translation3::new(0.0252, 0.0009, -0.0017),
                UnitQuaternion::from_euler_angles(0.003, -0.002, 0.004),
            ),
            depth_offset_px: [-4.75, -3.5],
            disparity: DisparityModel {
                c2: -0.0030711016 * 1.012,
                c3: 3.3309495161 * 0.994,
                sigma: 0.5,
            },
        }
    }

    /// The depth camera: the IR camera with the offset folded into its
    /// principal point.
    pub fn depth(&self) -> Intrinsics {
        Intrinsics {
            cx: self.ir.cx - self.depth_offset_px[0],
            cy: self.ir.cy - self.depth_offset_px[1],
            ..self.ir
        }
    }

    /// The truth in the terms of `kinectd calibrate`'s `.json`: each
    /// camera's intrinsics, the pair's ω φ κ and t, c2, c3 and the offset.
    pub fn to_json(&self) -> String {
        let camera = |c: &Intrinsics| {
            let d = c.distortion.to_opencv();
            serde_json::json!({
                "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                "k1": d[0], "k2": d[1], "p1": d[2], "p2": d[3], "k3": d[4],
            })
        };
        let opk = crate::geometry::se3::opk_from_rotation(
            &self.color_from_ir.rotation.to_rotation_matrix(),
        );
        let t = self.color_from_ir.translation.vector;
        let value = serde_json::json!({
            "color": camera(&self.color),
            "ir": camera(&self.ir),
            "stereo": {
                "omega_rad": opk[0], "phi_rad": opk[1], "kappa_rad": opk[2],
                "tx_m": t.x, "ty_m": t.y, "tz_m": t.z,
            },
            "disparity": {
                "c2": self.disparity.c2, "c3": self.disparity.c3, "sigma_d": self.disparity.sigma,
                "depth_offset_px": self.depth_offset_px,
            },
        });
        serde_json::to_string_pretty(&value).unwrap_or_default()
    }

    /// The calibration a perfect `kinectd calibrate` would write.
    pub fn calibration(&self) -> Calibration {
        Calibration {
            depth_registered_to_color: false,
            depth: self.depth(),
            color: self.color,
            color_from_depth: self.color_from_ir,
            disparity: self.disparity,
            origin: CalibrationOrigin::BuiltIn {
                name: "synthetic calibration views".into(),
            },
        }
    }
}

/// One board pose as the three streams saw it.
#[derive(Debug, Clone)]
pub struct View {
    pub ir_from_board: Pose,
    pub color: RgbImage,
    /// 8-bit grey, [`IR_SIZE`].
    pub ir: Vec<u8>,
    pub disparity: DepthImage,
}

/// Per-pixel rays of a camera, `samples × samples` per pixel.
struct Rays {
    samples: usize,
    xy: Vec<[f64; 2]>,
}

impl Rays {
    fn new(camera: &Intrinsics, (width, height): (usize, usize), samples: usize) -> Self {
        let mut xy = Vec::with_capacity(width * height * samples * samples);
        for v in 0..height {
            for u in 0..width {
                for sv in 0..samples {
                    for su in 0..samples {
                        let du = (su as f64 + 0.5) / samples as f64 - 0.5;
                        let dv = (sv as f64 + 0.5) / samples as f64 - 0.5;
                        let ray = camera
                            .unproject_normalized(u as f64 + du, v as f64 + dv)
                            .map_or([f64::NAN; 2], |(x, y)| [x, y]);
                        xy.push(ray);
                    }
                }
            }
        }
        Self { samples, xy }
    }

    /// The mean of `shade` over each pixel's rays.
    fn render(&self, mut shade: impl FnMut([f64; 2]) -> f64) -> Vec<f64> {
        let n = self.samples * self.samples;
        self.xy
            .chunks_exact(n)
            .map(|rays| rays.iter().map(|r| shade(*r)).sum::<f64>() / n as f64)
            .collect()
    }
}

/// Where a ray `(x, y, 1)` of a camera meets the board: board `(x, y)` and
/// the depth, or `None` when it meets the plane behind the camera.
fn board_hit(camera_from_board: &Pose, ray: [f64; 2]) -> Option<(f64, f64, f64)> {
    let normal = camera_from_board.rotation * Vector3::z();
    let distance = normal.dot(&camera_from_board.translation.vector);
    let r = Vector3::new(ray[0], ray[1], 1.0);
    let z = distance / normal.dot(&r);
    if z.is_nan() || z <= 0.0 {
        return None;
    }
    let p = camera_from_board.inverse_transform_point(&Point3::from(r * z));
    Some((p.x, p.y, z))
}

/// The board's reflectance at board `(x, y)`, `None` off its paper.
fn reflectance(board: &Board, x: f64, y: f64) -> Option<f64> {
    let s = board.square_m;
    let (x0, y0) = (-1.5 * s, -1.5 * s);
    let (x1, y1) = ((board.cols as f64 + 0.5) * s, (board.rows as f64 + 0.5) * s);
    if !(x0..=x1).contains(&x) || !(y0..=y1).contains(&y) {
        return None;
    }
    let printed =
        (-s..=board.cols as f64 * s).contains(&x) && (-s..=board.rows as f64 * s).contains(&y);
    let dark = printed && ((x / s).floor() as i64 + (y / s).floor() as i64) % 2 == 0;
    Some(if dark { 0.08 } else { 0.85 })
}

/// The wall behind: a plain, softly lit grey.
fn wall(ray: [f64; 2]) -> f64 {
    0.45 + 0.08 * (3.0 * ray[0]).sin() * (2.0 * ray[1]).cos()
}

/// A Gaussian blur of a `width`-wide image ([`Grey`]'s, edges clamped).
fn blur(image: &[f64], width: usize, sigma: f64) -> Vec<f64> {
    let grey = Grey {
        width,
        height: image.len() / width,
        data: image.iter().map(|v| *v as f32).collect(),
    };
    grey.blurred(sigma)
        .data
        .iter()
        .map(|v| f64::from(*v))
        .collect()
}

/// Renders calibration views of `board`.
pub struct Renderer {
    pub truth: Truth,
    pub board: Board,
    color_rays: Rays,
    ir_rays: Rays,
    depth_rays: Rays,
}

impl Renderer {
    pub fn new(truth: Truth, board: Board) -> Self {
        let depth = truth.depth();
        Self {
            color_rays: Rays::new(&truth.color, COLOR_SIZE, 3),
            ir_rays: Rays::new(&truth.ir, IR_SIZE, 3),
            depth_rays: Rays::new(&depth, DEPTH_SIZE, 1),
            truth,
            board,
        }
    }

    /// `n` views with the whole board (and a square around it) in both
    /// cameras, `distance_m` away from the IR camera, tilted up to about 40°.
    pub fn random_poses(&self, n: usize, distance_m: (f64, f64), seed: u64) -> Vec<Pose> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let s = self.board.square_m;
        let centre = Vector3::new(
            (self.board.cols - 1) as f64 * s / 2.0,
            (self.board.rows - 1) as f64 * s / 2.0,
            0.0,
        );
        // The paper's corners.
        let (x0, x1) = (-1.5 * s, (self.board.cols as f64 + 0.5) * s);
        let (y0, y1) = (-1.5 * s, (self.board.rows as f64 + 0.5) * s);
        let outline = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)].map(|(x, y)| Point3::new(x, y, 0.0));
        let inside = |camera: &Intrinsics, pose: &Pose, (w, h): (usize, usize)| {
            outline.iter().all(|p| {
                camera.project(&(pose * p)).is_some_and(|(u, v)| {
                    (4.0..w as f64 - 5.0).contains(&u) && (4.0..h as f64 - 5.0).contains(&v)
                })
            })
        };
        let mut poses = Vec::with_capacity(n);
        while poses.len() < n {
            let k = poses.len();
            let z = if n > 1 {
                distance_m.0 + (distance_m.1 - distance_m.0) * k as f64 / (n - 1) as f64
            } else {
                distance_m.0
            };
            let tilt = Vector3::new(
                rng.random_range(-0.7..0.7),
                rng.random_range(-0.7..0.7),
                rng.random_range(-0.4..0.4),
            );
            let r = UnitQuaternion::from_scaled_axis(tilt);
            let at = Vector3::new(
                rng.random_range(-0.3..0.3) * z,
                rng.random_range(-0.2..0.2) * z,
                z,
            );
            let pose = Pose::from_parts((at - r * centre).into(), r);
            let color_pose = self.truth.color_from_ir * pose;
            if inside(&self.truth.ir, &pose, IR_SIZE)
                && inside(&self.truth.color, &color_pose, COLOR_SIZE)
            {
                poses.push(pose);
            }
        }
        poses
    }

    /// The three images of the board at `ir_from_board`, with noise from `seed`.
    pub fn view(&self, ir_from_board: &Pose, seed: u64) -> View {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let board = &self.board;
        let color_from_board = self.truth.color_from_ir * ir_from_board;
        let light = |x: f64, y: f64| 0.85 + 0.15 * (x * 2.0).cos() * (y * 1.5).cos();
        let scene = |pose: &Pose, ray: [f64; 2]| {
            board_hit(pose, ray)
                .and_then(|(x, y, _)| reflectance(board, x, y).map(|r| r * light(x, y)))
                .unwrap_or_else(|| wall(ray))
        };

        // Colour: a little lens blur and sensor noise, slightly warm.
        let grey = blur(
            &self.color_rays.render(|r| scene(&color_from_board, r)),
            COLOR_SIZE.0,
            0.6,
        );
        let noise = Normal::new(0.0, 2.0).expect("σ > 0");
        let mut color = Vec::with_capacity(grey.len() * 3);
        for g in &grey {
            for tint in [1.0, 0.95, 0.85] {
                let value = 15.0 + 225.0 * g * tint + noise.sample(&mut rng);
                color.push(value.round().clamp(0.0, 255.0) as u8);
            }
        }

        // IR: dim, with the lamp's speckle (multiplicative, about a pixel
        // across) and read noise.
        let clean = self.ir_rays.render(|r| scene(ir_from_board, r));
        let gamma = Gamma::new(6.0, 1.0 / 6.0).expect("valid shape");
        let speckle: Vec<f64> = (0..clean.len()).map(|_| gamma.sample(&mut rng)).collect();
        let speckle = blur(&speckle, IR_SIZE.0, 0.7);
        let lit: Vec<f64> = clean.iter().zip(&speckle).map(|(c, s)| c * s).collect();
        let lit = blur(&lit, IR_SIZE.0, 0.7);
        let read = Normal::new(0.0, 1.5).expect("σ > 0");
        let ir = lit
            .iter()
            .map(|v| {
                (6.0 + 60.0 * v + read.sample(&mut rng))
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect();

        // Disparity of the board over the wall 3.5 m away, with d' noise and
        // the sensor's rounding to whole steps.
        let model = &self.truth.disparity;
        let d_noise = Normal::new(0.0, model.sigma).expect("σ > 0");
        let depth = self.depth_rays.render(|r| {
            board_hit(ir_from_board, r)
                .filter(|(x, y, _)| reflectance(board, *x, *y).is_some())
                .map_or(3.5, |(_, _, z)| z)
        });
        let disparity: Vec<u16> = depth
            .iter()
            .map(|z| {
                let d = model.disparity_of_depth(*z) + d_noise.sample(&mut rng);
                if d.is_finite() {
                    d.round().clamp(0.0, f64::from(RAW_DISPARITY_NO_DATA - 1)) as u16
                } else {
                    RAW_DISPARITY_NO_DATA
                }
            })
            .collect();

        View {
            ir_from_board: *ir_from_board,
            color: RgbImage {
                width: COLOR_SIZE.0,
                height: COLOR_SIZE.1,
                data: color.into(),
            },
            ir,
            disparity: DepthImage {
                width: DEPTH_SIZE.0,
                height: DEPTH_SIZE.1,
                data: disparity.into(),
                units: DepthUnits::RawDisparity,
            },
        }
    }

    /// The board's inner corners as `camera` sees them at `camera_from_board`.
    pub fn corners(camera: &Intrinsics, board: &Board, camera_from_board: &Pose) -> Vec<[f64; 2]> {
        board
            .corners()
            .iter()
            .filter_map(|p| camera.project(&(camera_from_board * Point3::new(p.x, p.y, 0.0))))
            .map(|(u, v)| [u, v])
            .collect()
    }
}

/// Writes `n` views (`distance_m` away, poses and noise from `seed`) as a
/// calibration-views directory `dir` (`color/NNN.png`, `ir/NNN.png`,
/// `depth/NNN.pgm`) and the calibration they were made with as
/// `dir/truth.toml`.
pub fn write_views(
    renderer: &Renderer,
    dir: &std::path::Path,
    n: usize,
    distance_m: (f64, f64),
    seed: u64,
) -> Result<(), String> {
    let folder = |name: &str| -> Result<std::path::PathBuf, String> {
        let f = dir.join(name);
        std::fs::create_dir_all(&f).map_err(|e| format!("cannot create {}: {e}", f.display()))?;
        Ok(f)
    };
    let (color, ir, depth) = (folder("color")?, folder("ir")?, folder("depth")?);
    let save = |path: std::path::PathBuf, data: &[u8], size, grey| {
        super::views::write_png(&path, data, size, grey).map_err(|e| e.to_string())
    };
    for (k, pose) in renderer
        .random_poses(n, distance_m, seed)
        .iter()
        .enumerate()
    {
        let view = renderer.view(pose, seed.wrapping_mul(1000).wrapping_add(k as u64));
        let stem = format!("{k:03}");
        save(
            color.join(format!("{stem}.png")),
            &view.color.data,
            COLOR_SIZE,
            false,
        )?;
        save(ir.join(format!("{stem}.png")), &view.ir, IR_SIZE, true)?;
        crate::frame::pnm::write_disparity_pgm(&depth.join(format!("{stem}.pgm")), &view.disparity)
            .map_err(|e| e.to_string())?;
    }
    let write = |name: &str, text: String| {
        let path = dir.join(name);
        crate::io::write_atomically(&path, text.as_bytes()).map_err(|e| e.to_string())
    };
    write("truth.toml", renderer.truth.calibration().to_toml())?;
    write("truth.json", renderer.truth.to_json())
}
