"""Test setup: 8 fake CPU devices, so sharding is testable on one CPU. Runs before jax is imported.

Fixture folders ship in tests/fixtures (tests/fixtures/README.md); an environment variable points a
test run at another folder of the same format instead.
"""

import functools
import importlib.metadata
import json
import os
import pathlib
import shutil
import socket

# 8 fake CPU devices. Most of this suite's time is XLA compiling tiny programs: LLVM at -O0 halves
# it, and on jaxlib 0.10 the older elemental fusion emitters take ~40 % off what is left (a smoke
# train step: 19 -> 11 s; jaxlib 0.11 removed them, and XLA aborts on a flag it does not know). At
# full optimisation they compile slower, so only the tests use them. Fast-math stays off; two
# programs of the same maths may fuse and round an ulp apart (tests/test_pi3_parity.py).
_JAXLIB = tuple(int(part) for part in importlib.metadata.version("jaxlib").split(".")[:2])
os.environ["XLA_FLAGS"] = " ".join([
    os.environ.get("XLA_FLAGS", ""), "--xla_force_host_platform_device_count=8",
    "--xla_backend_optimization_level=0",
    "--xla_cpu_use_fusion_emitters=false" if _JAXLIB < (0, 11) else ""]).strip()
# Programs that several tests compile alike (the same tiny train step) compile once per session,
# and a second run of the suite compiles nothing it compiled before.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(pathlib.Path.home() / ".cache" / "satjax" / "jax-tests"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"
DATASET_ENV = "SATJAX_DATASET_FIXTURES"
# The dataset folders every loader test runs on unless DATASET_ENV names one.
DATASET_DEFAULTS = ("datasets", "datasets_second")


def fixture_dir(env_var: str, default: str) -> pathlib.Path:
  """A fixture folder from `env_var`, else tests/fixtures/<default>; it must exist."""
  path = pathlib.Path(os.environ.get(env_var, FIXTURES / default)).resolve()
  if not path.is_dir():
    raise pytest.UsageError(f"fixture folder {path} not found; set {env_var} to its location")
  return path


@functools.cache
def dataset_roots() -> tuple[pathlib.Path, ...]:
  """The dataset fixture folders: $SATJAX_DATASET_FIXTURES alone, else both repo copies. Built
  once, so a module-scoped fixture parametrised with them is built once per folder."""
  if DATASET_ENV in os.environ:
    return (fixture_dir(DATASET_ENV, ""),)
  return tuple(fixture_dir(DATASET_ENV, name) for name in DATASET_DEFAULTS)


@pytest.fixture(scope="session")
def pi3_fixtures() -> pathlib.Path:
  return fixture_dir("SATJAX_PI3_FIXTURES", "pi3")


@pytest.fixture(scope="session")
def metric_fixtures() -> pathlib.Path:
  return fixture_dir("SATJAX_METRIC_FIXTURES", "metrics")


@pytest.fixture
def writable_copy(tmp_path):
  """copy(src, name) -> a copy of a (read-only) fixture folder under tmp_path that tests may break."""
  def copy(src: pathlib.Path, name: str) -> pathlib.Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    for dirpath, _, files in os.walk(dst):
      os.chmod(dirpath, 0o755)
      for f in files:
        os.chmod(pathlib.Path(dirpath) / f, 0o644)
    return dst
  return copy


def pytest_generate_tests(metafunc):
  # One test per upstream case file, so another fixture folder brings its own cases.
  if "pi3_case" in metafunc.fixturenames:
    cases = sorted(p.name for p in fixture_dir("SATJAX_PI3_FIXTURES", "pi3").glob("io_*.npz"))
    if not cases:
      raise pytest.UsageError("no io_*.npz cases in the Pi3 fixture folder")
    metafunc.parametrize("pi3_case", cases)
  # Every dataset test runs once per dataset folder.
  if "dataset_fixtures" in metafunc.fixturenames:
    roots = dataset_roots()
    metafunc.parametrize("dataset_fixtures", roots, ids=[r.name for r in roots], scope="session")


