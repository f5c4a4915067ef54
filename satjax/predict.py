"""Inference on your own data:

  python -m satjax.predict --config=configs/<name>.py --workdir=DIR [--checkpoint_step=K]
      --images=a.jpg,b.jpg --satellite=tile.png --meters_per_pixel=M --prior=x,y,yaw
      [--intrinsics=fx,fy,cx,cy | --fov_deg=F] --out=OUT

restores the run in DIR as eval.py does, turns the files into one sample of the contract
(docs/conventions.md), runs the model once and writes what it found, in the tile's own frame.

Inputs. The images are N <= config.data.num_views frames of one camera (one size), the first being
the query camera, the one the prior belongs to; each is resized to cover config.data.image_size and
centre-cropped to it, as the pipeline does. Every file is read as image viewers show it, its EXIF
orientation applied (a phone's portrait photo comes upright, as the model needs it), so sizes,
--intrinsics, --fov_deg and pixel maps are those of the upright images. The tile is a square RGB
satellite image of --meters_per_pixel metres per pixel; it and the prior go through
`pipeline.canonicalize` to the config's satellite_size, meters_per_pixel and alignment, the frame
the model was trained in.

The tile's frame, in which every input and output pose is given: metres, origin on the ground under
the tile's centre, x along its columns (image right), y against its rows (image up), z up; a yaw is
the heading of the optical axis, radians counter-clockwise from +x. A north-up tile has x east and
y north, so yaw 0 looks east and pi/2 north. --prior=x,y,yaw is the query camera's rough position
and heading in that frame (from GPS and a compass, say). --intrinsics are those of the original
images in the OpenCV convention (the top-left pixel's centre at (0, 0), as calibration tools give
them) and --fov_deg their horizontal field of view; the model does not read them (Pi3 finds its own
rays), poses.json reports them for the model's input pixels. Without either it reports none.

Outputs in OUT/ (a pixel is valid where its point is finite, in front of the camera and Pi3's
confidence sigmoid(conf) >= --min_confidence, by default Pi3's own threshold):
  points.ply           the metric point cloud of every valid pixel, view after view, each in row-
                       major order, coloured by the model's input image (binary PLY, viz.read_ply)
  poses.json           `cameras`, per camera its `image` file, its pose `cam_to_tile` (4x4
                       camera -> tile, OpenCV camera axes), `x`, `y`, `yaw` and `height`, the
                       `pixel_map` from its file to the model's input, the input's `intrinsics`
                       (both in the contract's pixels, docs/conventions.md: pixel (j, i) centred at
                       (j + 1/2, i + 1/2), so cx and cy are 1/2 more than the OpenCV values that
                       --intrinsics takes) and the count of `valid_pixels`; `beta` (metres per Pi3
                       unit); `correlation`, the correlation's pose (x, y, yaw) of camera 0, its
                       confidence and the beta it found (the points stay at the model's beta);
                       `regression`, C's own pose of camera 0; `estimate` (camera 0's pose above);
                       the `prior`; and what made them: `frame` (in words), `workdir`,
                       `checkpoint_step`, `min_confidence`, `tile` (its meters_per_pixel and
                       size_px) and the model's input `image_size`. With the satellite branch every
                       pose and point is placed by the correlation
  overlay.png          viz.localization_figure on the tile: the points seen from above, the
                       estimate (red) and the prior (yellow)
  depth_<i>.png        view i's metric depth at the model's input size, a 16-bit PNG of metres *
                       256 (KITTI's, what `pipeline.load_depth` reads), 0 invalid, 65535 >= 256 m
  depth_<i>_panel.png  the image and its depth in colour (viz.depth_panel)
"""

import dataclasses
import functools
import json
import math
import os
from collections.abc import Sequence
from typing import Any

import cv2
import jax
import ml_collections
import numpy as np
from absl import logging

from satjax import cli, evaluate, objective, sharding, trainer, viz, writer
from satjax.data import geo, pipeline
from satjax.models import satmetric

