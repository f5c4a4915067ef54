"""geo.py against the constants and expected values of the dataset fixtures."""

import json

import numpy as np
import pytest

from satjax.data import geo


@pytest.fixture(scope="module")
def kitti_expected(dataset_fixtures):
  return json.loads((dataset_fixtures / "kitti_cvl_mini" / "expected.json").read_text())


@pytest.fixture(scope="module")
def oxford_expected(dataset_fixtures):
  return json.loads((dataset_fixtures / "oxford_cvl_mini" / "expected.json").read_text())


def test_mercator_round_trip_and_definition():
  lat = np.array([-80.0, -33.9, 0.0, 1.29, 49.015, 51.76, 84.9])
  lon = np.array([-179.9, 18.4, 0.0, 103.78, 8.42, -1.25, 179.9])
  x, y = geo.latlon_to_mercator(lat, lon)
  assert x.shape == lat.shape
  lat2, lon2 = geo.mercator_to_latlon(x, y)
  np.testing.assert_allclose(lat2, lat, atol=1e-10)
  np.testing.assert_allclose(lon2, lon, atol=1e-10)
  # EPSG:3857 bounds: lon 180 -> pi * R, and the square world at lat 85.0511 deg.
  xe, ye = geo.latlon_to_mercator(85.05112878, 180.0)
  np.testing.assert_allclose([xe, ye], [20037508.342789244] * 2, rtol=1e-9)


def test_local_metres_from_mercator(kitti_expected):
  # One degree of latitude is ~111.2 km on the ground; Mercator metres times cos(lat) give it locally.
  lat0 = 49.0
  _, y0 = geo.latlon_to_mercator(lat0 - 0.0005, 8.4)
  _, y1 = geo.latlon_to_mercator(lat0 + 0.0005, 8.4)
  local = (y1 - y0) * geo.mercator_scale(lat0)
  assert abs(local - 111.2) < 0.3


def test_kitti_meters_per_pixel(kitti_expected):
  # Zoom 18, @2x tiles, at the peers' fixed latitude.
  from satjax.data import kitti
  mpp = geo.meters_per_pixel(18, kitti.KITTI_REF_LAT_DEG, scale=2)
  np.testing.assert_allclose(mpp, kitti_expected["meters_per_pixel_512"], rtol=1e-9)
  np.testing.assert_allclose(kitti_expected["shift_range_m"] / mpp, kitti_expected["shift_range_px"],
                             rtol=1e-9)


def test_oxford_meters_per_pixel_is_zoom_20(oxford_expected):
  # The peers' 0.0924 m/px is Web-Mercator zoom 20 at Oxford's latitude (an inference;
  # docs/datasets.md, Oxford: map pixels, metres and headings).
  a = np.asarray(oxford_expected["affine_utm_to_px"])
  e, n = oxford_expected["samples"][0]["easting"], oxford_expected["samples"][0]["northing"]
  lat, _ = geo.utm_to_latlon(e, n, zone=30)
  mpp = geo.meters_per_pixel(20, lat)
  np.testing.assert_allclose(mpp, oxford_expected["meters_per_pixel_full_map"], rtol=2e-3)
  # The affine's own scale agrees with it too.
  scale = 1 / np.sqrt(np.abs(np.linalg.det(a[:2])))
  np.testing.assert_allclose(scale, oxford_expected["meters_per_pixel_full_map"], rtol=3e-3)


def test_utm_round_trip_and_oxford_grid_convergence(oxford_expected):
  lat = np.array([51.70, 51.76, 51.80, 0.0, 30.0])
  lon = np.array([-1.30, -1.25, -4.0, -3.0, -1.0])
  e, n = geo.latlon_to_utm(lat, lon, zone=30)
  np.testing.assert_allclose([e[3], n[3]], [500000.0, 0.0], atol=1e-6)  # equator x central meridian
  lat2, lon2 = geo.utm_to_latlon(e, n, zone=30)
  np.testing.assert_allclose(lat2, lat, atol=1e-9)
  np.testing.assert_allclose(lon2, lon, atol=1e-9)
  # The fitted UTM -> north-up-map affine is rotated by the grid convergence at the samples.
  a = np.asarray(oxford_expected["affine_utm_to_px"])
  map_angle = np.degrees(np.arctan2(a[0, 1], a[0, 0]))  # row change per easting metre
  s = oxford_expected["samples"][0]
  lat_s, lon_s = geo.utm_to_latlon(s["easting"], s["northing"], zone=30)
  gamma = geo.utm_grid_convergence_deg(lat_s, lon_s, zone=30)
  assert abs(map_angle - gamma) < 0.05, (map_angle, gamma)


def test_cut_patch_reads_the_oxford_map_texture(dataset_fixtures, oxford_expected):
  import cv2
  root = dataset_fixtures / "oxford_cvl_mini"
  image = cv2.imread(str(root / "satellite_map_new.png"), cv2.IMREAD_COLOR)[..., ::-1]
  s = next(s for s in oxford_expected["samples"] if "eccv_ccvpe_float" in s)["eccv_ccvpe_float"]
  x0, y0, x1, y1 = s["crop800_x0y0_x1y1"]
  size = x1 - x0
  patch, m = geo.cut_patch(image, ((x0 + x1) / 2, (y0 + y1) / 2), size)
  assert patch.shape == (size, size, 3)
  np.testing.assert_array_equal(patch[0, 0], s["code_texture_at_crop_origin_rgb"])
  np.testing.assert_array_equal(patch, image[y0:y1, x0:x1])
  np.testing.assert_allclose(geo.apply_affine(m, [x0, y0]), [0, 0], atol=1e-9)


