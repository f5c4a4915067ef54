"""One row of bench/pi3_vs_torch.py on upstream PyTorch Pi3, run by a python that has torch.

  /path/to/torch/python bench/_torch_pi3_row.py '{"row": "large_224_n1", "B": 1, "N": 1, "H": 224,
      "W": 224, "runs": 5, "threads": 2, "upstream_dir": "/path/to/Pi3", "dims": null,
      "dtype": "float32"}'

bench/pi3_vs_torch.py runs it, one fresh process per measurement; it prints one JSON line last. It
needs torch, numpy and huggingface_hub (what `pi3.models.pi3` imports) and an upstream checkout
(yyfz/Pi3), which goes on sys.path; satjax is not imported here, and jax need not be installed.
"checkpoint": a model.safetensors path (bench/pi3_load.py) loads it into the built model with
`safetensors.torch.load_model(model, path, strict=True)`, as upstream's `Pi3.from_pretrained`
does once it has built `Pi3()` (that needs safetensors too); build_s then includes the load.

"dims": null builds upstream's `Pi3()` as it is (Pi3-large, upstream's own random init). The
upstream constructor has no size arguments, so for the tiny row "dims" (Pi3Config.tiny's sizes) is
applied the way tests/fixtures/pi3/config.json "how_built" did for the parity fixture: the real
`Pi3.__init__` runs while five factory names in `pi3.models.pi3` call the same upstream classes
with the smaller sizes; then the decoder list is cut to its depth and the register token remade at
the trunk width. `forward()` is upstream's, untouched. "dtype": "bfloat16" runs it under
`torch.autocast("cpu", dtype=torch.bfloat16)` (the weights stay float32), with the three heads'
modules under CPU autocast off: upstream turns autocast off for them with `device_type="cuda"`,
which on CPU leaves it on (and the camera head's LU then fails: no bfloat16 kernel).

On a machine with a CUDA GPU the model, the images and the reference matmul go there (build_s
includes the copy), every timed call ends with `torch.cuda.synchronize()`, and the row reports the
GPU's name, its peak allocated memory and torch's float32 matmul precision ("highest": no TF32).
"""

import json
import os
import resource
import sys
import time
from functools import partial

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402  (standard library only)


def build_tiny(pi3_module, dims: dict):
  """Upstream `Pi3()` at `dims` (see the module docstring): upstream classes, smaller sizes."""
  import torch
  from pi3.models.dinov2.models import vision_transformer as vits

  enc, heads = dims["encoder"], dims["heads"]
  if heads["conf_decoder"] != heads["point_decoder"]:  # upstream's conf decoder is a deepcopy
    raise ValueError("upstream's conf decoder copies the point decoder; the dims differ")
  by_out = {1024: heads["point_decoder"], 512: heads["camera_decoder"]}  # upstream's out_dims

  def encoder(pretrained):  # dinov2_vitl14_reg(pretrained=False), at enc's sizes
    assert not pretrained
    return vits.DinoVisionTransformer(
        img_size=enc["patch_size"] * enc["pos_grid"], patch_size=enc["patch_size"],
        embed_dim=enc["width"], depth=enc["depth"], num_heads=enc["num_heads"],
        mlp_ratio=enc["mlp_ratio"], block_fn=partial(vits.Block, attn_class=vits.MemEffAttention),
        num_register_tokens=enc["num_registers"], init_values=1.0, ffn_layer="mlp", block_chunks=0,
        interpolate_antialias=True, interpolate_offset=0.0)

  def block(**kw):
    return original["BlockRope"](**{**kw, "dim": dims["dec_width"], "num_heads": dims["dec_heads"],
                                    "mlp_ratio": dims["dec_mlp_ratio"]})

  def decoder(**kw):
    h = by_out[kw["out_dim"]]
    return original["TransformerDecoder"](**{
        **kw, "in_dim": 2 * dims["dec_width"], "dec_embed_dim": h["width"], "depth": h["depth"],
        "dec_num_heads": h["num_heads"], "mlp_ratio": h["mlp_ratio"], "out_dim": h["out_dim"]})

  def linear_pts3d(**kw):
    return original["LinearPts3d"](**{**kw, "dec_embed_dim": heads["point_decoder"]["out_dim"]})

  def camera_head(**kw):
    return original["CameraHead"](**{**kw, "dim": heads["camera_decoder"]["out_dim"]})

  names = {"dinov2_vitl14_reg": encoder, "BlockRope": block, "TransformerDecoder": decoder,
           "LinearPts3d": linear_pts3d, "CameraHead": camera_head}
  original = {n: getattr(pi3_module, n) for n in names}
  try:
    for n, f in names.items():
      setattr(pi3_module, n, f)
    model = pi3_module.Pi3()
  finally:
    for n, f in original.items():
      setattr(pi3_module, n, f)
  model.decoder = torch.nn.ModuleList(list(model.decoder)[:dims["dec_depth"]])
  model.dec_embed_dim = dims["dec_width"]
  model.register_token = torch.nn.Parameter(
      torch.randn(1, 1, model.patch_start_idx, dims["dec_width"]))
  torch.nn.init.normal_(model.register_token, std=1e-6)  # upstream's init of it
  return model


