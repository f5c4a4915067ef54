"""Cross-View KITTI loader against kitti_cvl_mini: every value comes from the fixture's files and
expected.json, so the same tests run on another fixture root of the same layout."""

import json
import re

import cv2
import numpy as np
import pytest

from satjax.data import BadSampleError, kitti
from satjax.data import sources as data_sources

SPLITS = {"train_files": "train", "test1_files": "test1", "test2_files": "test2"}
PX_TOL = 1.0   # the fixture's stated tolerance for marker / pixel locations


@pytest.fixture(scope="module")
def root(dataset_fixtures):
  return dataset_fixtures / "kitti_cvl_mini"


@pytest.fixture(scope="module")
def expected(root):
  return json.loads((root / "expected.json").read_text())


@pytest.fixture(scope="module")
def sources(root):
  return {s: kitti.CrossViewKitti(root, s) for s in ("train", "test1", "test2")}


def locate(root, split_file, line):
  """Index of a test line in its split file."""
  lines = [l.strip() for l in (root / "splits" / f"{split_file}.txt").read_text().splitlines() if l.strip()]
  return lines.index(line.strip())


def marker(patch, colour):
  """Continuous (col, row) centroid of a pure-colour marker disk in an RGB float patch."""
  want = np.asarray(colour, np.float64)
  mask = np.all(np.abs(patch - want) < 0.3, axis=-1)
  rows, cols = np.nonzero(mask)
  assert mask.sum() > 5, f"marker {colour} not found"
  return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


RED, BLUE = (1, 0, 0), (0, 0, 1)


def test_split_files_are_read_verbatim(root, expected, sources):
  for name, split in SPLITS.items():
    entries = sources[split].entries
    raw = [l for l in (root / "splits" / f"{name}.txt").read_text().splitlines() if l.strip()]
    assert [e.name for e in entries] == [l.split()[0] for l in raw]
    members = {n for n, f in expected["frames"].items() if f["split"] == split}
    assert {e.name for e in entries} == members
  for t in expected["test_lines"]:
    e = sources[SPLITS[t["split"]]].entries[locate(root, t["split"], t["line"])]
    np.testing.assert_allclose(e.offsets, [t["u"], t["v"], t["theta"]], rtol=0, atol=1e-12)
  assert all(e.offsets is None for e in sources["train"].entries)


def test_oxts_calib_and_intrinsics(root, expected):
  for name, f in expected["frames"].items():
    date, drive, png = name.split("/")
    d = root / "raw_data" / date
    o = kitti.read_oxts(d / drive / "oxts" / "data" / png.replace(".png", ".txt"))
    np.testing.assert_allclose([o[0], o[1], o[5]], [f["oxts_lat"], f["oxts_lon"], f["oxts_yaw_rad"]],
                               atol=1e-9)
    np.testing.assert_allclose(np.degrees(o[5]), f["oxts_yaw_deg"], atol=1e-9)
    image = kitti.read_image(d / drive / "image_02" / "data" / png)
    wh = (image.shape[1], image.shape[0])
    assert list(wh) == f["image_02_size_wh"]
    calib = kitti.read_calib(d / "calib_cam_to_cam.txt")
    np.testing.assert_allclose(kitti.intrinsics(calib, wh, kitti.DEFAULT_IMAGE_HW),
                               f["K_resized_true_size"], atol=1e-5)
    np.testing.assert_allclose(kitti.intrinsics(calib, wh, kitti.DEFAULT_IMAGE_HW, True),
                               f["K_resized_peer_convention"], atol=1e-5)


def test_camera_in_raw_tile(root, expected):
  assert kitti.METERS_PER_PIXEL == pytest.approx(expected["meters_per_pixel_512"], rel=1e-12)
  for name, f in expected["frames"].items():
    cam = kitti.camera_px_in_tile(f["oxts_yaw_rad"])
    np.testing.assert_allclose(cam, f["camera_px_in_raw_satmap_continuous"], atol=1e-5)
    np.testing.assert_allclose(cam - 0.5, f["camera_px_in_raw_satmap_index"], atol=1e-5)
    tile = kitti.read_image(root / "satmap" / name) / 255.0
    np.testing.assert_allclose(marker(tile, RED), cam, atol=PX_TOL)
    np.testing.assert_allclose(marker(tile, RED), f["red_marker_centroid_in_raw_satmap"], atol=1e-6)


