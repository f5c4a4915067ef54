"""The grain input pipeline: sources -> shuffled, host-sharded, transformed, static-shape batches.

  per source k:  range(len) -> shuffle(seed_k, reshuffled every epoch) -> [host::host_count] -> repeat
                 -> map_with_index(source[i], tagged with its pass = position // records per pass)
  mix by weights (grain's proportional interleave; a single source skips it)
  -> map: check values, pick views, decode (cv2), resize + crop with the intrinsics updated,
     satellite and poses into one metric frame (`canonicalize`)
  -> to_iter_dataset (thread prefetch) -> optional mp_prefetch (worker processes, sample by sample)
  -> skip-and-batch (static shapes)

One satellite frame (docs/conventions.md). `canonicalize` resamples every patch in one affine warp
to `satellite_size` px at `meters_per_pixel`, centred on the prior `gps_noisy` and, with
`satellite_alignment="heading"`, turned so the prior heading points along +x; every pose moves with
it. So a pixel is the same distance in every sample and source.

Static shapes. Every batch has the same shapes whatever N each sample has: `num_views` (config) is a
fixed maximum; each sample keeps its first n views, n in [min_views, num_views] (random when
`random_views`, else min(num_views, M)), so view 0 stays the query camera, and is padded to
`num_views` with a boolean `view_mask` (B, num_views). One compiled train step then serves all N,
sources with different N mix in one batch, and `min_views == num_views` gives a fixed N per config
through the same code path. Padded views have zero images and depth (depth 0 = invalid) and repeat
the last real view's intrinsics and pose, so nothing downstream divides by zero. An incomplete final
batch (finite epochs, `drop_remainder=False`) is padded with copies of its last sample and
`sample_mask` False.

Bad samples. A `BadSampleError` from a source, from decoding (missing, corrupt or truncated image) or
from the pipeline's own checks (a key of the contract missing or of another shape, fewer views
than `min_views`, images or satellite not finite in [0, 1], depth not float, finite and >= 0, poses
not finite and rigid, gps_true not cam_to_world[0]'s ground pose, intrinsics not camera matrices,
meters_per_pixel not > 0, ground-truth camera outside the satellite patch) is, with
`skip_bad_samples`, skipped and counted: `batch["stats"]["num_skipped"]` is the number of samples
dropped while filling that batch (sum it on the host; with mp workers it is still exact;
if only bad samples are left at the end of a finite stream, a batch of padding, `sample_mask` all
False, still reports them; training takes no step on it). A run of a source's samples all bad, two
passes' worth of it on this host (so one whole pass was: reshuffled, a lone good record can sit
at one pass's start and the next's end) or `MAX_BAD_IN_A_ROW`, stops the stream with a
`NoGoodSampleError` naming the first and the last: a repeated stream would otherwise skip forever,
or train a mixture without that source.
Without `skip_bad_samples` the error propagates, its message naming the source, index and file.

State. Everything is a pure function of (seed, position), so `iterator.get_state()` (a small JSON dict)
and `set_state` resume on exactly the next sample; `grain.checkpoint.CheckpointSave/Restore` store it
inside an Orbax checkpoint. Restore with the same sources, config, shard and `num_workers`.

Sources must be pure functions of the index for that (no global RNG in `__getitem__`).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import grain
import jax
import ml_collections
import numpy as np

from satjax.data import BadSampleError, geo
from satjax.data.depth import resize_depth
from satjax.data.imageio import decode_image

Array = np.ndarray
STATS_KEY = "stats"


def default_config() -> ml_collections.ConfigDict:
  """The `data` block of a training config, with the defaults used by the synthetic world."""
  return ml_collections.ConfigDict(dict(
      batch_size=8,  # global, over all hosts
      image_size=(112, 224),  # (H, W) after resize + crop
      satellite_size=128,  # S: every patch is resampled to S x S px ...
      meters_per_pixel=0.8,  # ... at this resolution (the synthetic world's), centred on the prior
      satellite_alignment="heading",  # prior heading along +x (image right); "none": source axes
      num_views=3,  # static maximum N; shorter samples are padded and masked
      min_views=1,
      random_views=True,  # random n in [min_views, num_views] (the first n views); else all
      random_crop=True,  # random crop offset after the cover-resize; else centred
      shuffle=True,
      seed=0,
      num_epochs=-1,  # -1: repeat forever
      drop_remainder=True,
      skip_bad_samples=False,
      extra_keys=(),  # further per-sample keys to batch as they are, e.g. ('noise', 'scale')
      extra_view_keys=(),  # per-view (N, H, W) maps picked, resized (nearest) and cropped like depth
      num_threads=2,  # thread prefetch of the MapDataset part (grain ReadOptions)
      prefetch_buffer_size=8,
      num_workers=0,  # >0: grain mp_prefetch with that many processes
      worker_buffer_size=2,
  ))


# ---------------------------------------------------------------------------------------------
# Decoding


def _read_bytes(item, what: str) -> tuple[bytes, str]:
  if isinstance(item, (str, os.PathLike)):
    path = os.fspath(item)
    try:
      with open(path, "rb") as f:
        return f.read(), path
    except FileNotFoundError:
      raise BadSampleError(f"{what}: image file {path} not found") from None
    except IsADirectoryError:
      raise BadSampleError(f"{what}: {path} is a folder, not an image file") from None
  return bytes(item), what


def _is_encoded(item) -> bool:
  return isinstance(item, (str, os.PathLike, bytes, bytearray, memoryview))


def load_image(item, what: str = "image", upright: bool = False) -> Array:
  """An RGB image as float32 (H, W, 3) in [0, 1] from a path, encoded bytes or an array; a file's
  pixels as stored (what K and depth describe), or with `upright` as viewers show them (its EXIF
  orientation applied)."""
  if _is_encoded(item):
    data, name = _read_bytes(item, what)
    image = decode_image(data, name, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH, upright)
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
  else:
    image, name = np.asarray(item), what
  if image.ndim != 3 or image.shape[-1] != 3:
    raise BadSampleError(f"{name}: expected an (H, W, 3) image, got shape {image.shape}")
  if image.dtype == np.uint8:
    return image.astype(np.float32) / 255.0
  if image.dtype == np.uint16:
    return image.astype(np.float32) / 65535.0
  if not np.issubdtype(image.dtype, np.floating):  # an int or bool array's scale is a guess
    raise BadSampleError(f"{name}: dtype {image.dtype}; an image is float RGB in [0, 1], uint8 or "
                         "uint16 (docs/conventions.md)")
  return np.asarray(image, np.float32)


def load_depth(item, what: str = "depth", png_scale: float = 256.0) -> Array:
  """Depth in metres, float32 (H, W), 0 = invalid, from an array or a 16-bit PNG (value / png_scale,
  KITTI's convention being 256)."""
  if _is_encoded(item):
    data, name = _read_bytes(item, what)
    depth = decode_image(data, name, cv2.IMREAD_UNCHANGED)
    if depth.ndim != 2 or depth.dtype != np.uint16:
      raise BadSampleError(f"{name}: a depth PNG must be 16-bit with one channel, got "
                           f"{depth.dtype} of shape {depth.shape}")
    return depth.astype(np.float32) / np.float32(png_scale)
  depth = np.asarray(item)
  if not np.issubdtype(depth.dtype, np.floating):  # a uint16 map would read as 256x the metres
    raise BadSampleError(f"{what}: a depth array must be float metres, got {depth.dtype} (pass a "
                         "16-bit PNG as its file or bytes to have it divided by its scale)")
  depth = depth.astype(np.float32)
  if depth.ndim != 2:
    raise BadSampleError(f"{what}: expected an (H, W) depth map, got shape {depth.shape}")
  return depth


# ---------------------------------------------------------------------------------------------
# Geometry of resize and crop


def resize_and_crop(image: Array, intrinsics: Array, size: Sequence[int],
                    rng: np.random.Generator | None = None, nearest: Sequence[Array] = (),
                    depth: Array | None = None
                    ) -> tuple[Array, Array, list[Array], Array | None]:
  """Resizes so the image covers `size` = (H', W') keeping its aspect, then crops to it.

  Returns (image, intrinsics, nearest maps, depth), the maps (labels: (H, W) each) and the depth
  resized and cropped alike (depth None when none is given). The crop is centred, or uniformly random with `rng`. Pixel convention: continuous, as
  everywhere in satjax (docs/conventions.md, the synthetic world): K maps to coordinates in which
  pixel (row i, column j) spans [j, j+1) x [i, i+1), so its centre is (j + 0.5, i + 0.5). cv2.resize
  maps pixel centres onto pixel centres, which in these coordinates is exactly x' = sx x, y' = sy y;
  the crop subtracts its offset. So K' = T S K with S = diag(sx, sy, 1) (sx, sy from the rounded new
  size) and T the crop shift. The image uses INTER_AREA to shrink and INTER_LINEAR to grow; the maps
  use INTER_NEAREST_EXACT (no blending across edges or labels); a sparse depth keeps every valid
  point when it shrinks (`depth.resize_depth`: lidar would otherwise be lost), a dense one is
  resampled like the maps; neither blends with the invalid 0s.
  """
  out_h, out_w = int(size[0]), int(size[1])
  h, w = image.shape[:2]
  for m in list(nearest) + ([] if depth is None else [depth]):
    if m.shape[:2] != (h, w):
      raise BadSampleError(f"a depth/label map of shape {m.shape} differs from the image's {(h, w)}")
  scale = max(out_h / h, out_w / w)
  new_h, new_w = max(out_h, round(h * scale)), max(out_w, round(w * scale))
  nearest = list(nearest)
  if (new_h, new_w) != (h, w):
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    # Both average their input, yet round past its range by an ulp: a saturated sky in [0, 1]
    # came out at 1.0000001, which the model's value check refuses ("0..255?"). Clipped, an
    # image in [0, 1] stays in it (and one in another range keeps that).
    low, high = min(0.0, float(np.min(image))), max(1.0, float(np.max(image)))
    image = np.clip(cv2.resize(image, (new_w, new_h), interpolation=interp), low, high)
    nearest = [cv2.resize(m, (new_w, new_h), interpolation=cv2.INTER_NEAREST_EXACT) for m in nearest]
    if depth is not None:
      depth = resize_depth(depth, (new_h, new_w))
  sx, sy = new_w / w, new_h / h
  if rng is None:
    y0, x0 = (new_h - out_h) // 2, (new_w - out_w) // 2
  else:
    y0, x0 = int(rng.integers(0, new_h - out_h + 1)), int(rng.integers(0, new_w - out_w + 1))
  crop = (slice(y0, y0 + out_h), slice(x0, x0 + out_w))
  pixel_map = np.array([[sx, 0.0, -x0], [0.0, sy, -y0], [0.0, 0.0, 1.0]])
  intrinsics = (pixel_map @ np.asarray(intrinsics, np.float64)).astype(np.float32)
  return (np.ascontiguousarray(image[crop]), intrinsics,
          [np.ascontiguousarray(m[crop]) for m in nearest],
          None if depth is None else np.ascontiguousarray(depth[crop]))


ALIGNMENTS = ("heading", "none")


def canonicalize(sample: Mapping[str, Any], satellite_size: int, meters_per_pixel: float,
                 alignment: str = "heading") -> dict[str, Any]:
  """One sample in the pipeline's satellite frame (docs/conventions.md, "What the pipeline makes
  uniform"): origin on the prior `gps_noisy`, x along the prior heading ("heading") or along the
  source's x ("none"), at `meters_per_pixel`.

  The patch is resampled in one affine warp to (satellite_size, satellite_size), black outside the
  source patch; when that shrinks it, it is first averaged down (INTER_AREA) to about the target
  resolution, so the warp does not alias. `cam_to_world`, `gps_noisy` and `gps_true` move into the
  new frame: `gps_noisy` becomes (0, 0, 0) with "heading" and (0, 0, yaw) with "none".

  Args:
    sample: a dict with satellite (S, S, 3) float array, meters_per_pixel and gps_noisy (3,) in the
      source's satellite frame, and, where known (not on user data to predict on), gps_true (3,)
      and cam_to_world (N, 4, 4).

  Returns:
    A shallow copy with those keys replaced (float32) and `canonical_to_source` (4, 4) float64, the
    rigid motion from the new frame back to the source's (to map predictions back). Source-specific
    extras (pixels, labels) stay as they are, in the source's frame.
  """
  if alignment not in ALIGNMENTS:
    raise ValueError(f"satellite alignment must be one of {ALIGNMENTS}, got {alignment!r}")
  satellite = np.asarray(sample["satellite"], np.float32)
  S = satellite.shape[0]
  if satellite.ndim != 3 or satellite.shape[:2] != (S, S):
    raise BadSampleError(f"satellite: expected a square (S, S, C) patch, got {satellite.shape}")
  m, size, mpp = float(sample["meters_per_pixel"]), int(satellite_size), float(meters_per_pixel)
  if not (math.isfinite(m) and m > 0):
    raise BadSampleError(f"meters_per_pixel: {m}, expected finite and > 0")
  x, y, yaw = np.asarray(sample["gps_noisy"], np.float64)
  turn = yaw if alignment == "heading" else 0.0

  # The new frame: p' = R(-turn) (p - prior), as a (4, 4) rigid motion of the source's frame.
  c, s = np.cos(turn), np.sin(turn)
  to_new = np.eye(4)
  to_new[:2, :2] = [[c, s], [-s, c]]
  to_new[:2, 3] = -to_new[:2, :2] @ (x, y)

  # INTER_AREA and the warp average the patch and the black outside it, yet round past that
  # range by an ulp: clipped, a patch in [0, 1] stays in it (the model checks it), one in
  # another range keeps that.
  low, high = min(0.0, float(np.min(satellite))), max(1.0, float(np.max(satellite)))
  if mpp > m * (1 + 1e-6):
    small = max(1, round(S * m / mpp))
    satellite = cv2.resize(satellite, (small, small), interpolation=cv2.INTER_AREA)
    m, S = m * S / small, small
  # Source pixel -> source metres -> new metres -> patch pixel: (col, row) = (S/2 + x/m, S/2 - y/m).
  from_px = np.array([[m, 0.0, -S / 2 * m], [0.0, -m, S / 2 * m]])
  to_px = np.array([[1 / mpp, 0.0, size / 2], [0.0, -1 / mpp, size / 2]])
  affine = geo.compose(to_px, geo.compose(to_new[:2][:, [0, 1, 3]], from_px))

  def move(pose):
    pose = np.asarray(pose, np.float64)
    xy = to_new[:2, :2] @ pose[:2] + to_new[:2, 3]
    return np.array([xy[0], xy[1], geo.wrap_angle(pose[2] - turn)], np.float32)

  out = dict(sample)
  out["satellite"] = np.clip(geo.warp_patch(satellite, affine, size).reshape(size, size, -1),
                             low, high)
  out["meters_per_pixel"] = np.float32(mpp)
  out["gps_noisy"] = np.array([0.0, 0.0, geo.wrap_angle(yaw - turn)], np.float32)
  if "gps_true" in sample:
    out["gps_true"] = move(sample["gps_true"])
  if "cam_to_world" in sample:
    poses = np.asarray(sample["cam_to_world"], np.float64)
    out["cam_to_world"] = (to_new @ poses).astype(np.float32)
  out["canonical_to_source"] = np.linalg.inv(to_new)
  return out


# ---------------------------------------------------------------------------------------------
# Value checks


def check_range(x: Array, key: str, high: float | None = None) -> None:
  """BadSampleError naming `key` unless x is finite, >= 0 and (with `high`) <= high, and not empty
  (np.min of no values is a ValueError that skip_bad_samples would not skip)."""
  if np.size(x) == 0:
    raise BadSampleError(f"{key}: no values, shape {np.shape(x)}")
  low, top = float(np.min(x)), float(np.max(x))  # NaN propagates through both
  ok = low >= 0.0 and (top <= high if high is not None else math.isfinite(top))
  if ok:
    return
  bad = np.argwhere(~np.isfinite(x))
  if bad.size:
    raise BadSampleError(f"{key}: {len(bad)} non-finite values, the first at "
                         f"{tuple(int(i) for i in bad[0])}")
  want = f"in [0, {high:g}]" if high is not None else ">= 0"
  hint = "; 0..255 values? divide by 255" if high == 1.0 and 1.0 < top <= 255.0 else ""
  raise BadSampleError(f"{key}: values span [{low:g}, {top:g}], expected finite and {want}{hint}")


SAMPLE_SHAPES = {"intrinsics": ("N", 3, 3), "cam_to_world": ("N", 4, 4), "gps_noisy": (3,),
                 "gps_true": (3,), "lat_lon": (2,), "meters_per_pixel": ()}


def check_sample(sample: Mapping[str, Any]) -> None:
  """BadSampleError naming the key unless the sample has every key of the contract
  (docs/conventions.md), the arrays of SAMPLE_SHAPES in their shapes and N views throughout."""
  missing = [k for k in ("images", "depth", "satellite", *SAMPLE_SHAPES) if k not in sample]
  if missing:
    raise BadSampleError(f"missing key(s) {missing} (docs/conventions.md lists a sample's keys)")
  n = len(sample["images"])
  for key, spec in SAMPLE_SHAPES.items():
    got, want = np.shape(sample[key]), tuple(n if d == "N" else d for d in spec)
    if got != want:
      raise BadSampleError(f"{key}: shape {got}, expected {want}" + (
          f" (N = {n} images)" if "N" in spec else ""))
  if len(sample["depth"]) != n:
    raise BadSampleError(f"images, depth, intrinsics and cam_to_world disagree on N={n}")


def check_poses(sample: Mapping[str, Any], tol: float = 1e-4) -> None:
  """BadSampleError naming the key unless the priors and the position are finite, every intrinsics
  a camera matrix (upper triangular, fx, fy > 0, last row 0 0 1), every cam_to_world a finite
  rigid motion (orthonormal rotation with det +1, last row 0 0 0 1), and gps_true the ground pose
  of cam_to_world[0] (1 cm, 0.1 deg: the triplet and the pose terms must not disagree)."""
  for key in ("intrinsics", "gps_noisy", "gps_true", "lat_lon"):
    if not np.all(np.isfinite(np.asarray(sample[key], np.float64))):
      raise BadSampleError(f"{key}: not finite: {np.asarray(sample[key]).tolist()}")
  for v, K in enumerate(np.asarray(sample["intrinsics"], np.float64)):
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[1:, 0], 0) and
            np.allclose(K[2, 1:], (0, 1))):
      raise BadSampleError(f"intrinsics[{v}]: not a camera matrix: {K.round(3).tolist()}")
  poses = np.asarray(sample["cam_to_world"], np.float64)
  for v, pose in enumerate(poses):
    R = pose[:3, :3]
    if not np.all(np.isfinite(pose)):
      raise BadSampleError(f"cam_to_world[{v}]: not finite")
    if (np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0
        or np.abs(pose[3] - (0, 0, 0, 1)).max() > tol):
      raise BadSampleError(f"cam_to_world[{v}]: not a rigid motion: {pose.round(4).tolist()}")
  true, pose = np.asarray(sample["gps_true"], np.float64), geo.ground_pose(poses[0])
  if (np.abs(true[:2] - pose[:2]).max() > 0.01 or
      abs(geo.wrap_angle(true[2] - pose[2])) > np.radians(0.1)):
    raise BadSampleError(f"gps_true {true.round(3).tolist()} is not cam_to_world[0]'s ground pose "
                         f"{np.round(pose, 3).tolist()} (x, y, yaw)")


