"""The synthetic cross-view world of docs/synthetic.md: ground frames that are scale-ambiguous by
construction, and a satellite patch that is not.

A scene is generated in *canonical* units (the world at global scale s = 1): a road with lane
markings and pavements through grass, box buildings on a road-aligned grid of lots, trees as
ellipsoid canopies on thin trunks, and a vehicle driving along the right lane. The metric world is
the canonical one scaled by s, camera height included, so every ray from the camera hits the same
canonical point for every s: the ground images do not change with s, the depth is multiplied by s,
and only the satellite patch, rendered at a fixed metres per pixel, shows how big the world is.
Textures are functions of the canonical point, never of metric coordinates.

Frames (docs/conventions.md):
  canonical C  origin under camera 0 at s = 1, x east, y north, z up (never returned)
  world W      the satellite frame: metric, origin at the patch centre, x east, y north, z up;
               p_W = s * p_C - centre, where centre (metric, in s * C) is the noisy GPS of camera 0
  camera       OpenCV: x right, y down, z forward; cam_to_world maps camera to W
  satellite    north-up, continuous pixel (u, v) = (S/2 + x/m, S/2 - y/m), pixel i spans [i, i+1)

Noise (docs/conventions.md): the patch is cut around the noisy GPS of camera 0 (the query camera):
the true position plus (u * 20 m forward, v * 20 m left) in the vehicle frame, heading plus
theta * 10 deg, with u, v, theta ~ U(-1, 1). So `gps_noisy` is (0, 0, true heading + yaw noise) in
W, and `gps_true`, camera 0, sits at -(forward * 20u + left * 20v). `noise="train"` draws it from
the stream (seed, split, index, draw), fresh for every index and every `draw` (the source's epoch);
`"eval"` once per (seed, split, index) from a separate stream, whatever the draw (the default of the
test splits); `"none"` is no noise (the prior is the truth).

Intrinsics are in the continuous pixel convention by construction: rays leave through the pixel
centres (j + 0.5, i + 0.5).

Everything is a pure function of (split, index, seed, settings): no files, no global RNG.
"""

import dataclasses
import functools
import math

import numpy as np

from satjax.data import NOISE_MODES, BadSampleError, check_index, check_int, check_noise, geo

SPLITS = ("train", "test_same_area", "test_cross_area")
_SPLIT_IDS = {name: i for i, name in enumerate(SPLITS)}
_STREAM_SCENE, _STREAM_TRAIN_NOISE, _STREAM_EVAL_NOISE = 0, 1, 2

# Where camera 0 of every sample of a split truly stands (lat, lon degrees), wherever the GPS noise
# puts the patch: each scene is a world of its own around it. The same area for train and
# test_same_area (Karlsruhe, where KITTI was driven), another for test_cross_area.
REFERENCE_LAT_LON = {
    "train": (49.015, 8.43),
    "test_same_area": (49.015, 8.43),
    "test_cross_area": (51.752, -1.258),  # Oxford
}

# Label values of `semantic` (ground frames) and `satellite_semantic`.
SKY, GROUND, ROAD, BUILDING, TREE = 0, 1, 2, 3, 4


@dataclasses.dataclass(frozen=True)
class BuildingStyle:
  """How the buildings of an area look; canonical metres, RGB in [0, 1]."""
  lot_m: float = 21.0                                  # side of the road-aligned lots
  fill: float = 0.75                                   # probability that a lot holds a building
  setback_m: float = 3.0                               # from the pavement to the first row of lots
  footprint_m: tuple[float, float] = (5.0, 18.0)
  height_m: tuple[float, float] = (4.0, 16.0)
  facades: tuple[tuple[float, float, float], ...] = (
      (0.80, 0.72, 0.58), (0.70, 0.42, 0.32), (0.85, 0.83, 0.78), (0.62, 0.60, 0.52))
  roofs: tuple[tuple[float, float, float], ...] = (
      (0.55, 0.22, 0.16), (0.38, 0.36, 0.36), (0.62, 0.34, 0.22), (0.30, 0.30, 0.34))
  window_rgb: tuple[float, float, float] = (0.20, 0.26, 0.34)
  floor_m: float = 3.0
  window_spacing_m: float = 2.5
  street_tree_gap_m: float = 11.0                      # mean gap of the trees along the pavements


SUBURBAN = BuildingStyle()
DOWNTOWN = BuildingStyle(
    lot_m=30.0, fill=0.95, setback_m=0.5, footprint_m=(16.0, 30.0), height_m=(12.0, 40.0),
    facades=((0.55, 0.62, 0.68), (0.42, 0.45, 0.50), (0.75, 0.76, 0.74), (0.36, 0.44, 0.52)),
    roofs=((0.45, 0.46, 0.48), (0.24, 0.25, 0.27), (0.58, 0.58, 0.55), (0.35, 0.40, 0.38)),
    window_rgb=(0.55, 0.70, 0.80), floor_m=3.8, window_spacing_m=1.8, street_tree_gap_m=18.0)


@dataclasses.dataclass(frozen=True)
class SyntheticSettings:
  """Generator and renderer settings. Defaults: 3 frames of 112x224, satellite 128 px, 0.8 m/px."""
  image_hw: tuple[int, int] = (112, 224)
  num_frames: int = 3
  hfov_deg: float = 80.0                 # horizontal field of view of the pinhole cameras
  sat_size: int = 128
  meters_per_pixel: float = 0.8          # fixed for every s: this is what reveals the scale
  sat_supersample: int = 2               # satellite samples per pixel and axis, box-filtered
  scale_range: tuple[float, float] = (0.6, 1.4)        # global s in train and test_same_area
  cross_scale_range: tuple[float, float] = (1.1, 1.9)  # global s in test_cross_area
  style: BuildingStyle = SUBURBAN
  cross_style: BuildingStyle = DOWNTOWN
  camera_height_m: float = 1.65          # canonical; metric height is s times this
  frame_gap_m: tuple[float, float] = (1.0, 5.0)        # canonical distance between frames
  yaw_jitter_deg: float = 3.0            # per-frame heading jitter about the road direction
  max_shift_m: float = 20.0              # GPS noise: U(-max, max) forward and left, metric
  max_yaw_noise_deg: float = 10.0
  max_depth_m: float = 200.0             # canonical; farther hits keep colour (haze) but depth 0
  haze_m: float = 250.0                  # canonical distance at which haze reaches 1 - 1/e

  def scale_range_for(self, split: str) -> tuple[float, float]:
    _check_split(split)
    return self.cross_scale_range if split == "test_cross_area" else self.scale_range

  def style_for(self, split: str) -> BuildingStyle:
    _check_split(split)
    return self.cross_style if split == "test_cross_area" else self.style

  def intrinsics(self) -> np.ndarray:
    """(3, 3) pinhole, square pixels, principal point at the continuous image centre."""
    H, W = self.image_hw
    f = (W / 2) / math.tan(math.radians(self.hfov_deg) / 2)
    return np.array([[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]])


