#!/usr/bin/env python3
"""kinectd's mesh against Open3D 0.20's VoxelBlockGrid TSDF, on the same
frames at the same poses, interleaved in one run (#30).

    python3 benches/open3d_tsdf.py OUT [--kinectd BIN] [--voxel-mm 10] [--rounds 3]

OUT is a `kinectd replay` output directory of a TUM-layout recording (its
report.json names the recording, its trajectory.tum holds the poses). Needs
`pip install open3d-cpu==0.20.0` (numpy comes with it).

- The frames: trajectory.tum's, thinned by kinectd's own mesh gate (the
  first, then each that moved 5 cm or turned 5 degrees from the last kept:
  `[mesh] min_motion_m`, `min_motion_deg`), each matched to its depth and
  colour files by time as kinectd pairs them (nearest, within 20 ms).
- Open3D gets what kinectd's fusion sees: the 16-bit depth PNG (value /
  5000 = metres, Open3D's depth_scale), undistorted here through calibration.toml's Brown
  model (OpenCV's convention, nearest sample: Open3D has no distortion),
  depth 0.4-4.0 m (`[mesh] min_depth_m`, `max_depth_m`), the pose
  camera-to-world inverted into Open3D's extrinsic. Colour is integrated
  too, with the colour camera's intrinsics (registered recordings; on
  unregistered ones Open3D's colour is off, its geometry and time are not).
  Open3D's settings are those of its reconstruction system (16^3 blocks,
  trunc_voxel_multiplier 8) but for the extraction's weight threshold,
  which is matched to kinectd's: Open3D keeps a voxel whose weight (its
  count of frames) is *above* the threshold, so kinectd's
  `[mesh] min_observations` m is Open3D's m - 0.5 (its reconstruction
  system's 3 keeps voxels 4 frames saw; one frame gives an empty mesh at
  1). Environment: O3D_WEIGHT_THRESHOLD, O3D_TRUNC_VOXELS (8),
  O3D_BLOCK_COUNT (20000), O3D_SAVE=FILE.ply (Open3D's mesh),
  O3D_NO_UNDISTORT.
- Timed: Open3D's integrate (block coordinates + integrate) and
  extract_triangle_mesh, its images already in memory; kinectd's mesh
  phase as `kinectd mesh OUT` reports it in report.json
  (post_session.mesh: reading and decoding the PNGs, which overlaps the
  fusion, then the surface), and the integrating and extracting within
  it. Rounds alternate kinectd, Open3D; medians reported.
- Compared: the Chamfer distance between the two meshes' vertices, each
  way (mean nearest-neighbour distance) and their mean; kinectd keeps only
  surface its voxels observed and removes fragments under 200 triangles,
  so the Open3D -> kinectd way also counts what Open3D extrapolates.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import tomllib

import numpy as np
import open3d as o3d
import open3d.core as o3c

TUM_DEPTH_PER_METRE = 5000.0


def read_tum(path):
    rows = []
    for line in open(path):
        if line.startswith("#") or not line.strip():
            continue
        v = [float(x) for x in line.split()]
        rows.append((v[0], np.array(v[1:4]), np.array(v[4:8])))
    return rows


def matrix(t, q):
    x, y, z, w = q / np.linalg.norm(q)
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def gate(poses, min_m, min_deg):
    """kinectd's MotionSelector: the first, then each past the gate from the last kept."""
    kept, last = [], None
    for stamp, m in poses:
        if last is not None:
            rel = np.linalg.inv(last) @ m
            angle = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
            if np.linalg.norm(rel[:3, 3]) < min_m and angle < min_deg:
                continue
        kept.append((stamp, m))
        last = m
    return kept


def listing(root, name):
    out = []
    for line in open(os.path.join(root, name)):
        if line.startswith("#") or not line.strip():
            continue
        stamp, file = line.split()[:2]
        out.append((float(stamp), os.path.join(root, file)))
    return out


def nearest(items, stamp, max_dt=0.02):
    best = min(items, key=lambda it: abs(it[0] - stamp))
    return best[1] if abs(best[0] - stamp) <= max_dt else None


def undistort_map(cam, width, height):
    """For each pixel of the ideal (undistorted) image, the distorted pixel it
    comes from (OpenCV's Brown model: k1 k2 p1 p2 k3), nearest."""
    fx, fy, cx, cy = cam["fx"], cam["fy"], cam["cx"], cam["cy"]
    k1, k2, p1, p2, k3 = (list(cam.get("distortion", [])) + [0.0] * 5)[:5]
    if os.environ.get("O3D_NO_UNDISTORT"):
        k1 = k2 = p1 = p2 = k3 = 0.0
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    ud, vd = np.rint(xd * fx + cx).astype(int), np.rint(yd * fy + cy).astype(int)
    inside = (ud >= 0) & (ud < width) & (vd >= 0) & (vd < height)
    return np.where(inside, vd * width + ud, -1)


