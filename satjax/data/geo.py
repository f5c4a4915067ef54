"""Geodesy for the loaders: WGS84 <-> Web Mercator, UTM, tile resolution, and cutting patches.

Pixel convention everywhere in satjax.data: continuous coordinates (col, row), pixel i spans [i, i+1),
so the centre of an S-pixel patch is (S/2, S/2) and pixel-index coordinates are continuous - 0.5.
"""

import numpy as np
import cv2

EARTH_RADIUS_M = 6378137.0          # WGS84 semi-major axis = the Web-Mercator sphere (EPSG:3857)
WGS84_FLATTENING = 1 / 298.257223563
EQUATOR_MPP_ZOOM0 = 156543.03392    # Web-Mercator metres per pixel of a 256-px tile at zoom 0, equator


def latlon_to_mercator(lat_deg, lon_deg):
  """WGS84 degrees -> EPSG:3857 metres (x east, y north), numpy-vectorised.

  Mercator metres are stretched by 1/cos(lat); multiply by `mercator_scale(lat_ref)` for local metres.
  """
  lat = np.radians(np.asarray(lat_deg, np.float64))
  lon = np.radians(np.asarray(lon_deg, np.float64))
  x = EARTH_RADIUS_M * lon
  y = EARTH_RADIUS_M * np.log(np.tan(np.pi / 4 + lat / 2))
  return x, y


def mercator_to_latlon(x_m, y_m):
  """EPSG:3857 metres -> WGS84 degrees (lat, lon), the exact inverse of `latlon_to_mercator`."""
  x = np.asarray(x_m, np.float64)
  y = np.asarray(y_m, np.float64)
  lon = np.degrees(x / EARTH_RADIUS_M)
  lat = np.degrees(2 * np.arctan(np.exp(y / EARTH_RADIUS_M)) - np.pi / 2)
  return lat, lon


def offset_to_latlon(lat0_deg, lon0_deg, x_east, y_north, radius_m=EARTH_RADIUS_M):
  """(lat, lon) degrees of the great-circle destination from (lat0, lon0) by the local offset
  (x east, y north) in metres: bearing atan2(x, y) clockwise from north, distance hypot(x, y)."""
  lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
  x, y = np.asarray(x_east, np.float64), np.asarray(y_north, np.float64)
  bearing, d = np.arctan2(x, y), np.hypot(x, y) / radius_m
  lat = np.arcsin(np.sin(lat0) * np.cos(d) + np.cos(lat0) * np.sin(d) * np.cos(bearing))
  lon = lon0 + np.arctan2(np.sin(bearing) * np.sin(d) * np.cos(lat0),
                          np.cos(d) - np.sin(lat0) * np.sin(lat))
  return np.degrees(lat), np.degrees(lon)


def latlon_to_offset(lat0_deg, lon0_deg, lat_deg, lon_deg, radius_m=EARTH_RADIUS_M):
  """Inverse of `offset_to_latlon`: initial bearing and haversine distance -> (x east, y north) m."""
  lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
  lat, lon = np.radians(np.asarray(lat_deg, np.float64)), np.radians(np.asarray(lon_deg, np.float64))
  dlon = lon - lon0
  bearing = np.arctan2(np.sin(dlon) * np.cos(lat),
                       np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * np.cos(dlon))
  h = np.sin((lat - lat0) / 2) ** 2 + np.cos(lat0) * np.cos(lat) * np.sin(dlon / 2) ** 2
  d = 2 * radius_m * np.arcsin(np.sqrt(h))
  return d * np.sin(bearing), d * np.cos(bearing)


def wrap_angle(angle):
  """Angles (radians, numpy-vectorised) wrapped to (-pi, pi], the convention of every yaw."""
  return np.pi - np.mod(np.pi - np.asarray(angle, np.float64), 2 * np.pi)


def ground_pose(cam_to_world) -> np.ndarray:
  """(..., 3) (x, y, yaw) of OpenCV cameras (..., 4, 4) in a z-up world: the ground position and the
  heading of the optical axis projected on the ground (radians CCW from world x, in (-pi, pi])."""
  T = np.asarray(cam_to_world, np.float64)
  yaw = wrap_angle(np.arctan2(T[..., 1, 2], T[..., 0, 2]))
  return np.stack([T[..., 0, 3], T[..., 1, 3], yaw], -1)


