"""The synthetic world: determinism, scale ambiguity, geometry, the satellite frame, the noise."""

import dataclasses
import math

import numpy as np
import pytest

from satjax.data import BadSampleError, geo
from satjax.data import synthetic as syn

DEFAULT = syn.SyntheticSettings()
# Small frames for the tests that need many samples; same world, same satellite resolution.
# 72 px * 0.8 m / 2 = 28.8 m > 20 m * sqrt 2: every camera inside the patch.
SMALL = syn.SyntheticSettings(image_hw=(28, 56), num_frames=2, sat_size=72)
CONTRACT = ("images", "depth", "intrinsics", "cam_to_world", "satellite", "meters_per_pixel",
            "gps_noisy", "gps_true", "lat_lon")


def _unproject(s, j):
  """(H, W, 3) W-frame points of frame j's pixels from depth, intrinsics and cam_to_world."""
  H, W = s["depth"].shape[1:]
  K, T = s["intrinsics"][j].astype(np.float64), s["cam_to_world"][j].astype(np.float64)
  u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)    # continuous pixel centres
  rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
  cam = rays * s["depth"][j, ..., None]
  return cam @ T[:3, :3].T + T[:3, 3]


def _heading(T):
  """Heading (radians CCW from east) of an OpenCV camera-to-world pose: its optical axis."""
  return math.atan2(T[1, 2], T[0, 2])


def _wrap(a):
  return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def train0():
  return syn.sample("train", 0, seed=0)


def test_shapes_dtypes_and_ranges(train0):
  s, (H, W), N, S = train0, DEFAULT.image_hw, DEFAULT.num_frames, DEFAULT.sat_size
  assert all(k in s for k in CONTRACT)
  assert s["images"].shape == (N, H, W, 3) and s["images"].dtype == np.float32
  assert s["depth"].shape == (N, H, W) and s["depth"].dtype == np.float32
  assert s["intrinsics"].shape == (N, 3, 3) and s["cam_to_world"].shape == (N, 4, 4)
  assert s["satellite"].shape == (S, S, 3) and s["satellite"].dtype == np.float32
  assert s["semantic"].shape == (N, H, W) and s["satellite_semantic"].shape == (S, S)
  assert s["gps_noisy"].shape == (3,) and s["lat_lon"].shape == (2,) and s["noise"].shape == (3,)
  assert s["gps_true"].shape == (3,) and s["gps_true"].dtype == np.float32
  for key in ("images", "satellite"):
    assert 0.0 <= s[key].min() and s[key].max() <= 1.0 and s[key].std() > 0.05
  assert float(s["meters_per_pixel"]) == pytest.approx(DEFAULT.meters_per_pixel)
  np.testing.assert_allclose(s["intrinsics"], np.broadcast_to(DEFAULT.intrinsics(), (N, 3, 3)),
                             rtol=1e-6)
  R = s["cam_to_world"][:, :3, :3].astype(np.float64)
  np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (N, 3, 3)),
                             atol=1e-6)
  np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
  np.testing.assert_array_equal(s["cam_to_world"][:, 3], np.broadcast_to([0, 0, 0, 1], (N, 4)))
  # Depth: none in the sky, metric and positive on the ground and on buildings.
  sky = s["semantic"] == syn.SKY
  assert sky.any() and not (s["depth"][sky] > 0).any()
  ground = np.isin(s["semantic"], (syn.GROUND, syn.ROAD))
  assert (s["depth"][ground] > 0).mean() > 0.9 and (s["depth"] >= 0).all()
  assert set(np.unique(s["semantic"])) >= {syn.SKY, syn.GROUND, syn.ROAD}
  # Frames move forward along the road, 1-5 canonical metres (times s) apart, at s * 1.65 m.
  scale = float(s["scale"])
  gaps = np.linalg.norm(np.diff(s["cam_to_world"][:, :2, 3], axis=0), axis=-1) / scale
  assert ((gaps > 0.9) & (gaps < 5.1)).all()
  np.testing.assert_allclose(s["cam_to_world"][:, 2, 3], 1.65 * scale, rtol=1e-5)


def test_deterministic_and_indexed():
  a = syn.sample("train", 3, seed=7, settings=SMALL)
  b = syn.sample("train", 3, seed=7, settings=SMALL)
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  others = [syn.sample("train", 4, seed=7, settings=SMALL),
            syn.sample("train", 3, seed=8, settings=SMALL),
            syn.sample("test_same_area", 3, seed=7, settings=SMALL)]
  for o in others:
    assert np.abs(o["images"] - a["images"]).mean() > 0.01
    assert np.abs(o["satellite"] - a["satellite"]).mean() > 0.01
    assert not np.array_equal(o["noise"], a["noise"])


