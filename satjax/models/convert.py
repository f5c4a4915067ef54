"""Load the official Pi3 `model.safetensors` into Flax params (no torch needed).

The mapping is a rename table built from the Flax param tree: `decoder_3/attn/qkv/kernel` is
upstream `decoder.3.attn.qkv.weight`, Linear weights are transposed to (in, out) and conv
weights to (kh, kw, in, out). Every upstream key must be used exactly once.

  python -m satjax.models.convert model.safetensors out_dir [--config_json=...] [--overwrite]

writes an Orbax checkpoint of the params to out_dir/params and the model config to
out_dir/pi3_config.json. --config_json takes that pi3_config.json or an upstream-fixture
config.json; without it the checkpoint must be the released model. Training needs no conversion:
a config's `init.pi3_checkpoint` takes model.safetensors itself as well as such a folder
(`load_base`).
"""

import dataclasses
import functools
import json
import math
import mmap
import os
import re
import shutil
from typing import Any

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from safetensors import SafetensorError, safe_open

from satjax import hosts
from satjax.models.pi3 import (HEAD_DECODERS, IMAGENET_MEAN, IMAGENET_STD, HeadDecoderConfig, Pi3,
                               Pi3Config)
from satjax.models.vit import ViTConfig

# Upstream buffers with no Flax parameter: the model holds them as constants, so the loader
# checks the checkpoint's values instead of copying them.
BUFFERS = {"image_mean": IMAGENET_MEAN, "image_std": IMAGENET_STD}


@functools.cache  # tracing Pi3-large's init takes 1.5-3.7 s
def param_shapes(config: Pi3Config) -> dict[str, Any]:
  """The params pytree of `Pi3(config)` as ShapeDtypeStructs, without allocating anything (one
  object per config: read it, do not change it)."""
  p = config.encoder.patch_size
  images = jax.ShapeDtypeStruct((1, 1, p, p, 3), jnp.float32)
  return jax.eval_shape(Pi3(config).init, jax.random.key(0), images)["params"]


def upstream_key(path: tuple[str, ...]) -> str:
  """('decoder_3', 'attn', 'qkv', 'kernel') -> 'decoder.3.attn.qkv.weight'."""
  *modules, leaf = path
  modules = [re.sub(r"_(\d+)$", r".\1", m) for m in modules]
  return ".".join(modules + [{"kernel": "weight", "scale": "weight"}.get(leaf, leaf)])


def to_upstream_layout(leaf: str, x):
  """The upstream shape (or array) of a Flax param; `to_flax_layout` inverts it."""
  if leaf == "kernel" and len(x.shape) == 2:
    return x.T if isinstance(x, np.ndarray) else tuple(reversed(x.shape))
  if leaf == "kernel" and len(x.shape) == 4:  # (kh, kw, in, out) <- (out, in, kh, kw)
    return x.transpose(3, 2, 0, 1) if isinstance(x, np.ndarray) else tuple(
        x.shape[i] for i in (3, 2, 0, 1))
  return x if isinstance(x, np.ndarray) else tuple(x.shape)


def to_flax_layout(leaf: str, x):
  """An upstream-layout array (numpy or jax) in Flax's layout."""
  if leaf == "kernel" and x.ndim == 2:
    return x.T
  if leaf == "kernel" and x.ndim == 4:
    return x.transpose(2, 3, 1, 0)
  return x


def rename_table(config: Pi3Config) -> dict[str, tuple[tuple[str, ...], tuple[int, ...]]]:
  """{upstream key: (Flax param path, upstream shape)} for every parameter of the model."""
  table = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(param_shapes(config))[0]:
    names = tuple(k.key for k in path)
    table[upstream_key(names)] = (names, to_upstream_layout(names[-1], leaf))
  return table


def _set(tree: dict, path: tuple[str, ...], value) -> None:
  for name in path[:-1]:
    tree = tree.setdefault(name, {})
  tree[path[-1]] = value


