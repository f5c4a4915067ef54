"""nuScenes with satellite tiles, read through the official devkit (1.2.0, installed as below).

docs/datasets.md, nuScenes with satellite tiles. The devkit gives the tables, the calibrated
sensors, the ego pose of every sample_data and
the lidar files; this module adds the satellite side: the map-origin lat/lon of each city, one north-up
tile of ~250 m x 250 m per sample from a user folder, the noise protocol (docs/datasets.md, Noise
and evaluation, common to all), and the satjax sample dict.

Frames (all right-handed):
  global     nuScenes map frame: metres, x east, y north, z up, origin at the map's SW corner
  world      the satellite frame of docs/conventions.md: origin at the tile centre, x east, y north,
             z up. world = global - (g0_x, g0_y, 0), a pure translation; g0 is chosen so that the
             sample's ego position lands exactly where the tile's own lat/lon formula puts it (see
             `sample_world_origin`)
  ego        x forward, y left, z up;  camera: OpenCV (x right, y down, z forward), as nuScenes stores it.

The query camera is the first of `cameras` at the sample's keyframe: `gps_true` is its ground pose
(the heading of its optical axis), `gps_noisy` that pose under the noise protocol, `lat_lon` its
position; the ego pose (rear axle) stays as the extra `ego_pose`.

Intrinsics: the devkit's K is OpenCV's (pixel centres on integers); the samples carry it with cx, cy
+ 0.5, the continuous convention of docs/conventions.md, and splat lidar depth with it: a point at
continuous (u, v) lands in pixel (floor v, floor u).

Layout expected under `root` (the devkit's dataroot, plus `satmap/`):
  <version>/*.json                        the 13 tables (v1.0-trainval, v1.0-mini, ...)
  samples/CAM_*/..jpg, samples/LIDAR_TOP/..pcd.bin, sweeps/...   as released
  maps/<map_token>.png                    the devkit checks they exist
  satmap/<scene_name>/<sample_token>.png  north-up RGB tile, u east, v south
  satmap/<scene_name>/<sample_token>.json sidecar: centre_lat_deg, centre_lon_deg, width_px, height_px,
                                          metres_per_pixel, north_up, earth_radius_m
The satellite folder may live elsewhere (`satmap_dir`).

Install beside jax (the devkit pins numpy<2, which jax 0.10 cannot use; the code paths used here run
under numpy 2):
  pip install --no-deps nuscenes-devkit==1.2.0
  pip install matplotlib scikit-learn Pillow pyquaternion tqdm cachetools scipy
The second line is what NuScenes(), the lidar classes, export_poses and the splits import; add
"shapely~=2.0.3" descartes fire parameterized pycocotools for the rest of the devkit (map API, nuImages).
`pip check` then reports only the numpy<2 pin.
"""

import dataclasses
import json
import math
import os
import pathlib
from typing import Any, Sequence

import cv2
import numpy as np

from satjax.data import BadSampleError, check_index, check_int, check_noise
from satjax.data import geo, imageio

CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
           "CAM_BACK_RIGHT")
EARTH_RADIUS_M = geo.EARTH_RADIUS_M  # as devkit export_poses.py (export_gps.py uses 6371000: ~2 m at 2 km)
NOISE_SHIFT_M = 20.0         # +-20 m longitudinal / lateral in the vehicle frame (docs/datasets.md)
NOISE_YAW_DEG = 10.0         # +-10 deg

LAYOUT = """expected nuScenes layout (dataroot):
  <dataroot>/<version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,
                        sample_annotation,sample_data,scene,sensor,visibility}.json
  <dataroot>/samples/CAM_FRONT/<logfile>__CAM_FRONT__<timestamp>.jpg ...
  <dataroot>/samples/LIDAR_TOP/<logfile>__LIDAR_TOP__<timestamp>.pcd.bin
  <dataroot>/sweeps/...   <dataroot>/maps/<map_token>.png
  <satmap_dir>/<scene_name>/<sample_token>.png + <sample_token>.json (north-up tile + sidecar)"""

