"""Cross-View KITTI (Shi & Li 2022): KITTI raw drives + one 512x512 north-up satellite tile per frame.

Follows docs/datasets.md, Cross-View KITTI (the HighlyAccurate / Boosting / DenseFlow conventions).
Layout under the dataset root (see LAYOUT); the split lists are read verbatim, test offsets included.

The satellite chain of the peers (rotate by -yaw, shift by the camera lever arm, shift by the noise,
rotate by the yaw noise, four PIL resamplings) is one rigid transform of the tile; we compose it and
resample once (bilinear), which lands the camera on the label formula (docs/datasets.md, KITTI:
frames and the satellite patch) without the nearest-
neighbour jitter of the peers' chain (their chain agrees with the formula to < 1 px).

World frame of a sample (the satellite frame of satjax.data): origin on the ground under the patch
centre, x = patch right, y = patch up, z up, metres. The patch is heading-aligned as in the peers, so
x is the noisy prior's heading, not east. The prior (`gps_noisy`) is therefore (0, 0, 0) by
construction, and `gps_true` is image_02 of the query frame at (20u m ahead, 20v m left) along its
heading theta * 10 deg: the peers' labels (u, v, theta), whose sign is the opposite of the prior's
offset in docs/conventions.md (the same uniform distribution; the test offsets are theirs).

Intrinsics: P_rect_02 as stored, scaled with the image. KITTI's own depth maps store a point at
(floor u, floor v), so its coordinates already are the continuous pixel convention of
docs/conventions.md; no half-pixel term.
"""

import dataclasses
import pathlib
import re

import cv2
import numpy as np

from satjax.data import BadSampleError, check_index, check_int, check_noise
from satjax.data import geo, imageio
from satjax.data.depth import resize_depth, splat_depth

KITTI_REF_LAT_DEG = 49.015          # the peers' single latitude for tile resolution and Mercator scale
SATMAP_ZOOM, SATMAP_SCALE = 18, 2   # Google tiles at zoom 18, fetched at scale 2
SATMAP_SIZE = 512
METERS_PER_PIXEL = float(geo.meters_per_pixel(SATMAP_ZOOM, KITTI_REF_LAT_DEG, SATMAP_SCALE))
CAMERA_AHEAD_OF_GPS_M, CAMERA_RIGHT_OF_GPS_M = 1.08, 0.26   # image_02 vs the GPS/IMU (oxts)
CAMERA_HEIGHT_M = 1.65
SHIFT_RANGE_M, ROTATION_RANGE_DEG = 20.0, 10.0
PEER_IMAGE_WH = (1242, 375)         # the peers scale K with this size for every date
DEFAULT_IMAGE_HW = (256, 1024)      # the peers' ground-image size

OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay",
               "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy",
               "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode")
READ_OXTS_FIELDS = (0, 1, 5)        # lat, lon, yaw: the fields a sample reads
SPLIT_FILES = {"train": "train_files.txt", "test1": "test1_files.txt", "test2": "test2_files.txt"}

LAYOUT = """expected Cross-View KITTI layout (docs/datasets.md, KITTI: files on disk):
  <root>/raw_data/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
  <root>/raw_data/<date>/<drive>_sync/image_02/data/NNNNNNNNNN.png
  <root>/raw_data/<date>/<drive>_sync/oxts/data/NNNNNNNNNN.txt
  <root>/raw_data/<date>/<drive>_sync/velodyne_points/data/NNNNNNNNNN.bin   (depth='velodyne'/'auto')
  <root>/satmap/<date>/<drive>_sync/NNNNNNNNNN.png
  <root>/depth/data_depth_annotated/{train,val}/<drive>_sync/proj_depth/groundtruth/image_02/*.png
  <split_dir>/train_files.txt, test1_files.txt, test2_files.txt   (default <root>/splits)"""

_LINE_PATH = re.compile(r"^(\d{4}_\d{2}_\d{2})/(\d{4}_\d{2}_\d{2}_drive_\d{4}_sync)/(\d{10})\.png$")