MIN_CONFIDENCE = evaluate.MIN_CONFIDENCE  # on sigmoid(conf): Pi3's own threshold
DEPTH_PNG_SCALE = 256.0  # KITTI's: uint16 value = metres * 256
FRAME = ("the tile's satellite frame: metres, origin on the ground under the tile centre, x along "
         "its columns (right), y against its rows (up), z up; yaw in radians counter-clockwise "
         "from +x; cameras in OpenCV axes (x right, y down, z forward)")


# --------------------------------------------------------------------------------------------------
# Inputs: the user's files -> one sample of the contract


@dataclasses.dataclass(frozen=True)
class Inputs:
  """One sample for the model (in the pipeline's canonical frame) and what maps it back."""
  batch: dict[str, np.ndarray]   # images (1, N, H, W, 3), view_mask (1, N), satellite (1, S, S, 3),
                                 # gps_noisy (1, 3): the model's batch of one sample
  canonical_to_tile: np.ndarray  # (4, 4) rigid motion from the canonical frame to the tile's
  tile: np.ndarray               # (T, T, 3) float32 in [0, 1], the tile as given
  tile_meters_per_pixel: float
  prior: np.ndarray              # (3,) x, y, yaw in the tile's frame
  paths: tuple[str, ...]         # the N image files
  pixel_maps: np.ndarray         # (N, 3, 3) original image pixels -> model input pixels
  intrinsics: np.ndarray | None  # (N, 3, 3) K of the model inputs (continuous pixels), or None


def _numbers(values, count: int, flag: str, meaning: str) -> np.ndarray:
  """(count,) float64 of a 'a,b,c' string or a sequence; ValueError naming the flag otherwise."""
  text = values if isinstance(values, str) else ",".join(map(str, np.atleast_1d(values)))
  try:
    out = np.array([float(v) for v in text.split(",")], np.float64)
  except ValueError:
    out = np.zeros(0)
  if out.shape != (count,) or not np.all(np.isfinite(out)):
    raise ValueError(f"{flag} must be {count} finite numbers {meaning}, got {text!r}")
  return out