def infer_config(shapes: dict[str, tuple[int, ...]]) -> tuple[Pi3Config, tuple[str, ...]]:
  """What the tensor shapes of an upstream checkpoint tell of its Pi3Config.

  Widths, depths, register counts, the position-embedding grid, the patch size and every MLP and
  output dim are in the shapes; so is the trunk decoder's head count (its qk-norm is a LayerNorm
  over one head). The encoder's and the head decoders' head counts and the RoPE base are not:
  they are taken from the release and returned by name as the second value. Raises KeyError or
  ValueError when a tensor that every Pi3 has is absent or misshapen.
  """
  large = Pi3Config.large()

  def count(prefix):  # the number of blocks prefix.0., prefix.1., ...
    pattern = re.compile(rf"{re.escape(prefix)}\.(\d+)\.")
    return len({m.group(1) for k in shapes if (m := pattern.match(k))})

  width, _, patch, _ = shapes["encoder.patch_embed.proj.weight"]
  encoder = ViTConfig(width=width, depth=count("encoder.blocks"), num_heads=large.encoder.num_heads,
                      mlp_dim=shapes["encoder.blocks.0.mlp.fc1.weight"][0],
                      num_registers=shapes["encoder.register_tokens"][1],
                      pos_grid=math.isqrt(shapes["encoder.pos_embed"][1] - 1), patch_size=patch)
  heads = {name: HeadDecoderConfig(
      width=shapes[f"{name}.projects.weight"][0], depth=count(f"{name}.blocks"),
      num_heads=getattr(large, name).num_heads,
      mlp_dim=shapes[f"{name}.blocks.0.mlp.fc1.weight"][0],
      out_dim=shapes[f"{name}.linear_out.weight"][0]) for name in HEAD_DECODERS}
  dec_width = shapes["decoder.0.norm1.weight"][0]
  config = Pi3Config(encoder=encoder, dec_width=dec_width, dec_depth=count("decoder"),
                     dec_heads=dec_width // shapes["decoder.0.attn.q_norm.weight"][0],
                     dec_mlp_dim=shapes["decoder.0.mlp.fc1.weight"][0],
                     dec_registers=shapes["register_token"][2], rope_base=large.rope_base, **heads)
  untold = ("encoder.num_heads", *(f"{name}.num_heads" for name in HEAD_DECODERS), "rope_base")
  return config, untold


def describe(config: Pi3Config, untold: tuple[str, ...] = ()) -> str:
  """`config` as the Pi3Config(...) expression that builds it, the `untold` fields written `?`."""
  def expr(obj, prefix, sep):
    args = []
    for field in dataclasses.fields(obj):
      name, value = prefix + field.name, getattr(obj, field.name)
      if field.name in ("compute_dtype", "remat"):
        continue  # how to run it, not what the checkpoint holds
      text = (expr(value, name + ".", ", ") if dataclasses.is_dataclass(value)
              else "?" if name in untold else repr(value))
      args.append(f"{field.name}={text}")
    return f"{type(obj).__name__}({sep.join(args)})"
  return expr(config, "", ",\n    ")


def _summary(problems: list[str], limit: int = 10) -> str:
  shown = "\n  ".join(problems[:limit])
  more = f"\n  ... and {len(problems) - limit} more" if len(problems) > limit else ""
  return f"{len(problems)} problems:\n  {shown}{more}"


def _float_tolerance(dtype) -> float:
  """How far a stored normalisation constant may be from its float32 value: its dtype's rounding."""
  return max(1e-6, float(ml_dtypes.finfo(dtype).eps))