@pytest.mark.parametrize("index", [0, 5])
def test_scale_ambiguity(index):
  """Two scales: the same ground images, depth times the ratio, another satellite patch."""
  lo, hi = syn.sample("train", index, settings=DEFAULT, scale=0.7), \
      syn.sample("train", index, settings=DEFAULT, scale=1.3)
  ratio = 1.3 / 0.7
  # Rendered independently in metric coordinates; float64 geometry, so only rounding differs.
  np.testing.assert_allclose(lo["images"], hi["images"], atol=1e-5)
  np.testing.assert_array_equal(lo["semantic"], hi["semantic"])
  valid = lo["depth"] > 0
  np.testing.assert_array_equal(valid, hi["depth"] > 0)
  np.testing.assert_allclose(hi["depth"][valid], lo["depth"][valid] * ratio, rtol=1e-5)
  np.testing.assert_allclose(hi["cam_to_world"][:, 2, 3], lo["cam_to_world"][:, 2, 3] * ratio,
                             rtol=1e-5)
  # The satellite, at fixed metres per pixel, is where the two scenes differ.
  assert np.abs(hi["satellite"] - lo["satellite"]).mean() > 0.03
  # Bigger world -> a larger share of the patch under one roof: footprints scale with s.
  assert not np.array_equal(lo["satellite_semantic"], hi["satellite_semantic"])


def test_camera_height_matters():
  """The ambiguity holds only because the camera height scales too: a control that can fail."""
  scene, s, noise = syn.draw_scene("train", 0, settings=SMALL)
  a = syn.render(scene, 1.0, noise, SMALL)
  b = syn.render(dataclasses.replace(scene, cam_height=1.3 * scene.cam_height), 1.0, noise, SMALL)
  assert np.abs(a["images"] - b["images"]).max() > 0.1


@pytest.mark.parametrize("split,index", [("train", 0), ("test_cross_area", 2)])
def test_depth_lands_on_the_geometry(split, index):
  s = syn.sample(split, index, settings=DEFAULT)
  scene, scale, noise = syn.draw_scene(split, index, settings=DEFAULT)
  centre = syn.patch_centre(scene, scale, noise)
  labels, depth = s["semantic"], s["depth"]
  for j in range(DEFAULT.num_frames):
    p = _unproject(s, j)
    ground = np.isin(labels[j], (syn.GROUND, syn.ROAD)) & (depth[j] > 0)
    np.testing.assert_allclose(p[ground, 2], 0.0, atol=2e-3 + 1e-4 * depth[j][ground].max())
    # Building pixels lie on the surface of one of the scene's boxes (canonical signed distance).
    bld = (labels[j] == syn.BUILDING) & (depth[j] > 0)
    assert bld.sum() > 50
    q = (p[bld] + np.append(centre, 0.0)) / scale                  # (P, 3) canonical
    boxes = scene.boxes[scene.box_kind == 0]
    c, sn = np.cos(boxes[:, 5]), np.sin(boxes[:, 5])
    dx, dy = q[:, None, 0] - boxes[:, 0], q[:, None, 1] - boxes[:, 1]   # (P, B)
    lx, ly = np.abs(dx * c + dy * sn) - boxes[:, 2], np.abs(dy * c - dx * sn) - boxes[:, 3]
    lz = np.abs(q[:, None, 2] - boxes[:, 4] / 2) - boxes[:, 4] / 2
    sdf = np.maximum(np.maximum(lx, ly), lz)                          # exact on and inside a box
    assert np.abs(sdf).min(axis=1).max() < 1e-3 + 1e-5 * depth[j].max()
    # The roofs are above the camera, the sky is above the horizon.
    assert (p[bld, 2] > -1e-3).all()