def _intrinsics(intrinsics, fov_deg, height: int, width: int) -> np.ndarray | None:
  """(3, 3) K of the original images in satjax's continuous pixels, or None when not given."""
  if intrinsics is not None and fov_deg is not None:
    raise ValueError("pass --intrinsics or --fov_deg, not both")
  if intrinsics is not None:
    fx, fy, cx, cy = _numbers(intrinsics, 4, "--intrinsics", "fx,fy,cx,cy (pixels)")
    if fx <= 0 or fy <= 0:
      raise ValueError(f"--intrinsics: fx and fy must be > 0, got {fx:g}, {fy:g}")
    # OpenCV puts pixel centres on integers, satjax on half-integers (docs/conventions.md).
    return np.array([[fx, 0.0, cx + 0.5], [0.0, fy, cy + 0.5], [0.0, 0.0, 1.0]])
  if fov_deg is not None:
    if not 0 < float(fov_deg) < 180:
      raise ValueError(f"--fov_deg must be a horizontal field of view in (0, 180) degrees, got "
                       f"{fov_deg}")
    f = width / 2 / math.tan(math.radians(float(fov_deg)) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
  return None


# Below this share of the model's satellite patch on the tile, predict warns: the training patches
# were mostly covered (black only in the corners their turn to the heading leaves).
MIN_TILE_COVER = 0.5


def load_inputs(config: ml_collections.ConfigDict, images: Sequence[str], satellite: str,
                meters_per_pixel: float | None, prior, intrinsics=None, fov_deg=None) -> Inputs:
  """The files as one sample of the contract at the config's sizes, in the pipeline's frame.

  Raises ValueError (or FileNotFoundError) naming the flag or file for a missing or undecodable
  image, images of different sizes, more images than config.data.num_views, a tile that is not
  square or has no scale, a prior that is not three numbers or lies outside the tile.
  """
  data = config.data
  paths = (os.fspath(images),) if isinstance(images, (str, os.PathLike)) else tuple(
      os.fspath(p) for p in images)
  if not paths:
    raise ValueError("--images names no image")
  if "" in paths:  # "a.png," names a file "" (absl's list flag keeps the empty item)
    raise ValueError(f"--images: item {paths.index('') + 1} of {len(paths)} is empty (a stray "
                     f"comma?): {','.join(paths)}")
  if len(paths) > data.num_views:
    raise ValueError(f"--images names {len(paths)} images, the model takes at most "
                     f"config.data.num_views = {data.num_views} (the first is the query camera)")
  prior = _numbers(prior, 3, "--prior", "x,y,yaw (metres from the tile centre along its columns "
                   "and against its rows, radians counter-clockwise from +x)")
  if abs(prior[2]) > 2 * math.pi:  # degrees, most likely: a heading in radians never needs it
    raise ValueError(f"--prior: yaw {prior[2]:g} is beyond +-2 pi; it is in radians "
                     f"({prior[2]:g} degrees would be {math.radians(prior[2]):.4f})")
  if meters_per_pixel is None:
    raise ValueError("--meters_per_pixel is missing: the tile needs its scale, metres per pixel")
  try:
    mpp = float(meters_per_pixel)
  except (TypeError, ValueError):
    mpp = math.nan
  if not (math.isfinite(mpp) and mpp > 0):
    raise ValueError(f"--meters_per_pixel: the tile needs its scale, metres per pixel > 0; got "
                     f"{meters_per_pixel!r}")

  tile = pipeline.load_image(satellite, "--satellite", upright=True)
  if tile.shape[0] != tile.shape[1]:
    raise ValueError(f"--satellite {satellite}: the tile is {tile.shape[0]}x{tile.shape[1]} px "
                     "(rows x columns); it must be square (its centre is the frame's origin)")
  pipeline.check_range(tile, f"--satellite {satellite}", 1.0)
  half = tile.shape[0] * mpp / 2
  if np.abs(prior[:2]).max() >= half:
    raise ValueError(f"--prior ({prior[0]:g}, {prior[1]:g}) m lies outside the tile, whose x and y "
                     f"span +-{half:g} m ({tile.shape[0]} px at {mpp:g} m/px)")

  views = [pipeline.load_image(p, "--images", upright=True) for p in paths]
  for path, view in zip(paths, views):
    pipeline.check_range(view, f"--images {path}", 1.0)
  sizes = [v.shape[:2] for v in views]
  if len(set(sizes)) > 1:
    raise ValueError("--images must be frames of one camera, of one size; got " + ", ".join(
        f"{p} {h}x{w}" for p, (h, w) in zip(paths, sizes)))
  K = _intrinsics(intrinsics, fov_deg, *sizes[0])
  resized, pixel_maps = [], []
  for view in views:  # an identity K comes back as the pixel map of the resize and crop
    view, pixel_map, _, _ = pipeline.resize_and_crop(view, np.eye(3), pipeline.image_size(data))
    resized.append(np.clip(view, 0.0, 1.0))  # interpolation may round past [0, 1]
    pixel_maps.append(pixel_map.astype(np.float64))
  pixel_maps = np.stack(pixel_maps)  # (N, 3, 3)

  cut = lambda patch: pipeline.canonicalize(
      {"satellite": patch, "meters_per_pixel": mpp, "gps_noisy": prior}, data.satellite_size,
      data.meters_per_pixel, data.satellite_alignment)
  sample = cut(tile)
  covered = float(cut(np.ones_like(tile))["satellite"].mean())
  if covered < MIN_TILE_COVER:
    side = data.satellite_size * data.meters_per_pixel
    logging.warning("--satellite %s: only %.0f %% of the model's %g m patch around the prior lies "
                    "on the tile (%g m a side); the rest is black, as little of a training patch "
                    "was", satellite, 100 * covered, side, tile.shape[0] * mpp)
  batch = {"images": np.stack(resized)[None], "view_mask": np.ones((1, len(paths)), bool),
           "satellite": sample["satellite"][None], "gps_noisy": sample["gps_noisy"][None]}
  satmetric.check_input_values(batch["images"], batch["satellite"], batch["gps_noisy"],
                               batch["view_mask"])
  return Inputs(batch, sample["canonical_to_source"], tile, mpp, prior, paths, pixel_maps,
                None if K is None else pixel_maps @ K)


# --------------------------------------------------------------------------------------------------
# The model, and its outputs in the tile's frame


_OUTPUTS = ("beta", "metric_camera_poses", "metric_local_points", "points_sat", "conf", "corr",
            "position_corr", "yaw_corr", "scale_corr")


@functools.partial(jax.jit, static_argnums=(0, 1))
def _predict(model: satmetric.SatMetricConfig, obj: objective.ObjectiveConfig, params: Any,
             batch: dict[str, jax.Array]) -> dict[str, jax.Array]:
  pred = objective.predict(model, obj, params, batch, localize=True)
  return {k: pred[k] for k in _OUTPUTS if k in pred}


def to_tile(canonical_to_tile: np.ndarray, points: np.ndarray) -> np.ndarray:
  """(..., 3) points of the canonical frame -> the tile's (a rotation about z and a shift)."""
  M = np.asarray(canonical_to_tile, np.float64)
  return np.asarray(points, np.float64) @ M[:3, :3].T + M[:3, 3]


def _pose(x: float, y: float, yaw: float) -> dict[str, float]:
  return {"x": float(x), "y": float(y), "yaw": float(geo.wrap_angle(yaw))}


def tile_frame_results(inputs: Inputs, pred: dict[str, np.ndarray], obj: objective.ObjectiveConfig,
                       min_confidence: float = MIN_CONFIDENCE) -> dict[str, Any]:
  """The prediction of one sample (host numpy, batch dim 1) in the tile's frame.

  With the satellite branch the reconstruction is placed by the correlation (the evaluation's
  "Ours"): the cameras and points of C's placement turned about camera 0 by the yaw search's turn
  and moved to the correlation's position; `regression` keeps C's own pose of camera 0.

  Returns cam_to_tile (N, 4, 4), points (N, H, W, 3) metres, depth (N, H, W) metres, valid
  (N, H, W) bool, beta, the estimate (x, y, yaw) of camera 0, C's pose of it (`regression`), and
  the correlation's pose and confidence (None without the satellite branch).
  """
  M = inputs.canonical_to_tile
  poses = np.asarray(pred["metric_camera_poses"][0], np.float64)  # (N, 4, 4) canonical, C's
  regression = _pose(*geo.ground_pose(M @ poses[0]))
  place = np.eye(4)  # C's placement -> the correlation's, canonical frame
  correlation = None
  if "corr" in pred:
    place = evaluate.correlation_placement(poses[0], pred["position_corr"][0],
                                           float(pred["yaw_corr"][0]))
    _, search = objective.bev_search(obj, inputs.batch["satellite"].shape[1])
    score = evaluate.correlation_confidence(np.asarray(pred["corr"]), search, obj.triplet_alpha)
    correlation = {**_pose(*geo.ground_pose(M @ place @ poses[0])), "confidence": float(score[0]),
                   "beta": float(pred["scale_corr"][0])}
  cam_to_tile = M @ place @ poses
  points = to_tile(M @ place, pred["points_sat"][0])  # (N, H, W, 3)
  depth = np.asarray(pred["metric_local_points"][0, ..., 2], np.float64)  # (N, H, W)
  valid = (np.isfinite(points).all(-1) & np.isfinite(depth) & (depth > 0)
           & evaluate.trusted(pred["conf"][0, ..., 0], min_confidence))
  return {"cam_to_tile": cam_to_tile, "points": points, "depth": depth, "valid": valid,
          "beta": float(pred["beta"][0]), "correlation": correlation, "regression": regression,
          "estimate": _pose(*geo.ground_pose(cam_to_tile[0]))}


# --------------------------------------------------------------------------------------------------
# Writing


def _depth_png(path: str, depth: np.ndarray, valid: np.ndarray) -> None:
  value = np.clip(np.round(depth * DEPTH_PNG_SCALE), 1, 65535)  # a valid pixel is never 0
  if not cv2.imwrite(path, np.where(valid, value, 0).astype(np.uint16)):
    raise OSError(f"cv2 could not write {path}")


def _remove_earlier_views(out_dir: str, count: int) -> None:
  try:
    with open(os.path.join(out_dir, "poses.json")) as f:
      earlier = json.load(f)
  except (OSError, ValueError):
    return
  if not isinstance(earlier, dict) or earlier.get("frame") != FRAME:
    return  # not a poses.json of ours
  for i in range(count, len(earlier.get("cameras", []))):
    for name in (f"depth_{i}.png", f"depth_{i}_panel.png"):
      if os.path.isfile(os.path.join(out_dir, name)):
        os.remove(os.path.join(out_dir, name))


def write_outputs(out_dir: str, inputs: Inputs, results: dict[str, Any], meta: dict[str, Any],
                  obj: objective.ObjectiveConfig) -> dict[str, Any]:
  """points.ply, poses.json, overlay.png, depth_<i>.png and depth_<i>_panel.png (module docstring);
  returns the poses.json content. The depth files of the views an earlier prediction into
  out_dir had beyond this one's (its poses.json says how many) are removed, so OUT/ describes one
  run; nothing predict did not write is touched."""
  os.makedirs(out_dir, exist_ok=True)
  _remove_earlier_views(out_dir, len(inputs.paths))
  images = inputs.batch["images"][0]  # (N, H, W, 3)
  valid = results["valid"]
  viz.write_ply(os.path.join(out_dir, "points.ply"), results["points"][valid], images[valid])
  cameras = []
  for i, path in enumerate(inputs.paths):
    T = results["cam_to_tile"][i]
    cameras.append({
        "image": path, "cam_to_tile": T.tolist(), **_pose(*geo.ground_pose(T)),
        "height": float(T[2, 3]), "pixel_map": inputs.pixel_maps[i].tolist(),
        "intrinsics": None if inputs.intrinsics is None else inputs.intrinsics[i].tolist(),
        "valid_pixels": int(valid[i].sum())})
    _depth_png(os.path.join(out_dir, f"depth_{i}.png"), results["depth"][i], valid[i])
    viz.save_png(os.path.join(out_dir, f"depth_{i}_panel.png"),
                 viz.depth_panel(images[i], np.where(valid[i], results["depth"][i], 0.0)))
  poses = {
      "frame": FRAME, **meta,
      "tile": {"meters_per_pixel": inputs.tile_meters_per_pixel, "size_px": inputs.tile.shape[0]},
      "image_size": list(images.shape[1:3]),
      "prior": _pose(*inputs.prior), "beta": results["beta"], "cameras": cameras,
      "correlation": results["correlation"], "regression": results["regression"],
      "estimate": results["estimate"]}
  writer.write_whole(os.path.join(out_dir, "poses.json"), json.dumps(poses, indent=2))
  estimate = results["estimate"]
  figure = viz.localization_figure(
      images[0], inputs.tile, inputs.tile_meters_per_pixel, results["points"][valid],
      images[valid], est_pose=[estimate[k] for k in ("x", "y", "yaw")], gps_pose=inputs.prior,
      z_band=(obj.bev_z_min, obj.bev_z_max))
  viz.save_png(os.path.join(out_dir, "overlay.png"), figure)
  return poses


def run(config: ml_collections.ConfigDict, workdir: str, images: Sequence[str], satellite: str,
        meters_per_pixel: float | None, prior, out: str, *, intrinsics=None, fov_deg=None,
        checkpoint_step: int | None = None, min_confidence: float = MIN_CONFIDENCE
        ) -> dict[str, Any]:
  """What `python -m satjax.predict` does (module docstring); returns the poses.json content.

  images: paths; prior: (x, y, yaw) or 'x,y,yaw'; intrinsics: (fx, fy, cx, cy) or 'fx,fy,cx,cy'.
  Bad input raises ValueError or FileNotFoundError naming the flag or file, before any model runs.
  """
  if config.task != "metric":
    raise ValueError(f"--config: predict needs the metric model, this config trains "
                     f"task={config.task!r}")
  for flag, folder in (("--workdir", workdir), ("--out", out)):
    if os.path.isfile(folder):
      raise ValueError(f"{flag}={folder} is a file, not a folder")
  if not 0 <= min_confidence <= 1:  # NaN too: either would leave no valid pixel, silently
    raise ValueError(f"--min_confidence is a threshold on sigmoid(conf), in [0, 1]; got "
                     f"{min_confidence!r}")
  inputs = load_inputs(config, images, satellite, meters_per_pixel, prior, intrinsics, fov_deg)
  params, step, setup = trainer.restore_for_eval(config, workdir, checkpoint_step)
  obj = setup.task.objective
  batch = jax.device_put(inputs.batch, sharding.replicated(setup.mesh))
  pred = jax.device_get(_predict(setup.task.model, obj, params, batch))
  results = tile_frame_results(inputs, pred, obj, min_confidence)
  broken = [name for name, value in (("beta", results["beta"]), ("poses", results["cam_to_tile"]))
            if not np.isfinite(value).all()]
  if broken:  # a diverged run: poses.json would hold NaN (not JSON) and the PNGs garbage
    raise ValueError(f"--workdir={workdir}: the checkpoint of step {step} predicts non-finite "
                     f"{' and '.join(broken)}; nothing written")
  meta = {"workdir": os.path.abspath(workdir), "checkpoint_step": step,
          "min_confidence": float(min_confidence)}
  return write_outputs(out, inputs, results, meta, obj)


# --------------------------------------------------------------------------------------------------
# The command line (flags are defined only when run as a program, so importing defines none)


def _main(argv) -> None:
  from absl import flags
  del argv  # cli.parse_flags refused any positional one
  FLAGS = flags.FLAGS
  trainer.quiet_library_logs()
  try:
    poses = run(FLAGS.config, FLAGS.workdir, FLAGS.images, FLAGS.satellite,
                FLAGS.meters_per_pixel, FLAGS.prior, FLAGS.out, intrinsics=FLAGS.intrinsics,
                fov_deg=FLAGS.fov_deg, checkpoint_step=FLAGS.checkpoint_step,
                min_confidence=FLAGS.min_confidence)
  except (ValueError, OSError) as e:  # bad input: the message names the flag or file
    raise SystemExit(f"predict.py: {e}") from None  # as cli.parse_flags names it
  e, c = poses["estimate"], poses["correlation"]
  confidence = f", correlation confidence {c['confidence']:.3f}" if c else ""
  print(f"estimate: camera 0 at x={e['x']:.2f} m, y={e['y']:.2f} m, yaw "
        f"{math.degrees(e['yaw']):.1f} deg; beta={poses['beta']:.4g}{confidence}; "
        f"wrote {FLAGS.out}")


def main() -> None:
  from absl import app, flags
  from ml_collections import config_flags
  config_flags.DEFINE_config_file("config", None, "the run's config file", lock_config=True)
  flags.DEFINE_string("workdir", None, "the run's workdir (checkpoints/ inside)")
  flags.DEFINE_integer("checkpoint_step", None, "the step to restore (default: the latest)")
  flags.DEFINE_list("images", None, "image files, the query camera's first")
  flags.DEFINE_string("satellite", None, "the satellite tile, a square image")
  flags.DEFINE_float("meters_per_pixel", None, "the tile's metres per pixel")
  flags.DEFINE_string("prior", None, "x,y,yaw of the first camera in the tile's frame (metres "
                      "from the tile centre along its columns and against its rows; radians CCW)")
  flags.DEFINE_string("intrinsics", None, "fx,fy,cx,cy of the images, OpenCV convention")
  flags.DEFINE_float("fov_deg", None, "horizontal field of view of the images (instead of "
                     "--intrinsics)")
  flags.DEFINE_float("min_confidence", MIN_CONFIDENCE, "Pi3 confidence a valid pixel needs")
  flags.DEFINE_string("out", None, "the folder to write into")
  flags.mark_flags_as_required(["config", "workdir", "images", "satellite", "prior", "out"])
  app.run(_main, flags_parser=cli.parse_flags)


if __name__ == "__main__":
  main()