# The modules that take minutes (trainings, subprocesses), slowest first, start before the rest, so
# the workers (pyproject's `-n 2`, one module at a time) finish together rather than one waiting on
# the last. pyproject turns off xdist's own order (most tests first), which would undo this one: it
# started test_nuscenes' 235 quick tests first and left test_readme's 3 minutes for the end. Their
# order is what a run of the suite took: test_trainer ~12 minutes of the ~36 both workers spend.
SLOW_MODULES = ("test_trainer.py", "test_evaluate.py", "test_readme.py", "test_satmetric.py",
                "test_sweep.py", "test_losses.py", "test_contract.py", "test_pi3.py",
                "test_predict.py")


def pytest_collection_modifyitems(items):
  rank = lambda item: (SLOW_MODULES.index(item.path.name) if item.path.name in SLOW_MODULES
                       else len(SLOW_MODULES))
  items.sort(key=rank)  # stable: the order within a module, and among the others, is kept


FIXTURE_SOURCES = ("synthetic", "kitti", "oxford", "nuscenes")


@pytest.fixture
def fixture_source(dataset_fixtures):
  """make(name, noise) -> that source on the dataset fixture folder (synthetic: no files), small."""
  def make(name: str, noise):
    root = dataset_fixtures
    if name == "synthetic":
      from satjax.data import synthetic
      settings = synthetic.SyntheticSettings(image_hw=(28, 56), num_frames=2, sat_size=72)
      return synthetic.SyntheticSource("train", num_samples=3, settings=settings, noise=noise)
    if name == "kitti":
      from satjax.data import kitti
      return kitti.CrossViewKitti(root / "kitti_cvl_mini", "test1", num_views=3, noise=noise,
                                  depth="none")
    if name == "oxford":
      from satjax.data import oxford
      return oxford.CrossViewOxford(root / "oxford_cvl_mini", "val", noise=noise)
    from satjax.data import nuscenes
    folder = root / "nuscenes_mini"
    expected = json.loads((folder / "expected.json").read_text())
    sample = next(iter(expected["samples"].values()))
    cameras = tuple(c for c in nuscenes.CAMERAS if c in sample)[:2]  # the folder's own cameras
    return nuscenes.NuScenesSource(folder, expected["version"], noise=noise, cameras=cameras)
  return make


def tensorboard_events(path):
  """The events of one TensorBoard file (TFRecord framing: length, its CRC, data, CRC)."""
  from tensorboardX.proto import event_pb2
  data, i, events = path.read_bytes(), 0, []
  while i < len(data):
    n = int.from_bytes(data[i:i + 8], "little")
    events.append(event_pb2.Event.FromString(data[i + 12:i + 12 + n]))
    i += 12 + n + 4
  return events


def tensorboard_scalars(folder):
  """[(tag, step)] of a run's event files as TensorBoard reads them: a file's START at step s
  (a writer's purge_step) hides what the files before it logged at steps s and later."""
  out = []
  for path in sorted(folder.iterdir(), key=lambda p: p.stat().st_mtime):
    for event in tensorboard_events(path):
      if event.session_log.status == 1:
        out = [(tag, step) for tag, step in out if step < event.step]
      out += [(value.tag, event.step) for value in event.summary.value]
  return out


def free_port() -> int:
  """A TCP port free on this machine now: a two-process test's coordinator address."""
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def fill_the_disk(monkeypatch, *modules):
  """open() in `modules` as on a disk that fills up: a file opened for writing takes half of the
  first text written to it, then raises ENOSPC (what a kill mid-write leaves, too)."""
  import errno
  real = open

  class Filling:
    def __init__(self, f):
      self._f = f

    def write(self, text):
      self._f.write(text[:len(text) // 2])
      self._f.flush()
      raise OSError(errno.ENOSPC, "No space left on device")

    def writelines(self, lines):
      self.write("".join(lines))

    def __enter__(self):
      return self

    def __exit__(self, *exc):
      self._f.close()

  def filling_open(path, mode="r", *args, **kwargs):
    f = real(path, mode, *args, **kwargs)
    return Filling(f) if "w" in mode else f

  for module in modules:
    monkeypatch.setattr(module, "open", filling_open, raising=False)
