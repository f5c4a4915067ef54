"""satjax.viz: markers and points land on the pixels the frame conventions say, colour maps are
monotone with invalid pixels black, PLY round-trips, the z-buffer keeps the nearer point, curves
merge resumed logs. numpy and cv2 only, except the correlation test, which takes its geometry from
satjax.bev (eager, no compilation to speak of)."""

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from satjax import viz

S, M = 64, 0.5  # satellite side in pixels, metres per pixel
GREY = np.full((S, S, 3), 128, np.uint8)
LUMA = np.array([0.299, 0.587, 0.114])


def colour_mask(img, color):
  return np.all(img == np.asarray(color, np.uint8), axis=-1)


def centroid(mask):
  """(col, row) mean index of a mask's pixels."""
  rows, cols = np.nonzero(mask)
  return np.array([cols.mean(), rows.mean()])


def contains(big, small):
  """Whether small appears pixel for pixel somewhere in big (matchTemplate finds the place)."""
  res = cv2.matchTemplate(big.astype(np.float32), small.astype(np.float32), cv2.TM_SQDIFF)
  i, j = np.unravel_index(np.argmin(res), res.shape)
  return np.array_equal(big[i:i + small.shape[0], j:j + small.shape[1]], small)


# --------------------------------------------------------------------------------------------------
# Localisation


@pytest.mark.parametrize("kind, pose_arg, color", [("true", "true_pose", viz.TRUE_COLOR),
                                                   ("estimate", "est_pose", viz.ESTIMATE_COLOR),
                                                   ("gps", "gps_pose", viz.GPS_COLOR)])
@pytest.mark.parametrize("x, y, yaw", [(3.3, -4.1, 0.6), (-7.05, 5.7, 2.5), (0.0, 0.0, -1.9)])
def test_pose_marker_is_centred_on_its_pixel_and_points_along_its_heading(kind, pose_arg, color, x,
                                                                          y, yaw):
  r = 5.0
  fwd = viz.localization_overlay(GREY, M, **{pose_arg: (x, y, yaw)}, marker_px=r)[:S]
  back = viz.localization_overlay(GREY, M, **{pose_arg: (x, y, yaw + math.pi)}, marker_px=r)[:S]
  u, v = S / 2 + x / M, S / 2 - y / M  # continuous pixel of docs/conventions.md
  # The arrows point opposite ways, so what both images share is the marker's shape.
  shape = colour_mask(fwd, color) & colour_mask(back, color)
  np.testing.assert_allclose(centroid(shape), [u - 0.5, v - 0.5], atol=0.3)
  ahead = (u + 3 * r * math.cos(yaw), v - 3 * r * math.sin(yaw))
  behind = (u - 3 * r * math.cos(yaw), v + 3 * r * math.sin(yaw))
  pixel = lambda img, p: img[int(p[1]), int(p[0])]
  assert np.array_equal(pixel(fwd, ahead), color)
  assert np.array_equal(pixel(fwd, behind), GREY[0, 0])
  assert np.array_equal(pixel(back, behind), color)


def test_overlay_keeps_the_patch_pixel_for_pixel_above_its_legend():
  sat = np.random.default_rng(0).uniform(size=(S, S, 3)).astype(np.float32)
  img = viz.localization_overlay(sat, M)
  assert img.dtype == np.uint8 and img.shape[1] == S and img.shape[0] > S
  np.testing.assert_array_equal(img[:S], np.round(sat * 255).astype(np.uint8))
  # All three poses: three legend rows with each pose's error to the truth.
  full = viz.localization_overlay(sat, M, true_pose=(0, 0, 0), est_pose=(1, 0, 0),
                                  gps_pose=(5, 5, 0.1))
  assert full.shape[0] > img.shape[0]