def level_camera_to_world(xy, height, yaw):
  """(4, 4) OpenCV camera (x right, y down, z forward) -> a z-up world for a level camera at ground
  position `xy`, `height` above z = 0, heading `yaw` (rad, counter-clockwise from world x)."""
  c, s = np.cos(yaw), np.sin(yaw)
  m = np.eye(4)
  m[:3, 0] = (s, -c, 0.0)      # right
  m[:3, 1] = (0.0, 0.0, -1.0)  # down
  m[:3, 2] = (c, s, 0.0)       # forward
  m[:3, 3] = (xy[0], xy[1], height)
  return m


def mercator_scale(lat_ref_deg):
  """Local metres per Mercator metre at a reference latitude (the KITTI devkit's `scale`)."""
  return np.cos(np.radians(np.asarray(lat_ref_deg, np.float64)))


def meters_per_pixel(zoom, lat_deg, scale=1):
  """Ground resolution of a Web-Mercator tile at `zoom` and latitude; `scale` = 2 for @2x tiles."""
  return EQUATOR_MPP_ZOOM0 * np.cos(np.radians(np.asarray(lat_deg, np.float64))) / 2.0**zoom / scale


# --- UTM (transverse Mercator on WGS84, Krueger series to n^3: sub-millimetre inside a zone) ---

_K0 = 0.9996
_N = WGS84_FLATTENING / (2 - WGS84_FLATTENING)
_A = EARTH_RADIUS_M / (1 + _N) * (1 + _N**2 / 4 + _N**4 / 64)
_ALPHA = (_N / 2 - 2 * _N**2 / 3 + 5 * _N**3 / 16, 13 * _N**2 / 48 - 3 * _N**3 / 5, 61 * _N**3 / 240)
_BETA = (_N / 2 - 2 * _N**2 / 3 + 37 * _N**3 / 96, _N**2 / 48 + _N**3 / 15, 17 * _N**3 / 480)
_DELTA = (2 * _N - 2 * _N**2 / 3 - 2 * _N**3, 7 * _N**2 / 3 - 8 * _N**3 / 5, 56 * _N**3 / 15)


def utm_central_meridian(zone):
  return 6.0 * zone - 183.0


def latlon_to_utm(lat_deg, lon_deg, zone, northern=True):
  """WGS84 degrees -> UTM (easting, northing) metres in a given zone."""
  lat = np.radians(np.asarray(lat_deg, np.float64))
  dlon = np.radians(np.asarray(lon_deg, np.float64) - utm_central_meridian(zone))
  c = 2 * np.sqrt(_N) / (1 + _N)
  t = np.sinh(np.arctanh(np.sin(lat)) - c * np.arctanh(c * np.sin(lat)))
  xi = np.arctan2(t, np.cos(dlon))
  eta = np.arctanh(np.sin(dlon) / np.sqrt(1 + t * t))
  e = eta + sum(a * np.cos(2 * j * xi) * np.sinh(2 * j * eta) for j, a in enumerate(_ALPHA, 1))
  n = xi + sum(a * np.sin(2 * j * xi) * np.cosh(2 * j * eta) for j, a in enumerate(_ALPHA, 1))
  easting = 500000.0 + _K0 * _A * e
  northing = _K0 * _A * n + (0.0 if northern else 10000000.0)
  return easting, northing


def utm_to_latlon(easting, northing, zone, northern=True):
  """UTM metres -> WGS84 degrees (lat, lon); Oxford RobotCar is zone 30, northern."""
  xi = (np.asarray(northing, np.float64) - (0.0 if northern else 10000000.0)) / (_K0 * _A)
  eta = (np.asarray(easting, np.float64) - 500000.0) / (_K0 * _A)
  xi_p = xi - sum(b * np.sin(2 * j * xi) * np.cosh(2 * j * eta) for j, b in enumerate(_BETA, 1))
  eta_p = eta - sum(b * np.cos(2 * j * xi) * np.sinh(2 * j * eta) for j, b in enumerate(_BETA, 1))
  chi = np.arcsin(np.sin(xi_p) / np.cosh(eta_p))
  lat = chi + sum(d * np.sin(2 * j * chi) for j, d in enumerate(_DELTA, 1))
  lon = utm_central_meridian(zone) + np.degrees(np.arctan2(np.sinh(eta_p), np.cos(xi_p)))
  return np.degrees(lat), lon