def run(spec: dict) -> dict:
  threads = spec["threads"]
  import torch
  torch.set_num_threads(threads)
  sys.path.insert(0, spec["upstream_dir"])
  import pi3.models.pi3 as pi3_module

  cuda = torch.cuda.is_available()  # a GPU if there is one, as satjax's jax takes it
  device = "cuda" if cuda else "cpu"
  done = torch.cuda.synchronize if cuda else (lambda: None)  # CUDA calls return before the work
  a = torch.ones(2048, 2048, device=device)
  peak = 2 * 2048 ** 3 / timing.median_seconds(lambda: (a @ a, done()), 10) / 1e9

  torch.manual_seed(0)
  images = torch.rand(spec["B"], spec["N"], 3, spec["H"], spec["W"],
                      generator=torch.Generator().manual_seed(101)).to(device)
  t = time.perf_counter()  # build: the model and its random weights, in memory
  model = pi3_module.Pi3() if spec["dims"] is None else build_tiny(pi3_module, spec["dims"])
  if spec.get("checkpoint"):  # then the weights, as upstream's `Pi3.from_pretrained` reads them
    import safetensors.torch
    safetensors.torch.load_model(model, spec["checkpoint"], strict=True)
  model = model.float().eval().to(device)
  done()
  build_s = time.perf_counter() - t
  build_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
  memory_built = timing.memory_gib()
  bf16 = spec.get("dtype", "float32") == "bfloat16"
  if bf16 and not cuda:  # upstream turns autocast off for its heads on CUDA only
    for head in (model.point_head, model.conf_head, model.camera_head):
      head.forward = torch.autocast("cpu", enabled=False)(head.forward)
  # inference_mode: no grad, and no version counters either (as TIMINGS.md)
  with torch.inference_mode(), torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
    seconds = timing.median_seconds(lambda: (model(images), done()), spec["runs"])
  return dict(row=spec["row"], build_s=build_s, build_rss_gib=build_rss,
              n_params=sum(p.numel() for p in model.parameters()), forward_s=seconds,
              peak_gflops=peak, dtype=spec.get("dtype", "float32"),
              peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
              device=torch.cuda.get_device_name() if cuda else "cpu",
              peak_device_gib=torch.cuda.max_memory_allocated() / 2 ** 30 if cuda else None,
              float32_matmul=torch.get_float32_matmul_precision(),
              threads=torch.get_num_threads(), cpus=len(os.sched_getaffinity(0)),
              torch=torch.__version__, memory_built=memory_built, memory_end=timing.memory_gib())


if __name__ == "__main__":
  print(json.dumps(run(json.loads(sys.argv[1]))))
