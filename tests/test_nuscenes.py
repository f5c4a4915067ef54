"""nuScenes + satellite loader against the fixture's expected.json, read through the devkit.

Scenes, samples, channels and values all come from the fixture folder ($SATJAX_DATASET_FIXTURES/
nuscenes_mini), so the same tests run on another root of the same layout. Tolerances are the fixture's
`tolerances.recommended` unless a comment says why another one applies.
"""

import json
import math
import os
import re

import cv2
import numpy as np
import pytest

pytest.importorskip("nuscenes")
os.environ.setdefault("MPLBACKEND", "Agg")   # the devkit imports pyplot; no display here

from conftest import dataset_roots  # noqa: E402
from nuscenes.eval.common.utils import quaternion_yaw as devkit_quaternion_yaw  # noqa: E402
from nuscenes.nuscenes import NuScenesExplorer  # noqa: E402
from nuscenes.scripts.export_poses import derive_latlon  # noqa: E402
from nuscenes.utils.data_classes import LidarPointCloud  # noqa: E402
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box  # noqa: E402
from nuscenes.utils.splits import create_splits_scenes  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

from satjax.data import BadSampleError  # noqa: E402
from satjax.data import nuscenes as nus  # noqa: E402

CAMERA_KEYS = [c for c in nus.CAMERAS]


def _cases(name, exp):
  """[(value, id)] of one per-case argument, read from a folder's expected.json."""
  if name == "scene_name":
    return [(n, n) for n in sorted(exp["scenes"])]
  if name == "sample_token":
    return [(t, t[:8]) for t in sorted(exp["samples"])]
  if name == "sample_cam":
    return [((t, c), f"{t[:8]}-{c}") for t, s in sorted(exp["samples"].items()) for c in CAMERA_KEYS
            if c in s]
  return [((n, k[:-len("_chain")]), f"{n}-{k[:-len('_chain')]}") for n, s in sorted(exp["scenes"].items())
          for k in sorted(s) if k.endswith("_chain")]


def pytest_generate_tests(metafunc):
  # Every test runs on each dataset folder (conftest.dataset_roots); the per-scene, per-sample and
  # per-camera ones take their cases from that folder's own expected.json.
  if "root" not in metafunc.fixturenames:
    return
  names = [n for n in ("scene_name", "sample_token", "sample_cam", "scene_chain")
           if n in metafunc.fixturenames]
  assert len(names) <= 1, f"{metafunc.function.__name__} takes several per-case arguments {names}"
  values, ids = [], []
  for folder in dataset_roots():
    root = folder / "nuscenes_mini"
    if not names:
      values.append((root,))
      ids.append(folder.name)
      continue
    exp = json.loads((root / "expected.json").read_text())
    for value, case_id in _cases(names[0], exp):
      values.append((root, value))
      ids.append(f"{folder.name}-{case_id}")
  metafunc.parametrize(["root", *names], values, ids=ids, scope="module")


@pytest.fixture(scope="module")
def expected(root):
  return json.loads((root / "expected.json").read_text())


@pytest.fixture(scope="module")
def tol(expected):
  return expected["tolerances"]["recommended"]


@pytest.fixture(scope="module")
def version(expected):
  return expected["version"]


@pytest.fixture(scope="module")
def nusc(root, version):
  return nus.open_nuscenes(root, version)


@pytest.fixture(scope="module")
def cameras(expected):
  """The camera channels the fixture has expectations for, CAM_FRONT first when present."""
  s = next(iter(expected["samples"].values()))
  return tuple(c for c in CAMERA_KEYS if c in s)


@pytest.fixture(scope="module")
def source(root, version, nusc, cameras):
  # The tile as stored, world origin at its centre: pixels compare with expected.json.
  return nus.NuScenesSource(root, version, cameras=cameras, nusc=nusc)


def _close(actual, want, atol, what=""):
  np.testing.assert_allclose(np.asarray(actual, np.float64), np.asarray(want, np.float64), rtol=0,
                             atol=atol, err_msg=what)


def _index_of(source, token):
  return next(i for i, (_, toks) in enumerate(source.samples) if toks[0] == token)


def _quat_close(q, want, atol):
  q, want = np.asarray(q, np.float64), np.asarray(want, np.float64)
  assert min(np.abs(q - want).max(), np.abs(q + want).max()) <= atol, (q, want)


# --- tables, scenes, sensor chains ---

def test_table_sizes(nusc, expected):
  for table, n in expected["tables"].items():
    assert len(getattr(nusc, table)) == n, table


def test_scene(nusc, expected, scene_name, tol):
  exp = expected["scenes"][scene_name]
  scene = nusc.get("scene", exp["token"])
  log = nusc.get("log", scene["log_token"])
  assert scene["name"] == scene_name
  assert scene["log_token"] == exp["log_token"] and log["logfile"] == exp["logfile"]
  assert nus.scene_location(nusc, scene["token"]) == exp["location"]
  map_tokens = [m["token"] for m in nusc.map if scene["log_token"] in m["log_tokens"]]
  assert map_tokens == [exp["map_token"]]
  _close(nus.map_origin_latlon(exp["location"]), exp["map_origin_latlon"], tol["latlon_deg"])
  assert scene_name in create_splits_scenes()[exp["devkit_split"]]
  assert scene["nbr_samples"] == exp["nbr_samples"]
  assert nus.scene_sample_tokens(nusc, scene["token"]) == exp["sample_tokens"]