def remap(image, where):
    flat = image.reshape(-1, *image.shape[2:])
    out = flat[np.maximum(where, 0)].reshape(*where.shape, *image.shape[2:])
    out[where < 0] = 0
    return np.ascontiguousarray(out)


def intrinsic(cam):
    return o3c.Tensor(np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]]),
                      o3c.float64)


def open3d_mesh(frames, depth_cam, color_cam, voxel_m, min_depth, max_depth, weight_threshold):
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel_m,
        block_resolution=16,
        block_count=int(os.environ.get("O3D_BLOCK_COUNT", "20000")),
        device=o3c.Device("CPU:0"),
    )
    kd, kc = intrinsic(depth_cam), intrinsic(color_cam)
    trunc = float(os.environ.get("O3D_TRUNC_VOXELS", "8"))
    t = time.perf_counter()
    for depth, color, world_from_camera in frames:
        extrinsic = o3c.Tensor(np.linalg.inv(world_from_camera), o3c.float64)
        coords = vbg.compute_unique_block_coordinates(depth, kd, extrinsic, TUM_DEPTH_PER_METRE, max_depth, trunc)
        vbg.integrate(coords, depth, color, kd, kc, extrinsic, TUM_DEPTH_PER_METRE, max_depth, trunc)
    fusion = time.perf_counter() - t
    t = time.perf_counter()
    print(f"  Open3D: {vbg.hashmap().size()} blocks of capacity {vbg.hashmap().capacity()}")
    mesh = vbg.extract_triangle_mesh(weight_threshold=weight_threshold)
    extraction = time.perf_counter() - t
    return mesh, fusion, extraction