def load_pi3(path: str | os.PathLike, config: Pi3Config | None = None, shardings=None):
  """Reads an upstream Pi3 safetensors checkpoint. Returns (config, params): float32 jax arrays on
  the default device, or placed by `shardings` (a pytree of `jax.sharding.Sharding`s shaped like
  the params), read one tensor at a time (the peak: the weights and one tensor).

  `config=None` takes the released model, `Pi3Config.large()`, after checking that the tensor
  shapes are the release's; any other checkpoint raises a ValueError that names the dims its
  shapes show (`infer_config`) and asks for the config. float16 and bfloat16 checkpoints load,
  upcast (exactly) to float32. Raises ValueError listing the first unknown, missing and misshapen
  keys (with both shapes) and their count, and for a file that is not a complete safetensors file.
  """
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"no Pi3 checkpoint at {path}")
  try:
    f = safe_open(path, framework="numpy")
  except SafetensorError as e:
    raise ValueError(f"{path} is not a complete safetensors file ({e}). Pi3 is loaded from the "
                     "official model.safetensors; re-download it if it is truncated.") from None
  with f:
    shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    try:
      inferred, untold = infer_config(shapes)
    except (KeyError, ValueError, IndexError):
      inferred, untold = None, ()  # not even the skeleton of a Pi3: the key check says why
    if config is None:
      if inferred is not None and inferred != Pi3Config.large():
        raise ValueError(
            f"{path} is not the released Pi3 (Pi3Config.large()); this looks like a\n  "
            f"{describe(inferred, untold)}\ncheckpoint: pass config=Pi3Config(...) with these "
            f"dims (on the command line: --config_json, a pi3_config.json of them). The tensor "
            f"shapes cannot tell the ? fields ({', '.join(untold)}; the release has 16 heads "
            "everywhere and rope_base=100.0): take them from the code that made it.")
      config = Pi3Config.large()
    table = rename_table(config)
    expected = {k: shape for k, (_, shape) in table.items()} | {k: (1, 3, 1, 1) for k in BUFFERS}
    problems = [f"shape mismatch for {k}: checkpoint {shapes[k]}, model {expected[k]}"
                for k in expected if k in shapes and shapes[k] != expected[k]]
    problems += [f"unknown key {k} {shapes[k]}" for k in shapes if k not in expected]
    problems += [f"missing key {k} {expected[k]}" for k in expected if k not in shapes]
    if problems:
      hint = (f"\nIts shapes look like\n  {describe(inferred, untold)}\n(? = not in the shapes)"
              if inferred is not None and inferred != config else "")
      raise ValueError(f"{path} does not match the Pi3 config: {_summary(problems)}{hint}")
    for name, value in BUFFERS.items():
      stored = f.get_tensor(name)
      atol = _float_tolerance(stored.dtype)
      if not np.allclose(stored.astype(np.float32).ravel(), value, atol=atol):
        raise ValueError(f"{path}: buffer {name} is {stored.ravel().tolist()} ({stored.dtype}), "
                         f"but Pi3 normalises with {list(value)}")
    dtypes = {k: f.get_slice(k).get_dtype() for k in table}
  bad = {k: d for k, d in dtypes.items() if d not in _FLOAT_DTYPES}
  if bad:
    raise ValueError(f"{path} holds weights that are not float32, float16 or bfloat16: "
                     f"{_summary([f'{k} is {d}' for k, d in bad.items()])}")
  return config, _read_params(path, table, dtypes, shardings)