# --- files ---

@dataclasses.dataclass(frozen=True)
class SplitEntry:
  date: str                       # 2011_09_26
  drive: str                      # 2011_09_26_drive_0001_sync
  frame: int                      # 72
  offsets: tuple | None           # (u, v, theta) in [-1, 1] from a test line, None for train lines
  where: str                      # "<file>:<line>" for error messages

  @property
  def name(self) -> str:
    return f"{self.date}/{self.drive}/{self.frame:010d}.png"


def parse_split_line(line: str, where: str) -> SplitEntry:
  """`date/drive/NNNNNNNNNN.png` optionally followed by the three test offsets u v theta."""
  parts = line.split()
  m = _LINE_PATH.match(parts[0]) if parts else None
  if m is None or m.group(2)[:10] != m.group(1) or len(parts) not in (1, 4):
    raise ValueError(f"{where}: cannot parse split line {line.strip()!r}; expected "
                     "'YYYY_MM_DD/YYYY_MM_DD_drive_XXXX_sync/NNNNNNNNNN.png [u v theta]'")
  try:
    offsets = tuple(float(x) for x in parts[1:]) or None
  except ValueError:
    raise ValueError(f"{where}: offsets of {line.strip()!r} are not numbers") from None
  if offsets and not np.all(np.isfinite(offsets)):  # float() reads 'nan': no patch, no label
    raise ValueError(f"{where}: offsets of {line.strip()!r} are not finite")
  return SplitEntry(m.group(1), m.group(2), int(m.group(3)), offsets, where)


def read_split(path) -> list[SplitEntry]:
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"split file {path} not found.\n{LAYOUT}")
  lines = path.read_text().splitlines()
  return [parse_split_line(l, f"{path}:{i}") for i, l in enumerate(lines, 1) if l.strip()]


def read_oxts(path) -> np.ndarray:
  """One oxts line: (30,) float64 in OXTS_FIELDS order (lat, lon deg; yaw rad, 0 = east, CCW)."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise BadSampleError(f"oxts file {path} not found.\n{LAYOUT}")
  try:
    values = np.array(path.read_text().split(), np.float64)
  except ValueError:
    raise BadSampleError(f"oxts file {path} holds non-numeric fields") from None
  if values.shape != (len(OXTS_FIELDS),):
    raise BadSampleError(f"oxts file {path} has {values.size} fields, expected {len(OXTS_FIELDS)}")
  for i in READ_OXTS_FIELDS:  # float() reads 'nan': it would give NaN poses naming no file
    if not np.isfinite(values[i]):
      raise BadSampleError(f"oxts file {path}: {OXTS_FIELDS[i]} is {values[i]}, expected finite")
  return values


def read_calib(path, required: dict[str, int] | None = None) -> dict[str, np.ndarray]:
  """A KITTI `key: numbers` calibration file; non-numeric entries (calib_time) are dropped.
  `required` maps the keys a caller needs to their number of values: a missing or short one
  raises ValueError naming the file."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"calibration file {path} not found.\n{LAYOUT}")
  out = {}
  for line in path.read_text().splitlines():
    key, _, value = line.partition(":")
    try:
      out[key.strip()] = np.array(value.split(), np.float64)
    except ValueError:
      continue
  for key, size in (required or {}).items():
    if key not in out:
      raise ValueError(f"calibration file {path} has no {key} entry ({size} numbers)")
    if out[key].size != size:
      raise ValueError(f"calibration file {path}: {key} has {out[key].size} numbers, expected {size}")
    if not np.all(np.isfinite(out[key])):
      raise ValueError(f"calibration file {path}: {key} holds non-finite numbers: "
                       f"{out[key].tolist()}")
  return out