def _check_split(split: str) -> None:
  if split not in _SPLIT_IDS:
    raise ValueError(f"unknown synthetic split {split!r}; expected one of {SPLITS}")


@dataclasses.dataclass(frozen=True)
class Scene:
  """One scene in canonical units (s = 1, frame C). Boxes include tree trunks (`box_kind` 1)."""
  road_heading: float          # radians CCW from east
  road_origin: np.ndarray      # (2,) a point on the main road's centre line
  road_width: float
  pavement_width: float
  cross_at: float              # along-road position of a perpendicular road; nan = none
  boxes: np.ndarray            # (B, 6) centre x, centre y, half length, half width, height, yaw
  box_kind: np.ndarray         # (B,) 0 building, 1 trunk
  facade_rgb: np.ndarray       # (B, 3)
  roof_rgb: np.ndarray         # (B, 3)
  trees: np.ndarray            # (T, 5) canopy centre x, y, z, horizontal radius, vertical radius
  tree_rgb: np.ndarray         # (T, 3)
  cam_xy: np.ndarray           # (N, 2) camera ground positions
  cam_yaw: np.ndarray          # (N,) headings, radians CCW from east
  cam_height: float
  sun: np.ndarray              # (3,) unit vector towards the sun
  tex_offset: np.ndarray       # (2,) shifts the noise lattice, so scenes do not share texture
  style: BuildingStyle


# ------------------------------------------------------------------ scene generation

def _place_radius(settings: SyntheticSettings, scale_min: float) -> float:
  """Canonical radius around camera 0 that the satellite patch can show at the smallest s."""
  half_diag = settings.sat_size * settings.meters_per_pixel / math.sqrt(2)
  return (half_diag + settings.max_shift_m * math.sqrt(2)) / scale_min + 10.0


def make_scene(rng: np.random.Generator, settings: SyntheticSettings, style: BuildingStyle,
               place_radius: float) -> Scene:
  """Draw a canonical scene; nothing here depends on the global scale s."""
  psi = rng.uniform(-math.pi, math.pi)
  fwd, left = np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])
  road_w = rng.uniform(7.0, 10.0)
  pave_w = rng.uniform(2.5, 4.0)
  cross_at = rng.uniform(-30.0, 60.0) if rng.random() < 0.5 else math.nan
  lane = -road_w / 4                       # right-hand traffic: the vehicle keeps right of centre
  road_origin = -lane * left               # camera 0 stands at the origin of C

  # The vehicle: N frames forward along the lane.
  N = settings.num_frames
  along = np.concatenate([[0.0], np.cumsum(rng.uniform(*settings.frame_gap_m, N - 1))])  # (N,)
  lateral = np.concatenate([[0.0], rng.uniform(-0.3, 0.3, N - 1)])
  cam_xy = along[:, None] * fwd + lateral[:, None] * left                               # (N, 2)
  cam_yaw = psi + np.radians(rng.uniform(-1, 1, N) * settings.yaw_jitter_deg)

  # Lots: a road-aligned grid on both sides of the corridor, inside the placement disc.
  R, L = place_radius, style.lot_m
  corridor = road_w / 2 + pave_w + style.setback_m
  rows = (np.arange(int(math.ceil((R + 60.0) / L)) + 1) + 0.5) * L  # lot centres from a corridor
  sides = np.concatenate([corridor + rows, -corridor - rows])        # (2 * rows,) across the road
  if math.isnan(cross_at):
    along_c = (np.arange(-len(rows), len(rows)) + 0.5 + rng.uniform(-0.5, 0.5)) * L
  else:
    along_c = cross_at + sides                                       # blocks start at the junction
  lot_a, lot_c = (g.ravel() for g in np.meshgrid(along_c, sides))
  keep = lot_a**2 + lot_c**2 < R**2
  lot_a, lot_c = lot_a[keep], lot_c[keep]
  built = rng.random(lot_a.size) < style.fill

  # Buildings: roughly road-aligned, the rotated footprint kept inside its lot.
  a_b, c_b = lot_a[built], lot_c[built]
  nb = a_b.size
  size = rng.uniform(*style.footprint_m, (nb, 2))
  turn = rng.uniform(-0.12, 0.12, nb)
  ext = np.abs(np.cos(turn))[:, None] * size + np.abs(np.sin(turn))[:, None] * size[:, ::-1]
  shrink = np.minimum(1.0, (L - 2.0) / ext.max(axis=1))
  size, ext = size * shrink[:, None], ext * shrink[:, None]
  slack = (L - ext) / 2 - 0.5
  a_b = a_b + rng.uniform(-1, 1, nb) * slack[:, 0]
  c_b = c_b + rng.uniform(-1, 1, nb) * slack[:, 1]
  centre = road_origin + a_b[:, None] * fwd + c_b[:, None] * left
  heights = rng.uniform(*style.height_m, nb)
  buildings = np.column_stack([centre, size / 2, heights, psi + turn])          # (nb, 6)
  facades = np.asarray(style.facades)[rng.integers(len(style.facades), size=nb)]
  roofs = np.asarray(style.roofs)[rng.integers(len(style.roofs), size=nb)]
  facades = np.clip(facades * rng.uniform(0.85, 1.15, (nb, 1)), 0, 1)
  roofs = np.clip(roofs * rng.uniform(0.85, 1.15, (nb, 1)), 0, 1)

  # Trees: along both pavements, and a few in every empty lot.
  n_st = int(2 * R / style.street_tree_gap_m) + 2
  st_a = -R + np.cumsum(rng.uniform(0.6, 1.4, (2, n_st)) * style.street_tree_gap_m, axis=1)
  st_c = np.array([[1.0], [-1.0]]) * (road_w / 2 + pave_w - 0.8) + 0 * st_a
  st_a, st_c = st_a.ravel(), st_c.ravel()
  ok = np.abs(st_a) < R
  if not math.isnan(cross_at):
    ok &= np.abs(st_a - cross_at) > road_w / 2 + pave_w + 3.0
  st_a, st_c = st_a[ok], st_c[ok]
  empty_a, empty_c = np.repeat(lot_a[~built], 2), np.repeat(lot_c[~built], 2)
  empty_a = empty_a + rng.uniform(-0.35, 0.35, empty_a.size) * L
  empty_c = empty_c + rng.uniform(-0.35, 0.35, empty_c.size) * L
  t_a, t_c = np.concatenate([st_a, empty_a]), np.concatenate([st_c, empty_c])
  nt = t_a.size
  t_xy = road_origin + t_a[:, None] * fwd + t_c[:, None] * left
  radius = np.concatenate([rng.uniform(1.5, 2.6, st_a.size), rng.uniform(2.0, 4.0, empty_a.size)])
  rz = radius * rng.uniform(0.9, 1.4, nt)
  cz = 2.3 + rz                              # canopies start above the camera
  trees = np.column_stack([t_xy, cz, radius, rz])                                # (nt, 5)
  tree_rgb = np.array([0.20, 0.38, 0.14]) * rng.uniform(0.75, 1.25, (nt, 1))
  trunks = np.column_stack([t_xy, np.full((nt, 2), 0.18), cz, np.zeros(nt)])    # (nt, 6)

  sun_az, sun_el = rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(40, 65))
  sun = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az),
                  math.sin(sun_el)])
  trunk_rgb = np.tile([0.33, 0.24, 0.16], (nt, 1))
  return Scene(
      road_heading=psi, road_origin=road_origin, road_width=road_w, pavement_width=pave_w,
      cross_at=cross_at, boxes=np.concatenate([buildings, trunks]),
      box_kind=np.concatenate([np.zeros(nb, np.int8), np.ones(nt, np.int8)]),
      facade_rgb=np.concatenate([facades, trunk_rgb]).astype(np.float32),
      roof_rgb=np.concatenate([roofs, trunk_rgb]).astype(np.float32),
      trees=trees, tree_rgb=tree_rgb.astype(np.float32), cam_xy=cam_xy, cam_yaw=cam_yaw,
      cam_height=settings.camera_height_m, sun=sun.astype(np.float32),
      tex_offset=rng.uniform(0, 256, 2), style=style)