# ---------------------------------------------------------------------------------------------
# Per-sample transforms (grain transforms are classes so that mp_prefetch can pickle them)


class NoGoodSampleError(ValueError):
  """Under `skip_bad_samples`, a source's samples were all bad for a pass or `MAX_BAD_IN_A_ROW`."""


# Shuffled, a source with a share p of good records draws this many bad ones in a row with
# chance (1 - p)^1000: about 4e-5 at p = 1 %, so such a run says it is (nearly) all bad. A source
# whose records repeat for its epochs (KITTI's 100) is then not read for passes before it stops.
MAX_BAD_IN_A_ROW = 1000


class _Skipped:
  """Stands in for a sample of source `source_id` that raised BadSampleError under
  `skip_bad_samples`."""

  def __init__(self, message: str, source_id: int):
    self.message, self.source_id = message, source_id


class _Load(grain.transforms.MapWithIndex):
  """(position, index) -> the source's sample dict, tagged with its source, index and pass (the
  position in the repeated stream // `pass_length`, this host's records per pass)."""

  def __init__(self, source, source_id: int, name: str, skip_bad_samples: bool,
               pass_length: int):
    self._source, self._source_id, self._name = source, source_id, name
    self._skip, self._pass_length = skip_bad_samples, pass_length

  def map_with_index(self, position, index):
    index = int(index)
    try:
      sample = self._source[index]
    except BadSampleError as e:
      message = f"{self._name}[{index}]: {e}"
      if self._skip:
        return _Skipped(message, self._source_id)
      raise BadSampleError(message) from e
    except Exception as e:
      e.add_note(f"while reading {self._name}[{index}]")
      raise
    sample = dict(sample)
    sample["source_id"], sample["index"], sample["_name"] = self._source_id, index, \
        f"{self._name}[{index}]"
    sample["_pass"] = int(position) // self._pass_length
    return sample