_SIDECAR_KEYS = ("centre_lat_deg", "centre_lon_deg", "width_px", "height_px", "metres_per_pixel")
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
          "log", "scene", "sample", "sample_data", "sample_annotation", "map")   # what NuScenes() opens


def _missing(what: str, path: os.PathLike) -> FileNotFoundError:
  return FileNotFoundError(f"nuScenes: {what} not found: {path}\n{LAYOUT}")


def _sample_file_missing(what: str, path: os.PathLike) -> BadSampleError:
  """One sample's file (a camera image, a lidar sweep) absent: a bad sample, skipped with
  `skip_bad_samples` as KITTI's and Oxford's are (a missing table stops the source)."""
  return BadSampleError(f"nuScenes: {what} not found: {path}\n{LAYOUT}")


# --- devkit access ---

def open_nuscenes(dataroot: os.PathLike, version: str = "v1.0-trainval", verbose: bool = False):
  """`NuScenes(version, dataroot)` after checking the layout, so a wrong path names itself."""
  root = pathlib.Path(dataroot)
  if not root.is_dir():
    raise _missing("dataroot", root)
  if not (root / version).is_dir():
    raise _missing(f"table folder for version {version!r}", root / version)
  for table in TABLES:
    if not (root / version / f"{table}.json").is_file():
      raise _missing(f"table {table}", root / version / f"{table}.json")
  from nuscenes.nuscenes import NuScenes  # optional extra: imported only when a dataset is opened
  try:
    return NuScenes(version=version, dataroot=str(root), verbose=verbose)
  except json.JSONDecodeError as e:
    # The devkit's message names no file; find the table that does not parse (error path only).
    bad = next((p for p in (root / version / f"{t}.json" for t in TABLES) if not _parses(p)),
               root / version)
    raise ValueError(f"nuScenes: table {bad} is not valid JSON (truncated or corrupt): {e}") from e


def _parses(path: pathlib.Path) -> bool:
  try:
    json.loads(path.read_bytes())
    return True
  except json.JSONDecodeError:
    return False


def map_origin_latlon(location: str) -> tuple[float, float]:
  """(lat, lon) degrees of a city's map origin (SW corner), the devkit's REFERENCE_COORDINATES."""
  from nuscenes.scripts.export_poses import REFERENCE_COORDINATES
  if location not in REFERENCE_COORDINATES:
    raise ValueError(f"nuScenes: no map origin for location {location!r}; "
                     f"known: {sorted(REFERENCE_COORDINATES)}")
  lat, lon = REFERENCE_COORDINATES[location]
  return float(lat), float(lon)


