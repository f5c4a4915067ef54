"""Test setup: 8 fake CPU devices, so sharding is testable on one CPU. Runs before jax is imported."""

import os
import pathlib
import shutil

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           " --xla_force_host_platform_device_count=8").strip()

import pytest  # noqa: E402

SHARED_FIXTURES = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures"


def fixture_dir(env_var: str, default: str) -> pathlib.Path:
  """A fixture folder from `env_var`, else ../shared/fixtures/<default>; it must exist."""
  path = pathlib.Path(os.environ.get(env_var, SHARED_FIXTURES / default)).resolve()
  if not path.is_dir():
    raise pytest.UsageError(f"fixture folder {path} not found; set {env_var} to its location")
  return path


@pytest.fixture(scope="session")
def pi3_fixtures() -> pathlib.Path:
  return fixture_dir("SATJAX_PI3_FIXTURES", "pi3")


@pytest.fixture(scope="session")
def dataset_fixtures() -> pathlib.Path:
  return fixture_dir("SATJAX_DATASET_FIXTURES", "datasets")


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


@pytest.fixture(scope="session")
def metric_fixtures() -> pathlib.Path:
  return fixture_dir("SATJAX_METRIC_FIXTURES", "metrics")
