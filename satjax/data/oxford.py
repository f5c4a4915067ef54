"""Cross-View Oxford RobotCar (Xia et al. ECCV'22): preprocessed stereo-centre frames + one big map.

Follows docs/datasets.md, Cross-View Oxford RobotCar (ECCV / CCVPE / Boosting conventions), CCVPE's
layout: one
root holding the ground folders, the list files, the yaw arrays and `satellite_map_new.png`.

Map pixel coordinates are continuous (col, row) from the peers' 5-point UTM affine. A patch is the
800-px (73.9 m) square of docs/datasets.md (Oxford: patches, noise and evaluation), rotated
heading-up by default (the "known orientation" setting), resized
to 512 (0.1444 m/px). Validation/test use the peers' deterministic 400-px grid; training the peers'
random disc offset (r < 200 sqrt 2 px). The ground truth is kept at its float position (the peers round
it to the full-res pixel first: at most 0.45 px at 512).

World frame of a sample: origin on the ground under the patch centre, x = patch right, y = patch up,
z up; with `heading_up` the camera faces +y. The prior is the patch centre with the true heading
(the orientation is known in this protocol): `gps_noisy` = (0, 0, yaw), `gps_true` = (x, y, yaw) of
the camera, yaw in (-pi, pi]; with noise="none" the prior is the truth.

Intrinsics: Boosting's Bumblebee K as published, scaled with the image and shifted by the 40-px
crop; taken to be in the continuous pixel convention (no half-pixel term; the RobotCar SDK does not
say).
"""

import functools
import os
import pathlib
import re

import cv2
import numpy as np

from satjax.data import BadSampleError, check_index, check_int, check_noise
from satjax.data import geo, imageio

UTM_ZONE = 30
# (easting, northing) -> (col, row) control points of satellite_map_new.png (readdata_Oxford.py).
CONTROL_POINTS = (((619400, 5736195), (900, 900)), ((619400, 5734600), (492, 18168)),
                  ((620795, 5736195), (15966, 1260)), ((620795, 5734600), (15553, 18528)),
                  ((620100, 5735400), (8255, 9688)))
MAP_METERS_PER_PIXEL = 0.09240351462361521   # CCVPE's value (Boosting: 0.0924)
PATCH_SIZE_MAP_PX = 800                      # 73.9 m, resized to SAT_SIZE
SAT_SIZE = 512
GRID_STRIDE = 400                            # val/test crop grid
TRAIN_MAX_OFFSET_PX = 200 * np.sqrt(2)       # training disc radius at full resolution (~26 m)
ROTATION_MARGIN_PX = 1200                    # the peers crop this much before rotating
# Bumblebee XB3 centre camera on the 1280x960 frame (Boosting); the ground PNGs are rows 0:800,
# columns 40:1240 of it.
FX, FY, CX, CY = 964.828979, 964.828979, 643.788025, 484.407990
CROP_X0 = 40
GROUND_WH = (1200, 800)
# The Bumblebee rides on the roof of a Nissan LEAF (1.55 m tall); its height above the road is
# not published, so the KITTI camera's 1.65 m (the model's height_prior) stands in for it. The
# satellite frame's ground plane is z = 0 (docs/conventions.md): the BEV band keeps points near it.
CAMERA_HEIGHT_M = 1.65
DEFAULT_IMAGE_HW = (154, 231)                # Boosting's input size

# ECCV's training.txt has 17,067 lines; the ground images of five (0-based line numbers) are
# broken, and Boosting and DenseFlow train without them: their own training.txt has 17,062 lines,
# beside ECCV's train_yaw.npy of 17,067 yaws. Either list gives the same 17,062 samples here.
ECCV_TRAIN_LINES = 17067
BROKEN_TRAIN_LINES = (937, 9050, 11811, 12388, 16584)

LIST_FILES = {"train": "training.txt", "val": "validation.txt", "test1": "test1_j.txt",
              "test2": "test2_j.txt", "test3": "test3_j.txt"}