def pose_matrix(translation: Sequence[float], rotation_wxyz: Sequence[float]) -> np.ndarray:
  """(4, 4) float64 child->parent transform of a nuScenes record (quaternion w, x, y, z)."""
  w, x, y, z = np.asarray(rotation_wxyz, np.float64) / np.linalg.norm(rotation_wxyz)
  T = np.eye(4)
  T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
               [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
               [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
  T[:3, 3] = translation
  return T


def quaternion_yaw(rotation_wxyz: Sequence[float]) -> float:
  """Heading (rad) of the rotated body x axis, 0 = east, counter-clockwise (devkit quaternion_yaw)."""
  R = pose_matrix((0, 0, 0), rotation_wxyz)
  return math.atan2(R[1, 0], R[0, 0])


def sensor_to_ego(nusc, sd_token: str) -> np.ndarray:
  """(4, 4) float64 sensor -> ego from the sample_data's calibrated_sensor record."""
  cs = nusc.get("calibrated_sensor", nusc.get("sample_data", sd_token)["calibrated_sensor_token"])
  return pose_matrix(cs["translation"], cs["rotation"])


def ego_to_global(nusc, sd_token: str) -> np.ndarray:
  """(4, 4) float64 ego -> global at the sample_data's own timestamp."""
  ep = nusc.get("ego_pose", nusc.get("sample_data", sd_token)["ego_pose_token"])
  return pose_matrix(ep["translation"], ep["rotation"])


def sensor_to_global(nusc, sd_token: str) -> np.ndarray:
  """(4, 4) float64 sensor -> global: ego(t_sd) -> global after sensor -> ego."""
  return ego_to_global(nusc, sd_token) @ sensor_to_ego(nusc, sd_token)


def camera_intrinsics(nusc, sd_token: str) -> np.ndarray:
  """(3, 3) float64 OpenCV intrinsics (pixel centres at integer coordinates)."""
  cs = nusc.get("calibrated_sensor", nusc.get("sample_data", sd_token)["calibrated_sensor_token"])
  if not cs["camera_intrinsic"]:
    raise ValueError(f"nuScenes: sample_data {sd_token} is not a camera")
  return np.asarray(cs["camera_intrinsic"], np.float64)


def sample_ego_pose(nusc, sample_token: str) -> dict:
  """The sample's ego pose record: the one of its LIDAR_TOP keyframe (timestamp = sample timestamp)."""
  sd = nusc.get("sample_data", nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
  return nusc.get("ego_pose", sd["ego_pose_token"])


def scene_location(nusc, scene_token: str) -> str:
  return nusc.get("log", nusc.get("scene", scene_token)["log_token"])["location"]


def scene_sample_tokens(nusc, scene_token: str) -> list[str]:
  """Keyframe tokens of a scene in time order (following `next`)."""
  tokens, token = [], nusc.get("scene", scene_token)["first_sample_token"]
  while token:
    tokens.append(token)
    token = nusc.get("sample", token)["next"]
  return tokens


# --- lat/lon: the devkit's great circle from the map origin ---

def global_to_latlon(location: str, x, y, earth_radius_m: float = EARTH_RADIUS_M):
  """Global (x, y) metres -> (lat, lon) degrees: the great-circle destination from the city's map
  origin, as the devkit's export_poses.derive_latlon."""
  return geo.offset_to_latlon(*map_origin_latlon(location), x, y, earth_radius_m)


def latlon_to_global(location: str, lat_deg, lon_deg, earth_radius_m: float = EARTH_RADIUS_M):
  """Inverse of `global_to_latlon`."""
  return geo.latlon_to_offset(*map_origin_latlon(location), lat_deg, lon_deg, earth_radius_m)


# --- lidar ---

def lidar_points(nusc, lidar_sd_token: str, nsweeps: int = 1, min_distance: float = 1.0) -> np.ndarray:
  """(P, 4) float32 x, y, z, intensity in the keyframe's LIDAR_TOP frame, read by the devkit.

  nsweeps = 1 reads the keyframe file as it is (no close-point removal, as map_pointcloud_to_image);
  nsweeps > 1 uses LidarPointCloud.from_file_multisweep (motion-compensated into the keyframe lidar,
  each sweep cut at `min_distance`).
  """
  from nuscenes.utils.data_classes import LidarPointCloud
  sd = nusc.get("sample_data", lidar_sd_token)
  path = pathlib.Path(nusc.dataroot) / sd["filename"]
  if not path.is_file():
    raise _sample_file_missing("lidar file", path)
  if path.stat().st_size % (5 * 4):
    raise BadSampleError(f"nuScenes: lidar file {path} is truncated or corrupt "
                         f"({path.stat().st_size} bytes is not a multiple of 5 float32)")
  if nsweeps == 1:
    return LidarPointCloud.from_file(str(path)).points.T.copy()
  pc, _ = LidarPointCloud.from_file_multisweep(nusc, nusc.get("sample", sd["sample_token"]),
                                               "LIDAR_TOP", "LIDAR_TOP", nsweeps=nsweeps,
                                               min_distance=min_distance)
  return pc.points.T.copy()


def lidar_to_camera(nusc, lidar_sd_token: str, cam_sd_token: str) -> np.ndarray:
  """(4, 4) float64 T_cam<-lidar through lidar -> ego(t_lidar) -> global -> ego(t_cam) -> camera.

  Composed in float64 before it touches a point, so no point is carried at ~2 km from the origin
  in float32 (the devkit's explorer does that and moves pixels by up to ~0.03 px).
  """
  return np.linalg.inv(sensor_to_global(nusc, cam_sd_token)) @ sensor_to_global(nusc, lidar_sd_token)


def project_points(points: np.ndarray, T_cam_from_pts: np.ndarray, K: np.ndarray, width: int,
                   height: int, min_dist: float = 1.0):
  """Project (P, >=3) points into an image, with the devkit explorer's filter.

  Keeps depth > min_dist and 1 < u < W - 1, 1 < v < H - 1 (the devkit's one-pixel border).
  Returns uv (M, 2) float64, depth (M,) float64, index (M,) int64 into `points`.
  """
  xyz = np.asarray(points, np.float64)[:, :3] @ T_cam_from_pts[:3, :3].T + T_cam_from_pts[:3, 3]
  depth = xyz[:, 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    uvw = xyz @ np.asarray(K, np.float64).T          # (P, 3)
    uv = uvw[:, :2] / uvw[:, 2:3]
  keep = ((depth > min_dist) & (uv[:, 0] > 1) & (uv[:, 0] < width - 1) & (uv[:, 1] > 1)
          & (uv[:, 1] < height - 1))
  index = np.nonzero(keep)[0]
  return uv[index], depth[index], index


# OpenCV pixel coordinates (centres on integers) -> continuous ones (centres at j + 1/2).
OPENCV_TO_CONTINUOUS = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])


def depth_image(uv: np.ndarray, depth: np.ndarray, height: int, width: int) -> np.ndarray:
  """(H, W) float32 sparse depth, 0 = invalid, from (M, 2) continuous pixel coordinates: a point at
  (u, v) lands in pixel (floor v, floor u); the nearest point wins where several do."""
  out = np.full((height, width), np.inf, np.float32)
  cols = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, width - 1)
  rows = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, height - 1)
  np.minimum.at(out, (rows, cols), depth.astype(np.float32))
  out[np.isinf(out)] = 0.0
  return out