def test_sensor_chain(nusc, expected, scene_chain, tol):
  scene_name, channel = scene_chain
  exp = expected["scenes"][scene_name][f"{channel}_chain"]
  first = nusc.get("sample", expected["scenes"][scene_name]["sample_tokens"][0])
  sd = nusc.get("sample_data", first["data"][channel])
  while sd["prev"]:
    sd = nusc.get("sample_data", sd["prev"])
  chain = [sd]
  while chain[-1]["next"]:
    chain.append(nusc.get("sample_data", chain[-1]["next"]))
  assert [c["token"] for c in chain] == [e["token"] for e in exp]
  for rec, e in zip(chain, exp):
    assert (rec["timestamp"], rec["is_key_frame"], rec["sample_token"], rec["filename"]) == (
        e["timestamp"], e["is_key_frame"], e["sample_token"], e["filename"])
    _close(nus.sensor_to_global(nusc, rec["token"]), e["sensor_to_world_4x4"], tol["matrix_entries"],
           rec["token"])
    if "num_points" in e:
      assert nus.lidar_points(nusc, rec["token"]).shape[0] == e["num_points"]


# --- ego pose and lat/lon ---

def test_sample_ego_pose(nusc, expected, sample_token, tol):
  exp = expected["samples"][sample_token]
  sample = nusc.get("sample", sample_token)
  scene = nusc.get("scene", sample["scene_token"])
  assert scene["name"] == exp["scene_name"]
  assert nus.scene_sample_tokens(nusc, scene["token"]).index(sample_token) == exp["index_in_scene"]
  assert (sample["timestamp"], sample["prev"], sample["next"]) == (
      exp["timestamp"], exp["prev"], exp["next"])
  location = nus.scene_location(nusc, scene["token"])
  assert location == exp["location"]

  e = exp["ego_pose"]
  ego = nus.sample_ego_pose(nusc, sample_token)
  assert ego["timestamp"] == e["timestamp"] == sample["timestamp"]
  assert sample["data"]["LIDAR_TOP"] == e["sample_data_token"]
  _close(ego["translation"], e["translation"], tol["pose_translation_m"])
  _close(ego["rotation"], e["rotation_wxyz"], tol["matrix_entries"])
  # The expected yaws are printed to 1e-6 deg, the recommended angle tolerance; allow that rounding.
  yaw_tol = tol["angle_deg"] + 5e-7
  _close(math.degrees(nus.quaternion_yaw(ego["rotation"])), e["yaw_deg"], yaw_tol)
  _close(math.degrees(devkit_quaternion_yaw(Quaternion(ego["rotation"]))), e["yaw_deg"], yaw_tol)
  _close(math.degrees(Quaternion(ego["rotation"]).yaw_pitch_roll[0]), e["yaw_deg_pyquaternion_ypr"],
         yaw_tol)

  x, y = ego["translation"][:2]
  lat, lon = nus.global_to_latlon(location, x, y)
  # lat/lon are printed to 1e-10 deg; the recommended 1e-9 covers it.
  _close([lat, lon], [e["lat_deg"], e["lon_deg"]], tol["latlon_deg"])
  dk = derive_latlon(location, [ego])[0]
  _close([lat, lon], [dk["latitude"], dk["longitude"]], 1e-12, "vs devkit derive_latlon")
  lat2, lon2 = nus.global_to_latlon(location, x, y, earth_radius_m=6371000.0)
  _close([lat2, lon2], [e["lat_deg_R6371000"], e["lon_deg_R6371000"]], tol["latlon_deg"])
  # The shift between the two Earth radii, in metres (printed to 1e-4 m).
  dn = math.radians(lat2 - lat) * nus.EARTH_RADIUS_M
  de = math.radians(lon2 - lon) * nus.EARTH_RADIUS_M * math.cos(math.radians(lat))
  _close(math.hypot(dn, de), e["shift_R6371000_vs_R6378137_m"], 1e-3)
  # The inverse returns the global position.
  _close(nus.latlon_to_global(location, lat, lon), [x, y], 1e-6)


# --- lidar ---

def test_lidar(nusc, expected, sample_token, tol):
  e = expected["samples"][sample_token]["LIDAR_TOP"]
  sample = nusc.get("sample", sample_token)
  sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
  assert (sd["token"], sd["filename"], sd["timestamp"]) == (
      e["sample_data_token"], e["filename"], e["timestamp"])
  assert nus.lidar_points(nusc, sd["token"]).shape == (e["num_points"], 4)
  _close(nus.sensor_to_ego(nusc, sd["token"]), e["lidar_to_ego_4x4"], tol["matrix_entries"])
  _close(nus.sensor_to_global(nusc, sd["token"]), e["lidar_to_world_4x4"], tol["matrix_entries"])
  ms = e.get("multisweep_nsweeps5")
  if ms:
    assert nus.lidar_points(nusc, sd["token"], nsweeps=5).shape[0] == ms["num_points"]
    _, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=5)
    # time lags are printed to 1e-6 s; the timestamps are integer microseconds.
    _close(np.unique(times.round(6)), sorted(ms["time_lags_s"]), 1.5e-6)