YAW_FILES = {"train": "train_yaw.npy", "val": "val_yaw.npy", "test1": "test_yaw.npy",
             "test2": "test_yaw.npy", "test3": "test_yaw.npy"}

LAYOUT = """expected Cross-View Oxford layout (docs/datasets.md, Oxford: files on disk):
  <root>/satellite_map_new.png                     stitched north-up map (UTM -> pixel by the 5-point affine)
  <root>/<date>/ground/<easting>_<northing>.png   1200x800 RGB
  <list_dir>/training.txt validation.txt test1_j.txt test2_j.txt test3_j.txt   (default <root>)
      '<date>/ground/<E>_<N>.png <date>/satellite/<E>_<N>.png <E> <N>'
  <list_dir>/train_yaw.npy val_yaw.npy test_yaw.npy   (test = test1 + test2 + test3 concatenated)"""

_GROUND = re.compile(r"^[\w-]+/ground/[-\d.]+_[-\d.]+\.png$")


def utm_to_map_affine() -> np.ndarray:
  """(3, 2) least-squares A with [col, row] = [E, N, 1] . A, fitted to CONTROL_POINTS."""
  en = np.array([[e, n, 1.0] for (e, n), _ in CONTROL_POINTS])
  px = np.array([p for _, p in CONTROL_POINTS], np.float64)
  return np.linalg.lstsq(en, px, rcond=None)[0]


def utm_to_map_px(easting, northing, affine=None) -> np.ndarray:
  """(..., 2) continuous (col, row) in satellite_map_new.png."""
  a = utm_to_map_affine() if affine is None else affine
  e, n = np.broadcast_arrays(np.asarray(easting, np.float64), np.asarray(northing, np.float64))
  return np.stack([e, n, np.ones_like(e)], -1) @ a


def heading_cw_from_north_deg(yaw_rad):
  """The lists' yaw -> heading clockwise from map-up (true north), in [0, 360): yaw_deg - 90
  (docs/datasets.md, Oxford: map pixels, metres and headings)."""
  return np.mod(np.degrees(yaw_rad) - 90.0, 360.0)


def heading_ccw_from_east(yaw_rad):
  """The lists' yaw -> heading of the camera in the north-up map frame, radians counter-clockwise
  from east (x), in (-pi, pi]: 90 deg - heading_cw_from_north_deg."""
  return geo.wrap_angle(np.radians(90.0 - heading_cw_from_north_deg(yaw_rad)))


def read_list(path) -> list[tuple[str, float, float, str]]:
  """[(ground rel path, easting, northing, '<file>:<line>')] of a training/validation/test list."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"list file {path} not found.\n{LAYOUT}")
  out = []
  for i, line in enumerate(path.read_text().splitlines(), 1):
    if not line.strip():
      continue
    where = f"{path}:{i}"
    parts = line.split()
    try:
      if len(parts) != 4 or not _GROUND.match(parts[0]):
        raise ValueError
      out.append((parts[0], float(parts[2]), float(parts[3]), where))
    except ValueError:
      raise ValueError(f"{where}: cannot parse list line {line.strip()!r}; expected "
                       "'<date>/ground/<E>_<N>.png <date>/satellite/<E>_<N>.png <E> <N>'") from None
  return out


def read_yaws(list_dir, split, lengths) -> np.ndarray:
  """The yaw array of `split`, sliced out of test_yaw.npy by the test list lengths (not hard-coded);
  ECCV's 17,067 training yaws for Boosting's 17,062-line list lose the five broken lines'."""
  path = pathlib.Path(list_dir) / YAW_FILES[split]
  if not path.is_file():
    raise FileNotFoundError(f"yaw file {path} not found.\n{LAYOUT}")
  yaw = np.load(path).astype(np.float64)
  start = 0
  if split.startswith("test"):
    order = ("test1", "test2", "test3")
    start = sum(lengths[s] for s in order[:order.index(split)])
    need = sum(lengths[s] for s in order)
  else:
    need = lengths[split]
  boosting = (ECCV_TRAIN_LINES - len(BROKEN_TRAIN_LINES), (ECCV_TRAIN_LINES,))
  if split == "train" and (need, yaw.shape) == boosting:
    yaw = np.delete(yaw, BROKEN_TRAIN_LINES)  # Boosting's list beside ECCV's yaws
  if yaw.shape != (need,):
    raise ValueError(f"{path} holds {yaw.shape} yaws, but the lists need ({need},)")
  beyond = np.abs(yaw) > 2 * np.pi  # (NaN is not: __getitem__ names its line)
  if beyond.any():
    i = int(np.flatnonzero(beyond)[0])
    raise ValueError(f"{path}: yaw {i} is {yaw[i]:g}, beyond +-2 pi: the yaws are radians "
                     "(degrees would turn every patch and heading)")
  return yaw[start:start + lengths[split]]