def test_test_samples_reproduce_expected_labels_and_pixels(root, expected, sources):
  for t in expected["test_lines"]:
    src = sources[SPLITS[t["split"]]]
    s = src[locate(root, t["split"], t["line"])]
    f = expected["frames"][t["line"].split()[0]]
    np.testing.assert_allclose(s["gt_px"], t["gt_px_continuous"], atol=1e-3)
    np.testing.assert_allclose(s["gt_px"] - 0.5, t["gt_px_index"], atol=1e-3)
    np.testing.assert_allclose(s["yaw_deg"], t["heading_in_patch_deg_ccw_from_right"], atol=1e-4)
    np.testing.assert_allclose(s["yaw_deg"], t["yaw_noise_deg"], atol=1e-4)
    np.testing.assert_allclose(s["meters_per_pixel"], expected["meters_per_pixel_512"], rtol=1e-6)
    # The red marker (true camera) lands where the labels say, and where the peers' chain puts it.
    red = marker(s["satellite"], RED)
    np.testing.assert_allclose(red, t["gt_px_continuous"], atol=PX_TOL)
    np.testing.assert_allclose(red, t["red_marker_centroid_after_peer_chain"], atol=PX_TOL)
    blue = marker(s["satellite"], BLUE)
    heading = np.degrees(np.arctan2(-(blue[1] - red[1]), blue[0] - red[0]))
    assert abs(heading - t["heading_measured_from_markers_deg"]) < 1.0
    # The pose: camera ahead / left of the patch centre along its heading, 1.65 m up, facing yaw.
    pose = s["cam_to_world"][0]
    fwd = pose[:2, 2]
    np.testing.assert_allclose(np.degrees(np.arctan2(fwd[1], fwd[0])), t["yaw_noise_deg"], atol=1e-3)
    left = np.array([-fwd[1], fwd[0]])
    np.testing.assert_allclose([pose[:2, 3] @ fwd, pose[:2, 3] @ left],
                               [t["camera_ahead_of_patch_centre_m"], t["camera_left_of_patch_centre_m"]],
                               atol=1e-4)
    np.testing.assert_allclose(pose[:2, 3], [t["boosting_gt_delta_right_m"], -t["boosting_gt_delta_down_m"]],
                               atol=1e-4)
    np.testing.assert_allclose(s["intrinsics"][0], f["K_resized_true_size"], atol=1e-4)
    # The peers' training targets from the same labels.
    peak = (t["ccvpe_heatmap_argmax_col"], t["ccvpe_heatmap_argmax_row"])
    assert kitti.ccvpe_heatmap_peak(s["gt_px"]) == peak
    assert 90 - s["yaw_deg"] == pytest.approx(t["ccvpe_orientation_deg_cw_from_north"], abs=1e-4)
    for level in t["boosting_triplet_positive"]:
      got = kitti.boosting_triplet_positive(s["labels"].astype(np.float64), level["feat_side"])
      assert got["m_per_px"] == pytest.approx(level["m_per_px"], abs=1e-6)
      assert (got["kernel"], got["corr_side"]) == (level["kernel"], level["corr_side"])
      assert (got["pos_row"], got["pos_col"]) == (level["pos_row"], level["pos_col"])


def test_peer_compatible_intrinsics_switch(root, expected):
  # A line of a date whose images are not 1242x375 if there is one: there the switch matters.
  frame = lambda t: expected["frames"][t["line"].split()[0]]
  t = max(expected["test_lines"],
          key=lambda t: frame(t)["K_resized_peer_convention"] != frame(t)["K_resized_true_size"])
  f = frame(t)
  i = locate(root, t["split"], t["line"])
  src = kitti.CrossViewKitti(root, SPLITS[t["split"]], peer_compatible_intrinsics=True, depth="none")
  np.testing.assert_allclose(src[i]["intrinsics"][0], f["K_resized_peer_convention"], atol=1e-4)