def utm_grid_convergence_deg(lat_deg, lon_deg, zone):
  """Angle from true north to UTM grid north, degrees, positive = grid north east of true north."""
  dlon = np.radians(np.asarray(lon_deg, np.float64) - utm_central_meridian(zone))
  return np.degrees(np.arctan(np.tan(dlon) * np.sin(np.radians(lat_deg))))


# --- patches ---

def rotation_about(center, angle_deg, scale=1.0):
  """(2, 3) affine rotating points by `angle_deg` counter-clockwise *as seen in the image* (rows point
  down, so this is OpenCV's getRotationMatrix2D convention) about `center`, then scaling about it."""
  a = np.radians(angle_deg)
  c, s = scale * np.cos(a), scale * np.sin(a)
  cx, cy = center
  return np.array([[c, s, (1 - c) * cx - s * cy],
                   [-s, c, s * cx + (1 - c) * cy]], np.float64)


def compose(m2, m1):
  """(2, 3) affine m2 after m1."""
  h = lambda m: np.vstack([m, [0.0, 0.0, 1.0]])
  return (h(m2) @ h(m1))[:2]


def apply_affine(m, points):
  """Map (..., 2) continuous (col, row) points with a (2, 3) affine."""
  points = np.asarray(points, np.float64)
  return points @ m[:, :2].T + m[:, 2]


def patch_affine(center, size, out_size=None, angle_deg=0.0):
  """(2, 3) affine from source to patch coordinates for a `size`-pixel square centred on `center`
  (continuous col, row), rotated by `angle_deg` (image counter-clockwise) and resized to `out_size`."""
  out_size = size if out_size is None else out_size
  cx, cy = center
  shift = np.array([[1.0, 0.0, size / 2 - cx], [0.0, 1.0, size / 2 - cy]])
  rot = rotation_about((size / 2, size / 2), angle_deg)
  k = out_size / size
  resize = np.array([[k, 0.0, 0.0], [0.0, k, 0.0]])
  return compose(resize, compose(rot, shift))


def warp_patch(image, m, out_size, interpolation=cv2.INTER_LINEAR):
  """Resample `image` (H, W, C) into an (out_size, out_size, C) patch with the source->patch affine `m`
  in continuous coordinates; outside the source is black (as the peers' PIL/OpenCV fills).

  Runs OpenCV single-threaded (a process-wide setting, kept): its threaded warpAffine rounds some
  pixels differently with how the rows are split over threads, and the split depends on what else
  runs at that moment (a second pipeline thread warping), so the same sample would differ by an ulp
  from run to run. The pipeline's parallelism is across samples."""
  if cv2.getNumThreads() != 1:
    cv2.setNumThreads(1)
  # OpenCV works in pixel-index coordinates: index = continuous - 0.5 on both sides.
  to_index = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5]])
  to_cont = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5]])
  m_index = compose(to_index, compose(m, to_cont))
  return cv2.warpAffine(image, m_index, (out_size, out_size), flags=interpolation,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def cut_patch(image, center, size, out_size=None, angle_deg=0.0):
  """Cut a `size`-pixel square around `center` (continuous col, row) from a larger tile or map,
  rotated by `angle_deg` (image counter-clockwise, about the patch centre), resized to `out_size`.

  Returns (patch (out_size, out_size, C), m (2, 3) source->patch affine for ground-truth points).
  Downsizing is done after the rotation with INTER_AREA (as the Oxford peers), so it does not alias.
  """
  out_size = size if out_size is None else out_size
  size_i = int(round(size))
  patch = warp_patch(image, patch_affine(center, size, size_i, angle_deg), size_i)
  if out_size != size_i:
    inter = cv2.INTER_AREA if out_size < size_i else cv2.INTER_LINEAR
    patch = cv2.resize(patch, (out_size, out_size), interpolation=inter)
  return patch, patch_affine(center, size, out_size, angle_deg)


def inside(points, size, margin=0.0):
  """True where (..., 2) continuous points lie inside a size x size patch (minus a margin)."""
  points = np.asarray(points, np.float64)
  return np.all((points >= margin) & (points < size - margin), axis=-1)
