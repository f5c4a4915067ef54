"""Tests of satjax.data.pipeline on small in-test sources that follow the sample contract, and of
every real source (synthetic and the dataset fixtures) through it."""

import dataclasses
import json
import re

import cv2
import grain
import jax
import ml_collections
import numpy as np
import pytest

from satjax.data import BadSampleError, geo, pipeline

H, W, SAT = 48, 64, 32
K = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])


def _pose(x: float, y: float) -> np.ndarray:
  return geo.level_camera_to_world((x, y), 1.5, 0.0)


class FakeSource:
  """n samples; sample i has views_of(i) frames whose pixels and pose x encode (i, frame). The prior
  is the satellite frame's origin and axes, so the pipeline's frame is the source's."""

  def __init__(self, n, views_of=lambda i: 3, bad=(), outside=(), tag=0.0):
    self.n, self.views_of, self.bad, self.outside, self.tag = n, views_of, set(bad), set(outside), tag

  def __len__(self):
    return self.n

  def __getitem__(self, i):
    if i in self.bad:
      raise BadSampleError(f"/data/drive_0001/image_02/frame_{i:06d}.png: corrupt")
    m = self.views_of(i)
    rng = np.random.default_rng(i)
    images = rng.random((m, H, W, 3), dtype=np.float32)
    images[:, 0, 0, 0] = i / self.n
    x = 100.0 if i in self.outside else 0.0
    poses = np.stack([_pose(x + f, self.tag) for f in range(m)])
    return dict(
        images=images, depth=rng.random((m, H, W), dtype=np.float32) + 1.0,
        intrinsics=np.stack([K] * m), cam_to_world=poses,
        satellite=rng.random((SAT, SAT, 3), dtype=np.float32), meters_per_pixel=0.5,
        gps_noisy=np.zeros(3), gps_true=geo.ground_pose(poses[0]),
        lat_lon=np.array([49.0 + i * 1e-5, 8.4]))


def _config(**overrides):
  """Half-size images; the 16 m FakeSource patch at 1 m/px."""
  cfg = pipeline.default_config()
  cfg.image_size, cfg.satellite_size, cfg.batch_size = (H // 2, W // 2), SAT // 2, 4
  cfg.meters_per_pixel = 1.0
  cfg.update(overrides)
  return cfg


def _indices(ds, epochs_of_batches=None):
  out = []
  for i, batch in enumerate(ds):
    if epochs_of_batches is not None and i == epochs_of_batches:
      break
    out.extend(batch["index"][batch["sample_mask"]].tolist())
  return out


def _one_epoch(source, shard=(0, 1), **overrides):
  cfg = _config(num_epochs=1, drop_remainder=False, **overrides)
  return _indices(pipeline.build_dataset(source, cfg, shard_index=shard[0], shard_count=shard[1]))


def test_same_seed_same_order_and_each_epoch_reshuffled():
  src = FakeSource(24)
  a, b, c = _one_epoch(src, seed=3), _one_epoch(src, seed=3), _one_epoch(src, seed=4)
  assert a == b
  assert a != c
  assert sorted(a) == list(range(24)) and sorted(c) == list(range(24))
  assert a != list(range(24))
  two = _indices(pipeline.build_dataset(src, _config(seed=3, num_epochs=2), shard_count=1), 12)
  assert two[:24] == a and sorted(two[24:]) == list(range(24)) and two[24:] != a
  assert _one_epoch(src, shuffle=False) == list(range(24))


@pytest.mark.parametrize("n", [30, 31])
def test_host_shards_disjoint_and_covering(n):
  src = FakeSource(n)
  shards = [_one_epoch(src, shard=(h, 3), batch_size=6) for h in range(3)]
  assert sum(len(s) for s in shards) == n
  assert sorted(sum(shards, [])) == list(range(n))
  assert all(len(s) >= n // 3 for s in shards)


def test_a_sample_is_transformed_alike_on_one_host_or_many():
  # Random views and crops depend on the record, not on its place in a host's stream: the same
  # global batch, whatever the number of hosts (multi-host training matches a single process).
  src = FakeSource(12, views_of=lambda i: 3)
  cfg = _config(num_epochs=1, batch_size=4, random_views=True, random_crop=True, min_views=1)
  by_index = lambda batches: {int(i): (b["view_mask"][k].sum(), b["images"][k].sum())
                              for b in batches for k, i in enumerate(b["index"])}
  one = by_index(pipeline.build_dataset(src, cfg, shard_index=0, shard_count=1))
  two = {**by_index(pipeline.build_dataset(src, cfg, shard_index=0, shard_count=2)),
         **by_index(pipeline.build_dataset(src, cfg, shard_index=1, shard_count=2))}
  assert one.keys() == two.keys() == set(range(12))
  for i in one:
    assert one[i][0] == two[i][0] and np.isclose(one[i][1], two[i][1]), i
  assert len({int(v[0]) for v in one.values()}) > 1  # the views are random at all


def test_every_pass_draws_new_views_and_crops_the_first_keeps_its_own():
  # A stream repeated past one pass (num_epochs > 1, or -1 with total_steps beyond a pass) sees
  # each record again: its views and crops are drawn anew, alike on one host or two, while the
  # first pass draws what a one-pass stream draws.
  n = 12
  src = FakeSource(n, views_of=lambda i: 3)
  cfg = dict(batch_size=4, random_views=True, random_crop=True, min_views=1)
  draws = lambda b, k: (int(b["view_mask"][k].sum()), float(b["images"][k].sum()))

  def passes(shard_count):
    out = [{}, {}]
    for h in range(shard_count):
      ds = pipeline.build_dataset(src, _config(**cfg, num_epochs=2), shard_index=h,
                                  shard_count=shard_count)
      for i, b in enumerate(ds):
        for k, index in enumerate(b["index"].tolist()):
          out[i * 4 // n][index] = draws(b, k)  # host batches of 4 // shard_count
    return out

  one_host, two_hosts = passes(1), passes(2)
  one_pass = {int(index): draws(b, k)
              for b in pipeline.build_dataset(src, _config(**cfg, num_epochs=1))
              for k, index in enumerate(b["index"])}
  assert one_pass.keys() == set(range(n))
  for first, second in (one_host, two_hosts):
    assert first.keys() == second.keys() == one_pass.keys()
    assert all(np.isclose(first[i][1], one_pass[i][1]) for i in range(n))
    redrawn = sum(not np.isclose(first[i][1], second[i][1]) for i in range(n))
    assert redrawn >= n // 2, redrawn  # few crops and view counts to draw from: some coincide
  assert all(np.isclose(one_host[1][i][1], two_hosts[1][i][1]) for i in range(n))


def _blob(K_, point, shape, sigma):
  """A Gaussian blob centred where K projects `point`, in continuous pixel coordinates (pixel (i, j)
  spans [j, j+1) x [i, i+1), as the synthetic world renders)."""
  u, v, w = K_ @ point
  ys, xs = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
  g = np.exp(-((xs - u / w) ** 2 + (ys - v / w) ** 2) / (2 * sigma ** 2)).astype(np.float32)
  return np.repeat(g[..., None], 3, axis=-1)


def _centroid(image):
  g = image[..., 0].astype(np.float64)
  g = np.where(g > 0.05 * g.max(), g, 0.0)
  ys, xs = np.mgrid[0:g.shape[0], 0:g.shape[1]] + 0.5
  return np.array([(g * xs).sum(), (g * ys).sum()]) / g.sum()


def _project(K_, point):
  p = K_ @ point
  return p[:2] / p[2]


@pytest.mark.parametrize("in_hw,out_hw", [((240, 320), (60, 100)), ((240, 320), (112, 224)),
                                          ((90, 120), (150, 150)), ((120, 400), (64, 96))])
def test_resize_crop_keeps_projection_on_content(in_hw, out_hw):
  rng = np.random.default_rng(0)
  K_ = np.array([[0.8 * in_hw[1], 0.0, 0.52 * in_hw[1]], [0.0, 0.8 * in_hw[1], 0.47 * in_hw[0]],
                 [0, 0, 1]])
  scale = max(out_hw[0] / in_hw[0], out_hw[1] / in_hw[1])
  sigma = 3.0 / min(scale, 1.0)  # at least 3 px in the output
  for trial in range(4):
    point = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), 1.0]) * rng.uniform(2, 20)
    image = _blob(K_, point, in_hw, sigma)
    depth = np.full(in_hw, 7.0, np.float32)
    out, K_out, _, out_depth = pipeline.resize_and_crop(image, K_, out_hw,
                                                        None if trial == 0 else rng, depth=depth)
    assert out.shape == (*out_hw, 3) and out_depth.shape == out_hw
    np.testing.assert_allclose(_centroid(out), _project(K_out, point), atol=0.1)
    np.testing.assert_array_equal(out_depth, 7.0)