def intrinsics(image_hw, peer_compatible=False) -> np.ndarray:
  """(3, 3) K of the 1200x800 ground PNG resized to image_hw. The PNG starts 40 px into the frame,
  so cx shifts by 40; `peer_compatible` keeps Boosting's unshifted cx (docs/datasets.md, Oxford:
  where we differ from the peers)."""
  sx, sy = image_hw[1] / GROUND_WH[0], image_hw[0] / GROUND_WH[1]
  cx = CX if peer_compatible else CX - CROP_X0
  return np.array([[FX * sx, 0.0, cx * sx], [0.0, FY * sy, CY * sy], [0.0, 0.0, 1.0]])


def grid_crop_origin(c) -> np.ndarray:
  """Val/test crop origin per axis: s = floor(c / 400), one less if round(c - 400 s) < 200, so the GT
  sits in [200, 600) of the 800 crop (ECCV/CCVPE, float coordinate)."""
  c = np.asarray(c, np.float64)
  s = np.floor(c / GRID_STRIDE)
  s = np.where(np.round(c - GRID_STRIDE * s) < PATCH_SIZE_MAP_PX / 4, s - 1, s)
  return GRID_STRIDE * s


def train_offset(seed, index) -> np.ndarray:
  """(2,) integer (col, row) offset of the patch centre from the GT: alpha ~ U[0, 2 pi),
  r ~ U[0, 200 sqrt 2) px, (int(r sin alpha), int(r cos alpha)) as the peers; pure in (seed, index)."""
  rng = np.random.default_rng([seed, index])
  alpha = rng.uniform(0, 2 * np.pi)
  r = rng.uniform(0, TRAIN_MAX_OFFSET_PX)
  return np.array([int(r * np.sin(alpha)), int(r * np.cos(alpha))], np.float64)