def read_image(path, flags=cv2.IMREAD_COLOR) -> np.ndarray:
  """An image file as RGB uint8 (or as stored for IMREAD_UNCHANGED); BadSampleError if unreadable."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise BadSampleError(f"image {path} not found.\n{LAYOUT}")
  return imageio.read_image(path, flags)


def read_depth_png(path) -> np.ndarray:
  """KITTI depth-completion PNG -> (H, W) float32 metres, 0 = invalid (uint16 value / 256)."""
  depth = read_image(path, cv2.IMREAD_UNCHANGED)
  if depth.dtype != np.uint16 or depth.ndim != 2:
    raise BadSampleError(f"depth map {path} is {depth.dtype} {depth.shape}, expected 16-bit grey")
  return depth.astype(np.float32) / 256.0


def read_velodyne(path) -> np.ndarray:
  """(P, 4) float32 x forward, y left, z up (metres), reflectance."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise BadSampleError(f"velodyne scan {path} not found.\n{LAYOUT}")
  raw = np.fromfile(path, np.float32)
  if raw.size % 4:
    raise BadSampleError(f"velodyne scan {path} is truncated ({raw.size} floats, not a multiple of 4)")
  return raw.reshape(-1, 4)


# --- geometry ---

def intrinsics(calib_cam: dict, image_wh, out_hw, peer_compatible: bool = False) -> np.ndarray:
  """(3, 3) K of image_02 resized to out_hw, from P_rect_02.

  True-size scaling (default) uses the real image size; `peer_compatible` uses 1242x375 for every
  date as all peers do (docs/datasets.md, KITTI: where we differ from the peers; ~1.3% off in fx
  on 2011_09_30). No half-pixel term, as the peers.
  """
  p = calib_cam["P_rect_02"]
  w, h = PEER_IMAGE_WH if peer_compatible else image_wh
  sx, sy = out_hw[1] / w, out_hw[0] / h
  return np.array([[p[0] * sx, 0.0, p[2] * sx], [0.0, p[5] * sy, p[6] * sy], [0.0, 0.0, 1.0]])


def velo_to_image_projection(calib_cam: dict, calib_velo: dict) -> np.ndarray:
  """(3, 4) P_rect_02 . R_rect_00 . [R|T]_velo->cam: velodyne points to image_02 pixels."""
  r_rect = np.eye(4)
  r_rect[:3, :3] = calib_cam["R_rect_00"].reshape(3, 3)
  t = np.eye(4)
  t[:3, :3] = calib_velo["R"].reshape(3, 3)
  t[:3, 3] = calib_velo["T"]
  return calib_cam["P_rect_02"].reshape(3, 4) @ r_rect @ t


