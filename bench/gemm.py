"""One GEMM at Pi3-large's shapes, in the ways XLA can run it: time, GFLOP/s and error.

  python bench/gemm.py                                  # the Pi3-large block's GEMMs at 1x224^2
  python bench/gemm.py --shapes=522x1024x4096 --rounds=5

Per shape (M x K x N, float32 operands, weights drawn at std 0.02 as a trained layer's), in one
process, the variants alternated for `--rounds` rounds of 10 calls, the median:

  float32      the default float32 dot
  bf16->bf16   bf16 operands returning bf16 (what a bf16 `nn.Dense` asks of lax)
  bf16->f32    bf16 operands summed and returned in float32 (satjax.models.precision's CPU path)
  bf16x3       three bf16->f32 dots, hi*hi + (hi*lo + lo*hi), the weight's halves held: what
               TPUs run for `Precision.HIGH` and XLA:CPU does not (it runs float32 for every
               precision); the activation is split on every call, as a layer would
  bf16x3+split the same with the weight split on every call too (no held copies)

The error is the largest |x - exact| over the largest |exact|, against a float64 product, so
the bf16 rows' ~2e-3 and bf16x3's ~5e-6 read against float32's ~1e-6.
"""

import os
import sys

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402

# Pi3-large's trunk at 1x224^2 (261 tokens): qkv, fc1, fc2; and fc1 at 2x224^2.
_SHAPES = flags.DEFINE_list("shapes", ["261x1024x3072", "261x1024x4096", "261x4096x1024",
                                       "522x1024x4096"], "M x K x N")
_ROUNDS = flags.DEFINE_integer("rounds", 3, "alternations of the variants", lower_bound=1)
_CALLS = flags.DEFINE_integer("calls", 10, "timed calls per variant and round", lower_bound=1)


def _split(x):
  """x (float32) -> (hi, lo), both bfloat16, hi + lo = x to ~16 bits."""
  import jax.numpy as jnp
  hi = x.astype(jnp.bfloat16)
  return hi, (x - hi.astype(jnp.float32)).astype(jnp.bfloat16)


def variants():
  """{name: (fn, which weight form it takes)}."""
  import jax.numpy as jnp
  from jax import lax

  f32_dot = lambda x, y: lax.dot(x, y, preferred_element_type=jnp.float32)

  def bf16x3(a, w_hi, w_lo):
    a_hi, a_lo = _split(a)
    return f32_dot(a_hi, w_hi) + (f32_dot(a_hi, w_lo) + f32_dot(a_lo, w_hi))

  return {
      "float32": (lambda a, w: a @ w, "f32"),
      "bf16->bf16": (lambda a, w: a.astype(jnp.bfloat16) @ w, "bf16"),
      "bf16->f32": (lambda a, w: f32_dot(a.astype(jnp.bfloat16), w), "bf16"),
      "bf16x3": (bf16x3, "split"),
      "bf16x3+split": (lambda a, w: bf16x3(a, *_split(w)), "f32"),
  }


def measure(shape: tuple[int, int, int], rounds: int, calls: int) -> dict[str, dict]:
  """{variant: {"ms", "gflops", "error"}} for one M x K x N."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  m, k, n = shape
  rng = np.random.default_rng(0)
  a = jnp.asarray(rng.standard_normal((m, k)), jnp.float32)
  w = jnp.asarray(rng.standard_normal((k, n)) * 0.02, jnp.float32)
  exact = np.asarray(a, np.float64) @ np.asarray(w, np.float64)
  weights = {"f32": (w,), "bf16": (w.astype(jnp.bfloat16),), "split": _split(w)}
  fns = {name: (jax.jit(fn), (a, *weights[form])) for name, (fn, form) in variants().items()}
  times = {name: [] for name in fns}
  for _ in range(rounds):
    for name, (fn, args) in fns.items():
      times[name].append(timing.median_seconds(lambda: jax.block_until_ready(fn(*args)), calls))
  out = {}
  for name, (fn, args) in fns.items():
    seconds = float(np.median(times[name]))
    got = np.asarray(fn(*args), np.float64)
    out[name] = {"ms": 1e3 * seconds, "gflops": 2 * m * k * n / seconds / 1e9,
                 "error": float(np.abs(got - exact).max() / np.abs(exact).max())}
  return out


def parse_shape(text: str) -> tuple[int, int, int]:
  try:
    m, k, n = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise ValueError(f"--shapes: {text!r} is not MxKxN (e.g. 261x1024x4096)") from None
  if min(m, k, n) < 1:  # else numpy's "negative dimensions", or a table of an empty product
    raise ValueError(f"--shapes: {text!r} has a size below 1")
  return m, k, n


def main(argv):
  del argv
  import jax
  shapes = [parse_shape(s) for s in _SHAPES.value]
  names = list(variants())
  print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, load average at start "
        f"{os.getloadavg()[0]:.2f}; ms / GFLOP/s / error")
  print("| M x K x N | " + " | ".join(names) + " |")
  print("|---" * (len(names) + 1) + "|")
  for shape in shapes:
    r = measure(shape, _ROUNDS.value, _CALLS.value)
    cells = [f"{r[v]['ms']:.2f} / {r[v]['gflops']:.0f} / {r[v]['error']:.1e}" for v in names]
    print(f"| {'x'.join(map(str, shape))} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
  app.run(main)