def test_pipeline_intrinsics_follow_random_crop():
  """End to end: for every view the batch's intrinsics project the point onto its blob."""
  point = np.array([0.3, -0.2, 4.0])

  class BlobSource(FakeSource):
    def __getitem__(self, i):
      sample = super().__getitem__(i)
      sample["images"] = np.stack([_blob(K, point, (H, W), 2.0)] * len(sample["images"]))
      return sample

  cfg = _config(image_size=(32, 32), random_crop=True, random_views=False)
  batch = next(iter(pipeline.build_dataset(BlobSource(8), cfg, shard_count=1)))
  found = set()
  for b in range(cfg.batch_size):
    for v in range(cfg.num_views):
      uv = _project(batch["intrinsics"][b, v].astype(np.float64), point)
      np.testing.assert_allclose(_centroid(batch["images"][b, v]), uv, atol=0.15)
      found.add(round(float(uv[0]), 2))
  assert len(found) > 1, "random crops should differ between views"


def test_batch_shapes_static_across_n():
  src = FakeSource(40, views_of=lambda i: 1 + i % 3)
  cfg = _config(num_epochs=1, drop_remainder=False, batch_size=5)
  shapes, counts = set(), set()
  for batch in pipeline.build_dataset(src, cfg, shard_count=1):
    shapes.add(tuple((k, v.shape, v.dtype.str) for k, v in batch.items() if k != "stats"))
    for b in range(5):
      n = int(batch["view_mask"][b].sum())
      counts.add(n)
      assert batch["view_mask"][b, :n].all() and not batch["view_mask"][b, n:].any()
      assert n <= 1 + batch["index"][b] % 3
      xs = batch["cam_to_world"][b, :n, 0, 3]
      np.testing.assert_array_equal(xs, np.arange(n))  # the first n frames, in order
      np.testing.assert_allclose(batch["gps_true"][b], geo.ground_pose(batch["cam_to_world"][b, 0]),
                                 atol=1e-6)  # slot 0 is the query camera
      assert not batch["images"][b, n:].any() and not batch["depth"][b, n:].any()
      np.testing.assert_array_equal(batch["intrinsics"][b, n:], batch["intrinsics"][b, n - 1:n]
                                    .repeat(3 - n, 0))
  assert len(shapes) == 1
  assert {k: shape for k, shape, _ in shapes.pop()}["images"] == (5, 3, H // 2, W // 2, 3)
  assert counts == {1, 2, 3}


def test_fixed_n_per_config_skips_short_samples():
  src = FakeSource(12, views_of=lambda i: 1 + i % 3)
  cfg = _config(num_views=2, min_views=2, num_epochs=1, drop_remainder=False, skip_bad_samples=True)
  ds = pipeline.build_dataset(src, cfg, shard_count=1)
  batches = list(ds)
  assert all(b["view_mask"].shape == (4, 2) for b in batches)
  assert all(b["view_mask"][b["sample_mask"]].all() for b in batches)
  assert sum(int(b["stats"]["num_skipped"]) for b in batches) == 4  # the 1-view samples
  with pytest.raises(BadSampleError, match=r"source\[\d+\]: has 1 views"):
    list(pipeline.build_dataset(src, _config(num_views=2, min_views=2), shard_count=1))


@pytest.mark.parametrize("weights", [(3.0, 1.0), (1.0, 4.0)])
def test_mixture_follows_weights(weights):
  sources = {"synthetic": FakeSource(50, tag=1.0), "kitti": FakeSource(30, tag=2.0)}
  cfg = _config(batch_size=8, seed=1)
  it = iter(pipeline.build_dataset(sources, cfg, weights=dict(zip(sources, weights)),
                                   shard_count=1))
  ids, idx = [], {0: [], 1: []}
  for _ in range(50):
    batch = next(it)
    ids.extend(batch["source_id"].tolist())
    assert abs(batch["source_id"].sum() - 8 * weights[1] / sum(weights)) <= 1  # stratified
    for s, i, y in zip(batch["source_id"], batch["index"], batch["cam_to_world"][:, 0, 1, 3]):
      idx[int(s)].append(int(i))
      assert y == (1.0 if s == 0 else 2.0)  # the sample really comes from that source
  frac = np.mean(np.array(ids) == 1)
  assert abs(frac - weights[1] / sum(weights)) < 0.03
  assert idx[1][:30] != sorted(idx[1][:30])  # each source shuffled
  assert sorted(idx[1][:30]) == list(range(30))  # and a full epoch before repeating


def _assert_batches_equal(a, b):
  assert a.keys() == b.keys()
  for key in a:
    if key == "stats":
      assert a[key] == b[key]
    else:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _resume_config():
  return _config(seed=7, num_threads=2, prefetch_buffer_size=4, skip_bad_samples=True)


def _resume_sources():
  return {"a": FakeSource(10, views_of=lambda i: 1 + i % 3, bad=[3]), "b": FakeSource(7, tag=1.0)}


def test_resume_from_state_is_exact():
  weights = {"a": 2.0, "b": 1.0}
  ds = pipeline.build_dataset(_resume_sources(), _resume_config(), weights=weights, shard_count=1)
  it = iter(ds)
  reference = [next(it) for _ in range(10)]  # several epochs of both sources

  it = iter(pipeline.build_dataset(_resume_sources(), _resume_config(), weights=weights,
                                   shard_count=1))
  for _ in range(4):
    next(it)
  state = json.loads(json.dumps(it.get_state()))
  fresh = iter(pipeline.build_dataset(_resume_sources(), _resume_config(), weights=weights,
                                      shard_count=1))
  fresh.set_state(state)
  for k in range(4, 10):
    _assert_batches_equal(next(fresh), reference[k])
  assert sum(int(b["stats"]["num_skipped"]) for b in reference) > 0


def test_resume_through_orbax_checkpoint(tmp_path):
  ocp = pytest.importorskip("orbax.checkpoint")
  ds = pipeline.build_dataset(_resume_sources(), _resume_config(), shard_count=1)
  it = iter(ds)
  for _ in range(3):
    next(it)
  with ocp.CheckpointManager(tmp_path / "ckpt", item_names=("data",)) as manager:
    manager.save(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    manager.wait_until_finished()
  expected = [next(it) for _ in range(3)]
  restored = iter(pipeline.build_dataset(_resume_sources(), _resume_config(), shard_count=1))
  with ocp.CheckpointManager(tmp_path / "ckpt", item_names=("data",)) as manager:
    manager.restore(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(restored)))
  for want in expected:
    _assert_batches_equal(next(restored), want)


def test_skip_bad_samples_counts_and_skips_else_raises_naming_the_file():
  src = FakeSource(20, bad=[2, 11, 17])
  cfg = _config(num_epochs=1, drop_remainder=False, skip_bad_samples=True)
  batches = list(pipeline.build_dataset(src, cfg, shard_count=1))
  seen = sum((b["index"][b["sample_mask"]].tolist() for b in batches), [])
  assert sorted(seen) == sorted(set(range(20)) - {2, 11, 17})
  assert sum(int(b["stats"]["num_skipped"]) for b in batches) == 3
  assert all(b["images"].shape[0] == 4 for b in batches)
  with pytest.raises(BadSampleError, match=r"source\[(2|11|17)\]: /data/drive_0001/image_02/frame_0000"):
    list(pipeline.build_dataset(src, _config(num_epochs=1), shard_count=1))


def test_a_source_all_bad_stops_a_repeated_stream_naming_its_first_and_last_bad_sample():
  """Were every record bad, a repeated stream would skip forever, or a mixture train without that
  source: a run of a source's samples, all bad, stops it at two passes' worth of it (or
  MAX_BAD_IN_A_ROW). A lone good record is enough to go on, wherever the reshuffles put it."""
  cfg = _config(num_epochs=-1, skip_bad_samples=True)
  with pytest.raises(pipeline.NoGoodSampleError,
                     match=r"^12 samples of a source in a row.*The first, source\[\d\]: /data.*the "
                           r"last, source\[\d\]: /data/drive_0001/image_02/frame_00000\d.png"):
    next(iter(pipeline.build_dataset(FakeSource(6, bad=range(6)), cfg, shard_count=1)))
  n = pipeline.MAX_BAD_IN_A_ROW  # a long source stops there, not two passes (2n) on
  with pytest.raises(pipeline.NoGoodSampleError, match=rf"^{n} samples"):
    next(iter(pipeline.build_dataset(FakeSource(n, bad=range(n)), cfg, shard_count=1)))
  with pytest.raises(pipeline.NoGoodSampleError, match=r"^6 samples"):  # 3 records per pass
    next(iter(pipeline.build_dataset(FakeSource(6, bad=range(6)), cfg, shard_index=1,
                                     shard_count=2)))
  one_good = iter(pipeline.build_dataset(FakeSource(6, bad=range(1, 6)), cfg, shard_count=1))
  for _ in range(10):  # record 0 of 40 passes, up to 10 bad samples between two of them
    batch = next(one_good)
    assert batch["index"].tolist() == [0] * 4 and batch["sample_mask"].all()
  mixed = iter(pipeline.build_dataset({"good": FakeSource(3), "bad": FakeSource(6, bad=range(6))},
                                      cfg, shard_count=1))
  with pytest.raises(pipeline.NoGoodSampleError, match=r"^12 samples of a source.*the last, bad\["):
    for _ in range(10):
      next(mixed)


class FileSource(FakeSource):
  """Images and depth as files on disk; some of them missing, truncated or garbage."""

  def __init__(self, root, n):
    super().__init__(n, views_of=lambda i: 1)
    self.root = root
    for i in range(n):
      image = (np.random.default_rng(i).random((H, W, 3)) * 255).astype(np.uint8)
      cv2.imwrite(str(root / f"{i:03d}.png"), image)
      cv2.imwrite(str(root / f"{i:03d}.jpg"), image)
      cv2.imwrite(str(root / f"d{i:03d}.png"), np.full((H, W), 256 * 5 + 128, np.uint16))
    (root / "003.png").write_bytes((root / "003.png").read_bytes()[:300])  # truncated
    (root / "005.png").write_bytes(b"not an image at all" * 10)  # corrupt
    (root / "007.png").unlink()  # missing
    (root / "009.jpg").write_bytes((root / "009.jpg").read_bytes()[:-200])  # truncated JPEG
    (root / "011.png").write_bytes(b"")  # a half-copied dataset's empty file

  def __getitem__(self, i):
    sample = super().__getitem__(i)
    sample["images"] = [self.root / f"{i:03d}.{'jpg' if i == 9 else 'png'}"]
    sample["depth"] = [str(self.root / f"d{i:03d}.png")]
    return sample


def test_decode_from_files_and_bad_files(tmp_path):
  src = FileSource(tmp_path, 12)
  cfg = _config(num_epochs=1, drop_remainder=False, skip_bad_samples=True, image_size=(H, W),
                random_crop=False, shuffle=False)
  batches = list(pipeline.build_dataset(src, cfg, shard_count=1))
  assert sum(int(b["stats"]["num_skipped"]) for b in batches) == 5
  first = batches[0]
  expected = cv2.cvtColor(cv2.imread(str(tmp_path / "000.png")), cv2.COLOR_BGR2RGB) / 255.0
  np.testing.assert_allclose(first["images"][0, 0], expected, atol=1e-6)
  np.testing.assert_allclose(first["depth"][0, 0], 5.5)
  good = sum((b["index"][b["sample_mask"]].tolist() for b in batches), [])
  assert good == [0, 1, 2, 4, 6, 8, 10]

  strict = _config(num_epochs=1, shuffle=False, image_size=(H, W))
  for i, what in [(3, "truncated PNG"), (5, "cannot be decoded"), (7, "not found"),
                  (9, "truncated JPEG"), (11, "empty file \\(0 bytes\\)")]:
    with pytest.raises(BadSampleError, match=rf"{i:03d}\.(png|jpg).*{what}"):
      pipeline.load_image(tmp_path / f"{i:03d}.{'jpg' if i == 9 else 'png'}")
  with pytest.raises(BadSampleError, match=r"source\[3\].*003\.png: truncated PNG"):
    list(pipeline.build_dataset(src, strict, shard_count=1))


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
  """The JPEG with an APP1 Exif segment holding only the Orientation tag (0x0112), big-endian."""
  tiff = (b"MM\x00\x2a\x00\x00\x00\x08" + (1).to_bytes(2, "big")
          + b"\x01\x12\x00\x03" + (1).to_bytes(4, "big") + orientation.to_bytes(2, "big") + b"\0\0"
          + b"\0\0\0\0")
  body = b"Exif\x00\x00" + tiff
  return jpeg[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + jpeg[2:]


def test_images_decode_as_stored_and_depth_pngs_must_be_16_bit(tmp_path):
  # An Exif orientation would turn the pixels away from the grid that K and the depth describe.
  image = np.zeros((40, 80, 3), np.uint8)
  image[:, :40, 2] = 255  # the left half red (BGR)
  jpeg = _with_exif_orientation(cv2.imencode(".jpg", image)[1].tobytes(), 6)  # "turn 90 degrees"
  assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (80, 40)
  decoded = pipeline.load_image(jpeg)
  assert decoded.shape == (40, 80, 3)
  assert decoded[:, :40, 0].mean() > 0.9 and decoded[:, 40:, 0].mean() < 0.1
  # An 8-bit depth PNG would be divided by 256 like a 16-bit one, 256x too near.
  path = tmp_path / "depth8.png"
  cv2.imwrite(str(path), np.full((4, 6), 200, np.uint8))
  with pytest.raises(BadSampleError, match=r"depth8\.png: a depth PNG must be 16-bit .* uint8"):
    pipeline.load_depth(str(path))


def test_ground_truth_outside_satellite_is_skipped_or_raises():
  src = FakeSource(12, outside=[4, 8])
  cfg = _config(num_epochs=1, drop_remainder=False, skip_bad_samples=True)
  batches = list(pipeline.build_dataset(src, cfg, shard_count=1))
  seen = sum((b["index"][b["sample_mask"]].tolist() for b in batches), [])
  assert 4 not in seen and 8 not in seen and len(seen) == 10
  assert sum(int(b["stats"]["num_skipped"]) for b in batches) == 2
  with pytest.raises(BadSampleError, match=r"source\[(4|8)\]: ground-truth camera .* outside the "
                                           r"satellite patch"):
    list(pipeline.build_dataset(src, _config(num_epochs=1), shard_count=1))


def test_satellite_is_resampled_to_the_config_resolution():
  """0.5 m/px in, 1 m/px out: the INTER_AREA average of the source patch (the prior is the origin
  and the axes of the source frame, so the warp after it is the identity)."""
  src = FakeSource(4)
  cfg = _config(shuffle=False, num_epochs=1)
  batch = next(iter(pipeline.build_dataset(src, cfg, shard_count=1)))
  assert batch["satellite"].shape == (4, SAT // 2, SAT // 2, 3)
  np.testing.assert_array_equal(batch["meters_per_pixel"], 1.0)
  for b, i in enumerate(batch["index"]):
    want = cv2.resize(src[i]["satellite"], (SAT // 2, SAT // 2), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(batch["satellite"][b], want, atol=1e-6)


def test_global_batch_is_sharded_over_data_axis():
  assert jax.device_count() == 8
  mesh = jax.make_mesh((8,), ("data",), axis_types=(jax.sharding.AxisType.Explicit,))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  batch = next(iter(pipeline.build_dataset(FakeSource(20), _config(batch_size=16), shard_count=1)))
  out = pipeline.make_global_batch(batch, sharding)
  assert out["images"].shape == (16, 3, H // 2, W // 2, 3)
  for key in ("images", "view_mask", "index", "lat_lon", "sample_mask"):
    assert out[key].sharding == sharding, key
    assert out[key].sharding.spec == jax.sharding.PartitionSpec("data")
    shards = out[key].addressable_shards
    assert len(shards) == 8 and {s.data.shape[0] for s in shards} == {2}
  assert out["lat_lon"].dtype == np.float32 and out["index"].dtype == np.int32
  np.testing.assert_array_equal(np.asarray(out["images"]), batch["images"])
  assert out["stats"] is batch["stats"]


@pytest.mark.parametrize("size", [(28,), 28, "28x56", (28, 56.0), (0, 56)])
def test_image_size_must_be_height_and_width_in_pixels(size):
  # A config of the user's own, whose image_size was never a tuple: its field is not typed.
  cfg = ml_collections.ConfigDict({**_config().to_dict(), "image_size": size})
  with pytest.raises(ValueError, match=r"config.data.image_size must be \(height, width\)"):
    pipeline.build_dataset(FakeSource(4), cfg)


def test_batch_size_must_divide_hosts():
  with pytest.raises(ValueError, match="not divisible"):
    pipeline.build_dataset(FakeSource(20), _config(batch_size=5), shard_index=0, shard_count=2)


def test_multiprocessing_workers_resume_exactly():
  """mp_prefetch: two worker processes give the batches of none, and the state rewinds them to the
  same batches (in place, to spawn the workers once: a fresh iterator restores the same way, as
  the orbax test shows). A finite stream ends as it does without workers: one short batch."""
  source = FakeSource(10, bad=[2])
  cfg = _config(seed=5, skip_bad_samples=True, drop_remainder=False, num_epochs=1, batch_size=2)
  without = list(pipeline.build_dataset(source, cfg, shard_count=1))
  cfg.num_workers, cfg.worker_buffer_size = 2, 1
  it = iter(pipeline.build_dataset(source, cfg, shard_count=1))
  try:
    for _ in range(2):
      next(it)
    state = json.loads(json.dumps(it.get_state()))
    assert len(state["parent"]["iterators_in_use_states"]) == 2  # one state per worker process
    expected = [next(it) for _ in range(3)]
    with pytest.raises(StopIteration):
      next(it)
    it.set_state(state)
    for want in expected:
      _assert_batches_equal(next(it), want)
  finally:
    it.close()
  assert len(without) == 5  # 9 good samples in batches of 2
  for got, want in zip(without[2:], expected):
    _assert_batches_equal(got, want)
  seen = sum((b["index"][b["sample_mask"]].tolist() for b in without), [])
  assert 2 not in seen and sorted(seen) == [0, 1, 3, 4, 5, 6, 7, 8, 9]


def test_synthetic_world_through_the_pipeline():
  synthetic = pytest.importorskip("satjax.data.synthetic")
  source = synthetic.SyntheticSource("train", num_samples=4, seed=0)
  raw = source[0]
  cfg = _config(image_size=(56, 112), satellite_size=64, meters_per_pixel=1.6, batch_size=2,
                shuffle=False, random_views=False, random_crop=True, extra_keys=("noise", "scale"),
                extra_view_keys=("semantic",))
  batch = next(iter(pipeline.build_dataset(source, cfg, shard_count=1)))
  assert batch["images"].shape == (2, 3, 56, 112, 3) and batch["semantic"].shape == (2, 3, 56, 112)
  assert batch["view_mask"].all()
  np.testing.assert_allclose(batch["intrinsics"][0, :, :2, :2], raw["intrinsics"][:, :2, :2] / 2)
  np.testing.assert_array_equal(batch["meters_per_pixel"], np.float32(1.6))
  np.testing.assert_array_equal(batch["noise"][0], raw["noise"])
  # Heading-aligned: the prior is the origin facing +x; the truth moved rigidly with the poses.
  np.testing.assert_allclose(batch["gps_noisy"][0], 0, atol=1e-6)
  np.testing.assert_allclose(batch["gps_true"][0], geo.ground_pose(batch["cam_to_world"][0, 0]),
                             atol=1e-5)
  want = pipeline.canonicalize(raw, 64, 1.6)["cam_to_world"]
  np.testing.assert_allclose(batch["cam_to_world"][0], want, atol=1e-6)
  # the depth and the label maps went through the same crop: no depth in the sky
  assert not (batch["depth"] > 0)[batch["semantic"] == synthetic.SKY].any()
  assert (batch["depth"] > 0).any()


# ---------------------------------------------------------------------------------------------
# Value checks


def _nan_image(s):
  s["images"][1, 3, 4, 0] = np.nan


def _scale_255(s):
  s["images"] = s["images"] * 255.0


def _negative_depth(s):
  s["depth"][0, 5, 5] = -0.5


def _inf_depth(s):
  s["depth"][2, 0, 0] = np.inf


def _nan_satellite(s):
  s["satellite"][0, 0, 2] = np.nan


def _sheared_pose(s):
  s["cam_to_world"][1, 0, 1] = 0.3


def _nan_prior(s):
  s["gps_noisy"] = np.array([0.0, np.nan, 0.0])


def _short_depth(s):
  s["depth"] = list(s["depth"])
  s["depth"][1] = s["depth"][1][:-2]


def _set(key, value):
  def spoil(s):
    s[key] = value(s) if callable(value) else value
  return spoil


def _flat_camera(s):
  s["intrinsics"] = s["intrinsics"].copy()
  s["intrinsics"][2, 0, 0] = -s["intrinsics"][2, 0, 0]


SPOILERS = {1: (_nan_image, "images[1]"), 2: (_scale_255, "images[0]"),
            3: (_negative_depth, "depth[0]"), 4: (_inf_depth, "depth[2]"),
            5: (_nan_satellite, "satellite"), 6: (_sheared_pose, "cam_to_world[1]"),
            7: (_nan_prior, "gps_noisy"), 8: (_short_depth, "depth[1]"),
            9: (_set("meters_per_pixel", 0.0), "meters_per_pixel"),
            10: (_set("meters_per_pixel", np.nan), "meters_per_pixel"),
            11: (_set("intrinsics", lambda s: np.zeros_like(s["intrinsics"])), "intrinsics[0]"),
            12: (_flat_camera, "intrinsics[2]"),
            13: (_set("depth", lambda s: (s["depth"] * 256).astype(np.uint16)), "depth[0]"),
            14: (_set("gps_noisy", np.zeros(2)), "gps_noisy"),
            15: (_set("intrinsics", lambda s: np.tile(np.eye(4), (len(s["images"]), 1, 1))),
                 "intrinsics"),
            16: (_set("gps_true", lambda s: s["gps_true"] + [5.0, 0.0, 0.0]), "gps_true"),
            17: (_set("lat_lon", np.array([np.nan, 8.4])), "lat_lon"),
            18: (lambda s: s.pop("lat_lon"), "missing key(s) ['lat_lon']"),
            # No pixels at all (a crop outside its image): np.min raised a plain ValueError.
            19: (_set("images", lambda s: [s["images"][0], s["images"][1][:0], *s["images"][2:]]),
                 "images[1]"),
            20: (_set("satellite", np.zeros((0, 0, 3), np.float32)), "satellite"),
            # Integers in [0, 1] (or bools) passed as floats: their scale is anyone's guess.
            21: (_set("images", lambda s: np.round(s["images"]).astype(np.int64)), "images[0]"),
            22: (_set("satellite", lambda s: s["satellite"] > 0.5), "satellite")}


class SpoiledSource(FakeSource):
  def __getitem__(self, i):
    sample = super().__getitem__(i)
    if i in SPOILERS:
      SPOILERS[i][0](sample)
    return sample


def test_bad_values_are_bad_samples_naming_source_index_and_key():
  src = SpoiledSource(24)
  cfg = _config(num_epochs=1, drop_remainder=False, skip_bad_samples=True, random_views=False)
  batches = list(pipeline.build_dataset(src, cfg, shard_count=1))
  seen = sum((b["index"][b["sample_mask"]].tolist() for b in batches), [])
  assert sorted(seen) == [i for i in range(len(src)) if i not in SPOILERS]
  assert sum(int(b["stats"]["num_skipped"]) for b in batches) == len(SPOILERS)
  strict = _config(num_epochs=1, shuffle=False, random_views=False)
  for i, (_, key) in SPOILERS.items():
    one = {"kitti": _Only(src, i)}
    with pytest.raises(BadSampleError, match=rf"^kitti\[0\]: {re.escape(key)}[: ]"):
      list(pipeline.build_dataset(one, strict, shard_count=1))
  with pytest.raises(BadSampleError, match=r"source\[0\]: images\[0\]: values span \[[\d.]+, "
                                           r"25\d[\d.]*\], expected finite and in \[0, 1\]; "
                                           r"0..255 values\? divide by 255"):
    list(pipeline.build_dataset(_Only(src, 2), strict, shard_count=1))
  with pytest.raises(BadSampleError, match=r"images\[1\]: 1 non-finite values, the first at "
                                           r"\(3, 4, 0\)"):
    list(pipeline.build_dataset(_Only(src, 1), strict, shard_count=1))


class _Only:
  """Sample i of a source as a source of length 1."""

  def __init__(self, source, i):
    self.source, self.i = source, i

  def __len__(self):
    return 1

  def __getitem__(self, index):
    return self.source[self.i]


# ---------------------------------------------------------------------------------------------
# canonicalize: one satellite frame and resolution


def _gaussian_marks(size, m, marks, sigma_px=1.5):
  """(size, size, 3) black patch at m metres per pixel with a Gaussian blob per channel c at the
  metric point marks[c] of its satellite frame."""
  patch = np.zeros((size, size, 3), np.float32)
  rows, cols = np.mgrid[:size, :size] + 0.5
  for c, (x, y) in enumerate(marks):
    u, v = size / 2 + x / m, size / 2 - y / m
    patch[..., c] = np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * sigma_px ** 2))
  return patch


def _channel_centroids(patch):
  rows, cols = np.mgrid[:patch.shape[0], :patch.shape[1]] + 0.5
  w = patch.astype(np.float64)
  return np.stack([[(w[..., c] * cols).sum(), (w[..., c] * rows).sum()] / w[..., c].sum()
                   for c in range(patch.shape[-1])])


@pytest.mark.parametrize("out_size,out_mpp", [(64, 0.75), (96, 0.25)])   # shrink, enlarge
def test_canonicalize_puts_a_metric_point_where_the_frame_says(out_size, out_mpp):
  """Marks 10 m ahead of the prior, 6 m to its left and 4 m behind-right: with heading alignment
  they land right of, above and below-left of the patch centre, whatever the source's axes."""
  prior = np.array([3.0, -2.0, 2.4])                         # yaw past 90 deg: axes turn a lot
  fwd, left = np.array([np.cos(prior[2]), np.sin(prior[2])]), np.array([-np.sin(prior[2]),
                                                                        np.cos(prior[2])])
  marks = [prior[:2] + 10 * fwd, prior[:2] + 6 * left, prior[:2] - 4 * fwd - 4 * left]
  truth = geo.level_camera_to_world(marks[0], 1.6, prior[2] + 0.1)
  sample = dict(satellite=_gaussian_marks(100, 0.5, marks), meters_per_pixel=np.float32(0.5),
                gps_noisy=prior, gps_true=geo.ground_pose(truth), cam_to_world=truth[None])
  c, k = out_size / 2, 1 / out_mpp
  for alignment, want in [
      ("heading", [(c + 10 * k, c), (c, c - 6 * k), (c - 4 * k, c + 4 * k)]),
      ("none", [(c + (p[0] - prior[0]) * k, c - (p[1] - prior[1]) * k) for p in marks])]:
    out = pipeline.canonicalize(sample, out_size, out_mpp, alignment)
    assert out["satellite"].shape == (out_size, out_size, 3)
    assert out["meters_per_pixel"] == np.float32(out_mpp)
    np.testing.assert_allclose(_channel_centroids(out["satellite"]), want, atol=0.1)
    turn = prior[2] if alignment == "heading" else 0.0
    np.testing.assert_allclose(out["gps_noisy"], [0, 0, prior[2] - turn], atol=1e-6)
    # The camera standing on the first mark: where that mark is, in metres, turned with the frame.
    x, y, yaw = out["gps_true"]
    np.testing.assert_allclose([c + x / out_mpp, c - y / out_mpp], want[0], atol=1e-4)
    np.testing.assert_allclose(yaw, 0.1 + prior[2] - turn, atol=1e-6)
    np.testing.assert_allclose(out["gps_true"], geo.ground_pose(out["cam_to_world"][0]), atol=1e-5)
    np.testing.assert_allclose(out["canonical_to_source"] @ out["cam_to_world"][0], truth,
                               atol=1e-5)
  # User data to predict on has a prior and a patch only.
  bare = {k: sample[k] for k in ("satellite", "meters_per_pixel", "gps_noisy")}
  out = pipeline.canonicalize(bare, out_size, out_mpp)
  assert "gps_true" not in out and "cam_to_world" not in out
  np.testing.assert_allclose(_channel_centroids(out["satellite"])[0], (c + 10 * k, c), atol=0.1)
  with pytest.raises(ValueError, match="alignment"):
    pipeline.canonicalize(sample, out_size, out_mpp, "north")


def test_canonicalize_keeps_poses_rigid():
  rng = np.random.default_rng(0)
  pitch = np.eye(4)
  pitch[1:3, 1:3] = [[np.cos(0.2), -np.sin(0.2)], [np.sin(0.2), np.cos(0.2)]]
  poses = np.stack([geo.level_camera_to_world(rng.uniform(-20, 20, 2), 1.7, rng.uniform(-3, 3))
                    @ (pitch if k == 1 else np.eye(4)) for k in range(3)])
  sample = dict(satellite=np.zeros((64, 64, 3), np.float32), meters_per_pixel=np.float32(1.0),
                gps_noisy=np.array([5.0, -7.0, -3.0]), gps_true=geo.ground_pose(poses[0]),
                cam_to_world=poses.astype(np.float32))
  out = pipeline.canonicalize(sample, 32, 1.5)
  T = out["cam_to_world"].astype(np.float64)
  R = T[:, :3, :3]
  np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (3, 3, 3)),
                             atol=1e-6)
  np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
  np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (3, 4)))
  for k in (1, 2):  # relative poses, heights and distances do not move
    np.testing.assert_allclose(np.linalg.inv(T[0]) @ T[k], np.linalg.inv(poses[0]) @ poses[k],
                               atol=1e-4)
  np.testing.assert_allclose(T[:, 2, 3], poses[:, 2, 3], atol=1e-6)
  np.testing.assert_allclose(out["gps_true"], geo.ground_pose(T[0]), atol=1e-5)


