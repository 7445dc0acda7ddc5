#!/usr/bin/env python3
"""OpenCV's calibration of the same calibration-views directory as
`kinectd calibrate`, side by side with kinectd's result (and the truth, for
rendered views).

    cargo run --release --example calibration_views -- DIR 20 1
    kinectd calibrate DIR --board 9x6 --square-mm 40 --out DIR/calibration.toml
    python3 benches/opencv_calibrate.py DIR [--board 9x6 --square-mm 40]

Needs cv2 and numpy (pip install opencv-python-headless numpy); not a
dependency of the crate. OpenCV finds the corners itself
(findChessboardCorners with adaptive thresholds, then cornerSubPix), then
calibrates each camera (calibrateCameraExtended, which gives the standard
deviations) and the pair (stereoCalibrate, intrinsics refined from each
camera's own calibration, as kinectd does). Prints, per parameter,
kinectd's value ± σ, OpenCV's value (± σ where OpenCV gives one), their
difference in kinectd's σ, and the truth when DIR/truth.json exists.
"""
import argparse
import json
import math
import pathlib
import sys

import cv2
import numpy as np

parser = argparse.ArgumentParser()
parser.add_argument("dir", type=pathlib.Path)
parser.add_argument("--board", default="9x6")
parser.add_argument("--square-mm", type=float, default=40.0)
parser.add_argument("--kinectd-json", type=pathlib.Path,
                    help="kinectd's .json (default DIR/calibration.json)")
