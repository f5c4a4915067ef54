"""Cross-View Oxford loader against oxford_cvl_mini: every value comes from the fixture's lists, yaw
arrays and expected.json, so the same tests run on another fixture root of the same layout."""

import json
import re

import numpy as np
import pytest

from satjax.data import BadSampleError, kitti, oxford

LISTS = {"training": "train", "validation": "val", "test1_j": "test1", "test2_j": "test2", "test3_j": "test3"}
PX_TOL = 1.0


@pytest.fixture(scope="module")
def root(dataset_fixtures):
  return dataset_fixtures / "oxford_cvl_mini"


@pytest.fixture(scope="module")
def expected(root):
  return json.loads((root / "expected.json").read_text())


def locate(src, line):
  ground = line.split()[0]
  return [e[0] for e in src.entries].index(ground)


@pytest.fixture(scope="module")
def sources(root):
  return {s: oxford.CrossViewOxford(root, s) for s in set(LISTS.values())}


def decode_texture(rgb):
  """The fixture map encodes position: R = (col // 8) mod 256, G = (row // 8) mod 256."""
  return np.asarray(rgb[:2], np.float64)


def test_affine_and_resolution(expected):
  np.testing.assert_allclose(oxford.utm_to_map_affine(), expected["affine_utm_to_px"], rtol=1e-9)
  assert oxford.MAP_METERS_PER_PIXEL == pytest.approx(expected["meters_per_pixel_full_map"], rel=1e-12)
  mpp = oxford.MAP_METERS_PER_PIXEL * oxford.PATCH_SIZE_MAP_PX / oxford.SAT_SIZE
  assert mpp == pytest.approx(expected["meters_per_pixel_512_patch"], rel=1e-9)


def test_lists_yaws_and_map_pixels(expected, sources):
  for smp in expected["samples"]:
    src = sources[LISTS[smp["list"]]]
    i = locate(src, smp["line"])
    ground, e, n, _ = src.entries[i]
    assert (e, n) == (smp["easting"], smp["northing"])
    np.testing.assert_allclose(src.yaws[i], smp["yaw_rad"], atol=1e-12)
    np.testing.assert_allclose(oxford.heading_cw_from_north_deg(src.yaws[i]),
                               smp["heading_deg_cw_from_image_up"], atol=1e-5)
    px = oxford.utm_to_map_px(e, n)
    np.testing.assert_allclose(px, smp["map_px_col_row_float"], atol=1e-5)
    np.testing.assert_array_equal(np.round(px), smp["map_px_col_row_rounded"])
    hw = oxford.DEFAULT_IMAGE_HW
    np.testing.assert_allclose(oxford.intrinsics(hw, True), smp["K_resized_154x231_boosting"], atol=1e-5)
    np.testing.assert_allclose(oxford.intrinsics(hw), smp["K_resized_154x231_crop_corrected"], atol=1e-5)
    s = src[i]
    np.testing.assert_allclose(s["intrinsics"][0], smp["K_resized_154x231_crop_corrected"], atol=1e-4)
    assert s["name"] == ground and s["images"].shape == (1, *hw, 3)


def test_test_yaws_are_sliced_by_list_lengths(root):
  lens = {s: len(oxford.read_list(root / oxford.LIST_FILES[s])) for s in ("test1", "test2", "test3")}
  whole = np.load(root / "test_yaw.npy")
  got = np.concatenate([oxford.read_yaws(root, s, lens) for s in ("test1", "test2", "test3")])
  np.testing.assert_array_equal(got, whole)


def eval_samples(expected):
  return [s for s in expected["samples"] if "eccv_ccvpe_float" in s]


