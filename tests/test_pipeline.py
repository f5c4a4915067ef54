"""Tests of satjax.data.pipeline on small in-test sources that follow the sample contract."""

import json

import cv2
import grain
import jax
import numpy as np
import pytest

from satjax.data import BadSampleError, pipeline

H, W, SAT = 48, 64, 32
K = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])


def _pose(x: float, y: float) -> np.ndarray:
  pose = np.eye(4)
  pose[:2, 3] = x, y
  return pose


class FakeSource:
  """n samples; sample i has views_of(i) frames whose pixels and pose x encode (i, frame)."""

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
    return dict(
        images=images, depth=rng.random((m, H, W), dtype=np.float32) + 1.0,
        intrinsics=np.stack([K] * m), cam_to_world=np.stack([_pose(x + f, self.tag) for f in range(m)]),
        satellite=rng.random((SAT, SAT, 3), dtype=np.float32), meters_per_pixel=0.5,
        gps_noisy=np.array([1.0, 2.0, 0.1]), lat_lon=np.array([49.0 + i * 1e-5, 8.4]))


def _config(**overrides):
  cfg = pipeline.default_config()
  cfg.image_size, cfg.satellite_size, cfg.batch_size = (H // 2, W // 2), SAT // 2, 4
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
    out, K_out, (out_depth,) = pipeline.resize_and_crop(image, K_, out_hw,
                                                        None if trial == 0 else rng, [depth])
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
      np.testing.assert_array_equal(np.diff(xs), 1.0)  # consecutive frames, in order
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
  assert sum(int(b["stats"]["num_skipped"]) for b in batches) == 4
  first = batches[0]
  expected = cv2.cvtColor(cv2.imread(str(tmp_path / "000.png")), cv2.COLOR_BGR2RGB) / 255.0
  np.testing.assert_allclose(first["images"][0, 0], expected, atol=1e-6)
  np.testing.assert_allclose(first["depth"][0, 0], 5.5)
  good = sum((b["index"][b["sample_mask"]].tolist() for b in batches), [])
  assert good == [0, 1, 2, 4, 6, 8, 10, 11]

  strict = _config(num_epochs=1, shuffle=False, image_size=(H, W))
  for i, what in [(3, "truncated PNG"), (5, "cannot be decoded"), (7, "not found"),
                  (9, "truncated JPEG")]:
    with pytest.raises(BadSampleError, match=rf"{i:03d}\.(png|jpg).*{what}"):
      pipeline.load_image(tmp_path / f"{i:03d}.{'jpg' if i == 9 else 'png'}")
  with pytest.raises(BadSampleError, match=r"source\[3\].*003\.png: truncated PNG"):
    list(pipeline.build_dataset(src, strict, shard_count=1))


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


def test_satellite_resize_rescales_meters_per_pixel():
  batch = next(iter(pipeline.build_dataset(FakeSource(4), _config(), shard_count=1)))
  assert batch["satellite"].shape == (4, SAT // 2, SAT // 2, 3)
  np.testing.assert_allclose(batch["meters_per_pixel"], 0.5 * SAT / (SAT // 2))


def test_global_batch_is_sharded_over_data_axis():
  assert jax.device_count() == 8
  mesh = jax.make_mesh((8,), ("data",), axis_types=(jax.sharding.AxisType.Explicit,))
  sharding = pipeline.batch_sharding(mesh)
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


def test_batch_size_must_divide_hosts():
  with pytest.raises(ValueError, match="not divisible"):
    pipeline.build_dataset(FakeSource(20), _config(batch_size=5), shard_index=0, shard_count=2)


def test_multiprocessing_workers_resume_exactly():
  """mp_prefetch: two worker processes; the state rewinds them to the same batches (in place, to
  spawn the workers once: a fresh iterator restores the same way, as the orbax test shows)."""
  cfg = _config(num_workers=2, worker_buffer_size=1, seed=5, skip_bad_samples=True)
  it = iter(pipeline.build_dataset(FakeSource(10, bad=[2]), cfg, shard_count=1))
  try:
    for _ in range(2):
      next(it)
    state = json.loads(json.dumps(it.get_state()))
    assert len(state["iterators_in_use_states"]) == 2  # one state per worker process
    expected = [next(it) for _ in range(3)]
    it.set_state(state)
    for want in expected:
      _assert_batches_equal(next(it), want)
  finally:
    it.close()
  seen = sum((b["index"].tolist() for b in expected), [])
  assert 2 not in seen and len(set(seen)) == 9


def test_synthetic_world_through_the_pipeline():
  synthetic = pytest.importorskip("satjax.data.synthetic")
  source = synthetic.SyntheticSource("train", num_samples=4, seed=0)
  raw = source[0]
  cfg = _config(image_size=(56, 112), satellite_size=64, batch_size=2, shuffle=False,
                random_views=False, random_crop=True, extra_keys=("noise", "scale"),
                extra_view_keys=("semantic",))
  batch = next(iter(pipeline.build_dataset(source, cfg, shard_count=1)))
  assert batch["images"].shape == (2, 3, 56, 112, 3) and batch["semantic"].shape == (2, 3, 56, 112)
  assert batch["view_mask"].all()
  np.testing.assert_allclose(batch["intrinsics"][0, :, :2, :2], raw["intrinsics"][:, :2, :2] / 2)
  np.testing.assert_allclose(batch["meters_per_pixel"][0], raw["meters_per_pixel"] * 2)
  np.testing.assert_array_equal(batch["noise"][0], raw["noise"])
  np.testing.assert_array_equal(batch["cam_to_world"][0], raw["cam_to_world"])
  # the depth and the label maps went through the same crop: no depth in the sky
  assert not (batch["depth"] > 0)[batch["semantic"] == synthetic.SKY].any()
  assert (batch["depth"] > 0).any()
