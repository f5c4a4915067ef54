"""Datasets: the synthetic world, the real loaders and the grain pipeline.

Every source is a random-access sequence (`len(source)`, `source[i]`) of sample dicts with the keys
of docs/conventions.md:
  images (N, H, W, 3) in [0, 1] (float, or uint8 / uint16 / encoded files: docs/conventions.md),
  depth (N, H, W) float32 metres (0 = invalid),
  intrinsics (N, 3, 3) in continuous pixels, cam_to_world (N, 4, 4) OpenCV camera axes,
  satellite (S, S, 3) as images, meters_per_pixel (), gps_noisy and gps_true (3,) = (x, y, yaw)
  of the query camera (view 0), lat_lon (2,) float64
in the satellite frame: origin on the ground under the patch centre, x along the patch's columns,
y against its rows, z up, so a world point (x, y) sits at patch pixel (S/2 + x/m, S/2 - y/m); yaws
are radians CCW from x in (-pi, pi]. For north-up patches (synthetic, nuScenes, Oxford with
heading_up=False) x is east and y north; the peers' KITTI patches (and Oxford's heading-up ones) are
rotated, and their module docstrings say how. The sources take the same words: root, split,
num_views, satellite_size, noise ("train" | "eval" | "none"), seed, epochs (item i is record i % n
with a fresh train-noise draw per pass). The pipeline then brings every sample into one frame and
resolution (`pipeline.canonicalize`).
"""

import numbers


def check_int(value, name: str, minimum: int = 1, none_ok: bool = False):
  """`value` as an int >= minimum (or None, with none_ok), else ValueError naming the constructor
  word: a source must not read 0 or -1 views as some other number of them."""
  if none_ok and value is None:
    return None
  if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
    raise ValueError(f"{name} must be an integer >= {minimum}{' or None' * none_ok}, got {value!r}")
  return int(value)


def check_index(index, length: int, what: str) -> int:
  """`index` as an int in [0, length), else IndexError: a source's records repeat for its epochs
  (item i is record i % n), never past its length, so `for sample in source` ends."""
  index = int(index)
  if not 0 <= index < length:
    raise IndexError(f"index {index} out of range for {what} of length {length}")
  return index


NOISE_MODES = ("train", "eval", "none")


def check_noise(noise: str, epochs: int, what: str) -> int:
  """`epochs` as an int, once `noise` is a mode and `epochs` fits it: >= 1 passes, and only the
  train noise, drawn afresh per pass, has more than one."""
  if noise not in NOISE_MODES:
    raise ValueError(f"{what}: noise must be one of {NOISE_MODES}, got {noise!r}")
  if isinstance(epochs, bool) or not float(epochs).is_integer() or epochs < 1:  # inf, nan too
    raise ValueError(f"{what}: epochs must be a whole number >= 1, got {epochs!r}")
  if noise != "train" and epochs != 1:
    raise ValueError(f"{what}: noise={noise!r} is fixed per sample; epochs must be 1, got {epochs}")
  return int(epochs)


class BadSampleError(ValueError):
  """A sample that cannot be used (corrupt file, ground truth outside the satellite patch...).

  The message names the file or field. The pipeline skips and counts these when the config says
  `skip_bad_samples`, and raises them otherwise.
  """