def test_eval_grid_crops_and_ground_truth(root, expected, sources):
  for smp in eval_samples(expected):
    ref = smp["eccv_ccvpe_float"]
    src_up = sources[LISTS[smp["list"]]]
    i = locate(src_up, smp["line"])
    north = oxford.CrossViewOxford(root, LISTS[smp["list"]], heading_up=False)[i]
    up = src_up[i]
    x0, y0, x1, y1 = ref["crop800_x0y0_x1y1"]
    np.testing.assert_array_equal(north["patch_centre_map_px"], [(x0 + x1) / 2, (y0 + y1) / 2])
    np.testing.assert_array_equal(oxford.grid_crop_origin(north["map_px"]) / oxford.GRID_STRIDE,
                                  [ref["col_split"], ref["row_split"]])
    np.testing.assert_array_equal(np.round(north["map_px"] - [x0, y0]),
                                  [ref["col_pixel_in_800"], ref["row_pixel_in_800"]])
    # The peers round the GT to the full-res pixel (<= 0.46 px here); we keep it exact.
    np.testing.assert_allclose(north["gt_px"], ref["gt_in_512_before_rotation"], atol=0.5)
    np.testing.assert_allclose(up["gt_px"], ref["gt_in_512_after_heading_up_rotation"], atol=0.5)
    assert kitti.ccvpe_heatmap_peak(ref["gt_in_512_before_rotation"]) == (
        ref["ccvpe_heatmap_argmax_col"], ref["ccvpe_heatmap_argmax_row"])
    assert np.degrees(src_up.yaws[i]) - 90 == pytest.approx(ref["eccv_rotation_angle_deg"], abs=1e-4)
    # Heading-up: the camera faces +y (image up); north-up: it faces its compass heading.
    np.testing.assert_allclose(up["cam_to_world"][0, :3, 2], [0, 1, 0], atol=1e-6)
    h = np.radians(smp["heading_deg_cw_from_image_up"])
    np.testing.assert_allclose(north["cam_to_world"][0, :3, 2], [np.sin(h), np.cos(h), 0], atol=1e-6)
    wrap = lambda a: a % (2 * np.pi)
    np.testing.assert_allclose(wrap(north["gps_noisy"][2]), wrap(np.arctan2(np.cos(h), np.sin(h))),
                               atol=1e-5)
    # Position: metres from the patch centre; both patches hold the same distance.
    d_n, d_u = (np.linalg.norm(s["cam_to_world"][0, :2, 3]) for s in (north, up))
    np.testing.assert_allclose(d_n, d_u, atol=1e-3)
    np.testing.assert_allclose(north["cam_to_world"][0, :2, 3] / north["meters_per_pixel"],
                               [north["gt_px"][0] - 256, 256 - north["gt_px"][1]], atol=1e-3)