# --- images ---

def read_image(path: os.PathLike) -> np.ndarray:
  """(H, W, 3) uint8 RGB; a missing, corrupt or truncated file raises BadSampleError naming it."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise _sample_file_missing("image", path)
  return imageio.read_image(path)


# --- satellite tiles ---

@dataclasses.dataclass(frozen=True)
class Tile:
  """A north-up tile's sidecar: centre lat/lon, size in pixels, metres per pixel, sphere radius."""
  centre_lat_deg: float
  centre_lon_deg: float
  width_px: int
  height_px: int
  metres_per_pixel: float
  earth_radius_m: float = EARTH_RADIUS_M
  image: str = ""

  def latlon_to_metres(self, lat_deg, lon_deg):
    """(east, north) metres from the tile centre: R cos(lat_c) dlon, R dlat (the sidecar's model)."""
    R = self.earth_radius_m
    east = R * math.cos(math.radians(self.centre_lat_deg)) * np.radians(
        np.asarray(lon_deg, np.float64) - self.centre_lon_deg)
    north = R * np.radians(np.asarray(lat_deg, np.float64) - self.centre_lat_deg)
    return east, north

  def metres_to_pixel(self, east, north):
    """Continuous (u, v): u east, v south, centre (W/2, H/2)."""
    return (self.width_px / 2 + np.asarray(east) / self.metres_per_pixel,
            self.height_px / 2 - np.asarray(north) / self.metres_per_pixel)

  def latlon_to_pixel(self, lat_deg, lon_deg):
    return self.metres_to_pixel(*self.latlon_to_metres(lat_deg, lon_deg))


def tile_paths(satmap_dir: os.PathLike, scene_name: str, sample_token: str):
  """(png, json) paths of a sample's tile."""
  folder = pathlib.Path(satmap_dir) / scene_name
  return folder / f"{sample_token}.png", folder / f"{sample_token}.json"