def test_satellite_frame_matches_the_ground_views():
  """Camera 0 at satellite pixel (S/2 + x/m, S/2 - y/m) is on the road, and nearby ground pixels
  have the satellite's colour there; mirrored north-south they do not."""
  S, m = DEFAULT.sat_size, DEFAULT.meters_per_pixel
  err, err_flip = [], []
  for index in range(3):
    s = syn.sample("train", index, settings=DEFAULT)
    x, y = s["cam_to_world"][0, :2, 3]
    u, v = S / 2 + x / m, S / 2 - y / m
    assert s["satellite_semantic"][int(v), int(u)] == syn.ROAD
    for j in range(DEFAULT.num_frames):
      p = _unproject(s, j)
      near = np.isin(s["semantic"][j], (syn.GROUND, syn.ROAD)) & (s["depth"][j] > 0) & \
          (s["depth"][j] < 8 * float(s["scale"]))
      cu, cv, cvf = (S / 2 + p[near, 0] / m, S / 2 - p[near, 1] / m, S / 2 + p[near, 1] / m)
      ok = (cu >= 0) & (cu < S) & (cv >= 0) & (cv < S) & (cvf >= 0) & (cvf < S)
      iu, iv, ivf = cu[ok].astype(int), cv[ok].astype(int), cvf[ok].astype(int)
      seen = s["images"][j][near][ok]
      open_sky = np.isin(s["satellite_semantic"][iv, iu], (syn.GROUND, syn.ROAD))  # no canopy
      err.append(np.abs(seen - s["satellite"][iv, iu]).mean(-1)[open_sky])
      err_flip.append(np.abs(seen - s["satellite"][ivf, iu]).mean(-1))
  err, err_flip = np.concatenate(err), np.concatenate(err_flip)
  assert err.size > 1000
  # Typical pixel within 0.03 (measured 0.017: fine texture and lane markings are box-filtered in
  # the satellite, haze brightens the views a little); mirrored, colours belong elsewhere (0.13).
  assert np.median(err) < 0.03 and err.mean() < 0.5 * err_flip.mean()


@pytest.mark.parametrize("split,index", [("train", 0), ("train", 1), ("test_cross_area", 2)])
def test_satellite_roofs_are_the_scene_footprints(split, index):
  """The satellite's building mask, rasterised independently from the scene's boxes through
  (u, v) = (S/2 + x/m, S/2 - y/m): a shift by half a pixel already fails it."""
  S, m, k = DEFAULT.sat_size, DEFAULT.meters_per_pixel, DEFAULT.sat_supersample
  s = syn.sample(split, index, settings=DEFAULT)
  scene, scale, noise = syn.draw_scene(split, index, settings=DEFAULT)
  centre = syn.patch_centre(scene, scale, noise)
  c = np.arange(S) + 0.5 / k                       # a label is its pixel's top-left sub-sample
  x, y = np.meshgrid((c - S / 2) * m, (S / 2 - c) * m)               # (S, S) W metres
  qx, qy = (x[..., None] + centre[0]) / scale, (y[..., None] + centre[1]) / scale   # canonical
  b = scene.boxes[scene.box_kind == 0]
  dx, dy = qx - b[:, 0], qy - b[:, 1]                                 # (S, S, B)
  cs, sn = np.cos(b[:, 5]), np.sin(b[:, 5])
  inside = ((np.abs(dx * cs + dy * sn) <= b[:, 2]) & (np.abs(dy * cs - dx * sn) <= b[:, 3])).any(-1)
  labels = s["satellite_semantic"]
  open_ = labels != syn.TREE                                          # canopies may hide roofs
  assert inside.sum() > 200
  assert ((labels == syn.BUILDING) == inside)[open_].mean() > 0.998


def test_gps_noise_bounds_and_labels():
  us, vs, yaws = [], [], []
  for index in range(40):
    s = syn.sample("train", index, settings=syn.SyntheticSettings(image_hw=(14, 28), num_frames=1,
                                                                   sat_size=72))
    T = s["cam_to_world"][0].astype(np.float64)
    psi = _heading(T)
    fwd, left = np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])
    offset = s["gps_noisy"][:2] - T[:2, 3]                   # the prior minus the truth, in W
    u, v = offset @ fwd, offset @ left
    dyaw = _wrap(float(s["gps_noisy"][2]) - psi)
    np.testing.assert_allclose([u, v, dyaw], s["noise"], atol=1e-4)
    # gps_true is camera 0; every yaw in (-pi, pi].
    np.testing.assert_allclose(s["gps_true"], [T[0, 3], T[1, 3], psi], atol=1e-5)
    assert all(-np.pi < s[k][2] <= np.pi for k in ("gps_true", "gps_noisy"))
    us.append(u), vs.append(v), yaws.append(math.degrees(dyaw))
  us, vs, yaws = np.array(us), np.array(vs), np.array(yaws)
  assert (np.abs(us) <= 20 + 1e-4).all() and (np.abs(vs) <= 20 + 1e-4).all()
  assert (np.abs(yaws) <= 10 + 1e-4).all()
  # Uniform over the whole square, not a fraction of it.
  assert np.abs(us).max() > 15 and np.abs(vs).max() > 15 and np.abs(yaws).max() > 7.5
  assert (us > 0).any() and (us < 0).any() and (vs > 0).any() and (vs < 0).any()


