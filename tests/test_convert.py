"""The safetensors loader: every official key maps, bad checkpoints fail clearly, the config says
what the shapes say, the CLI round-trips."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec
from safetensors.numpy import load_file, save_file

from satjax import checkpoint
from satjax.models import convert
from satjax.models.pi3 import HEAD_DECODERS, HeadDecoderConfig, Pi3Config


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
  # The official shapes are recognised as the release: load_pi3(path) needs no config.
  inferred, _ = convert.infer_config(official)
  assert inferred == Pi3Config.large()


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


def fixture_dims(pi3_fixtures):
  """The `dims` section of the folder's config.json, as its builder wrote it."""
  return json.loads((pi3_fixtures / "config.json").read_text())["dims"]


def test_wrong_config_is_summarised_with_what_the_shapes_say(pi3_fixtures, fixture_tensors):
  path, tensors = fixture_tensors
  enc, dec = (fixture_dims(pi3_fixtures)[k] for k in ("encoder", "decoder"))
  with pytest.raises(ValueError) as e:
    convert.load_pi3(path, Pi3Config.large())
  message = str(e.value)
  # Over a thousand problems (every key of the tiny checkpoint mismatches the large model): the
  # count, the first ten and the dims the shapes show, not a thousand lines.
  count = int(message.split("Pi3 config: ")[1].split(" problems")[0])
  assert count > 1000
  assert message.count("shape mismatch for") == 10
  assert f"... and {count - 10} more" in message
  assert f"dec_width={dec['dim']}" in message
  assert f"encoder=ViTConfig(width={enc['embed_dim']}, depth={enc['depth']}, num_heads=?" in message
  assert len(message.splitlines()) < 30


def test_no_config_on_another_checkpoint_names_its_dims(pi3_fixtures, fixture_tensors):
  path, _ = fixture_tensors
  with pytest.raises(ValueError) as e:
    convert.load_pi3(path)
  message = str(e.value)
  assert f"{path} is not the released Pi3" in message
  assert "this looks like a" in message and "pass config=Pi3Config(...)" in message
  d = fixture_dims(pi3_fixtures)
  enc, dec = d["encoder"], d["decoder"]
  head = lambda name: (f"{name}=HeadDecoderConfig(width={d[name]['dec_embed_dim']}, "
                       f"depth={d[name]['depth']}, num_heads=?, "
                       f"mlp_dim={int(d[name]['dec_embed_dim'] * d[name]['mlp_ratio'])}, "
                       f"out_dim={d[name]['out_dim']})")
  for dims in (f"ViTConfig(width={enc['embed_dim']}, depth={enc['depth']}, num_heads=?, "
               f"mlp_dim={enc['mlp_hidden']}, num_registers={enc['num_register_tokens']}, "
               f"pos_grid={enc['pos_embed_grid'][0]}, patch_size={d['patch_size']})",
               f"dec_depth={dec['depth']}", f"dec_heads={dec['num_heads']}",
               f"dec_registers={dec['num_register_tokens']}", "rope_base=?",
               head("point_decoder"), head("camera_decoder")):
    assert dims in message, dims
  assert "cannot tell the ? fields (encoder.num_heads, point_decoder.num_heads" in message


def test_inferred_config_is_the_fixture_up_to_what_shapes_cannot_tell(fixture_tensors,
                                                                        fixture_config):
  _, tensors = fixture_tensors
  inferred, untold = convert.infer_config({k: v.shape for k, v in tensors.items()})
  heads = {f"{n}.num_heads" for n in HEAD_DECODERS}
  assert set(untold) == {"encoder.num_heads", "rope_base", *heads}
  told = dataclasses.replace(
      inferred, encoder=dataclasses.replace(inferred.encoder,
                                            num_heads=fixture_config.encoder.num_heads),
      rope_base=fixture_config.rope_base,
      **{n: dataclasses.replace(getattr(inferred, n),
                                num_heads=getattr(fixture_config, n).num_heads)
         for n in HEAD_DECODERS})
  assert told == fixture_config
  assert inferred.dec_heads == fixture_config.dec_heads  # from the qk-norm's head dim


