"""Datasets: the synthetic world, the real loaders and the grain pipeline.

Every source is a random-access sequence (`len(source)`, `source[i]`) of sample dicts with at least
  images (N, H, W, 3) float32 in [0, 1], depth (N, H, W) float32 metres (0 = invalid),
  intrinsics (N, 3, 3), cam_to_world (N, 4, 4) OpenCV camera axes, satellite (S, S, 3) float32,
  meters_per_pixel (), gps_noisy, lat_lon
in the satellite frame: origin on the ground under the patch centre, x along the patch's columns,
y against its rows, z up, so a world point (x, y) sits at patch pixel (S/2 + x/m, S/2 - y/m). For
north-up patches (synthetic, nuScenes, Oxford with heading_up=False) x is east and y north; the
peers' KITTI patches (and Oxford's heading-up ones) are rotated, and their module docstrings say how.
Training sources take `epochs`: item i is record i % n with a fresh noise draw per pass.
"""


class BadSampleError(ValueError):
  """A sample that cannot be used (corrupt file, ground truth outside the satellite patch...).

  The message names the file or field. The pipeline skips and counts these when the config says
  `skip_bad_samples`, and raises them otherwise.
  """