def test_noise_fresh_in_train_fixed_in_eval():
  a = syn.sample("train", 1, settings=SMALL, draw=0)
  b = syn.sample("train", 1, settings=SMALL, draw=1)
  np.testing.assert_array_equal(a["images"], b["images"])  # the same scene...
  assert not np.allclose(a["noise"], b["noise"])            # ...under a fresh prior
  assert np.abs(a["satellite"] - b["satellite"]).mean() > 0.01
  for split in ("test_same_area", "test_cross_area"):
    a = syn.sample(split, 1, settings=SMALL, draw=0)
    b = syn.sample(split, 1, settings=SMALL, draw=3)
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  # The source: item i is scene i % num_samples, with noise draw i // num_samples.
  src = syn.SyntheticSource("train", num_samples=3, seed=0, settings=SMALL, epochs=2)
  assert len(src) == 6
  x, y = src[1], src[4]
  np.testing.assert_array_equal(x["images"], y["images"])
  assert not np.allclose(x["noise"], y["noise"])
  np.testing.assert_array_equal(x["noise"], syn.sample("train", 1, settings=SMALL)["noise"])
  with pytest.raises(ValueError, match="epochs"):
    syn.SyntheticSource("test_same_area", num_samples=3, epochs=2)
  with pytest.raises(ValueError, match="epochs"):
    syn.SyntheticSource("train", num_samples=3, noise="eval", epochs=2)


def test_noise_modes():
  """"train" and "eval" are the two streams whatever the split; "none": the prior is the truth."""
  for split in ("train", "test_cross_area"):
    none = syn.sample(split, 2, settings=SMALL, noise="none")
    np.testing.assert_array_equal(none["noise"], 0)
    np.testing.assert_allclose(none["gps_noisy"], none["gps_true"], atol=1e-5)
    np.testing.assert_allclose(none["gps_true"][:2], 0, atol=1e-5)
    ev = [syn.sample(split, 2, settings=SMALL, noise="eval", draw=d)["noise"] for d in (0, 1)]
    tr = [syn.sample(split, 2, settings=SMALL, noise="train", draw=d)["noise"] for d in (0, 1)]
    np.testing.assert_array_equal(ev[0], ev[1])
    assert not np.allclose(tr[0], tr[1]) and not np.allclose(tr[0], ev[0])
    # Same scene under every mode: the ground images do not depend on the prior.
    np.testing.assert_array_equal(none["images"],
                                  syn.sample(split, 2, settings=SMALL, noise="train")["images"])
  default = syn.SyntheticSource("test_same_area", num_samples=3, settings=SMALL)
  assert default.noise == "eval" and syn.SyntheticSource("train").noise == "train"
  with pytest.raises(ValueError, match="noise"):
    syn.SyntheticSource("train", noise="random")


def test_cross_area_has_other_scales_and_buildings():
  train = syn.SyntheticSettings()
  assert train.scale_range_for("train") == train.scale_range_for("test_same_area")
  assert train.scale_range_for("test_cross_area") != train.scale_range_for("train")
  assert train.style_for("test_cross_area") != train.style_for("train")
  draws = {split: [syn.draw_scene(split, i, settings=SMALL) for i in range(20)]
           for split in syn.SPLITS}
  for split, items in draws.items():
    lo, hi = SMALL.scale_range_for(split)
    assert all(lo <= s <= hi for _, s, _ in items)
  mean_s = {split: np.mean([s for _, s, _ in items]) for split, items in draws.items()}
  assert mean_s["test_cross_area"] > mean_s["train"] + 0.3
  height = {split: np.median(np.concatenate([sc.boxes[sc.box_kind == 0, 4] for sc, _, _ in items]))
            for split, items in draws.items()}
  assert height["test_cross_area"] > 2 * height["train"]


def test_lat_lon_is_the_true_camera_whatever_the_noise():
  # The noise moves the patch, not the camera: every draw, and the cached source's, puts camera 0
  # at the split's reference point.
  want = syn.REFERENCE_LAT_LON["test_cross_area"]
  src = syn.SyntheticSource("test_cross_area", num_samples=2, settings=SMALL, noise="train",
                            epochs=2)
  cached = syn.SyntheticSource("test_cross_area", num_samples=2, settings=SMALL, noise="train",
                               epochs=2, cache=True)
  draws = [s[i] for s in (src, cached) for i in (1, 3)]          # record 1, two noise draws
  assert not np.allclose(draws[0]["gps_noisy"], draws[1]["gps_noisy"])
  for s in draws:
    np.testing.assert_array_equal(s["lat_lon"], want)