def test_point_is_painted_at_its_pixel_and_the_highest_point_wins():
  magenta, red, blue = (255, 0, 255), (255, 0, 0), (0, 0, 255)
  points = np.array([[2.3, -1.7, 0.2],  # -> col 32 + 4.6, row 32 + 3.4
                     [-5.1, 3.9, 0.0], [-5.1, 3.9, 2.0],  # (24, 21) from above: z = 2 wins
                     [9.0, 9.0, 5.0],  # outside the band below
                     [np.nan, 0.0, 0.0]])
  colors = np.array([magenta, red, blue, red, red], np.uint8)
  for order in ([0, 1, 2, 3, 4], [4, 3, 2, 1, 0]):
    img = viz.localization_overlay(GREY, M, points[order], colors[order], z_band=(-0.5, 3.0))[:S]
    changed = np.any(img != GREY, axis=-1)
    assert np.array_equal(np.argwhere(changed), [[24, 21], [35, 36]])
    assert np.array_equal(img[35, 36], magenta) and np.array_equal(img[24, 21], blue)
  # point_px = 1 paints the 3 x 3 square around the pixel.
  img = viz.localization_overlay(GREY, M, points[:1], colors[:1], point_px=1)[:S]
  assert np.array_equal(np.argwhere(np.any(img != GREY, axis=-1)),
                        [[r, c] for r in (34, 35, 36) for c in (35, 36, 37)])


def test_points_of_which_none_lands_on_the_patch_leave_it_as_it_is():
  # A prediction may have no trusted point, or all of them off the patch or out of the band
  # (predict's overlay, eval's pictures): the patch is drawn without them.
  plain = viz.localization_overlay(GREY, M)
  for points in (np.zeros((0, 3)), np.array([[500.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 50.0]])):
    img = viz.localization_overlay(GREY, M, points, np.ones_like(points), z_band=(-0.5, 3.0))
    np.testing.assert_array_equal(img, plain)
  figure = viz.localization_figure(GREY, GREY, M, np.zeros((0, 3)), np.zeros((0, 3)))
  assert figure.shape[1] == 2 * S + 4  # both panels of the patch, side by side


def test_localization_figure_holds_the_reconstruction_and_the_poses_panels():
  rng = np.random.default_rng(1)
  points = rng.uniform(-10, 10, (500, 3))
  colors = rng.uniform(size=(500, 3))
  ground = rng.uniform(size=(30, 80, 3))
  poses = dict(true_pose=(1, 2, 0.3), est_pose=(1.5, 2, 0.2), gps_pose=(-6, 4, 0.1))
  fig = viz.localization_figure(ground, GREY, M, points, colors, **poses)
  assert fig.shape[1] == 2 * S + 4
  assert contains(fig, viz.localization_overlay(GREY, M, points, colors)[:S])
  assert contains(fig, viz.localization_overlay(GREY, M, **poses)[:S])


@pytest.mark.parametrize("kwargs, name", [
    (dict(satellite=np.zeros((S, S - 1, 3))), "satellite"),
    (dict(satellite=np.full((S, S, 3), 1.5)), "satellite"),
    (dict(points=np.zeros((10, 2)), colors=np.zeros((10, 2))), "points"),
    (dict(points=np.zeros((10, 3)), colors=np.zeros((9, 3))), "colors"),
    (dict(points=np.zeros((10, 3)), colors=np.full((10, 3), 2.0)), "colors"),
    (dict(points=np.zeros((10, 3))), "colors"),
    (dict(true_pose=(0.0, 1.0)), "true_pose"),
    (dict(est_pose=(0.0, 1.0, np.nan)), "est_pose"),
    (dict(meters_per_pixel=0.0), "meters_per_pixel"),
    (dict(points=np.zeros((10, 3)), colors=np.zeros((10, 3)), z_band=(3.0, -0.5)), "z_band"),
    (dict(points=np.zeros((10, 3)), colors=np.zeros((10, 3)), point_px=-1), "point_px"),
])
def test_overlay_bad_input_names_the_argument(kwargs, name):
  args = dict(satellite=GREY, meters_per_pixel=M) | kwargs
  with pytest.raises(ValueError, match=name):
    viz.localization_overlay(**args)