def test_cut_patch_rotation_moves_a_marker_where_the_affine_says():
  image = np.zeros((300, 400, 3), np.uint8)
  image[200:204, 250:254] = 255               # marker centred at continuous (252, 202)
  center, angle = (210.0, 150.0), 37.0
  patch, m = geo.cut_patch(image, center, 160, out_size=128, angle_deg=angle)
  rows, cols = np.nonzero(patch[..., 0] > 20)
  w = patch[rows, cols, 0].astype(np.float64)
  found = np.array([np.sum((cols + 0.5) * w), np.sum((rows + 0.5) * w)]) / w.sum()
  want = geo.apply_affine(m, [252.0, 202.0])
  np.testing.assert_allclose(found, want, atol=0.3)
  # Counter-clockwise as seen: a point right of the centre moves up.
  right = geo.apply_affine(geo.rotation_about((0.0, 0.0), 90.0), [1.0, 0.0])
  np.testing.assert_allclose(right, [0.0, -1.0], atol=1e-12)


def test_warp_patch_is_the_same_whatever_opencv_threading_was():
  # OpenCV's threaded warpAffine rounds a few pixels differently with the row split over threads,
  # which in the pipeline depends on timing; warp_patch must give one answer.
  import cv2
  rng = np.random.default_rng(0)
  image = rng.random((200, 200, 3), dtype=np.float32)
  affines = [geo.patch_affine(100 + rng.uniform(-20, 20, 2), 128, 128, rng.uniform(-180, 180))
             for _ in range(40)]

  def warp_all(threads):
    out = []
    for m in affines:
      cv2.setNumThreads(threads)  # as another library, or a user, may have left it
      out.append(geo.warp_patch(image, m, 128))
    return np.stack(out)

  serial = warp_all(1)
  for threads in (2, 4):
    np.testing.assert_array_equal(warp_all(threads), serial, err_msg=f"cv2 threads {threads}")


def test_great_circle_offset_round_trip():
  x, y = np.array([0.0, 120.0, -850.0, 3.5]), np.array([0.0, -40.0, 2100.0, 1e4])
  lat, lon = geo.offset_to_latlon(42.336, -71.057, x, y)
  back = geo.latlon_to_offset(42.336, -71.057, lat, lon)
  np.testing.assert_allclose(back, [x, y], atol=1e-6)
  # Due north by d metres moves the latitude by d / R radians.
  lat_n, lon_n = geo.offset_to_latlon(42.336, -71.057, 0.0, 1000.0)
  np.testing.assert_allclose(lat_n - 42.336, np.degrees(1000.0 / geo.EARTH_RADIUS_M), rtol=1e-9)
  np.testing.assert_allclose(lon_n, -71.057, atol=1e-12)


def test_wrap_angle_is_half_open_at_minus_pi():
  a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 2 * np.pi, -1e-12, np.pi + 1e-9,
                -np.pi + 1e-9, 100.0, -100.0])
  w = geo.wrap_angle(a)
  np.testing.assert_allclose(w[:6], [np.pi, np.pi, np.pi, np.pi, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(w[6:9], [-1e-12, -np.pi + 1e-9, -np.pi + 1e-9], atol=1e-12)
  assert np.all((w > -np.pi) & (w <= np.pi))
  np.testing.assert_allclose(np.exp(1j * w), np.exp(1j * a), atol=1e-12)   # the same directions
  # Heading differences across +-180 deg: 179.88 deg -> -179.88 deg is a 0.24 deg turn.
  np.testing.assert_allclose(np.degrees(geo.wrap_angle(np.radians(-179.88 - 179.88))), 0.24,
                             atol=1e-9)


@pytest.mark.parametrize("yaw", [0.3, np.pi, -np.pi, -2.9, 7.0])
def test_ground_pose_reads_the_level_camera_back(yaw):
  T = geo.level_camera_to_world((3.0, -4.0), 1.65, yaw)
  x, y, got = geo.ground_pose(T)
  assert (x, y) == (3.0, -4.0)
  np.testing.assert_allclose(got, geo.wrap_angle(yaw), atol=1e-12)
  assert -np.pi < got <= np.pi
  # Pitched down by 20 deg: the heading is the optical axis projected on the ground, unchanged.
  c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
  pitch = np.eye(4)
  pitch[1:3, 1:3] = [[c, -s], [s, c]]                        # about the camera x axis (right)
  np.testing.assert_allclose(geo.ground_pose(T @ pitch)[2], geo.wrap_angle(yaw), atol=1e-12)
  np.testing.assert_allclose(geo.ground_pose(np.stack([T, T @ pitch]))[:, 2], geo.wrap_angle(yaw),
                             atol=1e-12)