# --- cameras: poses, intrinsics, projection ---

def _cam(nusc, expected, token, channel):
  e = expected["samples"][token][channel]
  sd = nusc.get("sample", token)["data"][channel]
  return e, sd


def test_camera_pose(nusc, root, expected, sample_cam, tol):
  token, channel = sample_cam
  e, sd = _cam(nusc, expected, token, channel)
  rec = nusc.get("sample_data", sd)
  assert (sd, rec["filename"], rec["timestamp"], rec["width"], rec["height"]) == (
      e["sample_data_token"], e["filename"], e["timestamp"], e["width"], e["height"])
  image = nus.read_image(root / rec["filename"])
  assert [image.shape[1], image.shape[0]] == e["decoded_size_wh"]
  _close(nus.camera_intrinsics(nusc, sd), e["intrinsic"], tol["matrix_entries"])
  _, _, K_devkit = nusc.get_sample_data(sd)
  _close(nus.camera_intrinsics(nusc, sd), K_devkit, 0)
  ep = nusc.get("ego_pose", rec["ego_pose_token"])
  assert ep["timestamp"] == e["ego_pose"]["timestamp"] == rec["timestamp"]
  _close(ep["translation"], e["ego_pose"]["translation"], tol["pose_translation_m"])
  _close(ep["rotation"], e["ego_pose"]["rotation_wxyz"], tol["matrix_entries"])
  _close(math.degrees(nus.quaternion_yaw(ep["rotation"])), e["ego_pose"]["yaw_deg"],
         tol["angle_deg"] + 5e-7)
  _close(nus.sensor_to_ego(nusc, sd), e["cam_to_ego_4x4"], tol["matrix_entries"])
  T = nus.sensor_to_global(nusc, sd)
  _close(T, e["cam_to_world_4x4"], tol["matrix_entries"])
  if "cam_to_first_cam_front_4x4" in e:
    first = nusc.get("sample", expected["scenes"][expected["samples"][token]["scene_name"]]
                     ["sample_tokens"][0])["data"][channel]
    _close(np.linalg.inv(nus.sensor_to_global(nusc, first)) @ T, e["cam_to_first_cam_front_4x4"],
           tol["matrix_entries"])
  if "painted" in e:
    # The ground plane's horizon (global z = 0 at infinity) through K and the camera rotation: the
    # generator painted the sky above exactly this line, so this checks the camera axes convention.
    K = nus.camera_intrinsics(nusc, sd)
    line = np.linalg.inv(K).T @ (T[:3, :3].T @ np.array([0.0, 0.0, 1.0]))
    v_at = lambda u: -(line[0] * u + line[2]) / line[1]
    _close([v_at(0), v_at(rec["width"])],
           [e["painted"]["horizon_v_at_u0"], e["painted"]["horizon_v_at_u1600"]], 1e-6)
    # Where the painted sky shows it is above that line, where the painted ground shows below it
    # (either may be hidden by objects). A pixel shows a colour when its 5 x 5 neighbourhood has
    # it (+-3 levels): JPEG ringing at object edges can mimic a flat colour on a pixel or two.
    horizon = v_at(np.arange(image.shape[1]))[None, :]
    rows = np.arange(image.shape[0])[:, None]
    shows = lambda rgb: cv2.erode(np.all(np.abs(image.astype(int) - rgb) <= 3, axis=-1).astype(np.uint8),
                                  np.ones((5, 5), np.uint8)) > 0
    sky, ground = shows(e["painted"]["sky_rgb"]), shows(e["painted"]["ground_rgb"])
    assert sky.any() or ground.any()
    assert not np.any(sky & (rows > horizon + 20)) and not np.any(ground & (rows < horizon - 20))