# --------------------------------------------------------------------------------------------------
# Depth


def test_depth_colours_are_monotone_shared_and_invalid_black():
  ramp = np.linspace(1.0, 50.0, 32)[None]  # (1, 32)
  luma = viz.depth_image(ramp, (1.0, 50.0))[0] @ LUMA
  assert np.all(np.diff(luma) < 0)  # near bright, far dark
  # One range: the same depth has the same colour in two maps; beyond the range it is clipped.
  a = viz.depth_image(np.array([[5.0, 20.0, 100.0]]), (1.0, 50.0))
  b = viz.depth_image(np.array([[20.0, 7.0, 50.0]]), (1.0, 50.0))
  assert np.array_equal(a[0, 1], b[0, 0]) and np.array_equal(a[0, 2], b[0, 2])
  invalid = viz.depth_image(np.array([[0.0, -1.0, np.nan, np.inf, 3.0]]), (1.0, 50.0))[0]
  assert not invalid[:4].any() and invalid[4].sum() > 0
  assert viz.depth_image(ramp).min(axis=-1).max() > 0  # valid pixels are never black


def test_depth_range_pools_the_valid_pixels_of_all_maps():
  gt = np.array([[0.0, 1.0, 4.0], [10.0, 0.0, np.nan]])
  pred = np.array([[2.0, 20.0, -3.0], [5.0, 6.0, 7.0]])
  assert viz.depth_range(gt, pred, percentiles=(0, 100)) == (1.0, 20.0)
  assert viz.depth_range(np.zeros((2, 2))) == (0.0, 1.0)


def test_depth_error_is_lighter_where_smaller_and_marks_invalid_pixels():
  gt = np.full((1, 8), 10.0)
  pred = gt + np.linspace(0.0, 2.0, 8)
  luma = viz.depth_error_image(pred, gt, max_error=2.0)[0] @ LUMA
  assert np.all(np.diff(luma) < 0) and luma[0] > 240  # no error: white
  img = viz.depth_error_image(np.array([[np.nan, 1.0, 1.0]]), np.array([[1.0, 0.0, 2.0]]))[0]
  assert not img[:2].any() and img[2].sum() > 0
  # Relative: the same 1 m error is smaller, so lighter, at 20 m than at 5 m.
  rel = viz.depth_error_image(np.array([[6.0, 21.0]]), np.array([[5.0, 20.0]]), relative=True,
                              max_error=0.25)[0] @ LUMA
  assert rel[1] > rel[0]


def test_depth_panel_stacks_image_truth_prediction_and_error_on_one_range():
  rng = np.random.default_rng(2)
  image = rng.uniform(size=(12, 20, 3))
  gt = rng.uniform(2, 40, (12, 20)) * (rng.uniform(size=(12, 20)) > 0.5)
  pred = rng.uniform(2, 40, (12, 20))
  panel = viz.depth_panel(image, pred, gt)
  rng_ = viz.depth_range(gt, pred)
  for part in (np.round(image * 255), viz.depth_image(gt, rng_), viz.depth_image(pred, rng_),
               viz.depth_error_image(pred, gt)):
    assert contains(panel, part)
  assert panel.shape[0] > 4 * 12 and viz.depth_panel(image, pred).shape[0] < panel.shape[0]
  with pytest.raises(ValueError, match="pred"):
    viz.depth_panel(image, pred[:, :-1], gt)
  with pytest.raises(ValueError, match="gt"):
    viz.depth_error_image(pred, gt[None])


# --------------------------------------------------------------------------------------------------
# The correlation map