def image_size(config) -> tuple[int, int]:
  """config.image_size as (height, width), refused naming the field unless two positive ints."""
  size = config.image_size
  size = tuple(size) if np.ndim(size) == 1 else (size,)  # a scalar is refused below, not by tuple()
  if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                               and v > 0 for v in size):
    raise ValueError(f"config.data.image_size must be (height, width) in pixels, got "
                     f"{config.image_size!r}")
  return int(size[0]), int(size[1])


class _Transform(grain.transforms.Map):
  """Raw sample -> fixed-shape sample: values checked, the first views decoded, resized + cropped,
  satellite and poses canonicalised.

  Its randomness (how many views, where to crop) is a pure function of (seed, source, record
  index, pass), not of where the sample falls in this host's stream (the pass, the stream's epoch,
  is the same on any number of hosts): a sample is transformed alike on one host or many, and
  after a resume, and anew on every pass of a repeated stream (the pass joins the seed from the
  second pass on, so a one-pass run keeps the draws it always had).
  """

  def __init__(self, config, seed: int):
    self._seed = int(seed)
    self._size = image_size(config)
    self._sat_size, self._mpp = int(config.satellite_size), float(config.meters_per_pixel)
    if self._sat_size < 1:  # else the first sample's warp fails, after the run's first writes
      raise ValueError(f"config.data.satellite_size must be >= 1 pixels, got {self._sat_size}")
    if not (math.isfinite(self._mpp) and self._mpp > 0):
      raise ValueError(f"config.data.meters_per_pixel must be finite and > 0, got {self._mpp}")
    self._alignment = str(config.satellite_alignment)
    if self._alignment not in ALIGNMENTS:
      raise ValueError(f"satellite_alignment must be one of {ALIGNMENTS}, got {self._alignment!r}")
    self._num_views, self._min_views = int(config.num_views), int(config.min_views)
    self._random_views, self._random_crop = bool(config.random_views), bool(config.random_crop)
    self._skip = bool(config.skip_bad_samples)
    self._extra_keys = tuple(config.extra_keys)
    self._extra_view_keys = tuple(config.extra_view_keys)
    if not 1 <= self._min_views <= self._num_views:
      raise ValueError(f"need 1 <= config.data.min_views <= config.data.num_views, got "
                       f"{self._min_views}, {self._num_views}")

  def map(self, element):
    if isinstance(element, _Skipped):
      return element
    passes = [element["_pass"]] if element["_pass"] else []
    rng = np.random.default_rng([self._seed, element["source_id"], element["index"], *passes])
    try:
      return self._transform(element, rng)
    except BadSampleError as e:
      message = f"{element['_name']}: {e}"
      if self._skip:
        return _Skipped(message, element["source_id"])
      raise BadSampleError(message) from e
    except Exception as e:  # not the sample's fault, as far as we know: say which one it was
      e.add_note(f"while transforming {element['_name']}")
      raise

  def _transform(self, sample: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    check_sample(sample)
    images, depths = sample["images"], sample["depth"]
    count = len(images)
    if count < self._min_views:
      raise BadSampleError(f"has {count} views, the config needs min_views={self._min_views}")
    n = min(self._num_views, count)
    if self._random_views:
      n = min(int(rng.integers(self._min_views, self._num_views + 1)), count)
    check_poses(sample)
    satellite = load_image(sample["satellite"], "satellite")  # map() names the sample
    check_range(satellite, "satellite", 1.0)
    sample = canonicalize(dict(sample, satellite=satellite), self._sat_size, self._mpp,
                          self._alignment)

    half = 0.5 * self._sat_size * self._mpp
    xy = sample["cam_to_world"][:n, :2, 3]
    outside = np.nonzero(np.any(np.abs(xy) >= half, axis=-1))[0]
    if outside.size:
      v = int(outside[0])
      raise BadSampleError(
          f"ground-truth camera {v} at (x, y) = ({xy[v, 0]:.2f}, {xy[v, 1]:.2f}) m lies "
          f"outside the satellite patch (half-width {half:.2f} m)")

    out_h, out_w = self._size
    out_images = np.zeros((self._num_views, out_h, out_w, 3), np.float32)
    out_depth = np.zeros((self._num_views, out_h, out_w), np.float32)
    out_k = np.zeros((self._num_views, 3, 3), np.float32)
    out_pose = np.zeros((self._num_views, 4, 4), np.float32)
    png_scale = float(sample.get("depth_png_scale", 256.0))
    crop_rng = rng if self._random_crop else None
    out_maps = {key: np.zeros((self._num_views, out_h, out_w), np.asarray(sample[key][0]).dtype)
                for key in self._extra_view_keys}
    for v in range(n):  # the first n views: view 0 is the query camera
      image = load_image(images[v], f"images[{v}]")
      check_range(image, f"images[{v}]", 1.0)
      depth = load_depth(depths[v], f"depth[{v}]", png_scale)
      check_range(depth, f"depth[{v}]")
      maps = [np.asarray(sample[key][v]) for key in self._extra_view_keys]
      for key, m in [("depth", depth), *zip(self._extra_view_keys, maps)]:
        if m.shape[:2] != image.shape[:2]:
          raise BadSampleError(f"{key}[{v}]: shape {m.shape} differs from images[{v}]'s "
                               f"{image.shape[:2]}")
      out_images[v], out_k[v], maps, out_depth[v] = resize_and_crop(
          image, sample["intrinsics"][v], self._size, crop_rng, maps, depth)
      for key, m in zip(self._extra_view_keys, maps):
        out_maps[key][v] = m
      out_pose[v] = sample["cam_to_world"][v]
    out_k[n:], out_pose[n:] = out_k[n - 1], out_pose[n - 1]

    out = dict(
        images=out_images, depth=out_depth, intrinsics=out_k, cam_to_world=out_pose,
        view_mask=np.arange(self._num_views) < n,
        satellite=sample["satellite"], meters_per_pixel=sample["meters_per_pixel"],
        gps_noisy=sample["gps_noisy"], gps_true=sample["gps_true"],
        lat_lon=np.asarray(sample["lat_lon"], np.float64),
        source_id=np.int32(sample["source_id"]), index=np.int64(sample["index"]))
    for key in self._extra_keys:
      out[key] = np.asarray(sample[key])
    out.update(out_maps)
    return out


# ---------------------------------------------------------------------------------------------
# Skip-and-batch: a checkpointable IterDataset with static batch shapes


def _collate(samples: list[dict[str, Any]], batch_size: int, num_skipped: int) -> dict[str, Any]:
  valid = len(samples)
  samples = samples + [samples[-1]] * (batch_size - valid)
  batch = {key: np.stack([s[key] for s in samples]) for key in samples[0]}
  batch["sample_mask"] = np.arange(batch_size) < valid
  batch[STATS_KEY] = {"num_skipped": np.int64(num_skipped)}
  return batch


class _SkipAndBatchIterator(grain.DatasetIterator):

  def __init__(self, parent: grain.DatasetIterator, batch_size: int, drop_remainder: bool,
               pass_lengths: Sequence[int]):
    super().__init__(parent)
    self._batch_size, self._drop_remainder = batch_size, drop_remainder
    self._last = None  # the last good sample, to pad an all-skipped final batch
    # Per source, its bad samples since its last good one, and the first of them.
    self._pass_lengths = pass_lengths
    self._bad_in_a_row, self._first_bad = [0] * len(pass_lengths), [None] * len(pass_lengths)

  def __next__(self):
    samples, skipped = [], 0
    while len(samples) < self._batch_size:
      try:
        element = next(self._parent)
      except StopIteration:
        if self._drop_remainder:
          raise
        if samples:
          break
        if skipped and self._last is not None:
          # Only bad samples were left: an all-padding batch still reports them.
          batch = _collate([self._last], self._batch_size, skipped)
          batch["sample_mask"][:] = False
          return batch
        raise
      if isinstance(element, _Skipped):
        skipped += 1
        logging.warning("skipping bad sample: %s", element.message)
        self._check_not_all_bad(element)
        continue
      self._bad_in_a_row[element["source_id"]], self._first_bad[element["source_id"]] = 0, None
      samples.append(element)
    self._last = samples[-1]
    return _collate(samples, self._batch_size, skipped)

  def _check_not_all_bad(self, skipped: _Skipped) -> None:
    k = skipped.source_id
    self._bad_in_a_row[k] += 1
    self._first_bad[k] = self._first_bad[k] or skipped.message
    if self._bad_in_a_row[k] >= min(2 * self._pass_lengths[k], MAX_BAD_IN_A_ROW):
      raise NoGoodSampleError(
          f"{self._bad_in_a_row[k]} samples of a source in a row were bad: its records are all "
          f"or nearly all unusable. The first, {self._first_bad[k]}; the last, {skipped.message}")

  def get_state(self) -> dict[str, Any]:
    # Batches are filled within one __next__, so between batches the parent's position is all.
    return {"parent": self._parent.get_state()}

  def set_state(self, state: dict[str, Any]) -> None:
    self._parent.set_state(state["parent"])


class _SkipAndBatchIterDataset(grain.IterDataset):

  def __init__(self, parent: grain.IterDataset, batch_size: int, drop_remainder: bool,
               pass_lengths: Sequence[int]):
    super().__init__(parent)
    self._batch_size, self._drop_remainder = batch_size, drop_remainder
    self._pass_lengths = tuple(pass_lengths)  # each source's records per pass on this host

  def __iter__(self) -> grain.DatasetIterator:
    return _SkipAndBatchIterator(self._parent.__iter__(), self._batch_size, self._drop_remainder,
                                 self._pass_lengths)

  def __str__(self) -> str:
    return f"SkipAndBatch(batch_size={self._batch_size}, drop_remainder={self._drop_remainder})"


# ---------------------------------------------------------------------------------------------
# The pipeline


def _derived_seed(seed: int, *stream: int) -> int:
  return int(np.random.SeedSequence((int(seed), *stream)).generate_state(1)[0])


def build_dataset(sources: Mapping[str, Sequence] | Sequence, config, *,
                  weights: Mapping[str, float] | None = None,
                  shard_index: int | None = None, shard_count: int | None = None) -> grain.IterDataset:
  """The training/eval input pipeline over one source or a weighted mixture.

  Args:
    sources: a source (len + getitem -> sample dict), or {name: source} to mix.
    config: a ConfigDict like `default_config()`.
    weights: {name: weight} mixing proportions (default uniform). Grain interleaves them
      deterministically and evenly (stratified, not drawn), so every batch holds each source in
      proportion up to rounding; within a source the order is the seeded per-epoch shuffle.
      With finite `num_epochs` the mixture ends when the first source runs out (in weight terms).
    shard_index, shard_count: this host's shard; default jax.process_index() / process_count().

  Returns:
    An IterDataset of host-local batches of `config.batch_size // shard_count` samples: images
    (B, N, H, W, 3), depth (B, N, H, W), intrinsics (B, N, 3, 3), cam_to_world (B, N, 4, 4),
    view_mask (B, N), satellite (B, S, S, 3), meters_per_pixel (B,), gps_noisy (B, 3),
    gps_true (B, 3), lat_lon (B, 2) float64, source_id (B,), index (B,), sample_mask (B,), the
    config's extra keys, and stats = {"num_skipped": ()} (host-side, not batched). Poses are in the
    canonical satellite frame of `canonicalize`.
  """
  if not isinstance(sources, Mapping):
    sources = {"source": sources}
  names = list(sources)
  shard_index = jax.process_index() if shard_index is None else int(shard_index)
  shard_count = jax.process_count() if shard_count is None else int(shard_count)
  if config.batch_size % shard_count:
    raise ValueError(f"global batch_size {config.batch_size} is not divisible by the "
                     f"{shard_count} hosts")
  if weights is not None and set(weights) != set(names):
    raise ValueError(f"weights name {sorted(weights)}, the sources are {sorted(names)}")
  num_epochs = None if config.num_epochs is None or config.num_epochs < 0 else int(config.num_epochs)

  per_source, pass_lengths = [], []
  for k, name in enumerate(names):
    length = len(sources[name])
    if length < shard_count:
      raise ValueError(f"source {name!r} has {length} samples, fewer than the {shard_count} hosts")
    ds = grain.MapDataset.range(length)
    if config.shuffle:
      ds = ds.shuffle(seed=_derived_seed(config.seed, 0, k))  # the seed is folded with the epoch
    ds = ds[shard_index::shard_count]  # same permutation on every host -> disjoint shards
    pass_length = len(ds)
    pass_lengths.append(pass_length)
    ds = ds.repeat(num_epochs)
    per_source.append(ds.map_with_index(
        _Load(sources[name], k, name, bool(config.skip_bad_samples), pass_length)))
  if len(per_source) == 1:
    ds = per_source[0]
  else:
    ds = grain.MapDataset.mix(per_source, None if weights is None else [weights[n] for n in names])
  ds = ds.map(_Transform(config, _derived_seed(config.seed, 1)))
  ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=int(config.num_threads),
                                            prefetch_buffer_size=int(config.prefetch_buffer_size)))
  if config.num_workers > 0:  # per sample, so the batches are the same for any worker count
    ds = ds.mp_prefetch(grain.MultiprocessingOptions(
        num_workers=int(config.num_workers), per_worker_buffer_size=int(config.worker_buffer_size)))
  return _SkipAndBatchIterDataset(ds, config.batch_size // shard_count, bool(config.drop_remainder),
                                  pass_lengths)