def test_head_decoders_have_their_own_dims(pi3_fixtures, tmp_path):
  d = json.loads((pi3_fixtures / "config.json").read_text())
  dims = d["dims"]
  point = dims["point_decoder"]  # kept; the other two are given dims of their own
  point_config = HeadDecoderConfig(width=point["dec_embed_dim"], depth=point["depth"],
                                   num_heads=point["dec_num_heads"],
                                   mlp_dim=int(point["dec_embed_dim"] * point["mlp_ratio"]),
                                   out_dim=point["out_dim"])
  dims["camera_decoder"].update(dec_embed_dim=24, depth=1, dec_num_heads=2, out_dim=16,
                                mlp_ratio=4)
  dims["camera_head"]["dim"] = 16
  conf_depth = point["depth"] + 1
  dims["conf_decoder"] = dict(point, out_dim=8, depth=conf_depth)
  dims["conf_head"]["dec_embed_dim"] = 8
  (tmp_path / "config.json").write_text(json.dumps(d))
  config = convert.config_from_fixture_json(tmp_path / "config.json")
  assert config.camera_decoder == HeadDecoderConfig(width=24, depth=1, num_heads=2, mlp_dim=96,
                                                    out_dim=16)
  assert config.conf_decoder == dataclasses.replace(point_config, depth=conf_depth, out_dim=8)
  assert config.point_decoder == point_config
  shapes = {k: shape for k, (_, shape) in convert.rename_table(config).items()}
  assert shapes["camera_decoder.projects.weight"] == (24, 2 * dims["decoder"]["dim"])
  assert "camera_decoder.blocks.1.norm1.weight" not in shapes
  assert f"conf_decoder.blocks.{conf_depth - 1}.norm1.weight" in shapes
  assert f"conf_decoder.blocks.{conf_depth}.norm1.weight" not in shapes
  assert shapes["conf_head.proj.weight"] == (dims["patch_size"] ** 2, 8)
  assert shapes["camera_head.fc_t.weight"] == (3, 16)
  inferred, _ = convert.infer_config(shapes)  # and the shapes tell these dims back
  assert inferred.camera_decoder == dataclasses.replace(config.camera_decoder, num_heads=16)
  assert inferred.conf_decoder == dataclasses.replace(config.conf_decoder, num_heads=16)
  # to_dict / from_dict round-trip, through JSON as convert writes it.
  for c in (config, Pi3Config.large(), Pi3Config.tiny(compute_dtype="bfloat16", remat=True)):
    assert Pi3Config.from_dict(json.loads(json.dumps(c.to_dict()))) == c
  old = {k: v for k, v in Pi3Config.tiny().to_dict().items() if k not in HEAD_DECODERS}
  with pytest.raises(ValueError, match=r"no fields \['head_depth', 'head_width'\]"):
    Pi3Config.from_dict({**old, "head_width": 48, "head_depth": 2})


@pytest.mark.parametrize("dtype", [np.float16, ml_dtypes.bfloat16])
def test_half_precision_checkpoints_load_as_float32(fixture_tensors, fixture_config, tmp_path,
                                                    dtype):
  _, tensors = fixture_tensors
  path = tmp_path / "half.safetensors"
  save_file({k: v.astype(dtype) for k, v in tensors.items()}, path)  # buffers included
  _, half = convert.load_pi3(path, fixture_config)
  _, full = convert.load_pi3(fixture_tensors[0], fixture_config)
  for a, b in zip(jax.tree.leaves(half), jax.tree.leaves(full)):
    assert a.dtype == np.float32
    np.testing.assert_array_equal(a, b.astype(dtype).astype(np.float32))  # the stored values


def test_integer_weights_are_refused_by_name(fixture_tensors, fixture_config, tmp_path):
  _, tensors = fixture_tensors
  key = next(k for k in tensors if k.endswith("qkv.weight"))
  path = tmp_path / "int.safetensors"
  save_file(dict(tensors, **{key: tensors[key].astype(np.int32)}), path)
  refusal = rf"{path} holds weights that are not float32, float16 or bfloat16: .*\n  {key} is I32"
  with pytest.raises(ValueError, match=refusal):
    convert.load_pi3(path, fixture_config)