def test_two_native_resolutions_give_the_same_model_input():
  """One synthetic scene rendered at 0.8 m/px x 128 px and at 0.4 m/px x 256 px (the same 102.4 m):
  the same extent, poses and priors after the pipeline's frame, and near-identical patches."""
  synthetic = pytest.importorskip("satjax.data.synthetic")
  coarse = synthetic.SyntheticSettings(image_hw=(28, 56), num_frames=2)
  fine = dataclasses.replace(coarse, sat_size=256, meters_per_pixel=0.4)
  a, b = (pipeline.canonicalize(synthetic.sample("train", 3, settings=s), 128, 0.8)
          for s in (coarse, fine))
  for key in ("cam_to_world", "gps_noisy", "gps_true"):
    np.testing.assert_allclose(a[key], b[key], atol=1e-5, err_msg=key)
  assert a["satellite"].shape == b["satellite"].shape == (128, 128, 3)
  assert a["meters_per_pixel"] == b["meters_per_pixel"] == np.float32(0.8)
  diff = np.abs(a["satellite"] - b["satellite"]).mean(-1)
  # Both box-filter the same scene (2x2 vs 4x4 sub-samples per output pixel), then one warp.
  assert diff.mean() < 0.01 and np.percentile(diff, 99) < 0.08, np.percentile(diff, [50, 99])
  # A control that can fail: the same patch half a pixel off is already further apart.
  shifted = np.abs(a["satellite"][:, 1:] - b["satellite"][:, :-1]).mean()
  assert shifted > 2 * diff.mean()