def project_points(points_xyz, projection) -> tuple[np.ndarray, np.ndarray]:
  """(P, 3) points, (3, 4) projection -> (P, 2) continuous pixel (u, v), in pixel (floor u, floor v)
  as KITTI's depth maps store it (the module docstring), and (P,) depth along the optical axis."""
  pts = np.asarray(points_xyz, np.float64)
  x = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ projection.T        # (P, 3)
  depth = x[:, 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    uv = x[:, :2] / depth[:, None]
  return uv, depth


def local_position_m(oxts) -> np.ndarray:
  """(2,) GPS/IMU position (east, north) in local metres: Mercator scaled by cos(49.015 deg), as the
  KITTI devkit and BevSplat do."""
  x, y = geo.latlon_to_mercator(oxts[0], oxts[1])
  return np.array([x, y]) * geo.mercator_scale(KITTI_REF_LAT_DEG)


def camera_offset_en(yaw) -> np.ndarray:
  """(2,) (east, north) metres from the GPS/IMU to image_02 for heading `yaw` (rad, 0 = east, CCW)."""
  c, s = np.cos(yaw), np.sin(yaw)
  return np.array([CAMERA_AHEAD_OF_GPS_M * c + CAMERA_RIGHT_OF_GPS_M * s,
                   CAMERA_AHEAD_OF_GPS_M * s - CAMERA_RIGHT_OF_GPS_M * c])


def camera_position_m(oxts) -> np.ndarray:
  return local_position_m(oxts) + camera_offset_en(oxts[5])


def relative_pose(oxts_a, oxts_b) -> tuple[float, float, float]:
  """Camera b relative to camera a: (forward m, left m, yaw rad CCW in (-pi, pi]), in a's heading
  frame."""
  d = camera_position_m(oxts_b) - camera_position_m(oxts_a)
  ya = oxts_a[5]
  fwd = d @ np.array([np.cos(ya), np.sin(ya)])
  left = d @ np.array([-np.sin(ya), np.cos(ya)])
  return float(fwd), float(left), float(geo.wrap_angle(oxts_b[5] - ya))


def camera_px_in_tile(yaw, mpp=METERS_PER_PIXEL, size=SATMAP_SIZE) -> np.ndarray:
  """(2,) continuous (col, row) of image_02 in the raw north-up tile centred on the GPS/IMU."""
  e, n = camera_offset_en(yaw)
  return np.array([size / 2 + e / mpp, size / 2 - n / mpp])


def label_px(offsets, mpp=METERS_PER_PIXEL, size=SATMAP_SIZE) -> np.ndarray:
  """(2,) continuous camera pixel in the processed patch for labels (u, v, theta) (docs/datasets.md,
  KITTI: frames and the satellite patch): the camera
  is 20u m ahead and 20v m left of the patch centre along its heading, which is 10 theta deg CCW
  from image-right."""
  u, v, th = offsets
  t = np.radians(th * ROTATION_RANGE_DEG)
  r = SHIFT_RANGE_M / mpp
  return np.array([size / 2 + r * (u * np.cos(t) - v * np.sin(t)),
                   size / 2 - r * (u * np.sin(t) + v * np.cos(t))])


def satellite_affine(yaw, offsets, tile_size=SATMAP_SIZE, out_size=SATMAP_SIZE) -> np.ndarray:
  """(2, 3) continuous-coordinate affine raw tile -> processed patch (the composed peer chain).

  Rigid in metres: the camera goes to `label_px(offsets)` and the true heading to 10 theta deg CCW
  from image-right; `out_size` rescales (metres per pixel = METERS_PER_PIXEL * tile_size / out_size
  when the tile is 512 px)."""
  mpp_tile = METERS_PER_PIXEL * SATMAP_SIZE / tile_size
  cam = camera_px_in_tile(yaw, mpp_tile, tile_size)
  heading = np.radians(offsets[2] * ROTATION_RANGE_DEG)
  # Image CCW rotation by (heading - yaw) takes the true heading (yaw from east) to `heading`.
  rot = geo.rotation_about(cam, np.degrees(heading - yaw))
  target = label_px(offsets, mpp_tile, tile_size)
  shift = np.array([[1.0, 0.0, target[0] - cam[0]], [0.0, 1.0, target[1] - cam[1]]])
  k = out_size / tile_size
  return geo.compose(np.array([[k, 0.0, 0.0], [0.0, k, 0.0]]), geo.compose(shift, rot))


def draw_noise(seed: int, index: int) -> np.ndarray:
  """(3,) training offsets (u, v, theta) ~ U(-1, 1), a pure function of (seed, index) so every
  worker draws the same numbers (docs/datasets.md, Noise and evaluation, common to all)."""
  return np.random.default_rng([seed, index]).uniform(-1.0, 1.0, 3)


# --- label helpers for parity with the peers' training targets ---

def ccvpe_heatmap_peak(gt_px, size=SATMAP_SIZE) -> tuple[int, int]:
  """(col, row) arg-max of CCVPE's Gaussian GT heat map for a continuous GT pixel: offsets are
  truncated toward zero and the grid is linspace(-S/2 + off, S/2 + off, S), so up to ~1.5 px off."""
  out = []
  for g in gt_px:
    off = -int(g - size / 2)
    grid = np.linspace(-size / 2 + off, size / 2 + off, size)
    out.append(int(np.argmin(np.abs(grid))))
  return out[0], out[1]


def boosting_triplet_positive(offsets, feat_side, tile_mpp=METERS_PER_PIXEL, tile_size=SATMAP_SIZE,
                              search_m=3 * SHIFT_RANGE_M) -> dict:
  """Boosting's correlation geometry at one level: template k = floor(A - 60 m / m_A), correlation
  side A - k + 1, positive (row, col) = round(side/2 - 0.5 + delta / m_A)."""
  m_a = tile_mpp * tile_size / feat_side
  kernel = int(np.floor(feat_side - search_m / m_a))
  side = feat_side - kernel + 1
  u, v, th = offsets
  t = np.radians(th * ROTATION_RANGE_DEG)
  dx = SHIFT_RANGE_M * (u * np.cos(t) - v * np.sin(t))       # metres right
  dy = -SHIFT_RANGE_M * (u * np.sin(t) + v * np.cos(t))      # metres down
  return {"m_per_px": m_a, "kernel": kernel, "corr_side": side,
          "pos_row": int(np.round(side / 2 - 0.5 + dy / m_a)),
          "pos_col": int(np.round(side / 2 - 0.5 + dx / m_a))}


# --- the source ---

class CrossViewKitti:
  """Random-access Cross-View KITTI source: `len(src)`, `src[i]` -> sample dict (satjax.data).

  split: 'train', 'test1' (same area) or 'test2' (cross area); split_dir defaults to <root>/splits.
  num_views / view_stride: the query frame k plus up to num_views - 1 previous frames k - stride,
    k - 2 stride... of the drive, as far back as its image_02 and oxts files go (so the first frames
    of a drive have fewer views).
  satellite_size: the patch side in pixels (default: the tile's, 512); the patch always spans the
    tile's 100.26 m.
  noise: 'eval' = the offsets stored in the test lines (the evaluation protocol; default for tests),
    'train' = U(-1, 1)^3 from (seed, index) (the training protocol; default for train),
    'none' = camera at the patch centre.
  epochs: with 'train' noise, item i is entry i % n with noise draw from index i, for `epochs`
    passes (len = n * epochs), so a pipeline epoch over this source sees fresh noise per pass.
  depth: 'auto' (annotated PNG where present, else projected velodyne), 'png', 'velodyne', 'none'.
  """

  def __init__(self, root, split="train", num_views=1, satellite_size=None, noise=None, seed=0,
               epochs=1, *, split_dir=None, image_hw=DEFAULT_IMAGE_HW, view_stride=1, depth="auto",
               peer_compatible_intrinsics=False):
    self.root = pathlib.Path(root)
    if not (self.root / "raw_data").is_dir() or not (self.root / "satmap").is_dir():
      raise FileNotFoundError(f"Cross-View KITTI root {self.root} lacks raw_data/ or satmap/.\n{LAYOUT}")
    if split not in SPLIT_FILES:
      raise ValueError(f"split must be one of {sorted(SPLIT_FILES)}, got {split!r}")
    if depth not in ("auto", "png", "velodyne", "none"):
      raise ValueError(f"depth must be 'auto', 'png', 'velodyne' or 'none', got {depth!r}")
    split_dir = self.root / "splits" if split_dir is None else pathlib.Path(split_dir)
    self.entries = read_split(split_dir / SPLIT_FILES[split])
    self.split = split
    self.noise = noise or ("train" if split == "train" else "eval")
    self.epochs = check_noise(self.noise, epochs, "KITTI")
    if self.noise == "eval" and any(e.offsets is None for e in self.entries):
      bad = next(e for e in self.entries if e.offsets is None)
      raise ValueError(f"{bad.where}: noise='eval' needs offsets u v theta on every line")
    self.image_hw = tuple(image_hw)
    self.satellite_size = check_int(satellite_size, "satellite_size", none_ok=True)
    # (0 views read every earlier frame but one, a stride < 1 none)
    self.num_views, self.view_stride = check_int(num_views, "num_views"), check_int(
        view_stride, "view_stride")
    self.depth, self.peer_compatible_intrinsics, self.seed = depth, peer_compatible_intrinsics, seed
    self._calib = {}

  def __len__(self):
    return len(self.entries) * self.epochs

  def calib(self, date):
    """(calib_cam_to_cam, calib_velo_to_cam) of a date, with the entries this source uses."""
    if date not in self._calib:
      d = self.root / "raw_data" / date
      velodyne = self.depth in ("auto", "velodyne")
      cam = {"P_rect_02": 12, **({"R_rect_00": 9} if velodyne else {})}
      self._calib[date] = (read_calib(d / "calib_cam_to_cam.txt", cam),
                           read_calib(d / "calib_velo_to_cam.txt", {"R": 9, "T": 3} if velodyne else {}))
    return self._calib[date]

  def offsets(self, index) -> np.ndarray:
    e = self.entries[index % len(self.entries)]
    if self.noise == "eval":
      return np.asarray(e.offsets, np.float64)
    if self.noise == "train":
      return draw_noise(self.seed, index)
    return np.zeros(3)

  def __getitem__(self, index):
    index = check_index(index, len(self), "a Cross-View KITTI source")
    return self.load(index, self.offsets(index))

  def _drive_dir(self, e):
    return self.root / "raw_data" / e.date / e.drive

  def frames(self, e) -> list[int]:
    """The query frame, then the previous frames at the stride that the drive has files for."""
    drive, frames = self._drive_dir(e), [e.frame]
    for f in range(e.frame - self.view_stride, -1, -self.view_stride)[:self.num_views - 1]:
      if not ((drive / "image_02" / "data" / f"{f:010d}.png").is_file()
              and (drive / "oxts" / "data" / f"{f:010d}.txt").is_file()):
        break
      frames.append(f)
    return frames

  def _depth(self, e, frame, image_wh, calib_cam, calib_velo):
    """(H, W) depth at self.image_hw and where it came from."""
    out_hw = self.image_hw
    if self.depth in ("auto", "png"):
      for sub in ("train", "val"):
        p = (self.root / "depth" / "data_depth_annotated" / sub / e.drive / "proj_depth" /
             "groundtruth" / "image_02" / f"{frame:010d}.png")
        if p.is_file():
          depth = read_depth_png(p)
          if depth.shape != (image_wh[1], image_wh[0]):  # a map of another grid would misalign
            raise BadSampleError(f"depth map {p} is {depth.shape[1]}x{depth.shape[0]} px, its "
                                 f"image {image_wh[0]}x{image_wh[1]}: they must share one grid")
          return resize_depth(depth, out_hw), "png"
      if self.depth == "png":
        return np.zeros(out_hw, np.float32), "none"
    if self.depth in ("auto", "velodyne"):
      pts = read_velodyne(self._drive_dir(e) / "velodyne_points" / "data" / f"{frame:010d}.bin")
      uv, z = project_points(pts[:, :3], velo_to_image_projection(calib_cam, calib_velo))
      scale = (out_hw[1] / image_wh[0], out_hw[0] / image_wh[1])
      return splat_depth(uv, z, out_hw, scale), "velodyne"
    return np.zeros(out_hw, np.float32), "none"

  def load(self, index, offsets) -> dict:
    """The sample of split entry `index % len` with labels `offsets` = (u, v, theta) in [-1, 1]."""
    e = self.entries[index % len(self.entries)]
    offsets = np.asarray(offsets, np.float64)
    calib_cam, calib_velo = self.calib(e.date)
    drive = self._drive_dir(e)
    frames = self.frames(e)
    oxts = [read_oxts(drive / "oxts" / "data" / f"{f:010d}.txt") for f in frames]

    # Satellite: the composed peer chain, one bilinear resampling (then INTER_AREA if downsizing).
    sat_path = self.root / "satmap" / e.date / e.drive / f"{e.frame:010d}.png"
    tile = read_image(sat_path)
    if tile.shape[0] != tile.shape[1]:
      raise BadSampleError(f"satellite tile {sat_path} is {tile.shape[:2]}, expected square")
    tile_size = tile.shape[0]
    size = self.satellite_size or tile_size
    warp_size = max(tile_size, size)
    sat = geo.warp_patch(tile, satellite_affine(oxts[0][5], offsets, tile_size, warp_size), warp_size)
    if warp_size != size:
      sat = cv2.resize(sat, (size, size), interpolation=cv2.INTER_AREA)
    mpp = METERS_PER_PIXEL * SATMAP_SIZE / size   # the tile always spans 512 * 0.1958 m
    gt_px = label_px(offsets, mpp, size)
    if not geo.inside(gt_px, size):
      raise BadSampleError(f"{e.where}: ground-truth camera {gt_px.round(2).tolist()} px falls outside "
                           f"the {size}-px satellite patch of {sat_path} (offsets {offsets})")

    # Query camera in the patch frame (x right, y up); other views through the oxts poses.
    heading = np.radians(offsets[2] * ROTATION_RANGE_DEG)
    q0 = np.array([(gt_px[0] - size / 2) * mpp, -(gt_px[1] - size / 2) * mpp])
    a = heading - oxts[0][5]          # east-north -> patch frame rotation
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c0 = camera_position_m(oxts[0])

    images, depths, ks, poses, sources = [], [], [], [], []
    for f, o in zip(frames, oxts):
      path = drive / "image_02" / "data" / f"{f:010d}.png"
      image = read_image(path)
      wh = (image.shape[1], image.shape[0])
      # P_rect_02 is K of the S_rect_02 grid: an image of another size (one resized on disk)
      # would get K and the projected depth scaled from the wrong size.
      rect = calib_cam.get("S_rect_02")
      if rect is not None and rect.size == 2 and tuple(rect) != wh:
        raise BadSampleError(f"image {path} is {wh[0]}x{wh[1]} px, but S_rect_02 of "
                             f"{self.root / 'raw_data' / e.date / 'calib_cam_to_cam.txt'} is "
                             f"{rect[0]:g}x{rect[1]:g}: P_rect_02 describes that grid")
      images.append(cv2.resize(image, self.image_hw[::-1], interpolation=cv2.INTER_AREA))
      ks.append(intrinsics(calib_cam, wh, self.image_hw, self.peer_compatible_intrinsics))
      d, src = self._depth(e, f, wh, calib_cam, calib_velo)
      depths.append(d)
      sources.append(src)
      # Level camera: roll and pitch are ignored, as the peers do.
      poses.append(geo.level_camera_to_world(q0 + rot @ (camera_position_m(o) - c0), CAMERA_HEIGHT_M,
                                             heading + geo.wrap_angle(o[5] - oxts[0][5])))

    cam_lat, cam_lon = geo.mercator_to_latlon(*(c0 / geo.mercator_scale(KITTI_REF_LAT_DEG)))
    poses = np.stack(poses)
    return {
        "images": np.stack(images).astype(np.float32) / 255.0,         # (N, H, W, 3)
        "depth": np.stack(depths),                                      # (N, H, W)
        "intrinsics": np.stack(ks).astype(np.float32),                  # (N, 3, 3)
        "cam_to_world": poses.astype(np.float32),                       # (N, 4, 4)
        "satellite": sat.astype(np.float32) / 255.0,                    # (S, S, 3)
        "meters_per_pixel": np.float32(mpp),
        "gps_noisy": np.zeros(3, np.float32),     # prior (x, y, yaw) = patch centre, heading +x
        "gps_true": geo.ground_pose(poses[0]).astype(np.float32),   # image_02 of the query frame
        "lat_lon": np.array([cam_lat, cam_lon]),  # true image_02 position, WGS84 degrees
        # KITTI only:
        "labels": offsets.astype(np.float32),     # (u, v, theta) in [-1, 1], the peers' labels
        "gt_px": gt_px.astype(np.float32),        # continuous (col, row) of the camera in the patch
        "yaw_deg": np.float32(offsets[2] * ROTATION_RANGE_DEG),  # true heading CCW from patch right
        "oxts_lat_lon_yaw": oxts[0][[0, 1, 5]],
        "depth_source": tuple(sources),
        "name": e.name,
    }