def test_correlation_image_marks_the_cells_of_the_search_geometry():
  from satjax import bev
  search = bev.Search(bev_size=8, sat_size=16, meters_per_pixel=0.5, radius_cells=4)
  assert (search.map_size, search.zero) == (9, 4.0)
  true_xy, found_xy = (1.0, -0.5), (-1.5, 1.0)
  # By hand from the search's convention: row = zero - t_y / m, col = zero + t_x / m.
  cells = np.asarray(search.translation_to_cell(np.array([true_xy, found_xy], np.float32)))
  np.testing.assert_array_equal(cells, [[5, 6], [2, 1]])
  d = np.full((9, 9), 1.0)
  d[3, 7] = 0.0  # the best cell is the brightest
  s = 10
  img = viz.correlation_image(d, search, true_xy, found_xy, scale=s, axes=False)
  assert img.shape == (9 * s, 9 * s, 3)
  np.testing.assert_allclose(centroid(colour_mask(img, viz.TRUE_COLOR)),
                             [(6 + 0.5) * s - 0.5, (5 + 0.5) * s - 0.5], atol=0.3)
  np.testing.assert_allclose(centroid(colour_mask(img, viz.ESTIMATE_COLOR)),
                             [(1 + 0.5) * s - 0.5, (2 + 0.5) * s - 0.5], atol=0.3)
  assert np.array_equal(img[3 * s + 1, 7 * s + 1], viz.VIRIDIS[255])
  assert np.array_equal(img[0, 0], viz.VIRIDIS[0])
  assert contains(viz.correlation_image(d, search, true_xy, found_xy, scale=s), img)  # framed
  with pytest.raises(ValueError, match="d must be"):
    viz.correlation_image(d[None], search)
  with pytest.raises(ValueError, match="true_xy"):
    viz.correlation_image(d, search, true_xy=(1.0, 2.0, 3.0))


# --------------------------------------------------------------------------------------------------
# Point clouds


def test_ply_round_trips_exactly_with_the_header_viewers_expect(tmp_path):
  rng = np.random.default_rng(3)
  points = rng.normal(size=(4, 5, 3)).astype(np.float32) * 30
  colors = rng.uniform(size=(4, 5, 3))
  normals = rng.normal(size=(4, 5, 3)).astype(np.float32)
  path = viz.write_ply(tmp_path / "sub" / "cloud.ply", points, colors, normals)
  header = ("ply\nformat binary_little_endian 1.0\ncomment written by satjax.viz\n"
            "element vertex 20\nproperty float x\nproperty float y\nproperty float z\n"
            "property float nx\nproperty float ny\nproperty float nz\nproperty uchar red\n"
            "property uchar green\nproperty uchar blue\nend_header\n").encode()
  data = path.read_bytes()
  assert data.startswith(header) and len(data) == len(header) + 20 * (6 * 4 + 3)
  p, c, n = viz.read_ply(path)
  assert p.dtype == np.float32 and c.dtype == np.uint8
  np.testing.assert_array_equal(p, points.reshape(-1, 3))
  np.testing.assert_array_equal(c, np.round(colors.reshape(-1, 3) * 255))
  np.testing.assert_array_equal(n, normals.reshape(-1, 3))
  # Bare points; uint8 colours go through unchanged.
  bare = viz.write_ply(tmp_path / "bare.ply", points)
  assert b"red" not in bare.read_bytes()[:300]
  p, c, n = viz.read_ply(bare)
  np.testing.assert_array_equal(p, points.reshape(-1, 3))
  assert c is None and n is None
  u8 = rng.integers(0, 256, (20, 3), dtype=np.uint8)
  np.testing.assert_array_equal(viz.read_ply(viz.write_ply(tmp_path / "u8.ply", points.reshape(
      -1, 3), u8))[1], u8)


def test_ply_bad_input_names_the_argument(tmp_path):
  p = np.zeros((5, 3))
  with pytest.raises(ValueError, match="points"):
    viz.write_ply(tmp_path / "a.ply", np.zeros((5, 4)))
  with pytest.raises(ValueError, match="points.*not finite"):
    viz.write_ply(tmp_path / "a.ply", np.array([[0.0, np.nan, 1.0]]))
  with pytest.raises(ValueError, match="colors"):
    viz.write_ply(tmp_path / "a.ply", p, np.zeros((4, 3)))
  with pytest.raises(ValueError, match="normals"):
    viz.write_ply(tmp_path / "a.ply", p, normals=np.zeros((5, 2)))
  ascii_ply = tmp_path / "ascii.ply"
  ascii_ply.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                       "property float y\nproperty float z\nend_header\n0 0 0\n")
  with pytest.raises(ValueError, match="binary_little_endian"):
    viz.read_ply(ascii_ply)


