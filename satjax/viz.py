"""Pictures of what the model does: host-side numpy and cv2, plain arrays in, RGB uint8 images out.

* Localisation (the paper's Fig. 1C and Fig. 5): `localization_overlay`, `localization_figure`.
* Depth (the monocular depth figure): `depth_range`, `depth_image`, `depth_error_image`,
  `depth_panel`.
* The BEV-to-satellite correlation map: `correlation_image`.
* Point clouds: `write_ply`, `read_ply` (binary little-endian PLY), `render_points` (a preview).
* Training curves of a metrics.jsonl: `read_metrics`, `plot_curves`.
* `save_png` writes any of these images (or a float [0, 1] one).

Frames and pixels are those of docs/conventions.md: a satellite-frame point (x, y) lies at the
continuous patch pixel (col, row) = (S/2 + x/m, S/2 - y/m), in pixel (floor(row), floor(col)); a
yaw is counter-clockwise from +x (image right), so it points along (cos, -sin) in image (col, row).
cv2 draws with pixel centres on integers, hence the 1/2 subtracted before every drawing call.

Colours: images are float in [0, 1] or uint8, RGB (channels as the arrays hold them; only `save_png`
swaps to cv2's BGR). Invalid pixels (no depth, no ground truth) are black in every map.

No jax here: the arrays are numpy ones (pass `jax.device_get` results); `correlation_image` calls
the geometry of the `satjax.bev.Search` it is given.
"""

import math
import pathlib
from typing import Mapping, Optional, Sequence

import cv2
import numpy as np

from satjax import writer

# Pose markers: colour (RGB) and shape. The colours appear in none of the colour maps below.
TRUE_COLOR = (0, 220, 0)  # ring
ESTIMATE_COLOR = (255, 40, 40)  # disc
GPS_COLOR = (255, 200, 0)  # diamond
_POSE_STYLES = {"true": (TRUE_COLOR, "ring"), "estimate": (ESTIMATE_COLOR, "disc"),
                "gps": (GPS_COLOR, "diamond")}
_POSE_LABELS = {"true": "true", "estimate": "estimate", "gps": "GPS prior"}
CURVE_COLOR = (31, 119, 180)

_SHIFT = 4  # cv2 fixed-point bits: shapes are drawn at 1/16-pixel precision
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _lut(anchors: Sequence[Sequence[int]]) -> np.ndarray:
  """(256, 3) uint8 colour map through evenly spaced RGB anchors, linear in between."""
  a = np.asarray(anchors, np.float64)  # (K, 3)
  t = np.linspace(0.0, 1.0, 256)
  knots = np.linspace(0.0, 1.0, len(a))
  return np.round(np.stack([np.interp(t, knots, a[:, c]) for c in range(3)], -1)).astype(np.uint8)


# Viridis-like (dark purple -> yellow), lightness increasing: near depth and low correlation
# distance are the bright end. Reds-like (white -> dark red), lightness decreasing: larger errors
# are darker, as the paper's figure. Neither reaches black, which marks invalid pixels.
VIRIDIS = _lut([(68, 1, 84), (71, 45, 123), (59, 82, 139), (44, 114, 142), (33, 145, 140),
                (39, 173, 129), (92, 200, 99), (170, 220, 50), (253, 231, 37)])
REDS = _lut([(255, 245, 240), (252, 187, 161), (251, 106, 74), (203, 24, 29), (103, 0, 13)])


# --------------------------------------------------------------------------------------------------
# Arrays in, images out


def _as_uint8_image(image, name: str) -> np.ndarray:
  """(H, W) or (H, W, 3), float in [0, 1] or uint8 -> uint8 of the same shape."""
  image = np.asarray(image)
  if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[-1] != 3) or 0 in image.shape:
    raise ValueError(f"{name} must be (H, W) or (H, W, 3), got shape {image.shape}")
  return _to_uint8(image, name)


def _to_uint8(values: np.ndarray, name: str) -> np.ndarray:
  if values.dtype == np.uint8:
    return values
  if not np.issubdtype(values.dtype, np.floating):
    raise ValueError(f"{name} must be float in [0, 1] or uint8, got dtype {values.dtype}")
  if values.size and not (np.all(np.isfinite(values)) and values.min() >= 0 and values.max() <= 1):
    raise ValueError(f"{name}: float values must be finite and in [0, 1], got range "
                     f"[{np.nanmin(values)}, {np.nanmax(values)}]")
  return np.round(values * 255).astype(np.uint8)


def _points_and_colors(points, colors, name: str = "points"):
  """(..., 3) points and optional (..., 3) colours -> (P, 3) float64 and (P, 3) uint8 or None."""
  points = np.asarray(points)
  if points.ndim < 1 or points.shape[-1] != 3:
    raise ValueError(f"{name} must be (..., 3) (x, y, z), got shape {points.shape}")
  if colors is not None:
    colors = np.asarray(colors)
    if colors.shape != points.shape:
      raise ValueError(f"colors must be {points.shape} like {name} (RGB per point), got shape "
                       f"{colors.shape}")
    colors = _to_uint8(colors.reshape(-1, 3), "colors")
  return points.reshape(-1, 3).astype(np.float64), colors