def kinectd_mesh(binary, out, config):
    t = time.perf_counter()
    extra = ["--config", config] if config else []
    subprocess.run([binary, "mesh", out, *extra], check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    stats = json.load(open(os.path.join(out, "report.json")))["post_session"]["mesh"]
    return stats, wall


def to_surface(points, mesh):
    """Each point's distance to the nearest point of `mesh`'s triangles."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene.compute_distance(o3c.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def read_ply_mesh(path):
    with open(path, "rb") as f:
        header = b""
        while not header.endswith(b"end_header\n"):
            header += f.readline()
        lines = header.decode().splitlines()
        n = int([l for l in lines if l.startswith("element vertex")][0].split()[2])
        m = int([l for l in lines if l.startswith("element face")][0].split()[2])
        v = np.frombuffer(f.read(n * 15), dtype=np.dtype([("p", "<f4", 3), ("c", "u1", 3)]))
        t = np.frombuffer(f.read(m * 13), dtype=np.dtype([("n", "u1"), ("i", "<i4", 3)]))
    out = o3d.t.geometry.TriangleMesh()
    out.vertex.positions = o3c.Tensor(np.ascontiguousarray(v["p"]))
    out.triangle.indices = o3c.Tensor(np.ascontiguousarray(t["i"]))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--kinectd", default=os.path.join(os.path.dirname(__file__), "../target/release/kinectd"))
    ap.add_argument("--voxel-mm", type=float, default=10.0)
    ap.add_argument("--config", help="a kinectd config for `kinectd mesh`")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-motion-m", type=float, help="the gate (default: the config's mesh.min_motion_m)")
    ap.add_argument("--min-motion-deg", type=float, help="the gate (default: the config's mesh.min_motion_deg)")
    args = ap.parse_args()
    voxel_m = args.voxel_mm / 1000.0
    report = json.load(open(os.path.join(args.out, "report.json")))
    rec = report["input"].get("path") or report["input"].get("dir")
    if not rec or not os.path.isfile(os.path.join(rec, "depth.txt")):
        sys.exit(f"{args.out}: its recording ({rec}) is not in the TUM layout this script reads")
    calib = tomllib.load(open(os.path.join(rec, "calibration.toml"), "rb"))
    # The replay's [mesh] settings, under those of --config (which
    # `kinectd mesh` is run with), so both fuse alike.
    mesh_cfg = dict(report["config"]["mesh"])
    if args.config:
        mesh_cfg.update(tomllib.load(open(args.config, "rb")).get("mesh", {}))
    if abs(mesh_cfg["voxel_m"] - voxel_m) > 1e-9:
        sys.exit(f"{args.out} was meshed at {mesh_cfg['voxel_m']} m; run with --voxel-mm {mesh_cfg['voxel_m'] * 1e3:g}")
    min_depth, max_depth = mesh_cfg["min_depth_m"], mesh_cfg["max_depth_m"]
    poses = [(s, matrix(t, q)) for s, t, q in read_tum(os.path.join(args.out, "trajectory.tum"))]
    min_m = mesh_cfg["min_motion_m"] if args.min_motion_m is None else args.min_motion_m
    min_deg = mesh_cfg["min_motion_deg"] if args.min_motion_deg is None else args.min_motion_deg
    kept = gate(poses, min_m, min_deg)
    depths, colours = listing(rec, "depth.txt"), listing(rec, "rgb.txt")
    frames, where_d, where_c = [], None, None
    for stamp, m in kept:
        dpath = nearest(depths, stamp)
        cpath = nearest(colours, stamp)
        if dpath is None or cpath is None:
            continue
        d = np.asarray(o3d.io.read_image(dpath)).astype(np.uint16)
        c = np.asarray(o3d.io.read_image(cpath))
        if where_d is None:
            where_d = undistort_map(calib["depth"], d.shape[1], d.shape[0])
            where_c = undistort_map(calib["color"], c.shape[1], c.shape[0])
        d = remap(d, where_d)
        metres = d / TUM_DEPTH_PER_METRE
        d[(metres < min_depth) | (metres > max_depth)] = 0
        c = remap(c, where_c)
        frames.append((o3d.t.geometry.Image(o3c.Tensor(d)), o3d.t.geometry.Image(o3c.Tensor(c)), m))
    weight_threshold = float(os.environ.get("O3D_WEIGHT_THRESHOLD", mesh_cfg["min_observations"] - 0.5))
    print(f"{args.out}: {len(frames)} frames of {len(poses)} (kinectd's mesh gate), "
          f"{args.voxel_mm:g} mm voxels, Open3D {o3d.__version__} (weight above {weight_threshold:g}), "
          f"{os.cpu_count()} cores")
    k_phase, k_compute, k_wall, o_total = [], [], [], []
    for _ in range(args.rounds):
        stats, wall = kinectd_mesh(args.kinectd, args.out, args.config)
        k_phase.append((stats["fusion_ms"] + stats["extraction_ms"]) / 1e3)
        k_compute.append((stats["integration_ms"] + stats["extraction_ms"]) / 1e3)
        k_wall.append(wall)
        mesh, fusion, extraction = open3d_mesh(frames, calib["depth"], calib["color"], voxel_m, min_depth, max_depth,
                                               weight_threshold)
        o_total.append(fusion + extraction)
        print(f"  round: kinectd {k_phase[-1]:.2f} s (integrating {k_compute[-1]:.2f} s of it; "
              f"`kinectd mesh` wall {wall:.2f} s, {stats['frames']} frames), "
              f"Open3D {fusion:.2f} + {extraction:.2f} s (images in memory)")
    ko, oo = statistics.median(k_phase), statistics.median(o_total)
    kc = statistics.median(k_compute)
    print(f"median: kinectd mesh phase {ko:.2f} s (integrating and extracting {kc:.2f} s, its reading alongside); "
          f"Open3D integrate+extract {oo:.2f} s")
    print(f"ratio kinectd/Open3D: {ko / oo:.2f} (kinectd reading its PNGs, Open3D's images in memory)")
    if os.environ.get("O3D_SAVE"):
        o3d.io.write_triangle_mesh(os.environ["O3D_SAVE"], mesh.to_legacy())
    ours = read_ply_mesh(os.path.join(args.out, "mesh.ply"))
    theirs = o3d.t.geometry.TriangleMesh()
    theirs.vertex.positions = mesh.vertex.positions.to(o3c.float32)
    theirs.triangle.indices = mesh.triangle.indices.to(o3c.int32)
    a = to_surface(ours.vertex.positions.numpy(), theirs)
    b = to_surface(theirs.vertex.positions.numpy(), ours)
    print(f"vertices: kinectd {len(a)}, Open3D {len(b)}")
    for name, d in (("kinectd -> Open3D", a), ("Open3D -> kinectd", b)):
        print(f"  {name}: mean {d.mean() * 1e3:.2f} mm, median {np.median(d) * 1e3:.2f}, "
              f"p90 {np.percentile(d, 90) * 1e3:.2f}; {np.mean(d > 2 * voxel_m) * 100:.1f} % "
              f"farther than 2 voxels (surface only one has)")
    chamfer = (a.mean() + b.mean()) / 2
    near = (a[a <= 2 * voxel_m].mean() + b[b <= 2 * voxel_m].mean()) / 2
    print(f"chamfer (vertex to surface, both ways): {chamfer * 1e3:.2f} mm = {chamfer / voxel_m:.2f} voxel; "
          f"over the surface both have (within 2 voxels): {near * 1e3:.2f} mm = {near / voxel_m:.2f} voxel")

if __name__ == "__main__":
    main()