def draw_noise(rng: np.random.Generator, settings: SyntheticSettings) -> np.ndarray:
  """(3,) GPS noise: metres forward, metres left (vehicle frame), yaw radians (CCW)."""
  u, v, theta = rng.uniform(-1.0, 1.0, 3)
  return np.array([u * settings.max_shift_m, v * settings.max_shift_m,
                   math.radians(theta * settings.max_yaw_noise_deg)])


# ------------------------------------------------------------------ textures (canonical points)

_LATTICE = np.random.default_rng(20240917).random((256, 256), np.float32)  # value noise, shared


def _value_noise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """Smooth noise in [0, 1] at lattice coordinates (x, y); period 256 cells."""
  ix, iy = np.floor(x), np.floor(y)
  fx, fy = x - ix, y - iy
  fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
  i00 = (iy.astype(np.int64) & 255) * 257 + (ix.astype(np.int64) & 255)   # lattice padded to 257
  top = _LATTICE_PAD.take(i00) * (1 - fx) + _LATTICE_PAD.take(i00 + 1) * fx
  bottom = _LATTICE_PAD.take(i00 + 257) * (1 - fx) + _LATTICE_PAD.take(i00 + 258) * fx
  return top * (1 - fy) + bottom * fy


# The lattice with its first row and column repeated, so the +1 neighbours need no wrap-around.
_LATTICE_PAD = np.pad(_LATTICE, ((0, 1), (0, 1)), mode="wrap").ravel()


def _fmod(x: np.ndarray, period: float) -> np.ndarray:
  """x mod period in [0, period), as np.mod but many times faster on floats."""
  return x - period * np.floor(x * (1.0 / period))


def _road_profile(along, lateral, road_w, pave_w):
  """Category (0 grass, 1 pavement, 2 asphalt, 3 marking) across one straight road."""
  d = np.abs(lateral)
  cat = (d < road_w / 2).astype(np.int8) + (d < road_w / 2 + pave_w)
  mark = ((d < 0.08) & (_fmod(along, 6.0) < 3.0)) | (np.abs(d - (road_w / 2 - 0.35)) < 0.08)
  cat[mark & (cat == 2)] = 3
  return cat


# Per ground category (grass, pavement, asphalt, marking): base colour, gain = a + b * coarse noise,
# and the amplitude of the fine noise.
_GROUND_RGB = np.array([[0.30, 0.47, 0.19], [0.63, 0.61, 0.57], [0.24, 0.24, 0.26],
                        [0.92, 0.92, 0.86]], np.float32).T                    # (3, 4)
_GROUND_A = np.array([0.7, 0.9, 0.85, 1.0], np.float32)
_GROUND_B = np.array([0.6, 0.2, 0.3, 0.0], np.float32)
_GROUND_FINE = np.array([0.12, 0.05, 0.04, 0.0], np.float32)