def test_processed_patch_matches_the_peer_chain_png(root, expected, sources):
  pngs = sorted(root.glob("expected_processed_satmap_*.png"))
  assert pngs, "fixture has no expected_processed_satmap_*.png"
  for png in pngs:
    pattern = r"expected_processed_satmap_(test\d)_(\d{4})_(\d{4})\.png"
    split, drive, frame = re.match(pattern, png.name).groups()
    t = next(t for t in expected["test_lines"] if t["split"] == f"{split}_files" and
             f"drive_{drive}_sync/{int(frame):010d}.png" in t["line"])
    ours = sources[split][locate(root, t["split"], t["line"])]["satellite"]
    theirs = kitti.read_image(png) / 255.0
    ours_black, theirs_black = ours.sum(-1) < 0.02, theirs.sum(-1) == 0
    # One composed resampling keeps everything the four-step chain keeps (and a bit of the corners).
    assert (ours_black & ~theirs_black).mean() < 0.01
    both = ~ours_black & ~theirs_black
    assert np.abs(ours - theirs)[both].mean() < 0.01


def test_training_without_noise_puts_the_camera_at_the_centre(root, expected):
  src = kitti.CrossViewKitti(root, "train", noise="none", depth="none")
  for i, e in enumerate(src.entries):
    s = src[i]
    want = expected["frames"][e.name]["noise_free_camera_px_after_alignment_continuous"]
    np.testing.assert_allclose(s["gt_px"], want, atol=1e-9)
    red, blue = marker(s["satellite"], RED), marker(s["satellite"], BLUE)
    np.testing.assert_allclose(red, want, atol=PX_TOL)
    assert abs(np.degrees(np.arctan2(-(blue[1] - red[1]), blue[0] - red[0]))) < 1.0


def test_training_noise_protocol(root):
  src = kitti.CrossViewKitti(root, "train", depth="none", seed=3, epochs=2)
  n = len(src.entries)
  a, b = src.offsets(1), src.offsets(1)
  np.testing.assert_array_equal(a, b)                                  # fixed per (seed, index)
  assert not np.allclose(src.offsets(1), src.offsets(1 + n))           # fresh next epoch
  s = src[1 + n]
  assert s["name"] == src.entries[1].name
  np.testing.assert_allclose(s["labels"], src.offsets(1 + n), atol=1e-7)
  draws = np.stack([kitti.draw_noise(0, i) for i in range(4000)])
  assert np.all(np.abs(draws) <= 1)
  np.testing.assert_allclose(draws.mean(0), 0, atol=0.03)
  np.testing.assert_allclose(draws.std(0), 1 / np.sqrt(3), atol=0.02)  # uniform, as the test lists
  # Shift = a square in the vehicle frame: 20 m per normalised unit, 10 deg yaw.
  r = kitti.SHIFT_RANGE_M / float(s["meters_per_pixel"])
  gt = kitti.label_px((1.0, 0.0, 0.0))
  np.testing.assert_allclose(gt, [256 + r, 256], atol=1e-9)


def test_epochs_give_fresh_training_noise_through_plain_indices(root):
  # The pipeline indexes 0..len-1 only: `epochs` is how a training source gets fresh noise per pass.
  one = kitti.CrossViewKitti(root, "train", depth="none", seed=3)
  two = kitti.CrossViewKitti(root, "train", depth="none", seed=3, epochs=2)
  n = len(one)
  assert len(two) == 2 * n
  first, second = two[0], two[n]
  assert first["name"] == second["name"]
  assert not np.allclose(first["labels"], second["labels"])
  with pytest.raises(ValueError, match="fixed per sample; epochs must be 1"):
    kitti.CrossViewKitti(root, "test1", epochs=2)
  for epochs in (0, 1.5, float("inf")):  # no pass, part of one, no end: refused when built
    with pytest.raises(ValueError, match="KITTI: epochs must be a whole number >= 1"):
      kitti.CrossViewKitti(root, "train", epochs=epochs)