def test_source_protocol_and_errors():
  src = syn.SyntheticSource("test_cross_area", num_samples=5, seed=2, settings=SMALL)
  assert len(src) == 5 and "test_cross_area" in repr(src)
  want = syn.sample("test_cross_area", 4, seed=2, settings=SMALL)
  np.testing.assert_array_equal(src[4]["satellite"], want["satellite"])
  with pytest.raises(IndexError):
    src[5]
  with pytest.raises(ValueError, match="split"):
    syn.sample("val", 0)
  with pytest.raises(ValueError, match="split"):
    syn.SyntheticSource("testing")
  # Refused when built, whatever the noise, not when the pipeline asks for the first item.
  for noise in ("train", "eval", "none"):
    with pytest.raises(ValueError, match="split"):
      syn.SyntheticSource("val", num_samples=3, noise=noise)
  for bad in (-1, 2.5):  # (2.5 was accepted, and len() raised a TypeError)
    with pytest.raises(ValueError, match=rf"num_samples must be an integer >= 0, got {bad}"):
      syn.SyntheticSource("train", num_samples=bad)
  with pytest.raises(ValueError, match=r"seed must be an integer >= 0, got -1"):
    syn.SyntheticSource("train", num_samples=3, seed=-1)  # it raised at the first item
  with pytest.raises(ValueError, match="epochs"):
    syn.SyntheticSource("train", num_samples=3, epochs=0)
  # A patch smaller than the noise square cannot hold every camera: named, never silently wrong.
  tiny = syn.SyntheticSettings(image_hw=(14, 28), num_frames=1, sat_size=8)
  with pytest.raises(BadSampleError, match="outside"):
    for index in range(20):
      syn.sample("train", index, settings=tiny)
  # The cached source too, on the same items (it cut a wide patch, which held every camera).
  def said(source, index):
    try:
      source[index]
    except BadSampleError as e:
      return str(e)
  plain, cached = (syn.SyntheticSource("train", 6, settings=tiny, cache=c) for c in (False, True))
  errors = [said(plain, i) for i in range(6)]
  assert any(errors) and errors == [said(cached, i) for i in range(6)]


def test_cached_source_is_the_same_world_rendered_once(monkeypatch):
  # cache=True renders each scene once with a patch wide enough for any prior; after the
  # pipeline's frame the sample is the one of the uncached source (up to one more resampling).
  from satjax.data import pipeline
  st = syn.SyntheticSettings(image_hw=(28, 56), num_frames=2)
  plain = syn.SyntheticSource("train", 3, settings=st, epochs=2)
  cached = syn.SyntheticSource("train", 3, settings=st, epochs=2, cache=True)
  calls = []
  real = syn.render
  monkeypatch.setattr(syn, "render", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
  for i in (1, 4):  # record 1, draws 0 and 1
    a, b = plain[i], cached[i]
    np.testing.assert_array_equal(a["noise"], b["noise"])
    ca, cb = (pipeline.canonicalize(s, 128, 0.8) for s in (a, b))
    for key in ("gps_noisy", "gps_true", "cam_to_world"):
      np.testing.assert_allclose(ca[key], cb[key], atol=1e-4, err_msg=key)
    np.testing.assert_allclose(b["images"] / 255.0, a["images"], atol=1 / 255)
    # The whole patch, its black corners included (the heading turns the uncached square).
    black = [np.all(c["satellite"] == 0, -1) for c in (ca, cb)]
    # Their edges resample otherwise (0.2-0.4 % of the pixels; 0.8-1.1 % a row off, 14 % unmasked).
    assert 0.02 < black[0].mean() and np.mean(black[0] != black[1]) < 0.006
    diff = np.abs(ca["satellite"] - cb["satellite"] / 255.0).mean(-1)
    assert diff.mean() < 0.02, diff.mean()
    # North up the square is the same to the pixel: no row of imagery more, none blacked out.
    north_up = [np.all(pipeline.canonicalize(s, 128, 0.8, "none")["satellite"] == 0, -1)
                for s in (a, b)]
    np.testing.assert_array_equal(north_up[0], north_up[1])
  assert len(calls) == 3  # the uncached source rendered both items, the cached one its scene once
  assert not np.array_equal(cached[1]["gps_noisy"], cached[4]["gps_noisy"])  # fresh noise per epoch