_FLOAT_DTYPES = {"F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16}


def _read_params(path: str, table: dict, dtypes: dict[str, str], shardings=None) -> dict:
  """The checkpoint's tensors as float32 jax arrays in Flax's layout, one tensor in memory at a
  time.

  safetensors' own reader maps the file, and every page it touches counts in the process's RSS
  until the file closes: a second copy of the weights at the peak (7.4 GiB for Pi3-large's 3.6).
  So the bytes are read with plain file reads, each tensor's into the buffer that jax on CPU then
  adopts without a copy; a kernel (or a half-precision leaf) is read into one reused buffer and
  written from there in Flax's layout, as float32 (bench/RESULTS.md has the time and the peak
  against torch's load).
  """
  with open(path, "rb") as f:
    header_bytes = int.from_bytes(f.read(8), "little")
    header = json.loads(f.read(header_bytes))  # safe_open has checked it against the file
    offsets = {k: header[k]["data_offsets"] for k in table}
    scratch = empty_pages((max(stop - start for start, stop in offsets.values()),), np.uint8)
    params = {}
    for key, (flax_path, _) in table.items():
      leaf, dtype, shape = flax_path[-1], _FLOAT_DTYPES[dtypes[key]], header[key]["shape"]
      start, stop = offsets[key]
      as_stored = leaf != "kernel" and dtype == np.float32
      stored = (empty_pages(shape, np.float32) if as_stored
                else scratch[:stop - start].view(dtype).reshape(shape))
      f.seek(8 + header_bytes + start)
      f.readinto(stored.reshape(-1).view(np.uint8))
      array = stored if as_stored else _to_flax_float32(leaf, stored)
      _set(params, flax_path, _place(array, _get(shardings, flax_path)))
  return params


def _get(tree, path: tuple[str, ...]):
  if tree is None:
    return None
  for name in path:
    tree = tree[name]
  return tree


def _place(array: np.ndarray, sharding) -> jax.Array:
  """A host buffer as a jax array on the default device or with `sharding`. On CPU an aligned
  buffer (`empty_pages`) becomes the array without a copy; elsewhere each device gets its shard."""
  if sharding is None:
    return jax.device_put(array)
  return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def empty_pages(shape, dtype) -> np.ndarray:
  """np.empty on its own anonymous memory map. Page-aligned, so XLA:CPU adopts it without a copy;
  and not marked for transparent huge pages, as numpy marks its large arrays: where the kernel
  compacts memory for those on the fault (defrag=madvise), loading Pi3-large took 4x longer."""
  count = math.prod(shape)
  flags = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | getattr(mmap, "MAP_POPULATE", 0)  # fault at once
  pages = mmap.mmap(-1, max(1, count * np.dtype(dtype).itemsize), flags=flags)
  return np.frombuffer(pages, dtype, count).reshape(shape)  # the array keeps the map alive


def _to_flax_float32(leaf: str, stored: np.ndarray) -> np.ndarray:
  """to_flax_layout(leaf, stored) as a new float32 array on its own pages. A 2-D transpose goes 64
  rows at a time, which keeps both sides in cache: 2-3x numpy's one-pass copy of a transposed
  view."""
  view = to_flax_layout(leaf, stored)
  out = empty_pages(view.shape, np.float32)
  if view.ndim == 2 and leaf == "kernel":
    for row in range(0, stored.shape[0], 64):
      out[:, row:row + 64] = stored[row:row + 64].T
  else:
    out[...] = view
  return out


def config_from_fixture_json(path: str | os.PathLike) -> Pi3Config:
  """Translates the `dims` section of an upstream-fixture config.json into a Pi3Config."""
  with open(path) as f:
    dims = json.load(f)["dims"]
  enc, dec = dims["encoder"], dims["decoder"]
  heads = {name: dims[name] for name in HEAD_DECODERS}
  if isinstance(heads["conf_decoder"], str):  # "same as point_decoder (deepcopy, ...)"
    heads["conf_decoder"] = heads["point_decoder"]
  grid = enc["pos_embed_grid"]
  checks = {
      "square pos_embed_grid": grid[0] == grid[1],
      "head decoders take the decoder's 2x width": all(
          head["in_dim"] == 2 * dec["dim"] for head in heads.values()),
      "integer head decoder mlp dims": all(
          float(head["dec_embed_dim"] * head["mlp_ratio"]).is_integer() for head in heads.values()),
      "point_head input == point_decoder out_dim":
          dims["point_head"]["dec_embed_dim"] == heads["point_decoder"]["out_dim"],
      "conf_head input == conf_decoder out_dim":
          dims["conf_head"]["dec_embed_dim"] == heads["conf_decoder"]["out_dim"],
      "camera_head dim == camera_decoder out_dim":
          dims["camera_head"]["dim"] == heads["camera_decoder"]["out_dim"],
  }
  failed = [k for k, ok in checks.items() if not ok]
  if failed:
    raise ValueError(f"{path}: dims that Pi3 cannot express: {failed}")
  return Pi3Config(
      encoder=ViTConfig(width=enc["embed_dim"], depth=enc["depth"], num_heads=enc["num_heads"],
                        mlp_dim=enc["mlp_hidden"], num_registers=enc["num_register_tokens"],
                        pos_grid=grid[0], patch_size=dims["patch_size"]),
      dec_width=dec["dim"], dec_depth=dec["depth"], dec_heads=dec["num_heads"],
      dec_mlp_dim=dec["mlp_hidden"], dec_registers=dec["num_register_tokens"],
      rope_base=dec["rope_base"],
      **{name: HeadDecoderConfig(width=head["dec_embed_dim"], depth=head["depth"],
                                 num_heads=head["dec_num_heads"],
                                 mlp_dim=int(head["dec_embed_dim"] * head["mlp_ratio"]),
                                 out_dim=head["out_dim"]) for name, head in heads.items()})


def load_config_json(path: str | os.PathLike) -> Pi3Config:
  """A Pi3Config from either JSON satjax reads: the pi3_config.json that `convert` writes
  (`Pi3Config.to_dict`) or an upstream-fixture config.json (its `dims` section)."""
  if os.path.isdir(path):
    raise ValueError(f"{path} is a folder, not a JSON config")
  with open(path) as f:
    try:
      d = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
      raise ValueError(f"{path}: not a JSON config ({e})") from None
  if not isinstance(d, dict):
    raise ValueError(f"{path}: not a Pi3 config (a JSON {type(d).__name__}, not an object)")
  try:
    return config_from_fixture_json(path) if "dims" in d else Pi3Config.from_dict(d)
  except (KeyError, TypeError, AttributeError) as e:  # a field missing or of another type
    raise ValueError(f"{path}: not a Pi3 config ({type(e).__name__}: {e})") from None


def convert(checkpoint: str, out_dir: str, config: Pi3Config | None = None,
            overwrite: bool = False) -> None:
  """Writes out_dir/params (Orbax) and out_dir/pi3_config.json from an upstream checkpoint.

  A folder that already holds a conversion is refused unless `overwrite`; the old one is removed
  only once the new checkpoint has loaded.
  """
  _refuse_existing(out_dir, overwrite)
  config, params = load_pi3(checkpoint, config)
  save_converted(out_dir, config, params, overwrite)


def _refuse_existing(out_dir: str, overwrite: bool) -> None:
  if os.path.exists(out_dir) and not os.path.isdir(out_dir):  # said before the load, not after
    raise FileExistsError(f"{out_dir} is a file, not a folder to write the conversion into")
  existing = [name for name in ("params", "pi3_config.json")
              if os.path.exists(os.path.join(out_dir, name))]
  if existing and not overwrite:
    raise FileExistsError(f"{out_dir} already holds a conversion ({', '.join(existing)}); pass "
                          "--overwrite (convert(..., overwrite=True)) to replace it")


def save_converted(out_dir: str, config: Pi3Config, params: Any, overwrite: bool = False) -> None:
  """out_dir/params + out_dir/pi3_config.json: a Pi3 that `load_converted` and a training config's
  `init.pi3_checkpoint` read (the converted release, or a base trained by satjax)."""
  from satjax import checkpoint as ckpt  # keeps orbax out of the import path of the loader

  _refuse_existing(out_dir, overwrite)
  params_dir = os.path.join(out_dir, "params")
  ckpt.wait_for_every_process()  # every host has looked before the primary changes anything

  def prepare():
    if os.path.isdir(params_dir):
      shutil.rmtree(params_dir)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "pi3_config.json"), "w") as f:
      json.dump(config.to_dict(), f, indent=2)

  hosts.on_host_0(f"writing {out_dir}/pi3_config.json", prepare)
  ckpt.save_params(params_dir, params)  # every host writes its shards