def read_image(path: str | os.PathLike) -> np.ndarray:
  """(H, W, 3) uint8 RGB; BadSampleError naming the file, and this layout when it is missing."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise BadSampleError(f"image {path} not found.\n{LAYOUT}")
  return imageio.read_image(path)


@functools.lru_cache(maxsize=2)
def _read_map(path: str, mtime_ns: int) -> np.ndarray:
  """The decoded map. A corrupt or truncated one is the dataset's fault, not one sample's: a
  ValueError, never the BadSampleError that `skip_bad_samples` would skip for every sample (and
  decode the whole map again for each)."""
  del mtime_ns  # part of the cache key only: a rewritten file is read again
  try:
    return read_image(path)
  except BadSampleError as e:
    raise ValueError(f"Cross-View Oxford map {path} cannot be read, so no sample can: "
                     f"{e}") from None


class CrossViewOxford:
  """Random-access Cross-View Oxford source: `len(src)`, `src[i]` -> sample dict (satjax.data).

  split: 'train', 'val', 'test1', 'test2', 'test3'; list_dir defaults to the root.
  satellite_size: the patch side in pixels; it always spans 800 map pixels (73.9 m); default 512,
    the peers' size; None: the map's own 800 pixels, as KITTI's and nuScenes' None keep theirs.
  noise: 'eval' (val/test default: the deterministic 400-px grid), 'train' (train default: the disc
    offset from (seed, index)), 'none' (patch centred on the rounded GT pixel, the peers' noise-free
    crop).
  epochs: with 'train' noise, item i is entry i % n with the offset drawn from index i, for `epochs`
    passes (len = n * epochs): fresh noise per pass.
  heading_up: rotate the patch by yaw_deg - 90 (OpenCV, CCW) so the vehicle faces up (known
    orientation, ECCV/Boosting); False keeps it north-up (CCVPE).
  camera_height_m: the camera's height above the road, the z of its pose (not published;
    CAMERA_HEIGHT_M by default).
  """

  def __init__(self, root, split="train", satellite_size=SAT_SIZE, noise=None, seed=0, epochs=1, *,
               list_dir=None, image_hw=DEFAULT_IMAGE_HW, heading_up=True,
               peer_compatible_intrinsics=False, camera_height_m=CAMERA_HEIGHT_M):
    self.root = pathlib.Path(root)
    self.map_path = self.root / "satellite_map_new.png"
    if not self.map_path.is_file():
      raise FileNotFoundError(f"Cross-View Oxford map {self.map_path} not found.\n{LAYOUT}")
    if split not in LIST_FILES:
      raise ValueError(f"split must be one of {sorted(LIST_FILES)}, got {split!r}")
    list_dir = self.root if list_dir is None else pathlib.Path(list_dir)
    needed = ("test1", "test2", "test3") if split.startswith("test") else (split,)
    lists = {s: read_list(list_dir / LIST_FILES[s]) for s in needed}
    self.entries = lists[split]
    self.yaws = read_yaws(list_dir, split, {s: len(v) for s, v in lists.items()})
    if split == "train" and len(self.entries) == ECCV_TRAIN_LINES:
      keep = np.setdiff1d(np.arange(ECCV_TRAIN_LINES), BROKEN_TRAIN_LINES)
      self.entries, self.yaws = [self.entries[i] for i in keep], self.yaws[keep]
    self.yaw_path = list_dir / YAW_FILES[split]
    self.split = split
    self.noise = noise or ("train" if split == "train" else "eval")
    self.epochs = check_noise(self.noise, epochs, "Oxford")
    self.image_hw = tuple(image_hw)
    self.satellite_size = check_int(satellite_size, "satellite_size", none_ok=True)
    self.heading_up = heading_up
    self.peer_compatible_intrinsics, self.seed = peer_compatible_intrinsics, seed
    self.camera_height_m = camera_height_m
    self.affine = utm_to_map_affine()
    self._map = None

  def __len__(self):
    return len(self.entries) * self.epochs

  @property
  def satellite_map(self) -> np.ndarray:
    """(H, W, 3) uint8 RGB, read once per process (the real map is ~1 GB decoded)."""
    if self._map is None:
      self._map = _read_map(str(self.map_path), self.map_path.stat().st_mtime_ns)
    return self._map

  def patch_centre(self, index, map_px) -> np.ndarray:
    """(2,) continuous map (col, row) of the patch centre under the noise protocol."""
    if self.noise == "eval":
      return grid_crop_origin(map_px) + PATCH_SIZE_MAP_PX / 2
    centre = np.round(map_px)
    if self.noise == "train":
      centre = centre + train_offset(self.seed, index)
    return centre

  def __getitem__(self, index):
    index = check_index(index, len(self), "a Cross-View Oxford source")
    ground, easting, northing, where = self.entries[index % len(self.entries)]
    yaw = self.yaws[index % len(self.entries)]
    if not np.isfinite([easting, northing, yaw]).all():
      raise BadSampleError(f"{where}: easting {easting}, northing {northing} and yaw {yaw} (of "
                           f"{self.yaw_path}) must be finite")
    map_px = utm_to_map_px(easting, northing, self.affine)
    centre = self.patch_centre(index, map_px)

    # The peers crop 1200 px around the centre before rotating: that window must lie on the map.
    big = self.satellite_map
    half = ROTATION_MARGIN_PX / 2
    map_wh = np.array([big.shape[1], big.shape[0]])
    if not (np.all(centre - half >= 0) and np.all(centre + half <= map_wh)):
      raise BadSampleError(f"{where}: the {ROTATION_MARGIN_PX}-px window around map pixel "
                           f"{centre.tolist()} leaves {self.map_path} ({big.shape[1]}x{big.shape[0]})")
    heading_cw = heading_cw_from_north_deg(yaw)
    angle = (np.degrees(yaw) - 90.0) if self.heading_up else 0.0
    size = self.satellite_size or PATCH_SIZE_MAP_PX
    sat, m = geo.cut_patch(big, centre, PATCH_SIZE_MAP_PX, size, angle)
    gt_px = geo.apply_affine(m, map_px)
    if not geo.inside(gt_px, size):
      raise BadSampleError(f"{where}: ground-truth camera {gt_px.round(2).tolist()} px falls outside "
                           f"the {size}-px patch")
    mpp = MAP_METERS_PER_PIXEL * PATCH_SIZE_MAP_PX / size

    image = read_image(self.root / ground)
    if (image.shape[1], image.shape[0]) != GROUND_WH:
      raise BadSampleError(f"ground image {self.root / ground} is {image.shape[1]}x{image.shape[0]}, "
                           f"expected {GROUND_WH[0]}x{GROUND_WH[1]}")
    image = cv2.resize(image, self.image_hw[::-1], interpolation=cv2.INTER_AREA)

    # Heading CCW from patch-right: the north-up heading plus the patch rotation.
    yaw_patch = float(geo.wrap_angle(heading_ccw_from_east(yaw) + np.radians(angle)))
    pos = np.array([(gt_px[0] - size / 2) * mpp, -(gt_px[1] - size / 2) * mpp])
    pose = geo.level_camera_to_world(pos, self.camera_height_m, yaw_patch)
    # The prior: the patch centre with the true heading (the orientation is known in this protocol);
    # without noise the truth itself, as the peers' noise-free crop is centred on the rounded pixel.
    gps_true = np.array([pos[0], pos[1], yaw_patch])
    gps_noisy = gps_true if self.noise == "none" else np.array([0.0, 0.0, yaw_patch])
    lat, lon = geo.utm_to_latlon(easting, northing, UTM_ZONE)
    h, w = self.image_hw
    return {
        "images": image[None].astype(np.float32) / 255.0,                   # (1, H, W, 3)
        "depth": np.zeros((1, h, w), np.float32),                           # no depth GT on Oxford
        "intrinsics": intrinsics(self.image_hw, self.peer_compatible_intrinsics)[None].astype(np.float32),
        "cam_to_world": pose[None].astype(np.float32),                      # (1, 4, 4)
        "satellite": sat.astype(np.float32) / 255.0,                        # (S, S, 3)
        "meters_per_pixel": np.float32(mpp),
        "gps_noisy": gps_noisy.astype(np.float32),
        "gps_true": gps_true.astype(np.float32),
        "lat_lon": np.array([lat, lon]),
        # Oxford only:
        "gt_px": gt_px.astype(np.float32),            # continuous (col, row) of the camera in the patch
        "map_px": map_px,                             # continuous (col, row) in satellite_map_new.png
        "patch_centre_map_px": centre,
        "heading_deg_cw_from_north": np.float32(heading_cw),
        "easting_northing": np.array([easting, northing]),
        "depth_source": ("none",),
        "name": ground,
    }