def test_render_keeps_the_nearer_point_whatever_the_order():
  red, blue, green, grey = (255, 0, 0), (0, 0, 255), (0, 255, 0), (90, 90, 90)
  # Top down (+x right, +y up): the higher of two points over one spot is the nearer.
  points = np.array([[0, 0, 0], [0, 0, 1], [1, 1, 0], [-1, -1, 0]], np.float64)
  colors = np.array([red, blue, green, grey], np.uint8)
  kw = dict(size=(40, 40), elevation_deg=90.0, azimuth_deg=-90.0, radius=0)
  img = viz.render_points(points, colors, **kw)
  assert np.array_equal(img, viz.render_points(points[::-1], colors[::-1], **kw))
  assert np.sum(np.any(img != 255, axis=-1)) == 3 and not colour_mask(img, red).any()
  (bc, br), (gc, gr) = centroid(colour_mask(img, blue)), centroid(colour_mask(img, green))
  assert gc > bc and gr < br  # (1, 1) is right of and above the origin
  # From the side (eye at -y): of two points along the line of sight the one at y = 0 wins, and
  # z = 1 is drawn above z = 0.
  side = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]], np.float64)
  colors = np.array([red, blue, green, grey], np.uint8)
  kw = dict(size=(40, 40), elevation_deg=0.0, azimuth_deg=-90.0, radius=1)
  img = viz.render_points(side, colors, **kw)
  assert np.array_equal(img, viz.render_points(side[::-1], colors[::-1], **kw))
  assert not colour_mask(img, blue).any() and colour_mask(img, red).sum() == 9
  assert centroid(colour_mask(img, green))[1] < centroid(colour_mask(img, red))[1]
  # The same scene in camera axes (x right, y down, z forward = +y above): the same picture.
  cam = side[:, [0, 2, 1]] * [1, -1, 1]
  np.testing.assert_array_equal(viz.render_points(cam, colors, up=(0, -1, 0), **kw), img)


def test_render_colours_by_height_and_skips_non_finite_points():
  points = np.array([[0, 0, 0], [1, 0, 5], [np.nan, 0, 0]], np.float64)
  img = viz.render_points(points, size=(30, 30), elevation_deg=0.0, azimuth_deg=-90.0, radius=0)
  assert colour_mask(img, viz.VIRIDIS[0]).sum() == 1  # z = 0, the lowest
  assert colour_mask(img, viz.VIRIDIS[255]).sum() == 1  # z = 5, the highest
  with pytest.raises(ValueError, match="up"):
    viz.render_points(points, up=(0, 0, 0))


# --------------------------------------------------------------------------------------------------
# Training curves


def write_jsonl(path, rows):
  path.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in rows) + "\n")
  return path


def test_read_metrics_keeps_the_last_value_of_a_step_and_merges_keys(tmp_path):
  path = write_jsonl(tmp_path / "metrics.jsonl", [
      {"step": 0, "loss": 4.0, "lr/sat": 0.0, "stage": "one"},
      {"step": 10, "loss": 3.0, "lr/sat": 1e-4},
      {"step": 20, "loss": 2.0},
      '{"step": 10, "loss": NaN, "scale": 0.5}',  # a resumed run from step 10
      {"step": 20, "loss": 1.5, "scale": None},
      {"step": 20, "eval/abs_rel": 0.3},  # another key at the same step
      "",
  ])
  m = viz.read_metrics(path)
  assert list(m) == ["loss", "lr/sat", "scale", "eval/abs_rel"]  # "stage" is no number
  np.testing.assert_array_equal(m["loss"][0], [0, 10, 20])
  np.testing.assert_array_equal(m["loss"][1], [4.0, np.nan, 1.5])
  np.testing.assert_array_equal(m["lr/sat"][1], [0.0, 1e-4])
  np.testing.assert_array_equal(m["scale"][1], [0.5, np.nan])
  np.testing.assert_array_equal(m["eval/abs_rel"][0], [20])
  bad = write_jsonl(tmp_path / "bad.jsonl", [{"step": 0, "loss": 1.0}, '{"step": 1, "lo'])
  with pytest.raises(ValueError, match="bad.jsonl:2"):
    viz.read_metrics(bad)
  # A last line without its newline is being written (or was cut short by a kill): left out.
  bad.write_text(bad.read_text().rstrip("\n"))
  np.testing.assert_array_equal(viz.read_metrics(bad)["loss"][0], [0])
  with pytest.raises(ValueError, match="step"):
    viz.read_metrics(write_jsonl(tmp_path / "nostep.jsonl", [{"loss": 1.0}]))