def _pose(pose, name: str) -> np.ndarray:
  pose = np.asarray(pose, np.float64)
  if pose.shape != (3,) or not np.all(np.isfinite(pose)):
    raise ValueError(f"{name} must be a finite (3,) (x, y, yaw), got {pose.tolist()}")
  return pose


def _cv(xy) -> tuple[int, int]:
  """cv2 pixel coordinates (pixel centres on integers) -> cv2's fixed-point drawing coordinates."""
  return tuple(int(round(c * (1 << _SHIFT))) for c in xy)


def _fixed(uv) -> tuple[int, int]:
  """Continuous pixel (u, v) of docs/conventions.md -> cv2's fixed-point drawing coordinates."""
  return _cv((uv[0] - 0.5, uv[1] - 0.5))


def _text(img, text: str, org, scale: float = 0.4, color=(0, 0, 0)):
  """Text with its baseline's left end at org = (x, y) in cv2 integer pixels."""
  cv2.putText(img, text, (int(org[0]), int(org[1])), _FONT, scale, color, 1, cv2.LINE_AA)


def _text_size(text: str, scale: float = 0.4) -> tuple[int, int]:
  (w, h), _ = cv2.getTextSize(text, _FONT, scale, 1)
  return w, h


def _nice_step(span: float, n: int) -> float:
  raw = max(span, 1e-300) / n
  k = 10.0 ** math.floor(math.log10(raw))
  return k * min((s for s in (1, 2, 5, 10) if s * k >= raw), default=10)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
  """Round values (steps of 1, 2 or 5 times a power of ten) in [lo, hi], about n of them."""
  step = _nice_step(hi - lo, n)
  first = math.ceil(lo / step - 1e-9)
  ticks = (first + np.arange(int(math.floor(hi / step + 1e-9)) - first + 1)) * step
  return np.where(np.abs(ticks) < step * 1e-9, 0.0, ticks)


def _splat(canvas: np.ndarray, rows, cols, key, colors, radius: int):
  """Paint colors[i] on a (2 radius + 1)^2 square at integer pixel (rows[i], cols[i]) of canvas.

  A z-buffer: where several points land on one pixel the one with the largest key wins (ties: the
  later point), whatever their order.
  """
  if not (isinstance(radius, int) and radius >= 0):
    raise ValueError(f"the point size (point_px, radius) must be an int >= 0, got {radius!r}")
  H, W = canvas.shape[:2]
  d = np.arange(-radius, radius + 1)
  dr, dc = (a.ravel() for a in np.meshgrid(d, d, indexing="ij"))  # (k,) offsets
  # Clipped before the int cast so far points cannot overflow; they stay outside the canvas.
  rows = np.clip(rows, -radius - 1, H + radius).astype(np.int64)
  cols = np.clip(cols, -radius - 1, W + radius).astype(np.int64)
  rows, cols = (rows[:, None] + dr).ravel(), (cols[:, None] + dc).ravel()  # (P k,)
  owner = np.repeat(np.arange(len(key)), len(dr))  # (P k,) the point of each painted pixel
  inside = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
  flat, owner = rows[inside] * W + cols[inside], owner[inside]
  if not flat.size:  # no point on the canvas (none, or all off it): nothing to paint
    return
  order = np.lexsort((np.asarray(key)[owner], flat))  # by pixel, then key ascending (stable)
  flat, owner = flat[order], owner[order]
  last = np.append(flat[1:] != flat[:-1], True)  # the largest key of each pixel
  canvas.reshape(-1, 3)[flat[last]] = colors[owner[last]]


def _caption(img: np.ndarray, text: str, scale: float = 0.45) -> np.ndarray:
  """img with a white strip above it holding text."""
  h = _text_size(text, scale)[1] + 10
  strip = np.full((h, img.shape[1], 3), 255, np.uint8)
  _text(strip, text, (4, h - 5), scale)
  return np.concatenate([strip, img], axis=0)