def ground_albedo(scene: Scene, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Ground colour (3, P) and label (P,) at canonical points (P,): roads, markings, pavement,
  grass."""
  c, s = math.cos(scene.road_heading), math.sin(scene.road_heading)
  px, py = x - float(scene.road_origin[0]), y - float(scene.road_origin[1])
  a, l = px * c + py * s, py * c - px * s                   # along / left of the main road
  cat = _road_profile(a, l, scene.road_width, scene.pavement_width)
  if not math.isnan(scene.cross_at):
    cat2 = _road_profile(l, a - scene.cross_at, scene.road_width, scene.pavement_width)
    # Asphalt of either road wins over pavement and grass; no markings inside the junction.
    cat = np.where((cat >= 2) & (cat2 >= 2), 2, np.maximum(cat, cat2))
  ox, oy = map(float, scene.tex_offset)
  coarse = _value_noise(x / 4.0 + ox, y / 4.0 + oy)
  fine = _value_noise(x / 0.6 + oy, y / 0.6 + ox) - 0.5
  gain = _GROUND_A.take(cat) + _GROUND_B.take(cat) * coarse
  tiles = (cat == 1) & ((_fmod(a, 1.5) < 0.1) | (_fmod(l, 1.5) < 0.1))
  gain[tiles] *= np.float32(0.8)
  rgb = _GROUND_RGB.take(cat, axis=1) * gain + _GROUND_FINE.take(cat) * fine    # (3, P)
  return rgb, np.where(cat >= 2, ROAD, GROUND).astype(np.uint8)


def _box_local(boxes: np.ndarray, ids: np.ndarray, x: np.ndarray, y: np.ndarray):
  """Canonical points (P,) in the local frames of boxes[ids]: along-length, along-width; and the
  (6, P) parameters of those boxes."""
  b = boxes[ids].T.astype(x.dtype)
  c, s = np.cos(b[5]), np.sin(b[5])
  dx, dy = x - b[0], y - b[1]
  return dx * c + dy * s, dy * c - dx * s, b


def roof_albedo(scene: Scene, ids, x, y) -> np.ndarray:
  """Roof colour (3, P) of boxes[ids] at canonical points: noisy, with a darker parapet rim."""
  lx, ly, b = _box_local(scene.boxes, ids, x, y)
  rim = np.minimum(b[2] - np.abs(lx), b[3] - np.abs(ly)) < 0.6
  ox, oy = map(float, scene.tex_offset)
  n = _value_noise(x / 2.0 + oy + 31.0, y / 2.0 + ox)
  return scene.roof_rgb.T[:, ids] * ((0.85 + 0.3 * n) * np.where(rim, 0.7, 1.0))


def facade_albedo(scene: Scene, ids, x, y, z, x_face) -> np.ndarray:
  """Facade colour (3, P) of boxes[ids] at canonical points; `x_face` marks the faces normal to the
  box's length axis. Windows on a floor grid; trunks are plain."""
  lx, ly, b = _box_local(scene.boxes, ids, x, y)
  h = np.where(x_face, ly + b[3], lx + b[2])                  # along the face, from its corner
  face_len = np.where(x_face, 2 * b[3], 2 * b[2])
  st = scene.style
  u = _fmod(h - face_len / 2, st.window_spacing_m) / st.window_spacing_m
  w = _fmod(z, st.floor_m) / st.floor_m
  window = ((u > 0.28) & (u < 0.72) & (w > 0.3) & (w < 0.8) & (z > 1.5) & (z < b[4] - 0.8)
            & (h > 0.8) & (h < face_len - 0.8) & (scene.box_kind[ids] == 0))
  return np.where(window, np.asarray(st.window_rgb)[:, None], scene.facade_rgb.T[:, ids])


def tree_albedo(scene: Scene, ids, x, y, z) -> np.ndarray:
  """Canopy colour (3, P) of trees[ids] at canonical points."""
  ox, oy = map(float, scene.tex_offset)
  n = _value_noise(x / 0.8 + 17.0 * ids + ox, y / 0.8 + 0.6 * z / 0.8 + oy)
  return scene.tree_rgb.T[:, ids] * (0.7 + 0.6 * n)


def _shade(normal: np.ndarray, sun: np.ndarray) -> np.ndarray:
  """Lambert with ambient light; normal (3, ...) unit."""
  return 0.45 + 0.55 * np.maximum(np.tensordot(sun, normal, 1), 0.0)


def _tree_normal(scene: Scene, ids, x, y, z) -> np.ndarray:
  """(3, P) unit outward normals of the canopies trees[ids] at canonical points."""
  tr = scene.trees[ids].T.astype(x.dtype)
  n = np.stack([(x - tr[0]) / tr[3]**2, (y - tr[1]) / tr[3]**2, (z - tr[2]) / tr[4]**2])
  return n / np.maximum(np.sqrt((n * n).sum(axis=0)), 1e-12)


_UP = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------ rendering
# Internally channel-first, (3, H, W) and (3, P): numpy is slow on a trailing axis of length 3.

@dataclasses.dataclass(frozen=True)
class _Metric:
  """A scene placed in W at scale s: metric boxes (B, 6) and trees (T, 5); canonical (p + o) / s."""
  boxes: np.ndarray
  trees: np.ndarray
  scale: float
  origin: np.ndarray           # (3,) o: the patch centre in s * C, z = 0


def _to_metric(scene: Scene, scale: float, centre_xy: np.ndarray) -> _Metric:
  boxes = scene.boxes.copy()
  boxes[:, :5] *= scale
  boxes[:, :2] -= centre_xy
  trees = scene.trees * scale
  trees[:, :2] -= centre_xy
  return _Metric(boxes, trees, scale, np.array([centre_xy[0], centre_xy[1], 0.0]))


@functools.lru_cache(maxsize=8)
def _pixel_rays(H: int, W: int, f: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
  """(3, H, W) camera-frame rays through pixel centres with z = 1 (so ray length t is depth), and
  their (H, W) Euclidean lengths."""
  u = (np.arange(W) + 0.5 - cx) / f
  v = (np.arange(H) + 0.5 - cy) / f
  rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((H, W))))
  norm = np.sqrt((rays * rays).sum(axis=0))
  rays.setflags(write=False)
  norm.setflags(write=False)
  return rays, norm


# Corners of a unit box [-1, 1]^2 x [0, 1] and its 12 edges, for the screen rectangles.
_CORNERS = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0],
                     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], np.float64)
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


def _object_corners(world: _Metric) -> np.ndarray:
  """(B + T, 8, 3) corners of the boxes, then of the trees' bounding boxes, in W."""
  sx, sy, sz = _CORNERS.T
  b = world.boxes
  c, s = np.cos(b[:, 5:6]), np.sin(b[:, 5:6])
  lx, ly = sx * b[:, 2:3], sy * b[:, 3:4]
  box = np.stack([b[:, 0:1] + lx * c - ly * s, b[:, 1:2] + lx * s + ly * c, sz * b[:, 4:5]], -1)
  t = world.trees
  tree = np.stack([t[:, 0:1] + sx * t[:, 3:4], t[:, 1:2] + sy * t[:, 3:4],
                   t[:, 2:3] + (2 * sz - 1) * t[:, 4:5]], -1)
  return np.concatenate([box, tree])


_NEAR = 1e-2  # metres; nothing in the world comes this close to a camera