def _check_sidecar_numbers(meta: dict, side: pathlib.Path) -> None:
  """BadSampleError naming the sidecar and field unless its numbers can place a point: a
  metres_per_pixel or earth_radius_m of 0 or < 0 put every pose at the tile centre or mirror it
  (a sample that looks fine), a NaN centre reads as ground truth outside the tile."""
  for key, low, high in (("centre_lat_deg", -90.0, 90.0), ("centre_lon_deg", -180.0, 180.0),
                         ("metres_per_pixel", 0.0, math.inf), ("earth_radius_m", 0.0, math.inf)):
    value = meta.get(key, EARTH_RADIUS_M)  # only earth_radius_m may be absent
    try:
      ok = math.isfinite(float(value)) and low <= float(value) <= high and (
          low < 0 or float(value) > 0)
    except (TypeError, ValueError):
      ok = False
    if not ok:
      want = f"in [{low:g}, {high:g}]" if low < 0 else "> 0"
      raise BadSampleError(f"nuScenes: satellite sidecar {side}: {key} is {value!r}, expected a "
                           f"finite number {want}")


def read_tile(satmap_dir: os.PathLike, scene_name: str, sample_token: str):
  """(image (H, W, 3) uint8 RGB, Tile) of a sample. A missing, unreadable or inconsistent tile is
  a BadSampleError naming the file (the layout too when missing), so the pipeline can skip it."""
  png, side = tile_paths(satmap_dir, scene_name, sample_token)
  if not side.is_file():
    raise BadSampleError(f"nuScenes: satellite sidecar not found: {side}\n{LAYOUT}")
  try:
    meta = json.loads(side.read_text())
  except json.JSONDecodeError as e:
    raise BadSampleError(f"nuScenes: satellite sidecar {side} is not valid JSON: {e}") from e
  absent = [k for k in _SIDECAR_KEYS if k not in meta]
  if absent:
    raise BadSampleError(f"nuScenes: satellite sidecar {side} lacks {absent}")
  north_up = meta.get("north_up", True)
  if north_up is not True:  # the string "false" is truthy: only JSON's true passes
    raise BadSampleError(f"nuScenes: satellite sidecar {side}: north_up is {north_up!r}; only "
                         "north-up tiles (true) are supported")
  if meta["width_px"] != meta["height_px"]:
    raise BadSampleError(f"nuScenes: satellite sidecar {side}: tiles must be square")
  _check_sidecar_numbers(meta, side)
  image_path = side.parent / meta.get("image", png.name)
  if not image_path.is_file():
    raise BadSampleError(f"nuScenes: satellite tile not found: {image_path} (named by {side})\n{LAYOUT}")
  image = read_image(image_path)
  if image.shape[:2] != (meta["height_px"], meta["width_px"]):
    raise BadSampleError(f"nuScenes: tile {image_path} is {image.shape[1]}x{image.shape[0]} px, "
                         f"sidecar {side} says {meta['width_px']}x{meta['height_px']}")
  tile = Tile(float(meta["centre_lat_deg"]), float(meta["centre_lon_deg"]), int(meta["width_px"]),
              int(meta["height_px"]), float(meta["metres_per_pixel"]),
              float(meta.get("earth_radius_m", EARTH_RADIUS_M)), str(image_path))
  return image, tile


def sample_world_origin(location: str, ego_xy: Sequence[float], tile: Tile,
                        earth_radius_m: float = EARTH_RADIUS_M) -> np.ndarray:
  """(2,) float64 global (x, y) of the world origin (= the tile centre) for one sample.

  The ego goes global -> lat/lon (devkit great circle) -> tile metres (sidecar model); the origin is
  placed so the ego lands there exactly. Everything else follows rigidly (a translation), which
  leaves out the meridian convergence: away from the map origin the devkit's global +y is not quite
  true north (up to 0.024 deg in Boston, 2.9 km east of it: 5 cm at 125 m from the ego, about
  a quarter of the 0.2 m pixel of configs/nuscenes.py; under 0.001 deg in Singapore).
  """
  lat, lon = global_to_latlon(location, ego_xy[0], ego_xy[1], earth_radius_m)
  east, north = tile.latlon_to_metres(lat, lon)
  return np.array([ego_xy[0] - east, ego_xy[1] - north], np.float64)