def test_relative_poses_and_multi_view_samples(root, expected):
  for rp in expected["relative_poses"]:
    date = rp["drive"][:10]
    d = root / "raw_data" / date / rp["drive"] / "oxts" / "data"
    oa, ob = (kitti.read_oxts(d / f"{rp[k]:010d}.txt") for k in ("frame_a", "frame_b"))
    fwd, left, dyaw = kitti.relative_pose(oa, ob)
    np.testing.assert_allclose([fwd, left, np.degrees(dyaw)],
                               [rp["delta_forward_m_in_a"], rp["delta_left_m_in_a"], rp["delta_yaw_deg"]],
                               atol=1e-5)
    delta = kitti.camera_position_m(ob) - kitti.camera_position_m(oa)
    np.testing.assert_allclose(delta, [rp["camera_delta_east_m"], rp["camera_delta_north_m"]], atol=1e-5)
  # A two-view sample: view 1 = the previous frame; its pose in view 0's camera frame is the oxts motion.
  for split in ("train", "test1", "test2"):
    src = kitti.CrossViewKitti(root, split, num_views=2, depth="none", noise="none")
    for i, e in enumerate(src.entries):
      rp = next((r for r in expected["relative_poses"]
                 if r["drive"] == e.drive and r["frame_b"] == e.frame and r["frame_a"] == e.frame - 1), None)
      if rp is None:
        continue
      s = src[i]
      assert s["images"].shape[0] == 2
      rel = np.linalg.inv(s["cam_to_world"][1]) @ s["cam_to_world"][0]   # view 0 in view 1's camera
      want = [rp["delta_forward_m_in_a"], rp["delta_left_m_in_a"]]
      np.testing.assert_allclose([rel[2, 3], -rel[0, 3]], want,
                                 atol=1e-4)
      return
  pytest.fail("no test line whose previous frame has an expected relative pose")


def depth_png_path(root, drive, frame):
  """The annotated depth map of a frame, in the train or the val folder; None if there is none."""
  for sub in ("train", "val"):
    path = (root / "depth" / "data_depth_annotated" / sub / drive / "proj_depth" / "groundtruth" /
            "image_02" / f"{frame:010d}.png")
    if path.is_file():
      return path
  return None


def test_velodyne_projection_and_depth_png(root, expected):
  for vp in expected["velodyne_projection"]:
    date, drive, frame = vp["frame"].split("/")
    d = root / "raw_data" / date
    pts = kitti.read_velodyne(d / drive / "velodyne_points" / "data" / f"{frame}.bin")
    np.testing.assert_allclose(pts[vp["point_index"], :3], vp["xyz_velo"], atol=1e-6)
    proj = kitti.velo_to_image_projection(kitti.read_calib(d / "calib_cam_to_cam.txt"),
                                          kitti.read_calib(d / "calib_velo_to_cam.txt"))
    uv, z = kitti.project_points(pts[vp["point_index"]][None, :3], proj)
    np.testing.assert_allclose([uv[0, 0], uv[0, 1], z[0]], [vp["u"], vp["v"], vp["depth_m"]], atol=1e-4)
    png = depth_png_path(root, drive, int(frame))
    raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    col, row = int(np.floor(vp["u"])), int(np.floor(vp["v"]))
    stored = raw[row, col] if 0 <= row < raw.shape[0] and 0 <= col < raw.shape[1] else 0
    assert stored == vp["png_value"]
    # The whole map: the fixture's PNGs are the projected scans (value = 256 * depth).
    full = kitti.splat_depth(*kitti.project_points(pts[:, :3], proj), raw.shape)
    np.testing.assert_array_equal(full > 0, raw > 0)
    np.testing.assert_allclose(full, kitti.read_depth_png(png), atol=0.5 / 256 + 1e-6)


