"""Load the official Pi3 `model.safetensors` into Flax params (no torch needed).

The mapping is a rename table built from the Flax param tree: `decoder_3/attn/qkv/kernel` is
upstream `decoder.3.attn.qkv.weight`, Linear weights are transposed to (in, out) and conv
weights to (kh, kw, in, out). Every upstream key must be used exactly once.

  python -m satjax.models.convert model.safetensors out_dir [--config_json=config.json]

writes an Orbax checkpoint of the params to out_dir/params and the model config to
out_dir/pi3_config.json.
"""

import json
import os
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from safetensors import SafetensorError, safe_open

from satjax.models.pi3 import IMAGENET_MEAN, IMAGENET_STD, Pi3, Pi3Config
from satjax.models.vit import ViTConfig

# Upstream buffers with no Flax parameter: the model holds them as constants, so the loader
# checks the checkpoint's values instead of copying them.
BUFFERS = {"image_mean": IMAGENET_MEAN, "image_std": IMAGENET_STD}


def param_shapes(config: Pi3Config) -> dict[str, Any]:
  """The params pytree of `Pi3(config)` as ShapeDtypeStructs, without allocating anything."""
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


def to_flax_layout(leaf: str, x: np.ndarray) -> np.ndarray:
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


def load_pi3(path: str | os.PathLike, config: Pi3Config | None = None):
  """Reads an upstream Pi3 safetensors checkpoint. Returns (config, params).

  `config` defaults to the released model, `Pi3Config.large()`. Raises ValueError naming every
  unknown key, missing key and shape mismatch (with both shapes), and for a file that is not a
  complete safetensors file.
  """
  config = config or Pi3Config.large()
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
    table = rename_table(config)
    expected = {k: shape for k, (_, shape) in table.items()} | {k: (1, 3, 1, 1) for k in BUFFERS}
    problems = [f"unknown key {k} {shapes[k]}" for k in shapes if k not in expected]
    problems += [f"missing key {k} {expected[k]}" for k in expected if k not in shapes]
    problems += [f"shape mismatch for {k}: checkpoint {shapes[k]}, model {expected[k]}"
                 for k in expected if k in shapes and shapes[k] != expected[k]]
    if problems:
      raise ValueError(f"{path} does not match the Pi3 config ({len(problems)} problems):\n  "
                       + "\n  ".join(problems))
    for name, value in BUFFERS.items():
      stored = np.asarray(f.get_tensor(name), np.float32).ravel()
      if not np.allclose(stored, value, atol=1e-6):
        raise ValueError(f"{path}: buffer {name} is {stored.tolist()}, but Pi3 normalises with "
                         f"{list(value)}")
    params = {}
    for key, (flax_path, _) in table.items():
      array = np.asarray(f.get_tensor(key), dtype=np.float32)
      _set(params, flax_path, to_flax_layout(flax_path[-1], array))
  return config, params


def config_from_fixture_json(path: str | os.PathLike) -> Pi3Config:
  """Translates the `dims` section of an upstream-fixture config.json into a Pi3Config."""
  with open(path) as f:
    dims = json.load(f)["dims"]
  enc, dec = dims["encoder"], dims["decoder"]
  point, camera = dims["point_decoder"], dims["camera_decoder"]
  grid = enc["pos_embed_grid"]
  checks = {
      "square pos_embed_grid": grid[0] == grid[1],
      "point_decoder and camera_decoder share embed dim, depth, heads, mlp ratio": all(
          point[k] == camera[k] for k in ("dec_embed_dim", "depth", "dec_num_heads", "mlp_ratio")),
      "head decoders take the decoder's 2x width": point["in_dim"] == 2 * dec["dim"],
      "point_head input == point_decoder out_dim":
          dims["point_head"]["dec_embed_dim"] == point["out_dim"],
      "camera_head dim == camera_decoder out_dim": dims["camera_head"]["dim"] == camera["out_dim"],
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
      rope_base=dec["rope_base"], head_width=point["dec_embed_dim"], head_depth=point["depth"],
      head_heads=point["dec_num_heads"],
      head_mlp_dim=int(point["dec_embed_dim"] * point["mlp_ratio"]),
      point_dim=point["out_dim"], camera_dim=camera["out_dim"])


def convert(checkpoint: str, out_dir: str, config: Pi3Config | None = None) -> None:
  """Writes out_dir/params (Orbax) and out_dir/pi3_config.json from an upstream checkpoint."""
  from satjax import checkpoint as ckpt  # keeps orbax out of the import path of the loader

  config, params = load_pi3(checkpoint, config)
  os.makedirs(out_dir, exist_ok=True)
  ckpt.save_params(os.path.join(out_dir, "params"), params)
  with open(os.path.join(out_dir, "pi3_config.json"), "w") as f:
    json.dump(config.to_dict(), f, indent=2)


def load_converted(out_dir: str) -> tuple[Pi3Config, Any]:
  """Reads back what `convert` wrote: (config, params)."""
  from satjax import checkpoint as ckpt

  with open(os.path.join(out_dir, "pi3_config.json")) as f:
    config = Pi3Config.from_dict(json.load(f))
  return config, ckpt.restore_params(os.path.join(out_dir, "params"))


def main(argv: list[str]) -> None:
  from absl import flags

  if len(argv) != 3:
    raise SystemExit("usage: python -m satjax.models.convert model.safetensors out_dir "
                     "[--config_json=config.json]")
  config_json = flags.FLAGS.config_json
  convert(argv[1], argv[2], config_from_fixture_json(config_json) if config_json else None)
  print(f"wrote {argv[2]}/params and {argv[2]}/pi3_config.json")


if __name__ == "__main__":
  from absl import app, flags

  flags.DEFINE_string("config_json", None, "upstream-fixture config.json with a `dims` section; "
                      "default: the released model's dims (Pi3Config.large())")
  app.run(main)