# --- noise protocol (docs/datasets.md, Noise and evaluation, common to all) ---

def eval_noise(sample_token: str, seed: int = 0) -> np.ndarray:
  """(3,) float64 (u, v, theta) in [-1, 1), fixed per sample for evaluation.

  The documented stream: numpy `default_rng(SeedSequence([seed, int(sample_token, 16)])).uniform(-1, 1, 3)`.
  Keyed by the sample token, not the index, so the noise of a sample does not depend on which scenes
  or samples a split holds, nor on their order.
  """
  ss = np.random.SeedSequence([int(seed), int(sample_token, 16)])
  return np.random.default_rng(ss).uniform(-1.0, 1.0, 3)


def train_noise(sample_token: str, seed: int = 0, draw: int = 0) -> np.ndarray:
  """(3,) float64 (u, v, theta) for training: fresh for every sample and every `draw` (epoch), yet a
  pure function of (seed, token, draw), so grain workers and resumed runs draw the same numbers.

  Stream: `default_rng(SeedSequence([seed, int(sample_token, 16), 1, draw])).uniform(-1, 1, 3)`
  (four words, so it never meets the two-word evaluation stream).
  """
  ss = np.random.SeedSequence([int(seed), int(sample_token, 16), 1, int(draw)])
  return np.random.default_rng(ss).uniform(-1.0, 1.0, 3)


def noisy_pose(x: float, y: float, yaw: float, noise_uvt: Sequence[float],
               shift_m: float = NOISE_SHIFT_M, yaw_deg: float = NOISE_YAW_DEG) -> np.ndarray:
  """(3,) float64 coarse pose (x, y, yaw rad): u*shift along the heading, v*shift to its left, yaw +
  theta*yaw_deg, i.e. a square in the vehicle frame, as the KITTI peers."""
  u, v, t = noise_uvt
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([x + shift_m * (u * c - v * s), y + shift_m * (u * s + v * c),
                   yaw + math.radians(t * yaw_deg)], np.float64)


# --- the source ---

@dataclasses.dataclass(frozen=True)
class _View:
  sample_token: str
  cam_sd: str
  lidar_sd: str