def _vstack(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
  """Images stacked top to bottom, left-aligned on white, gap pixels apart."""
  W = max(im.shape[1] for im in images)
  out = []
  for i, im in enumerate(images):
    out.append(np.pad(im, ((0, gap if i < len(images) - 1 else 0), (0, W - im.shape[1]), (0, 0)),
                      constant_values=255))
  return np.concatenate(out, axis=0)


def save_png(path, image) -> pathlib.Path:
  """Write an RGB (H, W, 3) or grey (H, W) image, float in [0, 1] or uint8, as a PNG file.

  Creates the parent folder. Returns the path.
  """
  path = pathlib.Path(path)
  if path.suffix.lower() != ".png":
    raise ValueError(f"save_png: path must end in .png, got {path}")
  image = _as_uint8_image(image, "image")
  path.parent.mkdir(parents=True, exist_ok=True)
  bgr = image[..., ::-1] if image.ndim == 3 else image  # cv2 writes BGR
  if not cv2.imwrite(str(path), np.ascontiguousarray(bgr)):
    raise OSError(f"save_png: cv2 could not write {path}")
  return path


# --------------------------------------------------------------------------------------------------
# Localisation: the reconstruction and the poses on the satellite patch


def _draw_glyph(img: np.ndarray, uv, kind: str, r: float):
  """The shape of a pose marker of radius r centred at continuous pixel uv, outlined in black.

  Rasterised here rather than by cv2 (whose polygon fill is biased by half a pixel): a pixel is
  painted when its centre is inside the shape.
  """
  color, shape = _POSE_STYLES[kind]
  H, W = img.shape[:2]
  reach = math.ceil(1.5 * r + 3)
  i0, i1 = max(0, math.floor(uv[1]) - reach), min(H, math.floor(uv[1]) + reach + 1)
  j0, j1 = max(0, math.floor(uv[0]) - reach), min(W, math.floor(uv[0]) + reach + 1)
  if i0 >= i1 or j0 >= j1:
    return
  dy = np.arange(i0, i1)[:, None] + 0.5 - uv[1]  # (h, 1) pixel centres relative to uv
  dx = np.arange(j0, j1)[None, :] + 0.5 - uv[0]  # (1, w)
  if shape == "ring":  # radius 1.3 r, about r / 3 wide, so a disc fits inside
    off = np.abs(np.hypot(dx, dy) - 1.3 * r) - max(1.0, r / 3) / 2
  elif shape == "disc":
    off = np.hypot(dx, dy) - r
  else:  # diamond
    off = (np.abs(dx) + np.abs(dy) - 1.2 * r) / math.sqrt(2)
  patch = img[i0:i1, j0:j1]
  patch[off <= 1.0] = 0  # a 1-pixel black outline
  patch[off <= 0.0] = color


def _draw_pose(img: np.ndarray, uv, yaw: float, kind: str, r: float):
  """A pose marker of radius r at continuous pixel uv, with an arrow 4 r long along yaw."""
  width = max(1, round(r / 3))
  tip = (uv[0] + 4 * r * math.cos(yaw), uv[1] - 4 * r * math.sin(yaw))
  for color, w in (((0, 0, 0), width + 2), (_POSE_STYLES[kind][0], width)):
    cv2.arrowedLine(img, _fixed(uv), _fixed(tip), color, w, cv2.LINE_8, _SHIFT, 0.3)
  _draw_glyph(img, uv, kind, r)


def _poses(true_pose, est_pose, gps_pose) -> dict:
  given = {"gps": gps_pose, "true": true_pose, "estimate": est_pose}  # drawing order: true on top
  return {k: _pose(p, f"{k}_pose" if k != "estimate" else "est_pose")
          for k, p in given.items() if p is not None}


def _satellite_canvas(satellite, meters_per_pixel: float, points, colors, poses: Mapping, z_band,
                      point_px: int, marker_px: Optional[float]) -> np.ndarray:
  """(S, S, 3) uint8: the patch, the points seen from above, then the pose markers."""
  canvas = _as_uint8_image(satellite, "satellite")
  if canvas.ndim != 3 or canvas.shape[0] != canvas.shape[1]:
    raise ValueError(f"satellite must be a square (S, S, 3) RGB patch, got shape {canvas.shape}")
  if not meters_per_pixel > 0:
    raise ValueError(f"meters_per_pixel must be > 0, got {meters_per_pixel!r}")
  canvas, S, m = canvas.copy(), canvas.shape[0], float(meters_per_pixel)
  if points is not None:
    p, c = _points_and_colors(points, colors)
    if c is None:
      raise ValueError("colors are needed with points (e.g. the images the points come from)")
    keep = np.all(np.isfinite(p), axis=-1)
    if z_band is not None:
      if np.shape(z_band) != (2,) or not z_band[0] < z_band[1]:
        raise ValueError(f"z_band must be (z_min, z_max) with z_min < z_max, got {z_band!r}")
      keep &= (p[:, 2] >= z_band[0]) & (p[:, 2] <= z_band[1])
    p, c = p[keep], c[keep]
    # Seen from above: the highest point of a pixel covers the ones below it.
    _splat(canvas, np.floor(S / 2 - p[:, 1] / m), np.floor(S / 2 + p[:, 0] / m), p[:, 2], c,
           point_px)
  r = max(3.0, S / 80) if marker_px is None else float(marker_px)
  for kind, (x, y, yaw) in poses.items():
    _draw_pose(canvas, (S / 2 + x / m, S / 2 - y / m), yaw, kind, r)
  return canvas


def _legend(width: int, meters_per_pixel: float, poses: Mapping) -> np.ndarray:
  """A white strip: one row per pose (marker, name, error to the truth) and a scale bar."""
  rows = []
  for kind, pose in poses.items():
    label = _POSE_LABELS[kind]
    if kind != "true" and "true" in poses:
      dist = math.hypot(*(pose[:2] - poses["true"][:2]))
      dyaw = math.degrees(abs(math.remainder(pose[2] - poses["true"][2], 2 * math.pi)))
      label += f"  {dist:.2f} m  {dyaw:.1f} deg"
    rows.append((kind, label))
  rows.sort(key=lambda kl: list(_POSE_LABELS).index(kl[0]))  # true, estimate, GPS
  row_h = 18
  strip = np.full((row_h * (len(rows) + 1) + 4, width, 3), 255, np.uint8)
  for i, (kind, label) in enumerate(rows):
    y = row_h * i + row_h / 2 + 2
    _draw_pose(strip, (10, y), 0.0, kind, 3.0)
    _text(strip, label, (28, y + 4))
  # Scale bar, about a fifth of the patch wide.
  bar_m = _nice_step(width * meters_per_pixel / 5, 1)
  bar_px = round(bar_m / meters_per_pixel)
  y = row_h * len(rows) + row_h // 2 + 2
  cv2.rectangle(strip, (6, y - 2), (6 + bar_px, y + 1), (0, 0, 0), -1)
  _text(strip, f"{bar_m:g} m", (12 + bar_px, y + 4))
  return strip


def localization_overlay(satellite, meters_per_pixel: float, points=None, colors=None, *,
                         true_pose=None, est_pose=None, gps_pose=None,
                         z_band: Optional[tuple[float, float]] = None, point_px: int = 0,
                         marker_px: Optional[float] = None) -> np.ndarray:
  """The metric reconstruction and the camera poses on the satellite patch (Fig. 1C).

  Args:
    satellite: (S, S, 3) RGB patch, float in [0, 1] or uint8.
    meters_per_pixel: m of the patch.
    points: optional (..., 3) metres in the satellite frame, e.g. `points_sat[b]` (N, H, W, 3).
      Non-finite points are skipped.
    colors: (..., 3) RGB per point, float in [0, 1] or uint8, e.g. `images[b]`.
    true_pose, est_pose, gps_pose: optional (3,) (x, y, yaw) in the satellite frame: the truth
      (green ring), the estimate (red disc) and the GPS prior (yellow diamond), each with an arrow
      4 marker_px long along its heading.
    z_band: optional (z_min, z_max) metres; only points in it are drawn, e.g. (-0.5, 3) for the
      ground and what stands on it. Points are seen from above: the highest point of a pixel wins.
    point_px: each point paints a (2 point_px + 1)^2 square.
    marker_px: marker radius in pixels, default max(3, S / 80).

  Returns:
    (S + legend, S, 3) uint8: the patch (rows 0..S-1, pixel for pixel) above a legend with each
    pose's error to the truth and a scale bar.
  """
  poses = _poses(true_pose, est_pose, gps_pose)
  canvas = _satellite_canvas(satellite, meters_per_pixel, points, colors, poses, z_band, point_px,
                             marker_px)
  return _vstack([canvas, _legend(canvas.shape[1], meters_per_pixel, poses)], gap=0)


def localization_figure(ground_image, satellite, meters_per_pixel: float, points, colors, *,
                        true_pose=None, est_pose=None, gps_pose=None,
                        z_band: Optional[tuple[float, float]] = None, point_px: int = 0,
                        marker_px: Optional[float] = None) -> np.ndarray:
  """Fig. 5's group: the ground image on top; below it, left, the reconstruction projected on the
  patch and, right, the poses on the patch; a legend at the bottom. Arguments as
  `localization_overlay`; ground_image (H, W, 3) is scaled to the figure's width.
  """
  poses = _poses(true_pose, est_pose, gps_pose)
  left = _satellite_canvas(satellite, meters_per_pixel, points, colors, {}, z_band, point_px, None)
  right = _satellite_canvas(satellite, meters_per_pixel, None, None, poses, None, 0, marker_px)
  S, gap = left.shape[0], 4
  bottom = np.concatenate([left, np.full((S, gap, 3), 255, np.uint8), right], axis=1)
  ground = _as_uint8_image(ground_image, "ground_image")
  if ground.ndim != 3:
    raise ValueError(f"ground_image must be (H, W, 3) RGB, got shape {ground.shape}")
  W = bottom.shape[1]
  ground = cv2.resize(ground, (W, max(1, round(ground.shape[0] * W / ground.shape[1]))),
                      interpolation=cv2.INTER_AREA)
  return _vstack([ground, bottom, _legend(W, meters_per_pixel, poses)])


# --------------------------------------------------------------------------------------------------
# Depth


def _depth_valid(depth) -> np.ndarray:
  return np.isfinite(depth) & (depth > 0)


def _check_depth(depth, name: str) -> np.ndarray:
  depth = np.asarray(depth)
  if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
    raise ValueError(f"{name} must be an (H, W) depth map in metres, got shape {depth.shape} and "
                     f"dtype {depth.dtype}")
  return depth.astype(np.float64)


def depth_range(*depths, percentiles: tuple[float, float] = (1.0, 99.0)) -> tuple[float, float]:
  """One (near, far) in metres for several (H, W) depth maps: percentiles of their valid pixels
  together (depth > 0 and finite), so a prediction and its ground truth share one colour scale.
  (0, 1) when no pixel is valid."""
  values = [d[_depth_valid(d)] for d in (_check_depth(d, f"depths[{i}]") for i, d in
                                         enumerate(depths))]
  values = np.concatenate(values) if values else np.zeros(0)
  if not values.size:
    return 0.0, 1.0
  lo, hi = np.percentile(values, percentiles)
  return float(lo), float(hi)


def _colorize(t: np.ndarray, valid: np.ndarray, lut: np.ndarray) -> np.ndarray:
  """(H, W) t in [0, 1] through a (256, 3) lut; invalid pixels black."""
  idx = np.round(np.clip(np.where(valid, t, 0), 0, 1) * 255).astype(np.int64)
  return np.where(valid[..., None], lut[idx], np.uint8(0))


def depth_image(depth, value_range: Optional[tuple[float, float]] = None) -> np.ndarray:
  """(H, W) metres -> (H, W, 3) uint8: near bright (yellow) to far dark (purple), invalid black.

  value_range: (near, far) metres mapped to the two ends, depths beyond clipped; default
  `depth_range(depth)`. Pass one range to the prediction and the ground truth.
  """
  depth = _check_depth(depth, "depth")
  near, far = depth_range(depth) if value_range is None else value_range
  t = (far - depth) / max(far - near, 1e-12)
  return _colorize(t, _depth_valid(depth), VIRIDIS)


def _depth_error(pred, gt, relative: bool):
  pred, gt = _check_depth(pred, "pred"), _check_depth(gt, "gt")
  if pred.shape != gt.shape:
    raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be the same (H, W)")
  valid = _depth_valid(gt) & np.isfinite(pred)
  err = np.abs(pred - gt)
  if relative:
    err = err / np.where(valid, gt, 1.0)
  return np.where(valid, err, 0.0), valid


def _top_error(err, valid) -> float:
  return float(np.percentile(err[valid], 99)) if valid.any() else 1.0


def depth_error_image(pred, gt, relative: bool = False,
                      max_error: Optional[float] = None) -> np.ndarray:
  """(H, W) |pred - gt| (metres) or, with relative, |pred - gt| / gt -> (H, W, 3) uint8.

  White for no error to dark red at max_error (default: the 99th percentile of the valid errors),
  lighter = smaller as the paper's figure. Invalid pixels (gt <= 0 or not finite, pred not finite)
  are black.
  """
  err, valid = _depth_error(pred, gt, relative)
  max_error = _top_error(err, valid) if max_error is None else max_error
  return _colorize(err / max(max_error, 1e-12), valid, REDS)


def depth_panel(image, pred, gt=None, relative: bool = False) -> np.ndarray:
  """The monocular depth figure for one view, top to bottom: the image, the ground-truth depth, the
  predicted depth (one colour range for both) and the error map, each captioned with its range.
  Without gt: the image and the prediction.

  image: (H, W, 3) RGB; pred, gt: (H, W) metres, 0 = invalid.
  """
  image = _as_uint8_image(image, "image")
  pred = _check_depth(pred, "pred")
  if image.shape != pred.shape + (3,):
    raise ValueError(f"image must be {pred.shape + (3,)} like pred, got shape {image.shape}")
  depths = (pred,) if gt is None else (_check_depth(gt, "gt"), pred)
  near, far = depth_range(*depths)
  span = f"{near:.1f} m (bright) - {far:.1f} m (dark)"
  rows = [_caption(image, "image")]
  if gt is not None:
    rows.append(_caption(depth_image(gt, (near, far)), f"ground truth  {span}"))
  rows.append(_caption(depth_image(pred, (near, far)), f"prediction  {span}"))
  if gt is not None:
    top = _top_error(*_depth_error(pred, gt, relative))
    unit = "" if relative else " m"
    name = "|pred - gt| / gt" if relative else "|pred - gt|"
    rows.append(_caption(depth_error_image(pred, gt, relative, top),
                         f"{name}  0 (white) - {top:.3g}{unit} (dark red)"))
  return _vstack(rows)


# --------------------------------------------------------------------------------------------------
# The correlation map


def correlation_image(d, search, true_xy=None, found_xy=None, *, scale: Optional[int] = None,
                      axes: bool = True) -> np.ndarray:
  """The correlation map d = 2 - 2 NCC of one sample, lower (brighter) is better.

  Args:
    d: (map, map) from `satjax.bev.correlate` (one batch element), map = search.map_size.
    search: the `satjax.bev.Search` that made d; its geometry places the markers and the ticks.
    true_xy: optional (2,) true translation (t_x, t_y) metres (green ring).
    found_xy: optional (2,) decoded translation, e.g. `bev.decode(d, search)[b]` (red disc).
    scale: pixels per map cell, default about 400 / map pixels for the whole map.
    axes: frame the map with t_x (right) and t_y (up) ticks in metres and a title; without, the
      image is the map alone, cell (i, j) on pixels [i scale, (i + 1) scale) x [j scale, ...).

  Returns:
    (H, W, 3) uint8.
  """
  d = np.asarray(d, np.float64)
  M = search.map_size
  if d.shape != (M, M):
    raise ValueError(f"d must be the ({M}, {M}) map of search (one batch element), got shape "
                     f"{d.shape}")
  s = max(1, round(400 / M)) if scale is None else int(scale)
  if s < 1:
    raise ValueError(f"scale must be >= 1 pixel per cell, got {scale}")
  finite = np.isfinite(d)
  lo, hi = (d[finite].min(), d[finite].max()) if finite.any() else (0.0, 1.0)
  img = _colorize((hi - d) / max(hi - lo, 1e-12), finite, VIRIDIS)
  img = np.ascontiguousarray(np.repeat(np.repeat(img, s, axis=0), s, axis=1))  # (M s, M s, 3)

  def to_pixel(t):  # (t_x, t_y) metres -> continuous image pixel (u, v)
    row, col = np.asarray(search.translation_to_cell(np.asarray(t, np.float32)), np.float64)
    return (col + 0.5) * s, (row + 0.5) * s

  r = max(3.0, s * 0.6)
  for kind, t in (("true", true_xy), ("estimate", found_xy)):
    if t is not None:
      t = np.asarray(t, np.float64)
      if t.shape != (2,) or not np.all(np.isfinite(t)):
        raise ValueError(f"{'true_xy' if kind == 'true' else 'found_xy'} must be a finite (2,) "
                         f"(t_x, t_y) in metres, got {t.tolist()}")
      _draw_glyph(img, to_pixel(t), kind, r)
  if not axes:
    return img

  left, top, right, bottom = 52, 24, 12, 40
  out = np.full((top + M * s + bottom, left + M * s + right, 3), 255, np.uint8)
  out[top:top + M * s, left:left + M * s] = img
  cv2.rectangle(out, (left - 1, top - 1), (left + M * s, top + M * s), (0, 0, 0), 1)
  # The metric extent of the map: its outer cell edges.
  (tx0, ty1), (tx1, ty0) = np.asarray(
      search.cell_to_translation(np.array([[-0.5, -0.5], [M - 0.5, M - 0.5]], np.float32)))
  for t in _nice_ticks(tx0, tx1):
    u = left + to_pixel((t, 0.0))[0] - 0.5
    cv2.line(out, (round(u), top + M * s), (round(u), top + M * s + 4), (0, 0, 0), 1)
    w, h = _text_size(f"{t:g}")
    _text(out, f"{t:g}", (u - w / 2, top + M * s + 6 + h))
  for t in _nice_ticks(ty0, ty1):
    v = top + to_pixel((0.0, t))[1] - 0.5
    cv2.line(out, (left - 5, round(v)), (left - 1, round(v)), (0, 0, 0), 1)
    w, h = _text_size(f"{t:g}")
    _text(out, f"{t:g}", (left - 8 - w, v + h / 2))
  _text(out, "t_x [m]", (left + M * s / 2 - 20, top + M * s + bottom - 6))
  _text(out, "t_y [m]", (2, top - 8))
  _text(out, f"d = 2 - 2 NCC  {lo:.3f} (bright) - {hi:.3f}", (left, top - 8))
  return out


# --------------------------------------------------------------------------------------------------
# Point clouds

# PLY scalar types (both spellings of the standard) -> numpy.
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def write_ply(path, points, colors=None, normals=None) -> pathlib.Path:
  """A binary little-endian PLY point cloud (MeshLab, CloudCompare, Open3D, Blender read it).

  One `vertex` element with float x y z, then float nx ny nz with normals, then uchar red green
  blue with colors. Args: points (..., 3) metres, finite (stored as float32); colors (..., 3) RGB
  float in [0, 1] or uint8; normals (..., 3). Returns the path.
  """
  shape = np.shape(points)
  points, colors = _points_and_colors(points, colors)
  if not np.all(np.isfinite(points)):
    raise ValueError(f"points: {np.sum(~np.all(np.isfinite(points), -1))} points are not finite; "
                     "select the valid ones first (viewers reject NaN)")
  fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
  if normals is not None:
    normals = np.asarray(normals)
    if normals.shape != shape:
      raise ValueError(f"normals must be {shape} like points, got shape {normals.shape}")
    normals = normals.reshape(-1, 3)
    fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
  if colors is not None:
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
  vertices = np.empty(len(points), np.dtype(fields))
  for i, axis in enumerate("xyz"):
    vertices[axis] = points[:, i]
    if normals is not None:
      vertices["n" + axis] = normals[:, i]
  if colors is not None:
    for i, channel in enumerate(("red", "green", "blue")):
      vertices[channel] = colors[:, i]
  ply_type = {"<f4": "float", "u1": "uchar"}
  header = ["ply", "format binary_little_endian 1.0", "comment written by satjax.viz",
            f"element vertex {len(points)}"]
  header += [f"property {ply_type[t]} {name}" for name, t in fields]
  header += ["end_header"]
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "wb") as f:
    f.write(("\n".join(header) + "\n").encode("ascii"))
    f.write(vertices.tobytes())
  return path