def test_lidar_projection(nusc, root, expected, sample_cam, tol):
  token, channel = sample_cam
  e, sd = _cam(nusc, expected, token, channel)
  exp = e["lidar_projection"]
  rec = nusc.get("sample_data", sd)
  lidar_sd = nusc.get("sample", token)["data"]["LIDAR_TOP"]
  points = nus.lidar_points(nusc, lidar_sd)
  K = nus.camera_intrinsics(nusc, sd)
  T = nus.lidar_to_camera(nusc, lidar_sd, sd)
  uv, depth, index = nus.project_points(points, T, K, rec["width"], rec["height"], exp["min_dist"])
  assert len(index) == exp["num_points"]
  assert int(index.sum()) == exp["indices_sum"]
  _close([depth.min(), depth.max(), depth.mean()],
         [exp["depth_min"], exp["depth_max"], exp["depth_mean"]], tol["projected_depth_m"])
  # u_mean/v_mean are the devkit's float32 values; the mean of per-point differences is bounded by
  # the named-point tolerance.
  _close(uv.mean(0), [exp["u_mean"], exp["v_mean"]], tol["projected_uv_px_named_points"])

  # No point sits on an edge of the filter, so float32 and float64 chains keep the same points.
  xyz = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
  front = xyz[:, 2] > 0
  u_all, v_all = (xyz[front] @ K.T)[:, 0] / xyz[front, 2], (xyz[front] @ K.T)[:, 1] / xyz[front, 2]
  near_edge = ((np.abs(xyz[front, 2] - exp["min_dist"]) < 0.01)
               | (np.minimum(np.abs(u_all - 1), np.abs(u_all - rec["width"] + 1)) < 0.3)
               | (np.minimum(np.abs(v_all - 1), np.abs(v_all - rec["height"] + 1)) < 0.3))
  assert int(near_edge.sum()) == exp["points_within_0p3px_or_1cm_of_filter_edges"]

  # The devkit's own projection of the same pair: same points, same pixels within |du| * depth.
  pts, coloring, _ = NuScenesExplorer(nusc).map_pointcloud_to_image(lidar_sd, sd, min_dist=1.0)
  assert pts.shape[1] == len(index)
  np.testing.assert_array_less(np.abs(pts[:2].T - uv).max(1) * depth,
                               tol["projected_uv_px_times_depth_all_points"])
  _close(coloring, depth, tol["projected_depth_m"])

  # The rasterised depth map holds every kept point (or a nearer one on the same pixel), in the
  # pixel (floor v, floor u) of its continuous coordinates (OpenCV's + 0.5).
  cont = uv + 0.5
  dmap = nus.depth_image(cont, depth, rec["height"], rec["width"])
  got = dmap[np.floor(cont[:, 1]).astype(int), np.floor(cont[:, 0]).astype(int)]
  assert np.all((got > 0) & (got <= depth.astype(np.float32)))
  assert int((dmap > 0).sum()) == len(np.unique(np.floor(cont).astype(int), axis=0))

  raw = np.fromfile(root / nusc.get("sample_data", lidar_sd)["filename"], np.float32).reshape(-1, 5)
  image = nus.read_image(root / rec["filename"])
  lidar_to_world = nus.sensor_to_global(nusc, lidar_sd)
  kept = {int(i): k for k, i in enumerate(index)}
  for name, p in e.get("named_points", {}).items():
    assert p["index"] in kept, name
    k = kept[p["index"]]
    _close(points[p["index"], :3], p["xyz_lidar"], 1e-6, name)   # printed to 1e-6
    assert points[p["index"], 3] == p["intensity"] and raw[p["index"], 4] == p["ring"]
    _close(lidar_to_world[:3, :3] @ points[p["index"], :3] + lidar_to_world[:3, 3], p["xyz_world"],
           1e-5, name)   # float32 point, printed to 1e-6 m
    _close(uv[k], [p["u"], p["v"]], tol["projected_uv_px_named_points"], name)
    _close(depth[k], p["depth_m"], tol["projected_depth_m"], name)
    _close(uv[k], [p["float64"]["u"], p["float64"]["v"]], tol["projected_uv_px_vs_float64_reference"],
           name)
    _close(depth[k], p["float64"]["depth_m"], 1e-6, name)   # printed to 1e-6 m
    # JPEG decoders differ by a few levels (PIL made the expected value, OpenCV decodes here).
    rgb = image[int(round(uv[k, 1])), int(round(uv[k, 0]))]
    _close(rgb, p["jpeg_rgb_at_round_uv"], 3, name)
  for name, p in e.get("rejected_points", {}).items():
    assert p["index"] not in kept, name
    q = xyz[p["index"]]
    _close(points[p["index"], :3], p["xyz_lidar"], 1e-6, name)
    _close(q[2], p["depth_m"], tol["projected_depth_m"], name)
    pix = (K @ q)[:2] / q[2]
    # The devkit's float32 chain moves a point by ~1e-4 m, which bounds its (u, v) * depth, not its
    # (u, v): those grow without bound as the depth nears 0 (just behind the camera).
    _close((K @ q)[:2], np.array([p["u"], p["v"]]) * p["depth_m"],
           tol["projected_uv_px_times_depth_all_points"], name)
    inside = 1 < pix[0] < rec["width"] - 1 and 1 < pix[1] < rec["height"] - 1
    assert (q[2] > exp["min_dist"]) and not inside or q[2] <= exp["min_dist"], name
    if "behind" in p["reason"]:
      assert q[2] <= 0, name
    elif "min_dist" in p["reason"]:
      assert 0 < q[2] <= exp["min_dist"], name


def test_visible_boxes(nusc, expected, sample_cam, tol):
  token, channel = sample_cam
  e, sd = _cam(nusc, expected, token, channel)
  _, boxes, _ = nusc.get_sample_data(sd, box_vis_level=BoxVisibility.ANY)
  assert [b.token for b in boxes] == [v["annotation_token"] for v in e["visible_boxes"]]
  for b, v in zip(boxes, e["visible_boxes"]):
    assert b.name == v["category"]
    _close(b.center, v["center_cam"], 1e-5)        # printed to 1e-5 m
    _close(b.wlh, v["wlh"], 1e-9)
    _quat_close(b.orientation.elements, v["orientation_wxyz_cam"], 1e-7)   # printed to 1e-8


