"""What a run spends before it compiles: building its setup, tracing and lowering a train step.

  python bench/startup.py                              # configs/kitti.py (Pi3-large, bf16), B = 1
  python bench/startup.py --config=configs/nuscenes.py --rounds=1
  python bench/startup.py --config=configs/synthetic.py:smoke --variants=jitted

Times, in a fresh process per variant and round (the variants alternated), `trainer.make_setup`
(the model's shapes, and for a 16-bit model the trace that finds which frozen weights the loss
reads in 16 bits), then tracing and lowering stage 1's step (`jit_train_step`) on one device at a
batch of 1: the Python work a run does on any platform, GPU hosts included, before XLA compiles.
Variants: "jitted" is satjax as it is (the stacks' transformer blocks and attention's
softmax(q k^T) v jitted, each traced once per config and shape); "plain_blocks" traces every block
of a stack anew, as before stop 36; "plain" also calls attention's Python function in every head
group, as before stop 35.
"""

import json
import os
import subprocess
import sys
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root

VARIANTS = ("jitted", "plain_blocks", "plain")


def measure(config_spec: str, variant: str) -> dict:
  """{make_setup_s, trace_s, lower_s} of stage 1's step of the config at batch 1, one device."""
  import importlib
  from satjax import sharding, trainer
  from satjax.data import pipeline
  from satjax.models import attention, blocks
  if variant not in VARIANTS:
    raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
  if variant != "jitted":
    blocks._JittedBlock = blocks.Block
  if variant == "plain":
    attention._attention = attention._attention.__wrapped__
  path, _, arg = config_spec.partition(":")
  module = importlib.import_module(path.removesuffix(".py").replace("/", "."))
  config = module.get_config(arg or None)
  config.mesh_shape, config.data.batch_size = (1, 1), 1
  t = time.perf_counter()
  setup = trainer.make_setup(config, 1000)
  make_setup_s = time.perf_counter() - t
  batch = pipeline.batch_shapes(config.data, sharding.batch_sharding(setup.mesh))
  step = trainer.jit_train_step(setup, setup.optim.stages[0][0], batch)
  t = time.perf_counter()
  traced = step.trace(setup.state_shapes, setup.frozen_shapes, batch)
  trace_s = time.perf_counter() - t
  t = time.perf_counter()
  traced.lower()
  return dict(make_setup_s=make_setup_s, trace_s=trace_s, lower_s=time.perf_counter() - t)


def main(argv):
  del argv
  FLAGS = flags.FLAGS
  if FLAGS.one:
    print("ROW " + json.dumps(measure(FLAGS.config, FLAGS.one)), flush=True)
    return
  rows = []
  for _ in range(FLAGS.rounds):
    for variant in FLAGS.variants:
      out = subprocess.run([sys.executable, __file__, f"--config={FLAGS.config}",
                            f"--one={variant}"], capture_output=True, text=True)
      line = [x for x in out.stdout.splitlines() if x.startswith("ROW ")]
      if out.returncode or not line:
        sys.exit(f"bench/startup.py: {variant} failed:\n{out.stderr[-3000:]}")
      rows.append((variant, json.loads(line[0][4:])))
  import jax
  print(f"{FLAGS.config}, stage 1, batch 1 on one device; {jax.devices()[0].device_kind}, "
        f"jax {jax.__version__}")
  print("| variant | make_setup s | trace s | lower s | total s |")
  print("|---|---|---|---|---|")
  for variant, r in rows:
    total = r["make_setup_s"] + r["trace_s"] + r["lower_s"]
    print(f"| {variant} | {r['make_setup_s']:.1f} | {r['trace_s']:.1f} | {r['lower_s']:.1f} | "
          f"{total:.1f} |")


if __name__ == "__main__":  # flags defined here: the tests import this beside the other benches
  flags.DEFINE_string("config", "configs/kitti.py", "config file[:arg], as train.py's")
  flags.DEFINE_list("variants", ["plain_blocks", "jitted"], ", ".join(VARIANTS))
  flags.DEFINE_integer("rounds", 2, "alternations of the variants")
  flags.DEFINE_string("one", None, "internal: run one variant in this process")
  app.run(main)