def curve_pixels(img):
  return np.linalg.norm(img.astype(float) - viz.CURVE_COLOR, axis=-1) < 40


def test_plot_curves_log_axis_gaps_and_file(tmp_path):
  rows = [{"step": 10 * k, "loss": 10.0 ** k, "points": [1, 2, np.nan, 4, 5][k],
           "lr/sat": float(k)} for k in range(5)]
  path = write_jsonl(tmp_path / "metrics.jsonl", rows + [{"step": 20, "empty": None},
                                                          {"step": 30, "nan": math.nan}])
  out = tmp_path / "curves" / "curves.png"
  img = viz.plot_curves(path, out, keys=["loss"])
  np.testing.assert_array_equal(cv2.imread(str(out))[..., ::-1], img)
  # Powers of ten on a log axis fall on a straight line.
  rows_, cols = np.nonzero(curve_pixels(img))
  fit = np.polyfit(cols, rows_, 1)
  assert fit[0] < 0 and np.abs(np.polyval(fit, cols) - rows_).max() < 1.5
  # A NaN breaks the line: nothing drawn between the steps either side of it.
  img = viz.plot_curves(path, out, keys=["points"])
  cols = np.nonzero(curve_pixels(img))[1]
  u0, u4 = cols.min(), cols.max()
  u1, u3 = u0 + (u4 - u0) / 4, u0 + 3 * (u4 - u0) / 4
  assert not np.any((cols > u1 + 2) & (cols < u3 - 2))
  assert np.any(cols < u1) and np.any(cols > u3)
  # Every numeric key by default, all-NaN panels included; unknown keys named.
  assert viz.plot_curves(path, out).shape[0] == 2 * img.shape[0]  # loss points lr/sat nan
  with pytest.raises(ValueError, match="'nope'"):
    viz.plot_curves(path, out, keys=["loss", "nope"])


# --------------------------------------------------------------------------------------------------


def test_save_png_writes_rgb_and_rejects_bad_images(tmp_path):
  img = np.zeros((2, 3, 3), np.float32)
  img[..., 0] = 1.0
  img[1, 2] = (0.2, 0.4, 0.6)
  path = viz.save_png(tmp_path / "a" / "img.png", img)
  back = cv2.imread(str(path))  # BGR
  assert np.array_equal(back[0, 0], [0, 0, 255]) and np.array_equal(back[1, 2], [153, 102, 51])
  with pytest.raises(ValueError, match="image"):
    viz.save_png(tmp_path / "b.png", img * 2)
  with pytest.raises(ValueError, match="image"):
    viz.save_png(tmp_path / "b.png", np.zeros((2, 3, 4), np.uint8))
  with pytest.raises(ValueError, match=".png"):
    viz.save_png(tmp_path / "b.jpg", img)


def test_viz_imports_no_jax():
  # Its pictures are drawn from numpy arrays: a plotting script need not start jax.
  out = subprocess.run([sys.executable, "-c", "import sys, satjax.viz; print('jax' in sys.modules)"],
                       capture_output=True, text=True, timeout=120)
  assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr[-2000:]