def test_annotations(nusc, expected, sample_token):
  exp = expected["samples"][sample_token]["annotations"]
  sample = nusc.get("sample", sample_token)
  assert sorted(sample["anns"]) == sorted(a["token"] for a in exp)
  lidar_sd = sample["data"]["LIDAR_TOP"]
  T = nus.sensor_to_global(nusc, lidar_sd)
  xyz = nus.lidar_points(nusc, lidar_sd)[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
  for a in exp:
    ann = nusc.get("sample_annotation", a["token"])
    assert ann["category_name"] == a["category"]
    assert ann["num_lidar_pts"] == a["num_lidar_pts"]
    assert int(points_in_box(nusc.get_box(a["token"]), xyz.T).sum()) == a["num_lidar_pts"]


# --- satellite tiles ---

def _blocks(tile_rgb, yellow):
  """Continuous (u, v) centroid of the README's marker pixels: pure red (ego) or yellow (20 m ahead)."""
  r, g, b = np.moveaxis(tile_rgb.astype(int), -1, 0)
  mask = (r >= 240) & (b <= 20) & ((g >= 200) if yellow else (g <= 20))
  rows, cols = np.nonzero(mask)
  assert len(rows), "no " + ("yellow" if yellow else "red") + " marker pixel"
  return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


def test_satellite_tile(nusc, root, expected, sample_token, tol):
  exp = expected["samples"][sample_token]
  s = exp["satellite"]
  image, tile = nus.read_tile(root / "satmap", exp["scene_name"], sample_token)
  png, side = nus.tile_paths(root / "satmap", exp["scene_name"], sample_token)
  assert png == root / s["image"] and side == root / s["sidecar"] and tile.image == str(png)
  _close([tile.centre_lat_deg, tile.centre_lon_deg], [s["centre_lat_deg"], s["centre_lon_deg"]], 0)
  location = exp["location"]
  centre_xy = nus.latlon_to_global(location, tile.centre_lat_deg, tile.centre_lon_deg)
  _close(centre_xy, s["centre_global_xy"], 1e-4)   # printed to 1e-4 m
  ego = nus.sample_ego_pose(nusc, sample_token)
  ego_xy = np.asarray(ego["translation"][:2])
  _close(np.asarray(centre_xy) - ego_xy, s["centre_offset_from_ego_m"], 0.005 + 1e-6)  # 1e-2 print

  lat, lon = nus.global_to_latlon(location, *ego_xy)
  px = tol["satellite_px"]
  ego_uv = np.array(tile.latlon_to_pixel(lat, lon))
  _close(ego_uv, s["ego_pixel_uv"], px)
  _close(tile.metres_to_pixel(*(ego_xy - centre_xy)), s["ego_pixel_uv_flat_xy"], px)
  _close(tile.latlon_to_pixel(*nus.global_to_latlon(location, *ego_xy, earth_radius_m=6371000.0)),
         s["ego_pixel_uv_if_R6371000"], px)
  cam_xy = nus.sensor_to_global(nusc, nusc.get("sample", sample_token)["data"]["CAM_FRONT"])[:2, 3]
  _close(tile.latlon_to_pixel(*nus.global_to_latlon(location, *cam_xy)), s["cam_front_pixel_uv"], px)
  yaw = nus.quaternion_yaw(ego["rotation"])
  ahead = ego_xy + 20.0 * np.array([math.cos(yaw), math.sin(yaw)])
  head_uv = np.array(tile.latlon_to_pixel(*nus.global_to_latlon(location, *ahead)))
  _close(head_uv, s["heading_marker_20m_pixel_uv"], px)

  red, yellow = _blocks(image, yellow=False), _blocks(image, yellow=True)
  _close(red, s["red_pixels_centroid_uv"], 1e-9)
  _close(red, s["ego_marker_block_centre"], 1e-9)
  _close(yellow, s["heading_marker_20m_block_centre"], 1e-9)
  assert np.linalg.norm(red - ego_uv) <= tol["marker_block_centre_vs_exact_px"]
  assert np.linalg.norm(yellow - head_uv) <= tol["marker_block_centre_vs_exact_px"]


# --- the source: the sample dict ---

def test_source_sample_dict(source, nusc, root, expected, sample_token, tol, cameras):
  exp = expected["samples"][sample_token]
  d = source[_index_of(source, sample_token)]
  N = len(cameras)
  H, W = exp[cameras[0]]["height"], exp[cameras[0]]["width"]
  assert d["images"].shape == (N, H, W, 3) and d["images"].dtype == np.float32
  assert 0.0 <= d["images"].min() and d["images"].max() <= 1.0
  assert d["depth"].shape == (N, H, W) and d["depth"].dtype == np.float32
  assert d["intrinsics"].shape == (N, 3, 3) and d["cam_to_world"].shape == (N, 4, 4)
  S = d["satellite"].shape[0]
  assert d["satellite"].shape == (S, S, 3) and d["satellite"].dtype == np.float32
  tile_rgb, tile = nus.read_tile(root / "satmap", exp["scene_name"], sample_token)
  _close(d["satellite"], tile_rgb / 255.0, 1e-7)
  assert d["meters_per_pixel"] == tile.metres_per_pixel
  assert d["sample_token"] == sample_token and d["scene_name"] == exp["scene_name"]
  assert d["cameras"] == cameras and d["location"] == exp["location"]

  # The world frame is the satellite frame: the ego and CAM_FRONT land on their expected tile pixels.
  mpp = float(d["meters_per_pixel"])
  to_px = lambda xy: np.array([S / 2 + xy[0] / mpp, S / 2 - xy[1] / mpp])
  _close(to_px(d["ego_pose"][:2]), exp["satellite"]["ego_pixel_uv"], tol["satellite_px"])
  _close(d["ego_pose"][2], math.radians(exp["ego_pose"]["yaw_deg"]), 1e-6)
  # gps_true and lat_lon are the query camera, view 0: its position and the heading of its optical
  # axis; lat/lon through the tile's own formula lands on the camera's pixel.
  query = np.asarray(exp[cameras[0]]["cam_to_world_4x4"])
  _close(d["gps_true"][:2], d["cam_to_world"][0][:2, 3], 1e-5)
  _close(d["gps_true"][2], math.atan2(query[1, 2], query[0, 2]), 1e-6)
  _close(tile.latlon_to_pixel(*d["lat_lon"]), to_px(d["gps_true"][:2]), tol["satellite_px"])
  if cameras[0] == "CAM_FRONT":
    _close(to_px(d["gps_true"][:2]), exp["satellite"]["cam_front_pixel_uv"], tol["satellite_px"])
  offset = np.array([*d["world_origin_global"], 0.0])
  for i, cam in enumerate(cameras):
    e = exp[cam]
    # float32 in the world frame (|t| < 200 m): ~1e-5 m resolution.
    _close(d["cam_to_world"][i][:3, :3], np.asarray(e["cam_to_world_4x4"])[:3, :3], 1e-6)
    _close(d["cam_to_world"][i][:3, 3] + offset, np.asarray(e["cam_to_world_4x4"])[:3, 3], 5e-5)
    # The devkit's OpenCV K with the pixel centres moved to j + 1/2.
    K = np.asarray(e["intrinsic"], np.float64)
    _close(d["intrinsics"][i], K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]], 1e-4)
    assert d["timestamps"][i] == e["timestamp"]
    assert int((d["depth"][i] > 0).sum()) <= e["lidar_projection"]["num_points"]
    # A named lidar point projected with the sample's own K and pose: at the devkit's pixel + 1/2,
    # and its depth (or a nearer one's) in pixel (floor v, floor u).
    T = d["cam_to_world"][i].astype(np.float64)
    for name, p in e.get("named_points", {}).items():
      q = np.linalg.inv(T) @ np.append(np.asarray(p["xyz_world"]) - offset, 1.0)
      u, v, w = d["intrinsics"][i].astype(np.float64) @ q[:3]
      _close([u / w, v / w], [p["u"] + 0.5, p["v"] + 0.5], tol["projected_uv_px_named_points"],
             name)
      # Its depth (or a nearer one's) in pixel (floor v, floor u) of the float64 projection (+ 1/2
      # in our convention); near a pixel edge that may be the neighbour within the tolerance.
      r = tol["projected_uv_px_vs_float64_reference"]
      at = lambda x: {int(np.floor(x + 0.5 - r)), int(np.floor(x + 0.5 + r))}
      z = [d["depth"][i][vv, uu] for vv in at(p["float64"]["v"]) for uu in at(p["float64"]["u"])]
      assert any(0 < x <= p["depth_m"] + tol["projected_depth_m"] for x in z), name
    if cam == "CAM_FRONT":
      _close(to_px(d["cam_to_world"][i][:2, 3]), exp["satellite"]["cam_front_pixel_uv"],
             tol["satellite_px"])

  # The noisy prior: a square of +-20 m in the vehicle frame and +-10 deg, from the labels.
  _close(d["gps_noisy"], nus.noisy_pose(*d["gps_true"].astype(np.float64), d["noise_uvt"]), 1e-4)
  assert np.all(np.abs(d["noise_uvt"]) <= 1)