def read_ply(path):
  """(points (P, 3) float32, colors (P, 3) uint8 or None, normals (P, 3) float32 or None) of a
  binary little-endian PLY whose first element is `vertex` with scalar properties."""
  path = pathlib.Path(path)
  with open(path, "rb") as f:
    if f.readline().strip() != b"ply":
      raise ValueError(f"{path}: not a PLY file (no 'ply' magic)")
    fields, count, element, fmt = [], None, None, None
    while True:
      line = f.readline()
      if not line:
        raise ValueError(f"{path}: the PLY header has no end_header")
      words = line.decode("ascii").split()
      if not words or words[0] in ("comment", "obj_info"):
        continue
      if words[0] == "end_header":
        break
      if words[0] == "format":
        fmt = words[1]
      elif words[0] == "element":
        element = words[1]
        if element == "vertex" and count is None:
          count = int(words[2])
        elif count is None:
          raise ValueError(f"{path}: the first PLY element must be 'vertex', got {element!r}")
      elif words[0] == "property" and element == "vertex":
        if words[1] == "list" or words[1] not in _PLY_TYPES:
          raise ValueError(f"{path}: unsupported vertex property {' '.join(words[1:])!r}")
        fields.append((words[2], "<" + _PLY_TYPES[words[1]]))
    if fmt != "binary_little_endian":
      raise ValueError(f"{path}: only binary_little_endian PLY is read, got format {fmt!r}")
    if count is None:
      raise ValueError(f"{path}: the PLY file has no vertex element")
    dtype = np.dtype(fields)
    data = f.read(count * dtype.itemsize)
  if len(data) != count * dtype.itemsize:
    raise ValueError(f"{path}: {count} vertices announced, the file holds "
                     f"{len(data) // dtype.itemsize}")
  v = np.frombuffer(data, dtype)
  names = set(dtype.names)

  def stack(keys, out_dtype):
    return np.stack([v[k] for k in keys], -1).astype(out_dtype) if names >= set(keys) else None

  points = stack(("x", "y", "z"), np.float32)
  if points is None:
    raise ValueError(f"{path}: the vertex element has no x, y, z")
  return (points, stack(("red", "green", "blue"), np.uint8),
          stack(("nx", "ny", "nz"), np.float32))