def _screen_rects(cam: np.ndarray, f: float, c: np.ndarray, H: int, W: int) -> np.ndarray:
  """(M, 4) pixel rectangles u0, v0, u1, v1 covering the parts with depth > _NEAR of M convex
  objects given by their (M, 8, 3) camera-frame corners; empty rectangles (u0 >= u1) = not visible.

  The visible part of a convex hull is the hull of its corners in front of the near plane and of
  the points where its edges cross that plane."""
  rect = np.zeros((len(cam), 4), np.int64)
  front = np.flatnonzero(cam[..., 2].max(axis=1) > _NEAR)          # the others are all behind
  cam = cam[front]
  a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]                  # (M', 12, 3)
  za, zb = a[..., 2:], b[..., 2:]
  crossing = (za > _NEAR) != (zb > _NEAR)
  w = (_NEAR - za) / np.where(crossing, zb - za, 1.0)
  cut = np.where(crossing, a + w * (b - a), np.nan)                  # (M', 12, 3)
  pts = np.concatenate([np.where(cam[..., 2:] > _NEAR, cam, np.nan), cut], axis=1)  # (M', 20, 3)
  with np.errstate(invalid="ignore"):
    uv = pts[..., :2] / np.maximum(pts[..., 2:], _NEAR) * f + c      # (M', 20, 2), nan = unused
  lo, hi = np.nanmin(uv, axis=1), np.nanmax(uv, axis=1)            # (M', 2)
  rect[front, :2] = np.clip(np.floor(lo), 0, (W, H))
  rect[front, 2:] = np.clip(np.ceil(hi), 0, (W, H))
  return rect


