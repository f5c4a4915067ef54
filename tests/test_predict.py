"""satjax.predict: a user's images and tile -> points, poses and pictures in the tile's own frame.

The user's data is a synthetic sample written as PNG files at sizes the smoke config does not use
(48x64 images, a 64 px tile at 1.6 m/px), so the resize, crop and resampling are exercised; the
prior is the sample's true camera 0, off the tile's centre and turned. One smoke run (a few steps)
and one workdir holding the initial parameters serve every test; each predict compiles alike.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest

from satjax import checkpoint, predict, trainer, viz
from satjax.data import geo, pipeline, synthetic

REPO = pathlib.Path(__file__).resolve().parents[1]
IMAGE_HW = (48, 64)  # -> x 0.875 -> 42x56 -> a centred 28x56 crop (7 rows off the top)
FOV_DEG = 80.0       # the synthetic cameras'
TILE_PX, TILE_MPP = 64, 1.6


def smoke_config():
  from configs import synthetic as synthetic_config
  c = synthetic_config.get_config("smoke")
  c.eval.protocols = ()
  c.mesh_shape = (1, 1)
  return c


def _png(path, image):
  cv2.imwrite(str(path), cv2.cvtColor(np.round(image * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
  return str(path)


@pytest.fixture(scope="module")
def user_files(tmp_path_factory):
  folder = tmp_path_factory.mktemp("user")
  settings = synthetic.SyntheticSettings(image_hw=IMAGE_HW, num_frames=2, sat_size=TILE_PX,
                                         meters_per_pixel=TILE_MPP, hfov_deg=FOV_DEG)
  s = synthetic.sample("test_cross_area", 0, settings=settings)
  images = [_png(folder / f"frame{i}.png", s["images"][i]) for i in range(2)]
  return {"folder": folder, "images": images, "prior": s["gps_true"].astype(np.float64),
          "satellite": _png(folder / "tile.png", s["satellite"]),
          "K": s["intrinsics"][0].astype(np.float64)}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("trained")
  trainer.train_and_evaluate(smoke_config(), str(workdir))
  return workdir


@pytest.fixture(scope="module")
def at_init(tmp_path_factory):
  """A workdir whose one checkpoint (step 0) holds the initial parameters: C is the prior."""
  workdir = tmp_path_factory.mktemp("init")
  config = smoke_config()
  state, _ = trainer.init_state(trainer.make_setup(config, config.total_steps), config)
  ckpt = checkpoint.Checkpointer(workdir / "checkpoints")
  ckpt.save(0, state.params, state.opt_state, {"step": state.step}, None, {"step": 0})
  ckpt.wait()
  ckpt.close()
  return workdir


@pytest.fixture(scope="module")
def diverged(tmp_path_factory):
  """A workdir whose checkpoint's beta head holds NaN, as a diverged run's would."""
  workdir = tmp_path_factory.mktemp("diverged")
  config = smoke_config()
  state, _ = trainer.init_state(trainer.make_setup(config, config.total_steps), config)
  params = {**state.params, "beta_head": jax.tree.map(lambda p: p * np.nan,
                                                      state.params["beta_head"])}
  ckpt = checkpoint.Checkpointer(workdir / "checkpoints")
  ckpt.save(0, params, state.opt_state, {"step": state.step}, None, {"step": 0})
  ckpt.wait()
  ckpt.close()
  return workdir


def _run(workdir, files, out, config=None, **overrides):
  args = dict(images=files["images"], satellite=files["satellite"], meters_per_pixel=TILE_MPP,
              prior=files["prior"], fov_deg=FOV_DEG)
  args.update(overrides)
  return predict.run(config or smoke_config(), str(workdir), out=str(out), **args)


def test_outputs_agree_with_each_other_in_the_tile_frame(trained, user_files, tmp_path):
  # What an earlier prediction of three views left: its third view's depth files go.
  (tmp_path / "poses.json").write_text(json.dumps({"frame": predict.FRAME, "cameras": [{}] * 3}))
  for name in ("depth_2.png", "depth_2_panel.png", "depth_7.png"):
    (tmp_path / name).write_text("earlier")
  poses = _run(trained, user_files, tmp_path)
  assert not (tmp_path / "depth_2.png").exists() and not (tmp_path / "depth_2_panel.png").exists()
  assert (tmp_path / "depth_7.png").read_text() == "earlier"  # not a view it wrote: kept
  assert poses == json.loads((tmp_path / "poses.json").read_text())
  for name in ("points.ply", "overlay.png", "depth_0.png", "depth_1.png", "depth_0_panel.png",
               "depth_1_panel.png"):
    assert (tmp_path / name).is_file(), name
  overlay = cv2.imread(str(tmp_path / "overlay.png"))
  assert overlay.shape[1] == 2 * TILE_PX + 4  # the tile as given, twice, side by side

  points, colors, _ = viz.read_ply(tmp_path / "points.ply")
  counts = [c["valid_pixels"] for c in poses["cameras"]]
  depths = [pipeline.load_depth(str(tmp_path / f"depth_{i}.png")) for i in range(2)]
  assert [int((d > 0).sum()) for d in depths] == counts
  assert len(points) == sum(counts) > 0
  # View 0's points, moved into camera 0 by the inverse of its pose, lie at its depth map, pixel
  # for pixel (PNG steps of 1/256 m), and carry its input image's colours.
  T0 = np.array(poses["cameras"][0]["cam_to_tile"])
  assert np.allclose(T0[:3, :3] @ T0[:3, :3].T, np.eye(3), atol=1e-5)
  in_camera = (points[:counts[0]] - T0[:3, 3]) @ T0[:3, :3]
  valid = depths[0] > 0
  # The PNG rounds to 1/256 m; the points went through float32 poses at ~100 m (1e-5 relative).
  np.testing.assert_allclose(in_camera[:, 2], depths[0][valid], rtol=1e-5, atol=1 / 512 + 1e-4)
  image0, _, _, _ = pipeline.resize_and_crop(pipeline.load_image(user_files["images"][0]),
                                          np.eye(3), (28, 56))
  np.testing.assert_array_equal(colors[:counts[0]], np.round(image0[valid] * 255))

  assert poses["prior"] == pytest.approx(dict(zip("x y yaw".split(), user_files["prior"])))
  corr, estimate, cam0 = poses["correlation"], poses["estimate"], poses["cameras"][0]
  regression = poses["regression"]
  assert np.isfinite([corr["x"], corr["y"], regression["x"], regression["y"]]).all()
  assert 0 <= corr["confidence"] <= 1
  # The correlation places the whole reconstruction: camera 0 is its pose, and the estimate.
  pose = lambda p: np.array([p["x"], p["y"], p["yaw"]])
  np.testing.assert_allclose(pose(cam0), pose(corr), atol=1e-9)
  np.testing.assert_allclose(pose(estimate), pose(corr), atol=1e-9)
  # The yaw search turns C_r's heading by one of its steps (1 degree within +-10 by default).
  turned = np.degrees(geo.wrap_angle(corr["yaw"] - regression["yaw"]))
  assert abs(turned) <= 10 + 1e-4 and abs(turned - round(turned)) < 1e-3, turned
  # --fov_deg on the 48x64 originals gives the K of a 28x56 synthetic camera of that field of view.
  want = synthetic.SyntheticSettings(image_hw=(28, 56), hfov_deg=FOV_DEG).intrinsics()
  np.testing.assert_allclose(cam0["intrinsics"], want, rtol=1e-6)
  assert poses["image_size"] == [28, 56] and poses["checkpoint_step"] == 4


@pytest.mark.parametrize("alignment", ["heading", "none"])
def test_at_initialisation_camera_0_is_the_prior_in_the_tile_frame(alignment, at_init, user_files,
                                                                   tmp_path):
  config = smoke_config()
  config.data.satellite_alignment = alignment
  # Predicting reads no dataset: a root that does not exist is no error.
  config.eval_data.kitti = {"kind": "kitti", "args": {"root": "/nowhere"}}
  fx, cx, cy = user_files["K"][0, 0], user_files["K"][0, 2], user_files["K"][1, 2]
  poses = _run(at_init, user_files, tmp_path, config, fov_deg=None, min_confidence=0.0,
               intrinsics=f"{fx},{fx},{cx - 0.5},{cy - 0.5}")  # OpenCV's pixel centres
  cam0, regression = poses["cameras"][0], poses["regression"]
  x, y, yaw = user_files["prior"]
  assert abs(regression["x"] - x) < 1e-3 and abs(regression["y"] - y) < 1e-3
  assert abs(geo.wrap_angle(regression["yaw"] - yaw)) < 1e-3
  assert cam0["height"] == pytest.approx(config.model.height_prior, abs=1e-3)
  assert poses["beta"] == pytest.approx(config.model.beta_prior, rel=1e-5)
  assert poses["checkpoint_step"] == 0
  want = synthetic.SyntheticSettings(image_hw=(28, 56), hfov_deg=FOV_DEG).intrinsics()
  np.testing.assert_allclose(cam0["intrinsics"], want, rtol=1e-6)
  # Every finite pixel of both views is valid without a confidence threshold.
  assert len(viz.read_ply(tmp_path / "points.ply")[0]) == 2 * 28 * 56


def test_canonical_points_map_back_to_the_tile_frame():
  """to_tile undoes canonicalize, whatever the prior and the alignment (the correlation's position
  and the points take this way back)."""
  rng = np.random.default_rng(0)
  tile = np.zeros((TILE_PX, TILE_PX, 3), np.float32)
  for alignment in ("heading", "none"):
    prior = np.array([*rng.uniform(-40, 40, 2), rng.uniform(-np.pi, np.pi)])
    camera = geo.level_camera_to_world(rng.uniform(-40, 40, 2), 1.7, rng.uniform(-np.pi, np.pi))
    c = pipeline.canonicalize({"satellite": tile, "meters_per_pixel": TILE_MPP, "gps_noisy": prior,
                               "gps_true": geo.ground_pose(camera), "cam_to_world": camera[None]},
                              32, 3.2, alignment)
    assert np.abs(c["gps_noisy"][:2]).max() < 1e-6  # the canonical frame is centred on the prior
    x, y, _ = c["gps_true"]
    np.testing.assert_allclose(predict.to_tile(c["canonical_to_source"], [x, y, 0.0])[:2],
                               camera[:2, 3], atol=1e-4)
    np.testing.assert_allclose(
        predict.to_tile(c["canonical_to_source"], c["cam_to_world"][0, :3, 3]), camera[:3, 3],
        atol=1e-4)


def _write(folder, name, data):
  path = folder / name
  path.write_bytes(data) if isinstance(data, bytes) else cv2.imwrite(str(path), data)
  return str(path)


BAD_INPUTS = {
    "missing image": (lambda f: {"images": [f["images"][0], str(f["folder"] / "nope.jpg")]},
                      r"--images: image file .*nope\.jpg not found"),
    "a folder for an image": (lambda f: {"images": [str(f["folder"])]},
                              r"--images: .* is a folder, not an image file"),
    "undecodable image": (lambda f: {"images": [_write(f["folder"], "junk.jpg", b"not a jpeg")]},
                          r"junk\.jpg: cannot be decoded"),
    "images of two sizes": (
        lambda f: {"images": [f["images"][0], _write(f["folder"], "small.png",
                                                     np.zeros((30, 50, 3), np.uint8))]},
        r"one size; got .*frame0\.png 48x64, .*small\.png 30x50"),
    "no scale": (lambda f: {"meters_per_pixel": None}, r"--meters_per_pixel is missing: the tile "),
    "zero scale": (lambda f: {"meters_per_pixel": 0.0}, r"--meters_per_pixel: .*> 0; got 0.0"),
    "non-square tile": (lambda f: {"satellite": _write(f["folder"], "wide.png",
                                                       np.zeros((64, 80, 3), np.uint8))},
                        r"--satellite .*wide\.png: the tile is 64x80 px .*must be square"),
    "prior of two numbers": (lambda f: {"prior": "1.0,2.0"},
                             r"--prior must be 3 finite numbers x,y,yaw .*got '1.0,2.0'"),
    "prior not numbers": (lambda f: {"prior": "a,b,c"}, r"--prior must be 3 finite numbers"),
    "prior yaw in degrees": (lambda f: {"prior": (1.0, 2.0, 270.0)},
                             r"--prior: yaw 270 is beyond \+-2 pi; it is in radians \(270 degrees would be 4.7124"),
    "prior off the tile": (lambda f: {"prior": (60.0, 0.0, 0.0)},
                           r"--prior \(60, 0\) m lies outside the tile.*\+-51.2 m"),
    "a stray comma": (lambda f: {"images": [f["images"][0], ""]},  # --images=a.png,
                      r"--images: item 2 of 2 is empty \(a stray comma\?\): .*\.png,$"),
    "too many images": (lambda f: {"images": f["images"] * 2},  # 4 > the smoke config's N
                        rf"--images names 4 images, .*num_views = {smoke_config().data.num_views}"),
    "intrinsics and fov": (lambda f: {"intrinsics": "30,30,32,24"}, r"--intrinsics or --fov_deg"),
    "no checkpoint": (lambda f: {"workdir": f["folder"]}, r"no checkpoint under .*user"),
    "workdir a file": (lambda f: {"workdir": _write(f["folder"], "run", b"")},
                       r"--workdir=.*run is a file, not a folder"),
    "out a file": (lambda f: {"out": _write(f["folder"], "out", b"")},
                   r"--out=.*out is a file, not a folder"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_named(case, trained, user_files, tmp_path):
  change, message = BAD_INPUTS[case]
  overrides = change(user_files)
  workdir = overrides.pop("workdir", trained)
  with pytest.raises((ValueError, FileNotFoundError), match=message):
    _run(workdir, user_files, overrides.pop("out", tmp_path / "out"), **overrides)
  assert not (tmp_path / "out").exists()  # nothing half-written


def test_a_diverged_checkpoint_is_named_and_nothing_is_written(diverged, user_files, tmp_path):
  out = tmp_path / "out"
  with pytest.raises(ValueError, match=r"step 0 predicts non-finite beta and poses; nothing"):
    _run(diverged, user_files, out)
  assert not out.exists()


@pytest.mark.parametrize("value", [2.0, -0.5, float("nan")])
def test_a_confidence_threshold_outside_0_1_is_named_before_the_model_runs(value, user_files,
                                                                            tmp_path):
  # 2 or NaN left no valid pixel and wrote an empty point cloud without a word.
  with pytest.raises(ValueError, match=r"--min_confidence is a threshold on sigmoid\(conf\), in "
                                       r"\[0, 1\]; got"):
    _run(tmp_path / "no_run", user_files, tmp_path / "out", min_confidence=value)
  assert not (tmp_path / "out").exists()


def test_a_tile_that_covers_little_of_the_models_patch_is_said(user_files, caplog):
  config = smoke_config()  # a patch of 32 px at 3.2 m/px: 102.4 m, as the user's tile at 1.6
  prior = (0.0, 0.0, 0.5)
  args = dict(images=user_files["images"], prior=prior, fov_deg=FOV_DEG)
  with caplog.at_level("WARNING"):
    predict.load_inputs(config, satellite=user_files["satellite"], meters_per_pixel=TILE_MPP,
                        **args)
    assert not caplog.records  # turned to the heading, the patch loses only its corners
    predict.load_inputs(config, satellite=user_files["satellite"], meters_per_pixel=TILE_MPP / 4,
                        **args)  # the same pixels, a quarter of the metres: 1/16 of the patch
  message, = [r.getMessage() for r in caplog.records]
  assert re.search(r"tile\.png: only \d % of the model's 102.4 m patch around the prior lies on "
                   r"the tile \(25.6 m a side\)", message), message


def test_a_photo_with_an_exif_orientation_is_read_upright(user_files, tmp_path):
  """A phone's portrait photo is stored sideways with an EXIF orientation; the model gets it as
  viewers show it (the pipeline's datasets keep the stored grid their K describes)."""
  from tests.test_pipeline import _with_exif_orientation
  stored = np.zeros((40, 80, 3), np.uint8)
  stored[:, :40, 2] = 255  # the left half red (BGR); turned 90 degrees clockwise: the top half
  path = tmp_path / "portrait.jpg"
  path.write_bytes(_with_exif_orientation(cv2.imencode(".jpg", stored)[1].tobytes(), 6))
  inputs = predict.load_inputs(smoke_config(), [str(path)], user_files["satellite"], TILE_MPP,
                               (0.0, 0.0, 0.0), fov_deg=FOV_DEG)
  # 80x40 upright -> x 1.4 -> 112x56 -> rows 42..69: the red half's last 14 rows, then the rest.
  np.testing.assert_allclose(inputs.pixel_maps[0], [[1.4, 0, 0], [0, 1.4, -42], [0, 0, 1]],
                             rtol=1e-6)
  red = inputs.batch["images"][0, 0, ..., 0]  # (28, 56)
  assert red[:13].mean() > 0.9 and red[15:].mean() < 0.1


def _cli(workdir, files, out, *extra):
  env = {**os.environ, "PYTHONPATH": str(REPO)}
  args = [sys.executable, "-m", "satjax.predict",
          f"--config={REPO / 'configs' / 'synthetic.py'}:smoke", "--config.mesh_shape=(1, 1)",
          f"--workdir={workdir}", f"--images={','.join(files['images'])}",
          f"--satellite={files['satellite']}", f"--meters_per_pixel={TILE_MPP}",
          f"--prior={','.join(map(repr, files['prior'].tolist()))}", f"--fov_deg={FOV_DEG}",
          f"--out={out}", *extra]
  return subprocess.run(args, env=env, cwd=REPO, capture_output=True, text=True, timeout=600)


def test_the_command_line_writes_what_run_writes_and_names_bad_input(trained, user_files, tmp_path):
  cli = _cli(trained, user_files, tmp_path / "cli")
  assert cli.returncode == 0, cli.stderr[-3000:]
  assert "camera 0 at" in cli.stdout
  got = json.loads((tmp_path / "cli" / "poses.json").read_text())
  want = _run(trained, user_files, tmp_path / "lib")
  for g, w in zip(got["cameras"], want["cameras"]):
    np.testing.assert_allclose(g["cam_to_tile"], w["cam_to_tile"], atol=1e-5)
  assert got["correlation"] == pytest.approx(want["correlation"], abs=1e-5)

  bad = _cli(trained, user_files, tmp_path / "bad", "--prior=1,2")
  assert bad.returncode == 1
  assert "predict.py: --prior must be 3 finite numbers" in bad.stderr
  assert "Traceback" not in bad.stderr