def test_source_len_and_splits(root, version, nusc, expected):
  everything = nus.NuScenesSource(root, version, nusc=nusc)
  assert len(everything) == sum(len(s["sample_tokens"]) for s in expected["scenes"].values())
  for name, s in expected["scenes"].items():
    part = nus.NuScenesSource(root, version, split=s["devkit_split"], nusc=nusc)
    in_split = [n for n, sc in expected["scenes"].items() if sc["devkit_split"] == s["devkit_split"]]
    assert [t[0] for _, t in part.samples] == [t for n in in_split
                                               for t in expected["scenes"][n]["sample_tokens"]]
    by_list = nus.NuScenesSource(root, version, split=[name], nusc=nusc)
    assert [t[0] for _, t in by_list.samples] == s["sample_tokens"]
  # Every keyframe, as KITTI keeps a drive's first frames: a scene's first has no earlier view.
  history = nus.NuScenesSource(root, version, history=1, nusc=nusc)
  assert len(history) == len(everything)
  scene_tokens = next(iter(expected["scenes"].values()))["sample_tokens"]
  i = _index_of(history, scene_tokens[1])
  assert history.samples[i][1] == [scene_tokens[1], scene_tokens[0]]
  d = history[i]
  assert d["images"].shape[0] == 2 and d["timestamps"][0] > d["timestamps"][1]
  assert history.samples[_index_of(history, scene_tokens[0])][1] == [scene_tokens[0]]
  assert history[_index_of(history, scene_tokens[0])]["images"].shape[0] == 1