# ---------------------------------------------------------------------------------------------
# Every source through the pipeline


from conftest import FIXTURE_SOURCES as SOURCES  # noqa: E402


@pytest.mark.parametrize("name", SOURCES)
def test_every_source_keeps_the_contract(name, fixture_source):
  """gps_true is the query camera, cam_to_world[0], in every sample of every source; yaws in
  (-pi, pi]; the noise moves the prior and nothing else."""
  src = fixture_source(name, None)
  plain = fixture_source(name, "none")
  for i in range(len(src)):
    s, p = src[i], plain[i]
    for key in ("gps_noisy", "gps_true"):
      assert s[key].shape == (3,) and -np.pi < s[key][2] <= np.pi, key
    np.testing.assert_allclose(s["gps_true"], geo.ground_pose(s["cam_to_world"][0]), atol=1e-5)
    np.testing.assert_allclose(p["gps_noisy"], p["gps_true"], atol=1e-5)
    assert s["lat_lon"].shape == (2,) and s["lat_lon"].dtype == np.float64
    # The views of a source do not depend on its noise; only the prior (and the patch) do.
    np.testing.assert_array_equal(s["images"], p["images"])
    assert not np.allclose(s["gps_noisy"], s["gps_true"], atol=1e-3)


@pytest.mark.parametrize("alignment", ["heading", "none"])
@pytest.mark.parametrize("name", SOURCES)
def test_every_source_without_noise_gives_the_prior_at_the_truth(name, alignment,
                                                                 fixture_source):
  src = fixture_source(name, "none")
  cfg = _config(image_size=(32, 64), satellite_size=64, meters_per_pixel=0.8, batch_size=2,
                shuffle=False, num_epochs=1, drop_remainder=False, random_views=False,
                satellite_alignment=alignment)
  seen = 0
  for batch in pipeline.build_dataset(src, cfg, shard_count=1):
    for b in np.nonzero(batch["sample_mask"])[0]:
      raw = src[int(batch["index"][b])]
      n = min(len(raw["images"]), cfg.num_views)
      assert batch["view_mask"][b].sum() == n and batch["view_mask"][b, :n].all()
      np.testing.assert_allclose(batch["gps_noisy"][b], batch["gps_true"][b], atol=1e-4)
      np.testing.assert_allclose(batch["gps_true"][b], geo.ground_pose(batch["cam_to_world"][b, 0]),
                                 atol=1e-4)
      np.testing.assert_allclose(batch["gps_true"][b, :2], 0, atol=1e-4)
      want_yaw = 0.0 if alignment == "heading" else raw["gps_true"][2]
      np.testing.assert_allclose(batch["gps_true"][b, 2], want_yaw, atol=1e-5)
      # The real views keep their poses relative to the query camera.
      T = batch["cam_to_world"][b, :n].astype(np.float64)
      R = raw["cam_to_world"][:n].astype(np.float64)
      for k in range(1, n):
        np.testing.assert_allclose(np.linalg.inv(T[0]) @ T[k], np.linalg.inv(R[0]) @ R[k],
                                   atol=1e-3)
      seen += 1
  assert seen == len(src)


