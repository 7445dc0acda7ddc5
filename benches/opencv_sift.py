#!/usr/bin/env python3
"""OpenCV's SIFT on the same frame as `cargo bench --bench sift`, one thread.

Run by that bench when python3 has cv2 (pip install opencv-python-headless);
prints one line: version, median ms over 30 runs, keypoint count.
"""
import statistics
import sys
import time

import cv2

cv2.setNumThreads(1)
image = cv2.imread(sys.argv[1], cv2.IMREAD_GRAYSCALE)
if image is None:
    sys.exit(f"cannot read {sys.argv[1]}")
sift = cv2.SIFT_create()  # defaults: 3 layers, contrast 0.04, edge 10, σ 1.6, doubled first octave
keypoints, _ = sift.detectAndCompute(image, None)
times = []
for _ in range(30):
    t = time.perf_counter()
    keypoints, _ = sift.detectAndCompute(image, None)
    times.append((time.perf_counter() - t) * 1e3)
print(f"OpenCV {cv2.__version__} SIFT (1 thread, upsampled first octave): "
      f"median {statistics.median(times):.1f} ms, {len(keypoints)} keypoints")