def test_patch_content_is_the_map_around_the_camera(root, expected, sources):
  smp = eval_samples(expected)[0]
  split = LISTS[smp["list"]]
  i = locate(sources[split], smp["line"])
  full = oxford.CrossViewOxford(root, split, heading_up=False, satellite_size=None)[i]
  assert full["satellite"].shape[:2] == (oxford.PATCH_SIZE_MAP_PX,) * 2  # the map's own pixels
  np.testing.assert_allclose(full["meters_per_pixel"], oxford.MAP_METERS_PER_PIXEL)
  np.testing.assert_array_equal(np.round(full["satellite"][0, 0] * 255),
                                smp["eccv_ccvpe_float"]["code_texture_at_crop_origin_rgb"])
  for s in (full, sources[split][i]):                     # north-up 800 px and heading-up 512 px
    col, row = np.floor(s["gt_px"]).astype(int)
    code = decode_texture(s["satellite"][row, col] * 255)
    np.testing.assert_allclose(code, (s["map_px"] // 8) % 256, atol=1.5)


def test_training_crops_and_noise(root, expected):
  split = "train"
  none = oxford.CrossViewOxford(root, split, noise="none")
  rand = oxford.CrossViewOxford(root, split, seed=5)
  for smp in (s for s in expected["samples"] if s["list"] == "training"):
    i = locate(none, smp["line"])
    s = none[i]
    c = s["patch_centre_map_px"]
    np.testing.assert_array_equal(np.concatenate([c - 600, c + 600]),
                                  smp["noise_free_crop1200_x0y0_x1y1"])
    np.testing.assert_allclose(s["gt_px"], 256, atol=0.5 * 0.64 * np.sqrt(2) + 1e-6)
    np.testing.assert_array_equal(s["gps_noisy"], s["gps_true"])     # no noise: the prior is true
    r = rand[i]
    off = r["patch_centre_map_px"] - np.round(r["map_px"])
    assert np.linalg.norm(off) < oxford.TRAIN_MAX_OFFSET_PX and np.all(off == np.round(off))
    np.testing.assert_array_equal(off, oxford.train_offset(5, i))
    assert not np.array_equal(off, oxford.train_offset(5, i + len(rand)))   # fresh next epoch
    # Rotated heading-up: distance of the GT from the centre is 0.64 * |GT - centre| at full res.
    np.testing.assert_allclose(np.linalg.norm(r["gt_px"] - 256),
                               0.64 * np.linalg.norm(r["map_px"] - r["patch_centre_map_px"]), atol=1e-3)
  # `epochs` makes plain indices 0..len-1 (all the pipeline uses) carry fresh noise per pass.
  two = oxford.CrossViewOxford(root, split, seed=5, epochs=2)
  n = len(rand)
  assert len(two) == 2 * n
  a, b = two[0], two[n]
  assert a["name"] == b["name"] and not np.array_equal(a["patch_centre_map_px"],
                                                        b["patch_centre_map_px"])
  with pytest.raises(ValueError, match="fixed per sample; epochs must be 1"):
    oxford.CrossViewOxford(root, "val", epochs=2)
  with pytest.raises(ValueError, match="Oxford: epochs must be a whole number >= 1"):
    oxford.CrossViewOxford(root, split, epochs=0)
  offs = np.stack([oxford.train_offset(0, i) for i in range(3000)])
  assert np.linalg.norm(offs, axis=1).max() < oxford.TRAIN_MAX_OFFSET_PX
  np.testing.assert_allclose(offs.mean(0), 0, atol=6)


def test_lat_lon(sources):
  s = sources["val"][0]
  e, n = s["easting_northing"]
  back = oxford.geo.latlon_to_utm(*s["lat_lon"], zone=oxford.UTM_ZONE)
  np.testing.assert_allclose(back, [e, n], atol=1e-3)
  assert 51.7 < s["lat_lon"][0] < 51.8 and -1.3 < s["lat_lon"][1] < -1.2   # Oxford


def test_gps_true_is_the_camera_and_the_prior_has_its_heading(root, sources):
  for split, src in sorted(sources.items()):
    north = oxford.CrossViewOxford(root, split, heading_up=False)
    for i in range(len(src)):
      for s in (src[i], north[i]):
        pose = s["cam_to_world"][0].astype(np.float64)
        yaw = np.arctan2(pose[1, 2], pose[0, 2])
        np.testing.assert_allclose(s["gps_true"], [pose[0, 3], pose[1, 3], yaw], atol=1e-5)
        np.testing.assert_allclose(s["gps_noisy"], [0.0, 0.0, s["gps_true"][2]], atol=0)
        assert -np.pi < s["gps_true"][2] <= np.pi
      np.testing.assert_allclose(src[i]["gps_true"][2], np.pi / 2, atol=1e-6)    # heading up


@pytest.mark.parametrize("yaw_deg,want_deg", [(4.7, 175.3), (-4.7, -175.3), (0.0, 180.0)])
def test_north_up_heading_wraps_across_180_degrees(root, yaw_deg, want_deg):
  """The lists' yaw is clockwise from west: 4.7 deg is 274.7 deg clockwise from north, i.e.
  175.3 deg counter-clockwise from east (not -184.7)."""
  src = oxford.CrossViewOxford(root, "val", heading_up=False)
  src.yaws = src.yaws.copy()
  src.yaws[0] = np.radians(yaw_deg)
  s = src[0]
  np.testing.assert_allclose(np.degrees(s["gps_true"][2]), want_deg, atol=1e-5)
  np.testing.assert_allclose(s["gps_noisy"][2], s["gps_true"][2], atol=0)
  want = np.radians(want_deg)
  np.testing.assert_allclose(s["cam_to_world"][0, :2, 2], [np.cos(want), np.sin(want)], atol=1e-6)
  np.testing.assert_allclose(oxford.heading_ccw_from_east(np.radians(yaw_deg)), want, atol=1e-12)


# --- bad input ---

@pytest.fixture
def broken(root, writable_copy):
  return writable_copy(root, "oxford")


@pytest.mark.parametrize("size", [0, -5, 2.5])
def test_a_satellite_size_that_is_no_size_is_refused(root, size):
  with pytest.raises(ValueError, match=rf"satellite_size must be an integer >= 1 or None, got "
                                       rf"{size}"):
    oxford.CrossViewOxford(root, "test1", satellite_size=size)


def test_yaws_in_degrees_are_refused(broken):
  path = broken / "test_yaw.npy"
  np.save(path, np.degrees(np.load(path)))
  with pytest.raises(ValueError, match=re.escape(f"{path}: yaw 0 is ") + ".* the yaws are radians"):
    oxford.CrossViewOxford(broken, "test1")


def test_missing_root_and_files(tmp_path, broken):
  with pytest.raises(FileNotFoundError, match=r"(?s)nowhere.*satellite_map_new\.png"):
    oxford.CrossViewOxford(tmp_path / "nowhere", "val")
  (broken / "test2_j.txt").unlink()
  with pytest.raises(FileNotFoundError, match=r"(?s)test2_j\.txt.*expected Cross-View Oxford layout"):
    oxford.CrossViewOxford(broken, "test1")       # the test yaws need all three test lists
  src = oxford.CrossViewOxford(broken, "val")
  (broken / src.entries[0][0]).unlink()
  with pytest.raises(BadSampleError, match=re.escape(str(broken / src.entries[0][0]))) as e:
    src[0]
  assert "Cross-View Oxford layout" in str(e.value) and "KITTI" not in str(e.value)


def test_the_five_broken_training_images_are_dropped_from_either_list(broken):
  # ECCV's 17,067-line training.txt and Boosting's 17,062 lines (without the five broken images)
  # beside the same 17,067 yaws give the same samples; the lines are made of the fixture's first.
  line = (broken / "training.txt").read_text().splitlines()[0]
  east = line.split()[2]
  lines = [line.replace(east, f"{float(east) + i * 1e-3!r}") for i in range(17067)]
  yaws = np.linspace(-3.0, 3.0, 17067)
  np.save(broken / "train_yaw.npy", yaws)
  (broken / "training.txt").write_text("\n".join(lines) + "\n")
  eccv = oxford.CrossViewOxford(broken, "train")
  kept = [i for i in range(17067) if i not in (937, 9050, 11811, 12388, 16584)]
  assert len(eccv) == 17062 and [e[3] for e in eccv.entries[935:939]] == [
      f"{broken / 'training.txt'}:{i + 1}" for i in (935, 936, 938, 939)]
  np.testing.assert_array_equal(eccv.yaws, yaws[kept])
  (broken / "training.txt").write_text("\n".join(lines[i] for i in kept) + "\n")
  boosting = oxford.CrossViewOxford(broken, "train")
  assert [e[:3] for e in boosting.entries] == [e[:3] for e in eccv.entries]
  np.testing.assert_array_equal(boosting.yaws, eccv.yaws)


def test_yaw_array_that_does_not_match_the_lists(broken):
  np.save(broken / "val_yaw.npy", np.zeros(len(oxford.read_list(broken / "validation.txt")) + 1))
  with pytest.raises(ValueError, match="val_yaw.npy"):
    oxford.CrossViewOxford(broken, "val")


def test_a_yaw_that_is_not_finite_names_its_file_and_entry(broken):
  yaws = np.load(broken / "val_yaw.npy")
  yaws[-1] = np.nan
  np.save(broken / "val_yaw.npy", yaws)
  src = oxford.CrossViewOxford(broken, "val")
  with pytest.raises(BadSampleError, match=rf"validation.txt:{len(yaws)}: .*yaw nan \(of "
                                           r".*val_yaw.npy\)"):
    src[len(yaws) - 1]


def test_corrupt_ground_image(broken):
  src = oxford.CrossViewOxford(broken, "val")
  path = broken / src.entries[0][0]
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 3])
  with pytest.raises(BadSampleError, match=re.escape(str(path))):
    src[0]