@pytest.mark.parametrize("in_hw, out_hw", [((900, 1600), (56, 98)), ((370, 1226), (42, 140))])
def test_resizing_a_saturated_frame_stays_in_0_1(in_hw, out_hw):
  # INTER_AREA averaged an all-white frame (a saturated sky) to 1.0000001 at these sizes
  # (nuScenes' and KITTI's frames at the tiny configs' sizes), which forward refuses ("0..255?").
  image = np.ones((*in_hw, 3), np.float32)
  out, *_ = pipeline.resize_and_crop(image, np.eye(3), out_hw)
  assert out.min() == out.max() == 1.0
  assert pipeline.resize_and_crop(image * 255, np.eye(3), out_hw)[0].max() >= 254.9  # no clip


def test_resampling_a_saturated_patch_stays_in_0_1():
  # INTER_AREA and the warp rounded an all-white patch to 1.0000002 here; black stays outside.
  white = np.ones((106, 106, 3), np.float32)
  sample = {"satellite": white, "meters_per_pixel": 0.8289873530975784, "gps_noisy": np.zeros(3)}
  out = pipeline.canonicalize(sample, 135, 1.994698877999501)["satellite"]
  assert out.max() == 1.0 and out.min() == 0.0 and out.dtype == np.float32


def test_shrinking_keeps_sparse_depth_points():
  # Lidar depth covers a few % of the pixels: a nearest resize would sample almost none of them.
  rng = np.random.default_rng(3)
  h, w = 90, 160
  depth = np.zeros((h, w), np.float32)
  rows, cols = rng.integers(0, h, 60), rng.integers(0, w, 60)
  depth[rows, cols] = rng.uniform(2, 50, 60)
  image = rng.random((h, w, 3), dtype=np.float32)
  _, K_out, _, out = pipeline.resize_and_crop(image, np.eye(3), (18, 32), depth=depth)
  kept = out > 0
  assert kept.sum() >= 0.8 * np.count_nonzero(depth)  # only points sharing an output pixel merge
  # Each output pixel holds the nearest point that falls in it.
  for r, c in zip(*np.nonzero(depth)):
    u, v = (K_out @ [c + 0.5, r + 0.5, 1.0])[:2]
    assert 0 < out[int(v), int(u)] <= depth[r, c]
  nearest = cv2.resize(depth, (32, 18), interpolation=cv2.INTER_NEAREST_EXACT)
  assert np.count_nonzero(nearest) < 0.2 * np.count_nonzero(depth)  # what was lost before