args = parser.parse_args()
cols, rows = (int(v) for v in args.board.lower().split("x"))
square = args.square_mm / 1000.0
object_points = np.zeros((cols * rows, 3), np.float32)
object_points[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square


def views(folder):
    out = {}
    for path in sorted((args.dir / folder).glob("*")):
        if path.suffix.lower() in (".png", ".ppm", ".pgm"):
            out[path.stem] = path
    return out


def corners(path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None, None
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, c = cv2.findChessboardCorners(image, (cols, rows), flags=flags)
    if not found:
        return None, image.shape[::-1]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
    c = cv2.cornerSubPix(image, c, (5, 5), (-1, -1), criteria)
    return c, image.shape[::-1]


def calibrate(found, size):
    stems = sorted(found)
    rms, k, d, _, _, std_in, _, per_view = cv2.calibrateCameraExtended(
        [object_points] * len(stems), [found[s] for s in stems], size, None, None)
    d = d.ravel()
    values = [k[0, 0], k[1, 1], k[0, 2], k[1, 2], d[0], d[1], d[2], d[3], d[4]]
    return dict(zip(NAMES, zip(values, std_in.ravel()[:9]))), k, d, rms


NAMES = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
color_files, ir_files = views("color"), views("ir")
found = {"color": {}, "ir": {}}
sizes = {}
for name, files in (("color", color_files), ("ir", ir_files)):
    for stem, path in files.items():
        c, size = corners(path)
        if size is not None:
            sizes[name] = size
        if c is not None:
            found[name][stem] = c
    print(f"OpenCV {cv2.__version__} found the board in {len(found[name])} of "
          f"{len(files)} {name} views")

kinectd = json.loads((args.kinectd_json or args.dir / "calibration.json").read_text())
truth_path = args.dir / "truth.json"
truth = json.loads(truth_path.read_text()) if truth_path.exists() else None


def row(label, ours, cv_value, cv_sigma, true, scale=1.0, digits=4):
    value, sigma = ours["value"] * scale, (ours["sigma"] or math.nan) * scale
    cv_value *= scale
    diff = (cv_value - value) / sigma if sigma else math.nan
    cv = f"{cv_value:.{digits}f}" + (f" ± {cv_sigma * scale:.{digits}f}" if cv_sigma is not None else "")
    t = f"{true * scale:.{digits}f}" if true is not None else "-"
    print(f"  {label:<10}{value:>14.{digits}f} ± {sigma:<10.{digits}f}{cv:>26}{diff:>+9.2f}σ{t:>14}")


header = f"  {'':<10}{'kinectd':>27}{'':<1}{'OpenCV':>25}{'diff':>10}{'truth':>14}"
cams = {}
for name in ("color", "ir"):
    if len(found[name]) < 3 or not kinectd[name]["calibrated"]:
        print(f"{name}: not compared (OpenCV found {len(found[name])} views; "
              f"kinectd calibrated: {kinectd[name]['calibrated']})")
        continue
    params, k, d, rms = calibrate(found[name], sizes[name])
    cams[name] = (k, d)
    # Like with like: OpenCV's one-camera calibration against kinectd's
    # camera alone (before the joint adjustment), when there was one.
    ours = kinectd[name].get("alone") or kinectd[name]
    print(f"\n{name} camera alone: RMS kinectd {ours['rms_px']:.4f} px, OpenCV {rms:.4f} px")
    print(header)
    for n in NAMES:
        true = truth[name][n] if truth else None
        row(n, ours["parameters"][n], params[n][0], params[n][1], true,
            digits=3 if n in ("fx", "fy", "cx", "cy") else 5)

pairs = sorted(set(found["color"]) & set(found["ir"]))
if "color" in cams and "ir" in cams and kinectd.get("stereo") and pairs:
    ir_points, color_points = [], []
    for s in pairs:
        a, b = found["ir"][s], found["color"][s]
        # OpenCV may order a board from either end; the two cameras look
        # the same way, so corner 0 → last points alike in both.
        if np.dot((a[-1] - a[0]).ravel(), (b[-1] - b[0]).ravel()) < 0:
            a = a[::-1].copy()
        ir_points.append(a)
        color_points.append(b)
    (k_ir, d_ir), (k_c, d_c) = cams["ir"], cams["color"]
    rms, k_ir2, d_ir2, k_c2, d_c2, r, t, _, _ = cv2.stereoCalibrate(
        [object_points] * len(pairs), ir_points, color_points, k_ir, d_ir, k_c, d_c,
        sizes["ir"], flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-12))
    # ω φ κ with R = Rz(κ)·Ry(φ)·Rx(ω), as calibration.toml.
    omega = math.atan2(r[2, 1], r[2, 2])
    phi = -math.asin(max(-1.0, min(1.0, r[2, 0])))
    kappa = math.atan2(r[1, 0], r[0, 0])
    st = kinectd["stereo"]
    print(f"\ncolour from IR: {len(pairs)} pairs, RMS kinectd {st['rms_px']:.4f} px, "
          f"OpenCV {rms:.4f} px (OpenCV gives no σ here)")
    print(header)
    deg = 180.0 / math.pi
    for label, key, cv_value in (("ω (°)", "omega_rad", omega), ("φ (°)", "phi_rad", phi),
                                 ("κ (°)", "kappa_rad", kappa)):
        row(label, st[key], cv_value, None, truth["stereo"][key] if truth else None, deg)
    for k, key in enumerate(("tx_m", "ty_m", "tz_m")):
        row(key[:2] + " (mm)", st[key], float(t[k, 0]), None,
            truth["stereo"][key] if truth else None, 1000.0, 3)
    for name, k, d in (("color", k_c2, d_c2), ("ir", k_ir2, d_ir2)):
        d = d.ravel()
        values = [k[0, 0], k[1, 1], k[0, 2], k[1, 2], d[0], d[1], d[2], d[3], d[4]]
        print(f"\n{name} camera adjusted with the pair: RMS kinectd {kinectd[name]['rms_px']:.4f} px")
        print(header)
        for n, v in zip(NAMES, values):
            row(n, kinectd[name]["parameters"][n], float(v), None,
                truth[name][n] if truth else None,
                digits=3 if n in ("fx", "fy", "cx", "cy") else 5)
sys.exit(0)
