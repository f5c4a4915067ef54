"""The safetensors loader: every official key maps, bad checkpoints fail clearly, the CLI round-trips."""

import subprocess
import sys

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from satjax.models import convert
from satjax.models.pi3 import Pi3Config


def read_key_listing(path):
  """full_keys.tsv: key, shape, dtype, numel per line; a last `total_params` line."""
  keys, total = {}, None
  for line in path.read_text().splitlines()[1:]:
    fields = line.split("\t")
    if fields[0] == "total_params":
      total = int(fields[1])
    else:
      keys[fields[0]] = tuple(int(d) for d in fields[1].split(","))
  return keys, total


def test_every_official_key_maps_with_its_shape(pi3_fixtures):
  official, total = read_key_listing(pi3_fixtures / "full_keys.tsv")
  table = convert.rename_table(Pi3Config.large())
  assert set(table) | set(convert.BUFFERS) == set(official)
  assert not set(table) & set(convert.BUFFERS)
  mismatched = {k: (shape, official[k]) for k, (_, shape) in table.items() if shape != official[k]}
  assert not mismatched
  flax_paths = [path for path, _ in table.values()]
  assert len(set(flax_paths)) == len(flax_paths)  # each key lands on its own param
  params = convert.param_shapes(Pi3Config.large())
  assert sum(x.size for x in jax.tree.leaves(params)) == total


@pytest.fixture(scope="module")
def fixture_tensors(pi3_fixtures):
  return pi3_fixtures / "model.safetensors", load_file(pi3_fixtures / "model.safetensors")


@pytest.fixture(scope="module")
def fixture_config(pi3_fixtures):
  return convert.config_from_fixture_json(pi3_fixtures / "config.json")


def test_unknown_missing_and_misshapen_keys_are_all_named(fixture_tensors, fixture_config, tmp_path):
  _, tensors = fixture_tensors
  tensors = dict(tensors)
  dropped = "decoder.1.attn.k_norm.bias"
  del tensors[dropped]
  tensors["decoder.1.attn.extra.weight"] = np.zeros((2, 2), np.float32)
  reshaped = "camera_head.fc_t.weight"
  original_shape = tensors[reshaped].shape
  tensors[reshaped] = np.zeros((original_shape[0] + 1, original_shape[1]), np.float32)
  path = tmp_path / "edited.safetensors"
  save_file(tensors, path)
  with pytest.raises(ValueError) as e:
    convert.load_pi3(path, fixture_config)
  message = str(e.value)
  assert str(path) in message
  assert f"missing key {dropped}" in message
  assert "unknown key decoder.1.attn.extra.weight (2, 2)" in message
  bigger = (original_shape[0] + 1, original_shape[1])
  assert f"shape mismatch for {reshaped}: checkpoint {bigger}, model {original_shape}" in message


def test_wrong_config_reports_every_key(fixture_tensors):
  path, tensors = fixture_tensors
  with pytest.raises(ValueError) as e:
    convert.load_pi3(path, Pi3Config.large())
  # The tiny checkpoint lacks the large model's extra blocks and mismatches everywhere else.
  assert "missing key decoder.35.mlp.fc2.weight" in str(e.value)
  assert "shape mismatch for encoder.pos_embed" in str(e.value)


def test_truncated_and_foreign_files_name_the_file(fixture_tensors, fixture_config, tmp_path):
  path, _ = fixture_tensors
  truncated = tmp_path / "truncated.safetensors"
  truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
  foreign = tmp_path / "model.pth"
  foreign.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)  # a zip, as torch.save writes
  for bad in (truncated, foreign):
    with pytest.raises(ValueError, match=rf"{bad} is not a complete safetensors file"):
      convert.load_pi3(bad, fixture_config)
  with pytest.raises(FileNotFoundError, match="no Pi3 checkpoint at .*absent.safetensors"):
    convert.load_pi3(tmp_path / "absent.safetensors", fixture_config)


def test_unexpected_normalisation_buffer_is_refused(fixture_tensors, fixture_config, tmp_path):
  _, tensors = fixture_tensors
  tensors = dict(tensors, image_std=np.full((1, 3, 1, 1), 0.5, np.float32))
  path = tmp_path / "other_std.safetensors"
  save_file(tensors, path)
  with pytest.raises(ValueError, match="buffer image_std"):
    convert.load_pi3(path, fixture_config)


def test_cli_writes_an_orbax_checkpoint_that_restores_exactly(pi3_fixtures, fixture_tensors,
                                                            fixture_config, tmp_path):
  path, _ = fixture_tensors
  out = tmp_path / "pi3_tiny"
  subprocess.run([sys.executable, "-m", "satjax.models.convert", str(path), str(out),
                  f"--config_json={pi3_fixtures / 'config.json'}"], check=True,
                 capture_output=True)
  config, restored = convert.load_converted(out)
  assert config == fixture_config
  _, params = convert.load_pi3(path, fixture_config)
  assert jax.tree.structure(restored) == jax.tree.structure(params)
  for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(params)):
    np.testing.assert_array_equal(np.asarray(a), b)