def check_converted_config(out_dir: str, expected: Pi3Config) -> None:
  """The converted Pi3 in out_dir must have the dims the model config expects."""
  path = os.path.join(out_dir, "pi3_config.json")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{out_dir} holds no pi3_config.json: not a converted Pi3 (write one "
                            "with `python -m satjax.models.convert model.safetensors <folder>`)")
  stored = dataclasses.replace(load_config_json(path), compute_dtype=expected.compute_dtype,
                               remat=expected.remat)
  if stored != expected:
    raise ValueError(f"the Pi3 in {out_dir} is {stored}, but the model config expects {expected}; "
                     "set config.model.pi3 to the checkpoint's dims")


def load_base(path: str, config: Pi3Config, target: Any) -> Any:
  """The Pi3 params a training config's `init.pi3_checkpoint` names, placed as `target`
  (ShapeDtypeStructs with shardings) says: an upstream model.safetensors as it is, or a folder
  that `save_converted` wrote (a conversion, or a base trained by satjax)."""
  from satjax import checkpoint as ckpt

  if os.path.isdir(path):
    check_converted_config(path, config)
    return ckpt.restore_params(os.path.join(path, "params"), target)
  try:
    return load_pi3(path, config, jax.tree.map(lambda s: s.sharding, target))[1]
  except ValueError as e:
    if "does not match the Pi3 config" not in str(e):
      raise
    raise ValueError(f"{e}\nSet config.model.pi3 to the checkpoint's dims.") from None


def load_converted(out_dir: str) -> tuple[Pi3Config, Any]:
  """Reads back what `convert` wrote: (config, params)."""
  from satjax import checkpoint as ckpt

  return (load_config_json(os.path.join(out_dir, "pi3_config.json")),
          ckpt.restore_params(os.path.join(out_dir, "params")))


def main(argv: list[str]) -> None:
  from absl import flags

  if len(argv) != 3:
    raise SystemExit("usage: python -m satjax.models.convert model.safetensors out_dir "
                     "[--config_json=config.json] [--overwrite]")
  from satjax import trainer
  trainer.quiet_library_logs()  # Orbax's chatter while it writes
  config_json = flags.FLAGS.config_json
  try:
    convert(argv[1], argv[2], load_config_json(config_json) if config_json else None,
            flags.FLAGS.overwrite)
  except (ValueError, FileExistsError, FileNotFoundError) as e:
    raise SystemExit(f"satjax.models.convert: {e}") from None  # the message says it all
  print(f"wrote {argv[2]}/params and {argv[2]}/pi3_config.json")


if __name__ == "__main__":
  from absl import app, flags

  flags.DEFINE_string("config_json", None, "the model's dims: a pi3_config.json that this tool "
                      "wrote, or an upstream-fixture config.json with a `dims` section; default: "
                      "the released model's (Pi3Config.large())")
  flags.DEFINE_bool("overwrite", False, "replace a conversion already in out_dir")
  app.run(main)
