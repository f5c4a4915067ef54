"""The scale target beta_hat (an L1-optimal scale) by bisection, against the sort it replaced.

  python bench/beta_hat.py                          # the synthetic batch: 8 x 2 x 112 x 224
  python bench/beta_hat.py --batch=1 --points=1048576
  python bench/beta_hat.py --train_step             # also the synthetic train step with each

`losses.beta_hat` finds the lower weighted median of the ratios gt / pred by bisection over their
integer keys (float32 sums, the answer checked with double-float ones); `sort_reference` is what
it replaced (argsort, a float32 running sum, the first index reaching half). In one process, the
two alternated for `--rounds` rounds of `--calls` calls of the batch (vmapped over samples, 10 %
of the points masked): the median of the rounds' medians per variant, and how many samples they
agree on to the bit.

With `--train_step` the synthetic config's stage-1 train step is compiled twice, once with each
(the sort patched into `satjax.losses` while tracing), on one state and batch, and alternated:
what the target's cost is in training.
"""

import os
import statistics
import sys

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402

_BATCH = flags.DEFINE_integer("batch", 8, "samples", lower_bound=1)
_POINTS = flags.DEFINE_integer("points", 2 * 112 * 224, "points per sample (N x H x W)",
                               lower_bound=1)
_ROUNDS = flags.DEFINE_integer("rounds", 5, "alternations of the variants", lower_bound=1)
_CALLS = flags.DEFINE_integer("calls", 5, "timed calls per variant and round", lower_bound=1)
_TRAIN_STEP = flags.DEFINE_bool("train_step", False, "also time the synthetic train step with each")


def sort_reference(pred, gt, weights=None, mask=None):
  """The sort-based lower weighted median (satjax's beta_hat before the bisection)."""
  import jax.numpy as jnp
  w = jnp.ones(pred.shape[:-1], pred.dtype) if weights is None else weights.astype(pred.dtype)
  if mask is not None:
    w = jnp.where(mask, w, 0)
  x, y = pred.reshape(-1), gt.reshape(-1)
  w = jnp.broadcast_to(w[..., None], pred.shape).reshape(-1) * jnp.abs(x)
  valid = w > 0
  ratio = jnp.where(valid, y / jnp.where(valid, x, 1), jnp.inf)
  order = jnp.argsort(ratio)
  ratio, w = ratio[order], jnp.where(valid, w, 0)[order]
  cum = jnp.cumsum(w)
  idx = jnp.argmax(cum >= 0.5 * cum[-1])
  return jnp.where(cum[-1] > 0, ratio[idx], jnp.zeros((), ratio.dtype))


def _alternate(fns: dict, rounds: int, calls: int) -> dict[str, float]:
  """{name: median over rounds of each round's median seconds}, the callables alternated."""
  times = {name: [] for name in fns}
  for _ in range(rounds):
    for name, fn in fns.items():
      times[name].append(timing.median_seconds(fn, calls))
  return {name: statistics.median(t) for name, t in times.items()}


def measure(batch: int, points: int, rounds: int, calls: int) -> dict:
  """{variant: ms}, plus `agree` (samples equal to the bit) and `batch`."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from satjax import losses
  rng = np.random.default_rng(0)
  pred = rng.normal(size=(batch, points, 3)).astype(np.float32)
  gt = (pred * rng.lognormal(2.2, 0.3, size=(batch, points, 1))).astype(np.float32)  # scale ~9
  mask = rng.uniform(size=(batch, points)) > 0.1
  args = [jnp.asarray(a) for a in (pred, gt, mask)]
  fns = {name: jax.jit(jax.vmap(lambda p, g, m, f=f: f(p, g, None, m)))
         for name, f in (("sort", sort_reference), ("bisection", losses.beta_hat))}
  out = {name: np.asarray(f(*args)) for name, f in fns.items()}
  ms = _alternate({name: (lambda f=f: jax.block_until_ready(f(*args))) for name, f in fns.items()},
                  rounds, calls)
  return {**{k: 1e3 * v for k, v in ms.items()}, "batch": batch,
          "agree": int(np.sum(out["sort"] == out["bisection"]))}


def measure_train_step(rounds: int, calls: int) -> dict[str, float]:
  """{variant: ms per synthetic stage-1 train step} on one state and batch."""
  import jax
  from configs import synthetic
  from satjax import losses, trainer
  trainer.quiet_library_logs()
  c = synthetic.get_config()
  setup = trainer.make_setup(c, c.total_steps)
  state, frozen = trainer.init_state(setup, c)
  batch, shapes = trainer.first_batch(c, setup.mesh)
  steps, bisection = {}, losses.beta_hat
  for name, f in (("sort", sort_reference), ("bisection", bisection)):
    losses.beta_hat = f
    try:
      steps[name] = trainer.jit_train_step(setup, "stage1", shapes).lower(
          setup.state_shapes, setup.frozen_shapes, shapes).compile()
    finally:
      losses.beta_hat = bisection

  def run(step):
    fresh = jax.tree.map(lambda a: a.copy(), state)  # the step donates its state
    jax.block_until_ready(step(fresh, frozen, batch))
  ms = _alternate({name: (lambda s=s: run(s)) for name, s in steps.items()}, rounds, calls)
  return {k: 1e3 * v for k, v in ms.items()}


def main(argv):
  del argv
  import jax
  print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, load average at start "
        f"{os.getloadavg()[0]:.2f}")
  r = measure(_BATCH.value, _POINTS.value, _ROUNDS.value, _CALLS.value)
  print("| what | sort ms | bisection ms | sort / bisection | samples equal |")
  print("|---|---|---|---|---|")
  print(f"| beta_hat, {r['batch']} x {_POINTS.value} points | {r['sort']:.1f} | "
        f"{r['bisection']:.1f} | {r['sort'] / r['bisection']:.2f} | {r['agree']} / {r['batch']} |",
        flush=True)
  if _TRAIN_STEP.value:
    s = measure_train_step(max(1, _ROUNDS.value // 2), _CALLS.value)
    print(f"| synthetic train step (stage 1) | {s['sort']:.1f} | {s['bisection']:.1f} | "
          f"{s['sort'] / s['bisection']:.2f} | |")
  print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
  app.run(main)
