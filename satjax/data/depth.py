"""Sparse depth maps: points splatted into pixels, and resizing that keeps every valid point.

Lidar depth is sparse (a few % of the pixels); a nearest-neighbour resize samples the output pixels'
centres and loses almost all of it when shrinking. These functions move each valid point into the
output pixel that contains it instead; where several land in one pixel, the nearest (smallest
depth) wins, as in the KITTI depth maps. 0 = invalid throughout.
"""

import cv2
import numpy as np


def splat_depth(uv, depth, image_hw, scale_xy=(1.0, 1.0), min_depth=1e-3) -> np.ndarray:
  """Nearest point per pixel: (P, 2) continuous (u, v) at full size, scaled by scale_xy into an
  image_hw grid (pixel = floor(u * sx), as the KITTI depth maps store floor(u)). (H, W) float32."""
  h, w = image_hw
  col = np.floor(uv[:, 0] * scale_xy[0])
  row = np.floor(uv[:, 1] * scale_xy[1])
  ok = (depth > min_depth) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
  idx = row[ok].astype(np.int64) * w + col[ok].astype(np.int64)
  flat = np.full(h * w, np.inf)
  np.minimum.at(flat, idx, depth[ok])
  flat[np.isinf(flat)] = 0.0
  return flat.reshape(h, w).astype(np.float32)


def resize_depth(depth: np.ndarray, out_hw) -> np.ndarray:
  """(H, W) -> out_hw without mixing valid and invalid pixels.

  A sparse map (under half its pixels valid: lidar) that shrinks moves every valid pixel to the
  output pixel containing its centre (the nearest wins). A dense one (rendered or completed depth),
  or one that grows, is resampled nearest-neighbour like the label maps, so it stays aligned with
  them pixel for pixel.
  """
  h, w = depth.shape
  out_h, out_w = int(out_hw[0]), int(out_hw[1])
  if (out_h >= h and out_w >= w) or np.count_nonzero(depth > 0) > 0.5 * depth.size:
    return cv2.resize(depth, (out_w, out_h), interpolation=cv2.INTER_NEAREST_EXACT)
  rows, cols = np.nonzero(depth > 0)
  uv = np.stack([cols + 0.5, rows + 0.5], 1)
  return splat_depth(uv, depth[rows, cols], (out_h, out_w), (out_w / w, out_h / h))