# ---------------------------------------------------------------------------------------------
# Global arrays for a sharded train step


def batch_shapes(config, sharding: jax.sharding.Sharding | None = None) -> dict[str, Any]:
  """ShapeDtypeStructs of a global batch of `build_dataset` -> `make_global_batch` (float32 and
  int32 as on device without x64), for lowering a step without data; `extra_keys` are not known
  here and left out."""
  B, N = int(config.batch_size), int(config.num_views)
  H, W = image_size(config)
  S = int(config.satellite_size)
  f32, i32 = np.float32, np.int32
  shapes = {"images": ((B, N, H, W, 3), f32), "depth": ((B, N, H, W), f32),
            "intrinsics": ((B, N, 3, 3), f32), "cam_to_world": ((B, N, 4, 4), f32),
            "view_mask": ((B, N), bool), "satellite": ((B, S, S, 3), f32),
            "meters_per_pixel": ((B,), f32), "gps_noisy": ((B, 3), f32), "gps_true": ((B, 3), f32),
            "lat_lon": ((B, 2), f32), "source_id": ((B,), i32), "index": ((B,), i32),
            "sample_mask": ((B,), bool)}
  shapes.update({k: ((B, N, H, W), np.uint8) for k in config.extra_view_keys})
  return {k: jax.ShapeDtypeStruct(shape, dtype, sharding=sharding)
          for k, (shape, dtype) in shapes.items()}


def make_global_batch(batch: dict[str, Any], sharding: jax.sharding.NamedSharding) -> dict[str, Any]:
  """Host-local batch -> global jax.Arrays with `sharding` (every host passes its own batch).

  float64 / int64 leaves become float32 / int32 unless jax_enable_x64 (keep `lat_lon` from the host
  batch where degrees need float64). `stats` stays a host-side numpy dict.
  """
  x64 = jax.config.jax_enable_x64

  def to_global(x):
    x = np.asarray(x)
    if not x64 and x.dtype == np.float64:
      x = x.astype(np.float32)
    elif not x64 and x.dtype == np.int64:
      x = x.astype(np.int32)
    return jax.make_array_from_process_local_data(sharding, x)

  out = {k: jax.tree.map(to_global, v) for k, v in batch.items() if k != STATS_KEY}
  if STATS_KEY in batch:
    out[STATS_KEY] = batch[STATS_KEY]
  return out