def test_noise_protocol(root, version, nusc, expected):
  tokens = [t for s in expected["scenes"].values() for t in s["sample_tokens"]]
  ev = nus.NuScenesSource(root, version, nusc=nusc, seed=7)
  assert ev.noise == "eval"
  # Fixed per sample, keyed by token: the same in any split, on every access.
  for i, (_, toks) in enumerate(ev.samples):
    _close(ev[i]["noise_uvt"], nus.eval_noise(toks[0], 7), 1e-7)
    _close(ev[i]["noise_uvt"], ev[i]["noise_uvt"], 0)
  name = next(iter(expected["scenes"]))
  one = nus.NuScenesSource(root, version, split=[name], nusc=nusc, seed=7)
  _close(one[0]["noise_uvt"], nus.eval_noise(one.samples[0][1][0], 7), 1e-7)
  assert not np.allclose(nus.eval_noise(tokens[0], 7), nus.eval_noise(tokens[0], 8))
  # Fresh in training: per sample and per epoch (item i = sample i % n, draw i // n), reproducibly.
  tr = nus.NuScenesSource(root, version, nusc=nusc, noise="train", seed=7, epochs=2)
  n = len(tr.samples)
  assert len(tr) == 2 * n
  first, again = tr[0]["noise_uvt"], tr[n]["noise_uvt"]
  assert not np.allclose(first, again) and not np.allclose(first, ev[0]["noise_uvt"])
  _close(first, nus.train_noise(tr.samples[0][1][0], 7, 0), 1e-7)
  _close(again, nus.train_noise(tr.samples[0][1][0], 7, 1), 1e-7)
  _close(tr[0]["noise_uvt"], first, 0)
  with pytest.raises(IndexError):
    tr[len(tr)]
  with pytest.raises(ValueError, match="epochs"):
    nus.NuScenesSource(root, version, nusc=nusc, epochs=2)
  with pytest.raises(ValueError, match="nuScenes: epochs must be a whole number >= 1"):
    nus.NuScenesSource(root, version, nusc=nusc, noise="train", epochs=0)
  # Spread: uniform on [-1, 1) per component, over many tokens.
  draws = np.stack([nus.eval_noise(f"{k:032x}", 0) for k in range(2000)])
  assert np.all(np.abs(draws) <= 1) and np.all(np.abs(draws.mean(0)) < 0.05)
  _close(draws.std(0), 1 / math.sqrt(3), 0.03)
  # The prior is (u * 20 m ahead, v * 20 m left, theta * 10 deg) in the vehicle frame.
  p = nus.noisy_pose(1.0, 2.0, math.radians(90), (0.5, -0.25, 1.0))
  _close(p, [1.0 + 5.0, 2.0 + 10.0, math.radians(100)], 1e-12)


def test_noise_none_and_resize(root, version, nusc, expected):
  token = sorted(expected["samples"])[0]
  a = nus.NuScenesSource(root, version, nusc=nusc)
  none = nus.NuScenesSource(root, version, nusc=nusc, noise="none")
  i = _index_of(a, token)
  _close(none[i]["gps_noisy"], none[i]["gps_true"], 0)
  _close(none[i]["gps_true"], a[i]["gps_true"], 0)
  assert not np.allclose(a[i]["gps_noisy"], a[i]["gps_true"])
  S = a[i]["satellite"].shape[0]
  big = nus.NuScenesSource(root, version, nusc=nusc, satellite_size=2 * S)[i]
  assert big["satellite"].shape[0] == 2 * S
  _close(big["meters_per_pixel"], a[i]["meters_per_pixel"] / 2, 1e-7)
  _close(big["cam_to_world"], a[i]["cam_to_world"], 0)    # the same metric frame
  # The default follows the devkit split: train noise for training splits, the fixed draw else.
  assert nus.NuScenesSource(root, version, split="mini_train", nusc=nusc).noise == "train"
  assert nus.NuScenesSource(root, version, split="mini_val", nusc=nusc).noise == "eval"
  with pytest.raises(ValueError, match="noise"):
    nus.NuScenesSource(root, version, nusc=nusc, noise="random")


# --- bad input ---

@pytest.fixture()
def copy(root, writable_copy):
  return writable_copy(root, "nus")


def test_view_words_that_name_no_view_are_refused(root, version, nusc):
  for args, says in (({"history": -1}, r"history must be an integer >= 0, got -1"),
                     ({"cameras": ()}, r"cameras names none"),
                     ({"nsweeps": 0}, r"nsweeps must be an integer >= 1, got 0"),
                     ({"satellite_size": 0}, r"satellite_size must be an integer >= 1 or None")):
    with pytest.raises(ValueError, match=says):
      nus.NuScenesSource(root, version, nusc=nusc, **args)
  one = nus.NuScenesSource(root, version, nusc=nusc, cameras="CAM_FRONT")  # one name, not letters
  assert one.cameras == ("CAM_FRONT",)


def test_missing_dataroot_names_path_and_layout(tmp_path, version):
  with pytest.raises(FileNotFoundError, match="expected nuScenes layout") as e:
    nus.NuScenesSource(tmp_path / "nowhere", version)
  assert str(tmp_path / "nowhere") in str(e.value)
  with pytest.raises(FileNotFoundError, match="table folder") as e:
    nus.open_nuscenes(tmp_path, version)
  assert str(tmp_path / version) in str(e.value)