def test_a_truncated_map_stops_the_run_instead_of_skipping_every_sample(broken):
  # The one map serves every sample: were it a BadSampleError, skip_bad_samples would skip them
  # all (an endless stream never filling a batch), decoding the whole map again for each.
  from satjax.data import pipeline
  path = broken / "satellite_map_new.png"
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 2])
  src = oxford.CrossViewOxford(broken, "val")
  with pytest.raises(ValueError, match=re.escape(str(path))) as e:
    src[0]
  assert not isinstance(e.value, BadSampleError)
  cfg = pipeline.default_config()
  cfg.update(batch_size=1, num_epochs=1, skip_bad_samples=True, num_views=1, num_threads=0)
  with pytest.raises(ValueError, match=re.escape(str(path))):
    next(iter(pipeline.build_dataset(src, cfg, shard_count=1)))


def test_list_line_that_does_not_parse(broken):
  path = broken / "validation.txt"
  lines = path.read_text().splitlines()
  e, n = lines[0].split()[2:]
  for bad in (" ".join(lines[0].split()[:3]), lines[0].replace(f" {n}", " north")):
    path.write_text("\n".join(lines + [bad]) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:{len(lines) + 1}")):
      oxford.CrossViewOxford(broken, "val")


def test_ground_truth_outside_the_map(broken):
  path = broken / "validation.txt"
  lines = path.read_text().splitlines()
  g, sat, e, n = lines[0].split()
  lines[0] = f"{g} {sat} {float(e) + 2000.0} {n}"       # 2 km east: far off any map tile here
  path.write_text("\n".join(lines) + "\n")            # the other lines keep the yaw array's length
  src = oxford.CrossViewOxford(broken, "val")
  with pytest.raises(BadSampleError, match="leaves"):
    src[0]


@pytest.mark.parametrize("arg", [None, "variant=tiny"])
def test_the_config_localises_at_the_known_heading(arg):
  """Orientation known: C_r is the prior's heading (the truth in Oxford; the head's test shows it
  stays so whatever the weights) and the correlation tries that heading alone."""
  from configs import oxford as oxford_config
  from satjax import objective, static_config
  from satjax.models import satmetric
  c = oxford_config.get_config(arg)
  assert static_config.to_dataclass(satmetric.SatMetricConfig, c.model).rotation == "prior"
  obj = static_config.to_dataclass(objective.ObjectiveConfig, c.objective)
  np.testing.assert_array_equal(objective.yaw_offsets(obj), [0.0])


@pytest.mark.parametrize("arg", [None, "variant=tiny"])
def test_the_configs_sources_read_images_at_the_models_size(arg, root):
  """Every split reads the PNGs resized once, straight to data.image_size (the loader's default,
  the peers' 154x231, would make the pipeline enlarge them), with the data root and the size
  overridden as a user would."""
  from configs import oxford as oxford_config
  from satjax.data import sources
  c = oxford_config.get_config(arg)
  c.data_root, c.data.image_size = str(root), (42, 63)
  for key in ("train_data", "eval_data"):
    for name, src in (sources.train_sources(c)[0] if key == "train_data" else
                      sources.eval_sources(c)).items():
      assert src.image_hw == (42, 63), (key, name)
  assert sources.eval_sources(c)["test1"][0]["images"].shape[1:3] == (42, 63)