class NuScenesSource:
  """Random-access nuScenes + satellite samples (`len(source)`, `source[i]` -> sample dict).

  One sample = a keyframe with `cameras` (and the same cameras at `history` previous keyframes), its
  north-up tile as stored (the world origin at its centre), lidar depth and the noisy prior of the
  query camera (`cameras[0]` at the keyframe). Every keyframe is a sample: one with fewer than
  `history` earlier keyframes in its scene has the views there are (the pipeline pads them, as it
  pads KITTI's first frames of a drive).

  Args:
    root: the devkit dataroot; version: "v1.0-trainval", "v1.0-mini", ...
    split: a devkit split name (create_splits_scenes: "train", "val", "mini_train", ...), a list of
      scene names, or None for every scene of the version.
    satellite_size: resize the tile to this many pixels (INTER_AREA), None = as stored.
    noise: "train" = `train_noise(token, seed, draw)`, fresh per sample and epoch (item i is sample
      i % n with draw i // n, for `epochs`); "eval" = the fixed `eval_noise(token, seed)`; "none" =
      the prior is the truth. Default: "train" for a devkit split whose name holds "train", else
      "eval".
    satmap_dir: tile folder; default <root>/satmap.
    nsweeps: lidar sweeps accumulated for the depth maps (1 = the keyframe only).
  """

  def __init__(self, root, version="v1.0-trainval", split=None, satellite_size=None, noise=None,
               seed=0, epochs=1, *, satmap_dir=None, cameras=("CAM_FRONT",), history=0, nsweeps=1,
               min_dist=1.0, earth_radius_m=EARTH_RADIUS_M, nusc=None):
    self.nusc = nusc if nusc is not None else open_nuscenes(root, version)
    self.satmap_dir = pathlib.Path(satmap_dir or pathlib.Path(self.nusc.dataroot) / "satmap")
    if not self.satmap_dir.is_dir():
      raise _missing("satellite folder", self.satmap_dir)
    self.cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    if not self.cameras:
      raise ValueError(f"nuScenes: cameras names none; choose from {CAMERAS}")
    bad = [c for c in self.cameras if c not in CAMERAS]
    if bad:
      raise ValueError(f"nuScenes: unknown cameras {bad}; choose from {CAMERAS}")
    if noise is None:
      noise = "train" if isinstance(split, str) and "train" in split else "eval"
    self.noise, self.seed, self.epochs = noise, int(seed), check_noise(noise, epochs, "nuScenes")
    self.history, self.nsweeps = check_int(history, "history", 0), check_int(nsweeps, "nsweeps")
    self.min_dist = float(min_dist)
    self.satellite_size = check_int(satellite_size, "satellite_size", none_ok=True)
    self.earth_radius_m = float(earth_radius_m)
    self.scenes = self._select_scenes(split)
    self.samples = []            # [(scene_name, [sample tokens, query first, then older])]
    for scene in self.scenes:
      tokens = scene_sample_tokens(self.nusc, scene["token"])
      for i in range(len(tokens)):
        self.samples.append((scene["name"], tokens[max(0, i - self.history):i + 1][::-1]))

  def _select_scenes(self, split):
    scenes = self.nusc.scene
    if split is None:
      return list(scenes)
    if isinstance(split, str):
      from nuscenes.utils.splits import create_splits_scenes
      splits = create_splits_scenes()
      if split not in splits:
        raise ValueError(f"nuScenes: unknown split {split!r}; devkit splits: {sorted(splits)}")
      names = set(splits[split])
    else:
      names = set(split)
    return [s for s in scenes if s["name"] in names]

  def __len__(self) -> int:
    return len(self.samples) * self.epochs

  def noise_uvt(self, index: int) -> np.ndarray:
    """(3,) (u, v, theta) of item `index` under the source's noise."""
    token = self.samples[index % len(self.samples)][1][0]
    if self.noise == "train":
      return train_noise(token, self.seed, index // len(self.samples))
    if self.noise == "eval":
      return eval_noise(token, self.seed)
    return np.zeros(3)

  def __getitem__(self, index: int) -> dict[str, Any]:
    index = check_index(index, len(self), "a nuScenes source")
    return self.load(index % len(self.samples), self.noise_uvt(index))

  def load(self, index: int, noise_uvt: Sequence[float]) -> dict[str, Any]:
    """The sample dict of `index` with a given noise (u, v, theta) in [-1, 1]."""
    nusc = self.nusc
    scene_name, tokens = self.samples[index]
    token = tokens[0]
    sample = nusc.get("sample", token)
    location = scene_location(nusc, sample["scene_token"])
    ego = sample_ego_pose(nusc, token)
    ego_xy = np.asarray(ego["translation"][:2], np.float64)

    sat, tile = read_tile(self.satmap_dir, scene_name, token)
    origin = sample_world_origin(location, ego_xy, tile, self.earth_radius_m)
    to_world = np.eye(4)
    to_world[:2, 3] = -origin    # global -> world
    views = []
    for tok in tokens:
      data = nusc.get("sample", tok)["data"]
      missing = [c for c in self.cameras if c not in data]
      if missing:
        raise BadSampleError(f"nuScenes: sample {tok} has no {missing} keyframe")
      views += [(data["LIDAR_TOP"], data[c], c) for c in self.cameras]
    poses = np.stack([to_world @ sensor_to_global(nusc, cam_sd) for _, cam_sd, _ in views])
    gps_true = geo.ground_pose(poses[0])                                   # the query camera
    gps_noisy = noisy_pose(*gps_true, noise_uvt)
    gps_noisy[2] = geo.wrap_angle(gps_noisy[2])
    ego_pose = np.array([*(ego_xy - origin), quaternion_yaw(ego["rotation"])])

    # The ground truth (ego and cameras) must lie on the tile.
    xy = np.concatenate([ego_pose[None, :2], poses[:, :2, 3]])             # (1 + N, 2)
    px = np.stack(tile.metres_to_pixel(xy[:, 0], xy[:, 1]), -1)
    if not np.all(geo.inside(px, tile.width_px)):
      raise BadSampleError(f"nuScenes: ground truth of sample {token} falls outside its satellite "
                           f"patch {tile.image} (ego and camera pixels {px.round(1).tolist()}, "
                           f"tile {tile.width_px} px)")
    mpp, size = tile.metres_per_pixel, sat.shape[0]
    if self.satellite_size and self.satellite_size != size:
      sat = cv2.resize(sat, (self.satellite_size, self.satellite_size), interpolation=cv2.INTER_AREA
                       if self.satellite_size < size else cv2.INTER_LINEAR)
      mpp *= size / self.satellite_size

    images, depths, Ks, stamps, names = [], [], [], [], []
    points, points_sd = None, None
    for lidar_sd, cam_sd, cam in views:
      if points_sd != lidar_sd:
        points, points_sd = lidar_points(nusc, lidar_sd, self.nsweeps, self.min_dist), lidar_sd
      rec = nusc.get("sample_data", cam_sd)
      image = read_image(pathlib.Path(nusc.dataroot) / rec["filename"])
      H, W = image.shape[:2]
      if (W, H) != (rec["width"], rec["height"]):
        raise BadSampleError(f"nuScenes: image {rec['filename']} is {W}x{H} px, the table says "
                             f"{rec['width']}x{rec['height']}")
      K = camera_intrinsics(nusc, cam_sd)
      # The devkit's filter on its own (OpenCV) coordinates; depth and K in continuous ones.
      uv, z, _ = project_points(points, lidar_to_camera(nusc, lidar_sd, cam_sd), K, W, H,
                                self.min_dist)
      images.append(image.astype(np.float32) / 255.0)
      depths.append(depth_image(uv + 0.5, z, H, W))
      Ks.append(OPENCV_TO_CONTINUOUS @ K)
      stamps.append(rec["timestamp"])
      names.append(cam)

    cam_xy = poses[0, :2, 3] + origin                                      # global metres
    lat, lon = global_to_latlon(location, cam_xy[0], cam_xy[1], self.earth_radius_m)
    return {
        "images": np.stack(images),                          # (N, H, W, 3) float32 [0, 1]
        "depth": np.stack(depths),                           # (N, H, W) metres, 0 = invalid
        "intrinsics": np.stack(Ks).astype(np.float32),       # (N, 3, 3) continuous pixels
        "cam_to_world": poses.astype(np.float32),            # (N, 4, 4) OpenCV camera -> world
        "satellite": sat.astype(np.float32) / 255.0,         # (S, S, 3) north-up
        "meters_per_pixel": np.float32(mpp),
        "gps_noisy": gps_noisy.astype(np.float32),           # (3,) x, y m, yaw rad (0 = east, CCW)
        "gps_true": gps_true.astype(np.float32),             # (3,) the query camera
        "lat_lon": np.array([lat, lon], np.float64),         # (2,) query camera, degrees
        # nuScenes only
        "ego_pose": ego_pose.astype(np.float32),             # (3,) ego (rear axle) x, y, yaw
        "noise_uvt": np.asarray(noise_uvt, np.float32),      # (3,) labels in [-1, 1]
        "world_origin_global": origin,                       # (2,) float64: global = world + this
        "timestamps": np.asarray(stamps, np.int64),          # (N,) microseconds
        "sample_token": token,
        "scene_name": scene_name,
        "location": location,
        "cameras": tuple(names),
    }