def test_missing_satmap_and_tile(copy, version, expected):
  token = sorted(expected["samples"])[0]
  sat = copy / "satmap"
  with pytest.raises(FileNotFoundError, match="satellite folder"):
    nus.NuScenesSource(copy, version, satmap_dir=copy / "no_satmap")
  src = nus.NuScenesSource(copy, version)
  png, side = nus.tile_paths(sat, expected["samples"][token]["scene_name"], token)
  # One sample's tile is gone: a BadSampleError, which the pipeline's skip_bad_samples skips.
  png.unlink()
  with pytest.raises(BadSampleError, match="satellite tile not found") as e:
    src[_index_of(src, token)]
  assert str(png) in str(e.value) and str(side) in str(e.value)
  side.unlink()
  with pytest.raises(BadSampleError, match="satellite sidecar not found") as e:
    src[_index_of(src, token)]
  assert str(side) in str(e.value) and "expected nuScenes layout" in str(e.value)


@pytest.mark.parametrize("key, value", [("metres_per_pixel", 0), ("metres_per_pixel", -1.0),
                                        ("earth_radius_m", 0), ("centre_lat_deg", float("nan")),
                                        ("metres_per_pixel", None)])
def test_a_sidecar_number_that_places_nothing_names_the_sidecar(copy, version, expected, key,
                                                                value):
  # A radius of 0 put the tile centre on the ego and a negative resolution mirrored the tile,
  # each a sample that looked fine; a NaN centre read as ground truth outside the tile.
  token = sorted(expected["samples"])[0]
  src = nus.NuScenesSource(copy, version)
  _, side = nus.tile_paths(copy / "satmap", expected["samples"][token]["scene_name"], token)
  side.write_text(json.dumps({**json.loads(side.read_text()), key: value}))
  with pytest.raises(BadSampleError, match=re.escape(f"sidecar {side}: {key} is {value!r}")):
    src[_index_of(src, token)]


@pytest.mark.parametrize("value", [False, "false", 0])
def test_a_sidecar_that_is_not_north_up_names_the_sidecar(copy, version, expected, value):
  token = sorted(expected["samples"])[0]
  src = nus.NuScenesSource(copy, version)
  _, side = nus.tile_paths(copy / "satmap", expected["samples"][token]["scene_name"], token)
  side.write_text(json.dumps({**json.loads(side.read_text()), "north_up": value}))
  with pytest.raises(BadSampleError, match=re.escape(f"sidecar {side}: north_up is {value!r}")):
    src[_index_of(src, token)]


def test_truncated_table_names_the_file(copy, version):
  path = copy / version / "sample_data.json"
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 2])
  with pytest.raises(ValueError, match="is not valid JSON") as e:
    nus.NuScenesSource(copy, version)
  assert str(path) in str(e.value)
  (copy / version / "visibility.json").unlink()
  with pytest.raises(FileNotFoundError, match="table visibility") as e:
    nus.open_nuscenes(copy, version)
  assert str(copy / version / "visibility.json") in str(e.value)


def test_missing_and_truncated_image(copy, version, expected):
  src = nus.NuScenesSource(copy, version)
  token = sorted(expected["samples"])[0]
  path = copy / expected["samples"][token]["CAM_FRONT"]["filename"]
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 2])
  with pytest.raises(BadSampleError, match="truncated") as e:
    src[_index_of(src, token)]
  assert str(path) in str(e.value)
  path.write_bytes(b"not an image at all")
  with pytest.raises(BadSampleError, match="cannot be decoded"):
    src[_index_of(src, token)]
  path.unlink()
  with pytest.raises(BadSampleError, match="image .*not found") as e:  # skippable, as KITTI's
    src[_index_of(src, token)]
  assert str(path) in str(e.value)


def test_corrupt_lidar(copy, version, expected):
  src = nus.NuScenesSource(copy, version)
  token = sorted(expected["samples"])[0]
  path = copy / expected["samples"][token]["LIDAR_TOP"]["filename"]
  path.write_bytes(path.read_bytes()[:-3])
  with pytest.raises(BadSampleError, match="lidar") as e:
    src[_index_of(src, token)]
  assert str(path) in str(e.value)
  path.unlink()  # one sample's sweep absent: skippable too
  with pytest.raises(BadSampleError, match="lidar file not found") as e:
    src[_index_of(src, token)]
  assert str(path) in str(e.value)


def test_ground_truth_outside_patch(copy, version, expected):
  src = nus.NuScenesSource(copy, version)
  token = sorted(expected["samples"])[0]
  png, side = nus.tile_paths(copy / "satmap", expected["samples"][token]["scene_name"], token)
  meta = json.loads(side.read_text())
  meta["centre_lat_deg"] += 0.01       # ~1.1 km north: the ego is far below the tile
  side.write_text(json.dumps(meta))
  with pytest.raises(BadSampleError, match="outside its satellite patch") as e:
    src[_index_of(src, token)]
  assert str(png) in str(e.value)
  meta["width_px"] += 1
  side.write_text(json.dumps(meta))
  with pytest.raises(BadSampleError, match="square"):
    src[_index_of(src, token)]