def test_loaded_params_are_jax_arrays_in_flax_layout(fixture_tensors, fixture_config):
  path, tensors = fixture_tensors
  _, params = convert.load_pi3(path, fixture_config)
  table = convert.rename_table(fixture_config)
  for key, (flax_path, _) in table.items():
    leaf = params
    for name in flax_path:
      leaf = leaf[name]
    assert isinstance(leaf, jax.Array), key
    np.testing.assert_array_equal(leaf, convert.to_flax_layout(flax_path[-1], tensors[key]), key)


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
  cli = lambda *args: subprocess.run([sys.executable, "-m", "satjax.models.convert", str(path),
                                      str(out), *args], capture_output=True, text=True)
  first = cli(f"--config_json={pi3_fixtures / 'config.json'}")
  assert first.returncode == 0, first.stderr
  # A second run into the same folder, with the config the first one wrote: refused, in one line.
  again = cli(f"--config_json={out / 'pi3_config.json'}")
  assert again.returncode != 0
  refusal = f"{out} already holds a conversion (params, pi3_config.json); pass --overwrite"
  assert again.stderr.startswith("satjax.models.convert: ") and refusal in again.stderr
  assert "Traceback" not in again.stderr
  (tmp_path / "dims.txt").write_text("fx=1\n")
  with pytest.raises(ValueError, match=r"dims.txt: not a JSON config"):
    convert.load_config_json(tmp_path / "dims.txt")
  # A config of missing or mistyped fields, or a folder, named too (they were tracebacks).
  for text, says in (('{"dims": {}}', r"dims.txt: not a Pi3 config \(KeyError: 'encoder'\)"),
                     ('{"encoder": 3}', r"dims.txt: not a Pi3 config \(TypeError: "),
                     ("[1, 2]", r"dims.txt: not a Pi3 config \(a JSON list, not an object\)")):
    (tmp_path / "dims.txt").write_text(text)
    with pytest.raises(ValueError, match=says):
      convert.load_config_json(tmp_path / "dims.txt")
  with pytest.raises(ValueError, match=rf"{tmp_path} is a folder, not a JSON config"):
    convert.load_config_json(tmp_path)
  # An out_dir that is a file: said before the checkpoint is read, not as Errno 17 after.
  with pytest.raises(FileExistsError, match=r"dims.txt is a file, not a folder"):
    convert.convert(tmp_path / "absent.safetensors", str(tmp_path / "dims.txt"))
  overwritten = cli(f"--config_json={out / 'pi3_config.json'}", "--overwrite")
  assert overwritten.returncode == 0, overwritten.stderr
  config, restored = convert.load_converted(out)
  assert config == fixture_config
  _, params = convert.load_pi3(path, fixture_config)
  assert jax.tree.structure(restored) == jax.tree.structure(params)
  for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(params)):
    np.testing.assert_array_equal(np.asarray(a), b)


def test_a_checkpoint_with_a_file_cut_short_is_named_in_one_line(tmp_path):
  # A data file copied in part: Orbax raised a bare Exception of TensorStore's spec, pages long.
  def cut_largest(folder):
    largest = max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    with open(largest, "r+b") as f:
      f.truncate(100)
  params = {"w": jnp.arange(20000.0), "b": jnp.ones(3)}
  checkpoint.save_params(tmp_path / "params", params)
  cut_largest(tmp_path / "params")
  with pytest.raises(checkpoint.IncompleteCheckpointError,
                     match=rf"^{tmp_path / 'params'} cannot be read \(.*\): a file of it is cut "
                           r"short or damaged; copy or write it again$"):
    checkpoint.restore_params(tmp_path / "params")
  run = checkpoint.Checkpointer(tmp_path / "run")
  run.save(3, params, {"count": jnp.int32(0)}, {"step": jnp.int32(3)}, None, {"config": "{}"})
  run.close()
  cut_largest(tmp_path / "run" / "3" / "params")
  run = checkpoint.Checkpointer(tmp_path / "run", read_only=True)
  with pytest.raises(checkpoint.IncompleteCheckpointError,
                     match=rf"^{tmp_path / 'run' / '3'} cannot be read \(.*\): delete that folder"):
    run.restore_params(3)
  run.close()


def test_params_saved_over_a_mesh_restore_in_a_process_with_one_device(tmp_path):
  # A base trained over this suite's 8 CPU devices (or over several hosts) read back by a
  # process that has one: Orbax alone would place each array on devices that are not there.
  mesh = jax.make_mesh((8,), ("data",))
  params = {"w": jax.device_put(jnp.arange(16.0).reshape(8, 2),
                                NamedSharding(mesh, PartitionSpec("data"))), "b": jnp.ones(3)}
  checkpoint.save_params(tmp_path / "params", params)
  run = checkpoint.Checkpointer(tmp_path / "run")  # and a training run's step, as eval reads it
  run.save(3, params, {"count": jnp.int32(0)}, {"step": jnp.int32(3)}, None, {"config": "{}"})
  run.close()
  script = ("import sys, jax, numpy as np; from satjax import checkpoint; "
            "p = checkpoint.restore_params(sys.argv[1]); "
            "q, meta = checkpoint.Checkpointer(sys.argv[2], read_only=True).restore_params(3); "
            "print(jax.device_count(), *(np.asarray(t['w']).sum() for t in (p, q)), "
            "p['w'].shape, p['b'].tolist(), meta)")
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
  out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "params"),
                        str(tmp_path / "run")], env={**os.environ, "XLA_FLAGS": " ".join(flags)},
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.split("\n")[0] == "1 120.0 120.0 (8, 2) [1.0, 1.0, 1.0] {'config': '{}'}"