def test_sample_depth_sources(root, sources):
  src_png = kitti.CrossViewKitti(root, "test1", depth="png")
  src_velo = kitti.CrossViewKitti(root, "test1", depth="velodyne")
  for i, e in enumerate(src_png.entries):
    has_png = depth_png_path(root, e.drive, e.frame) is not None
    s_auto, s_png, s_velo = sources["test1"][i], src_png[i], src_velo[i]
    assert s_auto["depth_source"] == (("png",) if has_png else ("velodyne",))
    assert s_velo["depth_source"] == ("velodyne",) and s_velo["depth"].shape == (1, *kitti.DEFAULT_IMAGE_HW)
    assert (s_velo["depth"] > 0).any()
    if not has_png:
      assert s_png["depth_source"] == ("none",) and not s_png["depth"].any()
      continue
    # The PNG stores each point at its full-size pixel floor(u); resized, that pixel's centre may
    # land one pixel away from floor(u * scale), where the scan puts the point, and on either pixel
    # a nearer point may win. So each resized PNG value is the depth of a scan point at most one
    # pixel away (to the PNG's 1/256 m), and the scan map has a value next to it.
    d = root / "raw_data" / e.date
    pts = kitti.read_velodyne(d / e.drive / "velodyne_points" / "data" / f"{e.frame:010d}.bin")
    proj = kitti.velo_to_image_projection(*src_velo.calib(e.date))
    uv, z = kitti.project_points(pts[:, :3], proj)
    image = kitti.read_image(d / e.drive / "image_02" / "data" / f"{e.frame:010d}.png")
    h, w = kitti.DEFAULT_IMAGE_HW
    col, row = np.floor(uv[:, 0] * w / image.shape[1]), np.floor(uv[:, 1] * h / image.shape[0])
    rows, cols = np.nonzero(s_png["depth"][0])
    near = ((np.abs(row[None] - rows[:, None]) <= 1) & (np.abs(col[None] - cols[:, None]) <= 1)
            & (z[None] > 0))                                          # (pixels, points)
    gap = np.where(near, np.abs(z[None] - s_png["depth"][0][rows, cols][:, None]), np.inf).min(1)
    assert np.all(gap <= 0.5 / 256 + 1e-5)
    scan = cv2.dilate((s_velo["depth"][0] > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.all(scan[rows, cols])


def test_sample_contract(sources):
  s = sources["test2"][0]
  n, (h, w), sz = 1, kitti.DEFAULT_IMAGE_HW, kitti.SATMAP_SIZE
  assert s["images"].shape == (n, h, w, 3) and s["images"].dtype == np.float32
  assert 0 <= s["images"].min() and s["images"].max() <= 1
  assert s["depth"].shape == (n, h, w) and s["intrinsics"].shape == (n, 3, 3)
  assert s["cam_to_world"].shape == (n, 4, 4) and s["satellite"].shape == (sz, sz, 3)
  np.testing.assert_allclose(s["cam_to_world"][0, 2, 3], kitti.CAMERA_HEIGHT_M)
  np.testing.assert_allclose(s["lat_lon"], s["oxts_lat_lon_yaw"][:2], atol=2e-5)   # ~1 m lever arm
  small = kitti.CrossViewKitti(sources["test2"].root, "test2", satellite_size=256,
                               image_hw=(112, 448),
                               depth="none")[0]
  assert small["satellite"].shape == (256, 256, 3) and small["images"].shape == (1, 112, 448, 3)
  np.testing.assert_allclose(small["gt_px"], s["gt_px"] / 2, atol=1e-4)
  np.testing.assert_allclose(small["meters_per_pixel"], 2 * s["meters_per_pixel"], rtol=1e-6)
  np.testing.assert_allclose(small["cam_to_world"], s["cam_to_world"], atol=1e-4)
  row_scale = np.array([[448 / 1024], [112 / 256]])                 # K rows scale with W and H
  np.testing.assert_allclose(small["intrinsics"][0, :2], s["intrinsics"][0, :2] * row_scale, atol=1e-4)


def test_gps_true_is_the_query_camera(sources):
  for split, src in sources.items():
    for i in range(len(src)):
      s = src[i]
      pose = s["cam_to_world"][0].astype(np.float64)
      x, y = pose[:2, 3]
      yaw = np.arctan2(pose[1, 2], pose[0, 2])
      np.testing.assert_allclose(s["gps_true"], [x, y, yaw], atol=1e-5, err_msg=f"{split}[{i}]")
      np.testing.assert_allclose(np.radians(s["yaw_deg"]), yaw, atol=1e-6)
      mpp, size = float(s["meters_per_pixel"]), s["satellite"].shape[0]
      np.testing.assert_allclose([size / 2 + x / mpp, size / 2 - y / mpp], s["gt_px"], atol=1e-3)
      np.testing.assert_array_equal(s["gps_noisy"], 0)       # the heading-aligned prior patch
      assert -np.pi < s["gps_true"][2] <= np.pi


def test_relative_yaw_wraps_across_180_degrees(root, expected):
  name = next(iter(expected["frames"]))
  date, drive, png = name.split("/")
  base = kitti.read_oxts(root / "raw_data" / date / drive / "oxts" / "data" /
                         png.replace("png", "txt"))
  for ya, yb, want in ((179.88, -179.88, 0.24), (-179.88, 179.88, -0.24), (-5.0, 175.0, 180.0)):
    a, b = base.copy(), base.copy()
    a[5], b[5] = np.radians(ya), np.radians(yb)
    fwd, left, dyaw = kitti.relative_pose(a, b)
    np.testing.assert_allclose(np.degrees(dyaw), want, atol=1e-9)
    # The lever arms of the two headings: only the turn, no drive.
    np.testing.assert_allclose(np.hypot(fwd, left), np.linalg.norm(
        kitti.camera_offset_en(b[5]) - kitti.camera_offset_en(a[5])), atol=1e-9)


def test_multi_view_returns_the_frames_the_drive_has(root):
  """Views k, k - stride, ... as far back as the drive's files go: fewer views near a drive's start,
  never an error; the poses of the views that exist are those of the full request."""
  for stride in (1, 2):
    for split in ("train", "test1", "test2"):
      src = kitti.CrossViewKitti(root, split, num_views=3, view_stride=stride, depth="none",
                                 noise="none")
      for i, e in enumerate(src.entries):
        drive = root / "raw_data" / e.date / e.drive
        want = [e.frame]
        for f in (e.frame - stride, e.frame - 2 * stride):
          if f < 0 or not (drive / "image_02" / "data" / f"{f:010d}.png").is_file() or \
              not (drive / "oxts" / "data" / f"{f:010d}.txt").is_file():
            break
          want.append(f)
        s = src[i]
        n = len(want)
        assert s["images"].shape[0] == s["depth"].shape[0] == n, (split, e.name, stride)
        assert s["intrinsics"].shape[0] == s["cam_to_world"].shape[0] == n
        one = kitti.CrossViewKitti(root, split, depth="none", noise="none")[i]
        np.testing.assert_array_equal(s["cam_to_world"][0], one["cam_to_world"][0])
        np.testing.assert_array_equal(s["images"][0], one["images"][0])
  # A stride past the drive's first frame: negative frame numbers do not exist.
  src = kitti.CrossViewKitti(root, "test1", num_views=3, depth="none",
                             view_stride=max(e.frame for e in kitti.read_split(
                                 root / "splits" / "test1_files.txt")) + 1)
  assert all(src[i]["images"].shape[0] == 1 for i in range(len(src)))


# --- bad input ---

@pytest.fixture
def broken(root, writable_copy):
  return writable_copy(root, "kitti")


def test_missing_root_and_files_name_the_path_and_layout(tmp_path, broken):
  with pytest.raises(FileNotFoundError, match=r"(?s)nowhere.*raw_data/<date>"):
    kitti.CrossViewKitti(tmp_path / "nowhere", "train")
  (broken / "splits" / "test2_files.txt").unlink()
  with pytest.raises(FileNotFoundError, match=r"(?s)test2_files\.txt.*expected Cross-View KITTI layout"):
    kitti.CrossViewKitti(broken, "test2")
  src = kitti.CrossViewKitti(broken, "test1", depth="none")
  e = src.entries[0]
  sat = broken / "satmap" / e.date / e.drive / f"{e.frame:010d}.png"
  sat.unlink()
  with pytest.raises(BadSampleError, match=re.escape(str(sat))):
    src[0]


def test_corrupt_and_truncated_images(broken):
  src = kitti.CrossViewKitti(broken, "test1", depth="none")
  e = src.entries[0]
  image = broken / "raw_data" / e.date / e.drive / "image_02" / "data" / f"{e.frame:010d}.png"
  data = image.read_bytes()
  image.write_bytes(data[: len(data) // 2])
  with pytest.raises(BadSampleError, match=re.escape(str(image))):
    src[0]
  image.write_bytes(b"not a png at all")
  with pytest.raises(BadSampleError, match=re.escape(str(image))):
    src[0]


def test_a_depth_map_of_another_size_than_its_image_is_refused(broken):
  # Stretched to the image's grid it would put every depth on the wrong pixel.
  e = kitti.CrossViewKitti(broken, "test1", depth="png").entries[0]
  path = (broken / "depth" / "data_depth_annotated" / "train" / e.drive / "proj_depth" /
          "groundtruth" / "image_02" / f"{e.frame:010d}.png")
  depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  h, w = depth.shape
  cv2.imwrite(str(path), depth[:, :w // 2])
  with pytest.raises(BadSampleError, match=re.escape(f"{path} is {w // 2}x{h} px, its image {w}x{h}")):
    kitti.CrossViewKitti(broken, "test1", depth="png")[0]


def test_an_image_of_another_size_than_its_calibration_is_refused(broken):
  # P_rect_02 is K of the S_rect_02 grid; scaled from a smaller image's size it came out wrong
  # by that factor, as did the projected velodyne depth, with no error.
  e = kitti.CrossViewKitti(broken, "test1", depth="none").entries[0]
  path = broken / "raw_data" / e.date / e.drive / "image_02" / "data" / f"{e.frame:010d}.png"
  image = cv2.imread(str(path))
  h, w = image.shape[:2]
  cv2.imwrite(str(path), cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
  with pytest.raises(BadSampleError, match=re.escape(f"image {path} is {w // 2}x{h // 2} px, but "
                                                     "S_rect_02 of") + f".* is {w}x{h}"):
    kitti.CrossViewKitti(broken, "test1", depth="none")[0]


def test_calibration_without_p_rect_02_names_the_file(broken):
  e = kitti.CrossViewKitti(broken, "test1", depth="none").entries[0]
  path = broken / "raw_data" / e.date / "calib_cam_to_cam.txt"
  lines = path.read_text().splitlines()
  path.write_text("\n".join(l for l in lines if not l.startswith("P_rect_02:")) + "\n")
  with pytest.raises(ValueError, match=re.escape(f"{path} has no P_rect_02 entry")):
    kitti.CrossViewKitti(broken, "test1", depth="none")[0]
  short = [" ".join(l.split()[:-1]) if l.startswith("P_rect_02:") else l for l in lines]
  path.write_text("\n".join(short) + "\n")
  with pytest.raises(ValueError, match=re.escape(f"{path}: P_rect_02 has 11 numbers, expected 12")):
    kitti.CrossViewKitti(broken, "test1", depth="none")[0]


@pytest.mark.parametrize("field", ["lat", "lon", "yaw"])
def test_a_field_that_is_not_finite_names_its_file(broken, field):
  # float() reads 'nan' and 'inf': the sample's poses and lat/lon would be NaN, naming no file.
  src = kitti.CrossViewKitti(broken, "test1", depth="none")
  e = src.entries[0]
  oxts = broken / "raw_data" / e.date / e.drive / "oxts" / "data" / f"{e.frame:010d}.txt"
  values = oxts.read_text().split()
  values[kitti.OXTS_FIELDS.index(field)] = "nan"
  oxts.write_text(" ".join(values) + "\n")
  with pytest.raises(BadSampleError, match=re.escape(f"oxts file {oxts}: {field} is nan")):
    src[0]
  calib = broken / "raw_data" / e.date / "calib_cam_to_cam.txt"
  lines = [l.replace(l.split()[1], "inf", 1) if l.startswith("P_rect_02:") else l
           for l in calib.read_text().splitlines()]
  calib.write_text("\n".join(lines) + "\n")
  with pytest.raises(ValueError, match=re.escape(f"{calib}: P_rect_02 holds non-finite")):
    kitti.CrossViewKitti(broken, "test1", depth="none")[0]  # the calibration is read first


@pytest.mark.parametrize("word, value", [("num_views", 0), ("num_views", -1), ("view_stride", 0),
                                         ("view_stride", -1), ("satellite_size", 0)])
def test_counts_below_one_are_refused_naming_the_word(root, word, value):
  """num_views=0 read every earlier frame of the drive but one; a stride < 1 read none."""
  with pytest.raises(ValueError, match=rf"{word} must be an integer >= 1.*, got {value}"):
    kitti.CrossViewKitti(root, "test1", **{word: value})


def test_a_split_file_that_is_not_text_names_its_config_block(broken):
  """make_source names the block of an error the constructor raised as its own type, and a type
  that takes other arguments (UnicodeDecodeError: 5) as a ValueError, not a TypeError."""
  (broken / "splits" / "test1_files.txt").write_bytes(b"\xff\xfe\x00 not text")
  with pytest.raises(ValueError, match=r"^config.eval_data.test1: 'utf-8' codec can't decode"):
    data_sources.make_source("kitti", {"root": str(broken), "split": "test1"},
                             "config.eval_data.test1")


def test_split_line_that_does_not_parse(broken):
  path = broken / "splits" / "test1_files.txt"
  lines = path.read_text().splitlines()
  for bad in (lines[0].split()[0] + " 0.1 0.2", "2011_09_26/drive_0001/72.png 0 0 0",
              lines[0].split()[0] + " 0.1 zero 0.3", lines[0].split()[0] + " 0.1 nan 0.3",
              lines[0].split()[0] + " inf 0.2 0.3"):
    path.write_text("\n".join(lines + [bad]) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:{len(lines) + 1}")):
      kitti.CrossViewKitti(broken, "test1")


def test_ground_truth_outside_the_patch(broken):
  path = broken / "splits" / "test1_files.txt"
  first = path.read_text().splitlines()[0].split()[0]
  path.write_text(f"{first} 3.0 0.0 0.0\n")
  src = kitti.CrossViewKitti(broken, "test1", depth="none")
  with pytest.raises(BadSampleError, match="outside"):
    src[0]


@pytest.mark.parametrize("arg", [None, "variant=tiny"])
def test_the_configs_feed_pi3_the_frames_at_their_own_aspect(arg, root):
  """Pi3 reads no intrinsics: every split's frames reach the model resized once, straight to
  data.image_size, with square pixels (the loader's default, the peers' 256x1024, stretched
  1242x375 by 21 %), and the size follows an override of data.image_size."""
  from configs import kitti as kitti_config
  from satjax.data import sources as data_sources
  c = kitti_config.get_config(arg)
  (w, h), (model_h, model_w) = kitti.PEER_IMAGE_WH, c.data.image_size
  assert abs(model_w / model_h / (w / h) - 1) < 0.01, c.data.image_size
  c.data_root = str(root)
  assert data_sources.eval_sources(c)["test1"][0]["images"].shape[1:3] == (model_h, model_w)
  c.data.image_size = (28, 98)
  for key in ("train_data", "eval_data"):
    for name, src in (data_sources.train_sources(c)[0] if key == "train_data" else
                      data_sources.eval_sources(c)).items():
      assert src.image_hw == (28, 98), (key, name)