def _rect_pixels(rects: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Every pixel of M rectangles (M, 4) u0, v0, u1, v1 (half-open; empty ones have none): (P,)
  rectangle index, (P,) row, (P,) column, rectangle after rectangle."""
  w = np.maximum(rects[:, 2] - rects[:, 0], 0)
  area = w * np.maximum(rects[:, 3] - rects[:, 1], 0)
  which = np.repeat(np.arange(len(rects)), area)
  k = np.arange(which.size) - np.repeat(np.cumsum(area) - area, area)   # index inside its rectangle
  dv, du = np.divmod(k, w[which])
  return which, rects[which, 1] + dv, rects[which, 0] + du


def _render_view(scene: Scene, world: _Metric, K: np.ndarray, cam_to_world: np.ndarray,
                 H: int, W: int, corners: np.ndarray, settings: SyntheticSettings):
  """Ray-cast one frame. Returns rgb (3, H, W), depth (H, W), label (H, W)."""
  R, o = cam_to_world[:3, :3], cam_to_world[:3, 3]
  rays, ray_len = _pixel_rays(H, W, K[0, 0], K[0, 2], K[1, 2])     # (3, H, W) camera frame
  d = R @ rays.reshape(3, -1)                                        # (3, H*W) world frame
  ray_len = ray_len.ravel()
  t = np.full(H * W, np.inf)                                         # depth of the nearest hit
  kind = np.zeros(H * W, np.int8)                                    # 0 sky 1 ground 2 box 3 tree
  obj = np.zeros(H * W, np.int64)                                    # box or tree index
  axis = np.zeros(H * W, np.int8)                                    # box entry slab: 0 x, 1 y, 2 z

  ground = d[2] < 0
  np.divide(-o[2], d[2], out=t, where=ground)
  kind[ground] = 1

  # Every object against the rays of its screen rectangle, all at once as (pixel, object) pairs,
  # then the nearest hit per pixel wins.
  nb = len(world.boxes)
  cam = (corners - o) @ R                                            # (B+T, 8, 3) camera frame
  which, row, col = _rect_pixels(_screen_rects(cam, K[0, 0], K[:2, 2], H, W))
  pix = row * W + col                                                # (P,)
  is_box = which < nb
  box_pix, tree_pix = pix[is_box], pix[~is_box]
  box_ids, tree_ids = which[is_box], which[~is_box] - nb
  tb, slab = _hit_boxes(world.boxes, box_ids, o, d[:, box_pix])
  tt = _hit_ellipsoids(world.trees, tree_ids, o, d[:, tree_pix])
  np.minimum.at(t, box_pix, tb)
  np.minimum.at(t, tree_pix, tt)
  for code, p, ids, th in ((2, box_pix, box_ids, tb), (3, tree_pix, tree_ids, tt)):
    win = np.isfinite(th) & (th == t[p])
    kind[p[win]], obj[p[win]] = code, ids[win]
    if code == 2:
      axis[p[win]] = slab[win]

  # Colours from the canonical hit points, per kind on flat pixel lists.
  rgb = np.empty((3, H * W), np.float32)
  label = np.zeros(H * W, np.uint8)
  origin = (o + world.origin)[:, None]

  def canonical(idx):
    """(3, P) canonical hit points of the flat pixels idx, and their rays (3, P). Float32: textures
    need no more, and rounding after the float64 geometry gives the same points for every s."""
    dm = d[:, idx]
    return ((origin + t[idx] * dm) / world.scale).astype(np.float32), dm

  idx = np.flatnonzero(kind == 1)
  pc, _ = canonical(idx)
  albedo, label[idx] = ground_albedo(scene, pc[0], pc[1])
  rgb[:, idx] = albedo * _shade(_UP, scene.sun)
  idx = np.flatnonzero(kind == 2)
  if idx.size:
    ids, ax = obj[idx], axis[idx]
    pc, dm = canonical(idx)
    yaw = scene.boxes[ids, 5]
    c, s = np.cos(yaw), np.sin(yaw)
    # Outward normal of the entry face: along the slab's local axis, against the ray.
    d_slab = np.choose(ax, [dm[0] * c + dm[1] * s, dm[1] * c - dm[0] * s, dm[2]])
    nl = -np.sign(d_slab)
    nx, ny = nl * (ax == 0), nl * (ax == 1)
    nrm = np.stack([nx * c - ny * s, nx * s + ny * c, nl * (ax == 2)])
    albedo = np.empty((3, idx.size), np.float32)
    roof = ax == 2                                  # only seen from above the roof: rare here
    albedo[:, roof] = roof_albedo(scene, ids[roof], pc[0, roof], pc[1, roof])
    wall = ~roof
    albedo[:, wall] = facade_albedo(scene, ids[wall], pc[0, wall], pc[1, wall], pc[2, wall],
                                    ax[wall] == 0)
    rgb[:, idx] = albedo * _shade(nrm, scene.sun)
    label[idx] = np.where(scene.box_kind[ids] == 0, BUILDING, TREE)
  idx = np.flatnonzero(kind == 3)
  if idx.size:
    ids = obj[idx]
    pc, _ = canonical(idx)
    nrm = _tree_normal(scene, ids, pc[0], pc[1], pc[2])
    rgb[:, idx] = tree_albedo(scene, ids, pc[0], pc[1], pc[2]) * _shade(nrm, scene.sun)
    label[idx] = TREE
  idx = np.flatnonzero(kind == 0)
  horizon, zenith = np.array([0.78, 0.84, 0.92])[:, None], np.array([0.36, 0.56, 0.86])[:, None]
  elev = np.clip(d[2, idx] / ray_len[idx], 0.0, 1.0) ** 0.6
  rgb[:, idx] = horizon * (1 - elev) + zenith * elev

  # Haze by canonical distance, so it is the same for every s.
  hit = kind > 0
  dist = np.where(hit, t * ray_len, 0.0) / world.scale                            # (H*W,)
  fog = 1.0 - np.exp(-dist / settings.haze_m)
  rgb += (horizon - rgb) * fog
  depth = np.where(hit & (dist < settings.max_depth_m), t, 0.0)
  return rgb.reshape(3, H, W), depth.reshape(H, W), label.reshape(H, W)


def _hit_boxes(boxes: np.ndarray, ids: np.ndarray, o: np.ndarray, d: np.ndarray):
  """Slab test of rays o + t d (d (3, P)) against the rotated boxes[ids] (P,): t (P,) (inf = miss)
  and the entry slab (P,) int8, 0 = x, 1 = y, 2 = z (the roof, seen from above the ground)."""
  cx, cy, hx, hy, hz, yaw = boxes.T                                  # (B,) each
  c, s = np.cos(yaw), np.sin(yaw)
  ox, oy = (o[0] - cx) * c + (o[1] - cy) * s, (o[1] - cy) * c - (o[0] - cx) * s   # camera, local
  c, s, ox, oy, hx, hy, hz = (v.take(ids) for v in (c, s, ox, oy, hx, hy, hz))    # (P,) each
  dx = d[0] * c + d[1] * s
  dy = d[1] * c - d[0] * s
  with np.errstate(divide="ignore", invalid="ignore"):
    ax, bx = (-hx - ox) / dx, (hx - ox) / dx
    ay, by = (-hy - oy) / dy, (hy - oy) / dy
    az, bz = -o[2] / d[2], (hz - o[2]) / d[2]
  nx, ny, nz = np.minimum(ax, bx), np.minimum(ay, by), np.minimum(az, bz)
  near = np.maximum(np.maximum(nx, ny), nz)
  far = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az, bz))
  t = np.where((near <= far) & (near > 1e-6), near, np.inf)
  slab = np.where(near == nx, 0, np.where(near == ny, 1, 2)).astype(np.int8)
  return t, slab


def _hit_ellipsoids(trees: np.ndarray, ids: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
  """Rays o + t d (d (3, P)) against the canopy ellipsoids trees[ids] (P,): t (P,), inf = miss."""
  cx, cy, cz, r, rz = trees.T                                        # (T,) each
  qx, qy, qz = (o[0] - cx) / r, (o[1] - cy) / r, (o[2] - cz) / rz   # camera in unit-sphere frames
  qq = qx * qx + qy * qy + qz * qz - 1.0
  qx, qy, qz, qq, ir, irz = (v.take(ids) for v in (qx, qy, qz, qq, 1.0 / r, 1.0 / rz))
  ex, ey, ez = d[0] * ir, d[1] * ir, d[2] * irz
  a = ex * ex + ey * ey + ez * ez
  b = ex * qx + ey * qy + ez * qz
  disc = b * b - a * qq
  with np.errstate(invalid="ignore"):
    th = (-b - np.sqrt(disc)) / a
  return np.where((disc > 0) & (th > 1e-6), th, np.inf)


def _render_satellite(scene: Scene, world: _Metric, settings: SyntheticSettings):
  """Top-down orthographic render at fixed metres per pixel. rgb (3, S, S), label (S, S)."""
  S, k, m = settings.sat_size, settings.sat_supersample, settings.meters_per_pixel
  n = S * k
  c = (np.arange(n) + 0.5) / k                                       # continuous pixel coordinates
  xs, ys = (c - S / 2) * m, (S / 2 - c) * m                          # (n,) east, (n,) north in W
  top = np.zeros(n * n)                                              # height of the visible surface
  kind = np.ones(n * n, np.int8)                                     # 1 ground, 2 roof, 3 canopy
  obj = np.zeros(n * n, np.int64)

  def rects(x, y, ex, ey):
    """(M, 4) sample rectangles u0, v0, u1, v1 covering [x - ex, x + ex] x [y - ey, y + ey]."""
    r = np.stack([np.floor(((x - ex) / m + S / 2) * k), np.floor((S / 2 - (y + ey) / m) * k),
                  np.ceil(((x + ex) / m + S / 2) * k), np.ceil((S / 2 - (y - ey) / m) * k)], -1)
    return np.clip(r, 0, n).astype(np.int64)

  # Roofs and canopies against the samples under their bounding squares, as (sample, object) pairs;
  # the highest surface wins.
  bi = np.flatnonzero(scene.box_kind == 0)
  cx, cy, hx, hy, hz, yaw = world.boxes[bi].T
  co, si = np.cos(yaw), np.sin(yaw)
  ex, ey = np.abs(hx * co) + np.abs(hy * si), np.abs(hx * si) + np.abs(hy * co)
  which, row, col = _rect_pixels(rects(cx, cy, ex, ey))
  dx, dy = xs[col] - cx[which], ys[row] - cy[which]
  cw, sw = co[which], si[which]
  inside = (np.abs(dx * cw + dy * sw) <= hx[which]) & (np.abs(dy * cw - dx * sw) <= hy[which])
  roof_pix, roof_obj, roof_h = (row * n + col)[inside], bi[which[inside]], hz[which[inside]]
  np.maximum.at(top, roof_pix, roof_h)

  cx, cy, cz, r, rz = world.trees.T
  which, row, col = _rect_pixels(rects(cx, cy, r, r))
  rho2 = ((xs[col] - cx[which])**2 + (ys[row] - cy[which])**2) / r[which]**2
  inside = rho2 < 1.0
  canopy_pix, canopy_obj = (row * n + col)[inside], which[inside]
  canopy_h = (cz[which] + rz[which] * np.sqrt(np.maximum(1.0 - rho2, 0.0)))[inside]
  np.maximum.at(top, canopy_pix, canopy_h)
  for code, p, ids, h in ((2, roof_pix, roof_obj, roof_h), (3, canopy_pix, canopy_obj, canopy_h)):
    win = h == top[p]
    kind[p[win]], obj[p[win]] = code, ids[win]

  # Colours at the canonical points of the visible surfaces, per kind on flat sample lists.
  gx = np.tile((xs + world.origin[0]) / world.scale, n).astype(np.float32)    # (n*n,) canonical x
  gy = np.repeat((ys + world.origin[1]) / world.scale, n).astype(np.float32)  # (n*n,) canonical y
  rgb = np.empty((3, n * n), np.float32)
  label = np.empty(n * n, np.uint8)
  idx = np.flatnonzero(kind == 1)
  albedo, label[idx] = ground_albedo(scene, gx[idx], gy[idx])
  rgb[:, idx] = albedo * _shade(_UP, scene.sun)
  idx = np.flatnonzero(kind == 2)
  if idx.size:
    rgb[:, idx] = roof_albedo(scene, obj[idx], gx[idx], gy[idx]) * _shade(_UP, scene.sun)
    label[idx] = BUILDING
  idx = np.flatnonzero(kind == 3)
  if idx.size:
    ids, x, y, z = obj[idx], gx[idx], gy[idx], (top[idx] / world.scale).astype(np.float32)
    nrm = _tree_normal(scene, ids, x, y, z)
    rgb[:, idx] = tree_albedo(scene, ids, x, y, z) * _shade(nrm, scene.sun)
    label[idx] = TREE
  rgb = rgb.reshape(3, S, k, S, k)
  rgb = sum(rgb[:, :, i, :, j] for i in range(k) for j in range(k)) / (k * k)  # box filter
  # The label of a pixel is the label of its first (top-left) sub-sample.
  return rgb, label.reshape(n, n)[::k, ::k]


def patch_centre(scene: Scene, scale: float, noise: np.ndarray) -> np.ndarray:
  """(2,) the noisy GPS of camera 0 in s * C metres: the satellite patch centre, W's origin."""
  psi0 = scene.cam_yaw[0]
  fwd = np.array([math.cos(psi0), math.sin(psi0)])
  left = np.array([-math.sin(psi0), math.cos(psi0)])
  return scale * scene.cam_xy[0] + noise[0] * fwd + noise[1] * left


def _check_in_patch(true0: np.ndarray, settings: SyntheticSettings) -> None:
  """BadSampleError unless camera 0, `true0` (2,) metres from the patch centre, lies on the
  patch: only a patch smaller than the noise square (half-size < max_shift * sqrt 2) misses it."""
  half = settings.sat_size * settings.meters_per_pixel / 2
  if np.abs(true0).max() >= half:
    raise BadSampleError(f"satellite: camera 0 at {np.round(true0, 2).tolist()} m lies outside "
                         f"the {settings.sat_size} px patch of +-{half:.1f} m")


def render(scene: Scene, scale: float, noise: np.ndarray, settings: SyntheticSettings,
           reference_lat_lon: tuple[float, float] = REFERENCE_LAT_LON["train"]) -> dict:
  """The sample dict of `scene` at global scale `scale` with GPS `noise` (3,) (see `draw_noise`)."""
  N, (H, W) = settings.num_frames, settings.image_hw
  psi0 = scene.cam_yaw[0]
  centre = patch_centre(scene, scale, noise)
  _check_in_patch(scale * scene.cam_xy[0] - centre, settings)
  world = _to_metric(scene, scale, centre)
  K = settings.intrinsics()
  corners = _object_corners(world)                                   # (B+T, 8, 3)

  images = np.empty((N, H, W, 3), np.float32)
  depth = np.empty((N, H, W), np.float32)
  labels = np.empty((N, H, W), np.uint8)
  c2w = np.empty((N, 4, 4))
  for j in range(N):
    c2w[j] = geo.level_camera_to_world(scale * scene.cam_xy[j] - centre, scale * scene.cam_height,
                                       scene.cam_yaw[j])
    rgb, depth[j], labels[j] = _render_view(scene, world, K, c2w[j], H, W, corners, settings)
    images[j] = np.clip(rgb, 0.0, 1.0).transpose(1, 2, 0)
  sat, sat_labels = _render_satellite(scene, world, settings)
  sat = np.clip(sat, 0.0, 1.0).transpose(1, 2, 0)

  return {
      "images": images,
      "depth": depth,
      "intrinsics": np.broadcast_to(K, (N, 3, 3)).astype(np.float32),
      "cam_to_world": c2w.astype(np.float32),
      "satellite": sat.astype(np.float32),
      "meters_per_pixel": np.float32(settings.meters_per_pixel),
      "gps_noisy": np.array([0.0, 0.0, geo.wrap_angle(psi0 + noise[2])], np.float32),  # x, y m, rad
      "gps_true": geo.ground_pose(c2w[0]).astype(np.float32),
      "lat_lon": np.array(reference_lat_lon, np.float64),  # the truth: the noise moves the patch
      # Only the synthetic world has these.
      "scale": np.float32(scale),
      "noise": noise.astype(np.float32),          # forward m, left m, yaw rad: localisation label
      "semantic": labels,                         # (N, H, W) SKY/GROUND/ROAD/BUILDING/TREE
      "satellite_semantic": sat_labels,           # (S, S)
  }


def default_noise(split: str) -> str:
  """"train" for the train split, "eval" (the fixed draw per sample) for the test splits."""
  _check_split(split)
  return "train" if split == "train" else "eval"


def draw_scene(split: str, index: int, seed: int = 0,
               settings: SyntheticSettings = SyntheticSettings(), *, noise: str | None = None,
               draw: int = 0) -> tuple[Scene, float, np.ndarray]:
  """The canonical scene, global scale s and GPS noise (3,) of sample `index`, without rendering.

  The scene and s come from the stream (seed, split, index). The noise (default: `default_noise`):
  "train" from (seed, split, index, draw), so every `draw` (epoch) is fresh; "eval" from
  (seed, split, index) alone; "none" zero.
  """
  _check_split(split)
  noise = default_noise(split) if noise is None else noise
  if noise not in NOISE_MODES:
    raise ValueError(f"noise must be one of {NOISE_MODES}, got {noise!r}")
  if index < 0 or seed < 0 or draw < 0:
    raise ValueError(f"index, seed and draw must be >= 0, got {index}, {seed}, {draw}")
  sid = _SPLIT_IDS[split]
  rng = np.random.default_rng([seed, sid, index, _STREAM_SCENE])
  s_range = settings.scale_range_for(split)
  s = rng.uniform(*s_range)
  scene = make_scene(rng, settings, settings.style_for(split), _place_radius(settings, s_range[0]))
  if noise == "none":
    return scene, s, np.zeros(3)
  if noise == "train":
    noise_rng = np.random.default_rng([seed, sid, index, _STREAM_TRAIN_NOISE, draw])
  else:
    noise_rng = np.random.default_rng([seed, sid, index, _STREAM_EVAL_NOISE])
  return scene, s, draw_noise(noise_rng, settings)


def sample(split: str, index: int, seed: int = 0, settings: SyntheticSettings = SyntheticSettings(),
           *, noise: str | None = None, draw: int = 0, scale: float | None = None) -> dict:
  """Sample `index` of `split`, a pure function of its arguments (see `draw_scene` for the streams).

  `scale` overrides the drawn s (same scene, same noise): how the scale ambiguity is shown.
  """
  scene, s, gps_noise = draw_scene(split, index, seed, settings, noise=noise, draw=draw)
  return render(scene, s if scale is None else scale, gps_noise, settings, REFERENCE_LAT_LON[split])


def _noise_only(split: str, index: int, seed: int, settings: SyntheticSettings, noise: str,
                draw: int) -> np.ndarray:
  """The GPS noise (3,) that `draw_scene` gives, without building the scene."""
  if noise == "none":
    return np.zeros(3)
  sid = _SPLIT_IDS[split]
  key = [seed, sid, index, _STREAM_TRAIN_NOISE, draw] if noise == "train" else [
      seed, sid, index, _STREAM_EVAL_NOISE]
  return draw_noise(np.random.default_rng(key), settings)


class SyntheticSource:
  """Random-access source for grain: item i is scene i % num_samples with noise draw
  i // num_samples, for `epochs` passes (train noise only; the other modes are fixed per sample).

  `settings.num_frames` is its number of views and `settings.sat_size` its satellite size.

  cache=True renders each scene once, noise-free, with a satellite patch wide enough for any prior
  (centred on the true camera 0, `settings.max_shift_m` sqrt 2 of margin), and keeps it in memory
  (images as uint8); every item then only draws its noise into `gps_noisy`, blacks out the patch
  outside the square an uncached render would have covered, and the pipeline cuts the model's
  patch around that prior. The same distribution as rendering every item (the patch is resampled
  once more), at the cost of one render per scene: what makes many epochs cheap.
  """

  def __init__(self, split: str, num_samples: int = 1000, seed: int = 0,
               settings: SyntheticSettings = SyntheticSettings(), noise: str | None = None,
               epochs: int = 1, cache: bool = False):
    _check_split(split)  # here, not at the first item: an explicit noise skips default_noise
    # (2.5 samples failed in len(), a seed < 0 at the first item)
    num_samples, seed = check_int(num_samples, "num_samples", 0), check_int(seed, "seed", 0)
    self.noise = default_noise(split) if noise is None else noise
    epochs = check_noise(self.noise, epochs, "synthetic")
    self.split, self.num_samples, self.seed = split, num_samples, seed
    self.settings, self.epochs, self.cache = settings, epochs, bool(cache)
    self._renders: dict[int, dict] = {}

  def __len__(self) -> int:
    return self.num_samples * self.epochs

  def __getitem__(self, index: int) -> dict:
    index = check_index(index, len(self), "a synthetic source")
    record, draw = index % self.num_samples, index // self.num_samples
    if not self.cache:
      return sample(self.split, record, self.seed, self.settings, noise=self.noise, draw=draw)
    base = self._renders.get(record)
    if base is None:  # threads may race here: the loser only repeats the work
      base = self._renders[record] = self._render_wide(record)
    noise = _noise_only(self.split, record, self.seed, self.settings, self.noise, draw)
    x, y, yaw = base["gps_true"].astype(np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    prior = [x + noise[0] * c - noise[1] * s, y + noise[0] * s + noise[1] * c,
             geo.wrap_angle(yaw + noise[2])]
    _check_in_patch(np.array([x - prior[0], y - prior[1]]), self.settings)  # as uncached
    return {**base, "satellite": self._as_rendered_around(base["satellite"], prior),
            "gps_noisy": np.array(prior, np.float32), "noise": noise.astype(np.float32)}

  def _as_rendered_around(self, wide: np.ndarray, prior: list[float]) -> np.ndarray:
    """The wide patch black outside the north-up square the uncached source renders around the
    prior: the pipeline's heading-aligned cut then has the same black corners either way (as a
    stored patch of the real datasets has), not a training patch full where the test one is not."""
    W, S, m = wide.shape[0], self.settings.sat_size, self.settings.meters_per_pixel
    centre = np.arange(W) + 0.5 - W / 2  # pixel centres from the wide centre, pixels: x, or -y
    inside = lambda d: (d >= -S / 2) & (d < S / 2)  # within the S-pixel square around the prior
    rows, cols = inside(-centre - prior[1] / m), inside(centre - prior[0] / m)
    return wide * (rows[:, None] & cols[None, :])[..., None].astype(wide.dtype)

  def _render_wide(self, record: int) -> dict:
    st = self.settings
    margin = math.ceil(st.max_shift_m * math.sqrt(2.0) / st.meters_per_pixel) + 1
    wide = dataclasses.replace(st, sat_size=st.sat_size + 2 * margin)
    # The scene of the plain settings (its objects are placed for every prior the noise allows);
    # only the satellite render is wider.
    scene, s, _ = draw_scene(self.split, record, self.seed, st, noise="none")
    out = render(scene, s, np.zeros(3), wide, REFERENCE_LAT_LON[self.split])
    to_u8 = lambda a: np.round(np.clip(a, 0.0, 1.0) * 255).astype(np.uint8)
    return {**out, "images": to_u8(out["images"]), "satellite": to_u8(out["satellite"])}

  def __repr__(self) -> str:
    return (f"SyntheticSource(split={self.split!r}, num_samples={self.num_samples}, "
            f"seed={self.seed}, noise={self.noise!r}, epochs={self.epochs}, cache={self.cache})")