def render_points(points, colors=None, *, size: tuple[int, int] = (480, 640),
                  azimuth_deg: float = -60.0, elevation_deg: float = 30.0,
                  up: Sequence[float] = (0.0, 0.0, 1.0), radius: int = 1,
                  background: Sequence[int] = (255, 255, 255)) -> np.ndarray:
  """A preview of a point cloud: an orthographic splat with a z-buffer (the nearer point wins).

  The eye looks at the cloud from azimuth_deg (counter-clockwise about `up`, 0 along the
  horizontal part of +x, -90 along the horizontal part of -(up x x)) and elevation_deg above the
  horizon; elevation 90 with azimuth -90 looks straight down with +x right. The central 98% of
  the projected points (per axis) fill 90% of the image.

  Args:
    points: (..., 3); non-finite points are skipped.
    colors: (..., 3) RGB float in [0, 1] or uint8; default: coloured by height along up.
    size: (H, W) of the image.
    up: the cloud's up direction: (0, 0, 1) for the satellite frame, (0, -1, 0) for camera frames.
    radius: each point paints a (2 radius + 1)^2 square.
    background: RGB uint8.

  Returns:
    (H, W, 3) uint8.
  """
  p, c = _points_and_colors(points, colors)
  H, W = size
  up = np.asarray(up, np.float64)
  if up.shape != (3,) or not np.linalg.norm(up) > 0:
    raise ValueError(f"up must be a non-zero (3,) vector, got {up.tolist()}")
  e3 = up / np.linalg.norm(up)
  x = np.array([1.0, 0.0, 0.0]) if abs(e3[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
  e1 = x - (x @ e3) * e3
  e1 /= np.linalg.norm(e1)
  e2 = np.cross(e3, e1)  # (e1, e2, e3) right-handed, e3 up
  az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
  eye = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * e3  # towards eye
  right = -math.sin(az) * e1 + math.cos(az) * e2
  screen_up = np.cross(eye, right)

  img = np.empty((H, W, 3), np.uint8)
  img[:] = np.asarray(background, np.uint8)
  keep = np.all(np.isfinite(p), axis=-1)
  p = p[keep]
  if not len(p):
    return img
  if c is None:
    h = p @ e3
    lo, hi = np.percentile(h, [1, 99])
    c = VIRIDIS[np.round(np.clip((h - lo) / max(hi - lo, 1e-12), 0, 1) * 255).astype(np.int64)]
  else:
    c = c[keep]
  sx, sy, toward_eye = p @ right, p @ screen_up, p @ eye  # (P,) each
  (x0, y0), (x1, y1) = np.percentile(np.stack([sx, sy], -1), [1, 99], axis=0)
  zoom = 0.9 * min(W / max(x1 - x0, 1e-12), H / max(y1 - y0, 1e-12))
  cols = np.floor(W / 2 + (sx - (x0 + x1) / 2) * zoom)
  rows = np.floor(H / 2 - (sy - (y0 + y1) / 2) * zoom)
  _splat(img, rows, cols, toward_eye, c, radius)  # the point nearest the eye wins
  return img


# --------------------------------------------------------------------------------------------------
# Training curves


def _is_number(v) -> bool:
  return isinstance(v, (int, float)) and not isinstance(v, bool)


def read_metrics(path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """A metrics.jsonl as key -> (steps (T,) int64 ascending, values (T,) float64).

  Each line is a JSON object with a numeric "step". A key's value at a step is the one of the last
  line holding the key at that step, so the lines a resumed run writes again replace the first
  run's, while lines of different keys at one step (train and eval) merge. null is NaN. Keys with
  no number anywhere (strings, lists) are left out. Keys keep their order of first appearance.
  """
  path = pathlib.Path(path)
  per_key: dict[str, dict[int, float]] = {}
  numeric = set()
  for n, row in writer.json_lines(path):
    if not isinstance(row, dict) or not _is_number(row.get("step")):
      raise ValueError(f"{path}:{n}: each line must be a JSON object with a numeric 'step'")
    step = int(row["step"])
    for k, v in row.items():
      if k == "step" or not (v is None or _is_number(v)):
        continue
      per_key.setdefault(k, {})[step] = math.nan if v is None else float(v)
      if v is not None:
        numeric.add(k)
  out = {}
  for k, by_step in per_key.items():
    if k in numeric:
      steps = np.array(sorted(by_step), np.int64)
      out[k] = steps, np.array([by_step[s] for s in steps], np.float64)
  return out


_PANEL = (220, 360)  # (H, W) of one curve
_MARGIN = (24, 12, 30, 64)  # top, right, bottom, left


def _curve_panel(key: str, steps: np.ndarray, values: np.ndarray) -> np.ndarray:
  """One curve: steps along x, values along y (log10 when all finite values are > 0)."""
  H, W = _PANEL
  top, right, bottom, left = _MARGIN
  img = np.full((H, W, 3), 255, np.uint8)
  ok = np.isfinite(values)
  if not ok.any():
    _text(img, key, (left, 16), 0.45)
    _text(img, "no finite values", (left, H // 2))
    return img
  log = bool(np.all(values[ok] > 0))
  _text(img, f"{key}  last {values[ok][-1]:.4g}{'  (log)' if log else ''}", (left, 16), 0.45)
  y = np.log10(np.where(ok, values, 1.0)) if log else values
  y0, y1 = float(y[ok].min()), float(y[ok].max())
  pad = 0.05 * (y1 - y0) if y1 > y0 else (0.5 if log else max(abs(y0) * 0.05, 1e-6))
  y0, y1 = y0 - pad, y1 + pad
  x0, x1 = float(steps.min()), float(steps.max())
  if x1 == x0:
    x0, x1 = x0 - 1, x1 + 1

  def to_u(s):
    return left + (s - x0) / (x1 - x0) * (W - left - right)

  def to_v(v):
    return top + (y1 - v) / (y1 - y0) * (H - top - bottom)

  cv2.rectangle(img, (left, top), (W - right, H - bottom), (120, 120, 120), 1)
  if log:
    # Decades over three or more of them, else 1, 2, 5 times powers of ten, else round values.
    decades = np.arange(math.floor(y0), math.ceil(y1) + 1, dtype=np.float64)
    ticks = decades[(decades >= y0) & (decades <= y1)]
    if len(ticks) < 3:
      ticks = np.log10(np.outer(10 ** decades, [1, 2, 5]).ravel())
      ticks = ticks[(ticks >= y0) & (ticks <= y1)]
    if len(ticks) < 2:
      ticks = np.log10([t for t in _nice_ticks(10 ** y0, 10 ** y1, 4) if t > 0])
    ticks = ticks[::math.ceil(len(ticks) / 6)]
    labels = [f"{10 ** t:.3g}" for t in ticks]
  else:
    ticks = _nice_ticks(y0, y1, 4)
    labels = [f"{t:.4g}" for t in ticks]
  for t, label in zip(ticks, labels):
    v = round(to_v(t))
    cv2.line(img, (left + 1, v), (W - right - 1, v), (225, 225, 225), 1)
    w, h = _text_size(label, 0.35)
    _text(img, label, (left - 4 - w, v + h / 2), 0.35)
  for t in _nice_ticks(x0, x1, 4):
    u = round(to_u(t))
    cv2.line(img, (u, H - bottom), (u, H - bottom + 4), (0, 0, 0), 1)
    label = f"{t:.0f}" if abs(t) < 1e6 else f"{t:.2g}"
    w, h = _text_size(label, 0.35)
    _text(img, label, (u - w / 2, H - bottom + 6 + h), 0.35)
  # Runs of finite values are polylines; a non-finite value breaks the line.
  pts = np.stack([to_u(steps.astype(np.float64)), to_v(y)], -1)
  breaks = np.flatnonzero(~ok)
  for run in np.split(np.arange(len(steps)), breaks):
    run = run[ok[run]]
    fixed = np.array([_cv(p) for p in pts[run]], np.int32).reshape(-1, 1, 2)
    if len(run) == 1:
      cv2.circle(img, tuple(fixed[0, 0]), 2 << _SHIFT, CURVE_COLOR, -1, cv2.LINE_AA, _SHIFT)
    elif len(run) > 1:
      cv2.polylines(img, [fixed], False, CURVE_COLOR, 1, cv2.LINE_AA, _SHIFT)
  return img


def plot_curves(metrics_jsonl_path, out_png, keys: Optional[Sequence[str]] = None) -> np.ndarray:
  """Training curves of a metrics.jsonl (see `read_metrics`), one panel per key, three per row.

  keys: which metrics, default every numeric one (loss, scale, rot, ..., lr/<group>). A panel uses
  a log y axis when all its finite values are > 0; NaN and null values break the line. Writes
  out_png and returns the (H, W, 3) uint8 image.
  """
  metrics = read_metrics(metrics_jsonl_path)
  keys = list(metrics) if keys is None else list(keys)
  missing = [k for k in keys if k not in metrics]
  if missing:
    raise ValueError(f"keys {missing} have no numeric values in {metrics_jsonl_path}; it has "
                     f"{list(metrics)}")
  if not keys:
    raise ValueError(f"{metrics_jsonl_path} holds no numeric metrics to plot")
  panels = [_curve_panel(k, *metrics[k]) for k in keys]
  ncols = min(3, len(panels))
  nrows = math.ceil(len(panels) / ncols)
  H, W = _PANEL
  grid = np.full((nrows * H, ncols * W, 3), 255, np.uint8)
  for i, panel in enumerate(panels):
    r, c = divmod(i, ncols)
    grid[r * H:(r + 1) * H, c * W:(c + 1) * W] = panel
  save_png(out_png, grid)
  return grid
