"""Where the Pi3 forward's time goes: XLA's own trace of the compiled forward, summed by kind of op.

  python bench/pi3_profile.py                      # Pi3-large, 1x224x224, float32
  python bench/pi3_profile.py --row=large_224_n2 --forwards=3 --dtype=bfloat16
  python bench/pi3_profile.py --dtype=bfloat16 --hold_as_read   # bf16 weights, cast once
  python bench/pi3_profile.py --cpu_logits_group_bytes=1099511627776   # attention's heads at once

Builds the row of bench/pi3_forward.py (random weights), compiles the forward once, traces --forwards
forwards with `jax.profiler`, and maps every executed XLA op (a fusion, a library GEMM, a copy) to
the model scope its HLO metadata names (`Pi3/decoder_3/attn/qkv/dot_general`). The table sums op
time per forward by kind. XLA:CPU runs independent ops side by side (the three head decoders), so
the sum can exceed the forward's wall time; the last line gives both, and the time between the
first op and the last during which none runs (the runtime's own cost, waits on the thread pool).
"""

import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import pi3_model, timing  # noqa: E402

_ROW = flags.DEFINE_enum("row", "large_224_n1", list(timing.PI3_ROWS), "the forward to profile")
_FORWARDS = flags.DEFINE_integer("forwards", 2, "traced forwards (after one untimed)",
                                 lower_bound=1)
_DTYPE = flags.DEFINE_enum("dtype", "float32", ["float32", "bfloat16"], "Pi3's compute dtype")
_HOLD = flags.DEFINE_bool("hold_as_read", False, "hold the weights in the dtype the forward reads "
                          "them in (precision.cast_as_read), as bench/pi3_forward.py does")
_GROUP_BYTES = flags.DEFINE_integer(
    "cpu_logits_group_bytes", None, "attention.CPU_LOGITS_GROUP_BYTES for this run (unset: the "
    "default); 1099511627776 runs all heads at once, as before head groups")

DENSE = re.compile(r"/(qkv|proj|fc1|fc2|projects|linear_out|more_mlps_\d|res_conv\d|fc_t|fc_rot)/"
                   r"(dot_general|conv_general_dilated)")
KINDS = (  # (kind, does an op scope belong to it), the first that matches
    ("dense layers (GEMM)", lambda s: bool(DENSE.search(s)) or "patch_embed" in s),
    ("attention: q k^T, softmax, p v", lambda s: "/attn/" in s and re.search(
        r"/attn/(dot_general|reduce_max|reduce_sum|exp|sub|div|add|mul)$", s) is not None),
    ("casts (weights unless held, activations)", lambda s: s.endswith("/convert_element_type")),
    ("q/k norms, RoPE, head layout", lambda s: "/attn/" in s),
    ("layer norms", lambda s: re.search(r"/norm\d?/", s) is not None),
    ("MLP activation", lambda s: "/mlp/" in s),
    ("everything else (residuals, heads' reshapes)", lambda s: True),
)


def op_scopes(hlo_text: str) -> dict[str, str]:
  """{instruction name: the model scope of its op_name} for the ops of the compiled module.

  XLA makes some ops without metadata (a convert joined to its neighbours, a dot it split off). A
  fusion without any takes the scope of the dot inside it, else of the first op inside that has
  one; any other op, or a fusion of ops with none, the scope of its first operand that has one
  (as that operand's `dot_general` where the fusion holds a dot: a GEMM stays a GEMM).
  """
  scope_of = lambda op_name: op_name.split(";")[0].split("/", 1)[-1]
  scopes, inside, has_dot, pending, computation = {}, {}, set(), [], None
  for line in hlo_text.splitlines():
    if line.endswith("{") and not line.startswith(" "):  # a computation's header
      computation = line.split()[1 if line.startswith("ENTRY") else 0].lstrip("%")
      continue
    m = re.match(r"\s*(?:ROOT )?%(\S+) = \S+ ([\w-]+)\((.*)", line)
    if not m:
      continue
    name, op, rest = m.groups()
    is_dot = op in ("dot", "convolution")
    if is_dot:
      has_dot.add(computation)
    if (meta := re.search(r'metadata=\{op_name="([^"]+)"', rest)):
      scopes[name] = scope_of(meta.group(1))
      first, dot = inside.get(computation, (None, None))
      inside[computation] = (first or scopes[name], dot or (scopes[name] if is_dot else None))
    else:
      called = re.search(r"calls=%([\w.-]+)", rest)
      pending.append((name, called and called.group(1), re.findall(r"%([\w.-]+)", rest)))
  for name, called, operands in pending:  # in program order: operands come first
    first, dot = inside.get(called, (None, None))
    scope = dot or first or next((scopes[o] for o in operands if o in scopes), None)
    if scope and not dot and called in has_dot:
      scope = scope.rsplit("/", 1)[0] + "/dot_general"
    if scope:
      scopes[name] = scope
  return scopes


def kind_of(scope: str) -> str:
  scope = re.sub(r"/cond/branch_\d+_fun", "", scope)  # inside lax.platform_dependent's branch
  scope = scope.replace("/jit(_attention)", "")  # attention's core, a jitted function
  return next(kind for kind, belongs in KINDS if belongs(scope))


def profile(row: str, runs: int, group_bytes: int | None = None, dtype: str = "float32",
            hold_as_read: bool = False) -> dict:
  """{row, wall_s, idle_s, kinds: {kind: seconds per forward}, calls: {kind: ops run per forward},
  device} of `runs` traced forwards."""
  import jax
  from satjax.models import attention, precision
  if group_bytes is not None:
    attention.CPU_LOGITS_GROUP_BYTES = group_bytes
  model, params, images = pi3_model.build(row, dtype)
  if hold_as_read:
    params = precision.cast_as_read(lambda p, x: model.apply({"params": p}, x), params, images)
  forward = pi3_model.upstream_forward(model)
  compiled = forward.lower(params, images).compile()
  scopes = op_scopes(compiled.as_text())
  jax.block_until_ready(compiled(params, images))
  with tempfile.TemporaryDirectory() as trace_dir:
    jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
    t = time.perf_counter()
    for _ in range(runs):
      jax.block_until_ready(compiled(params, images))
    wall = (time.perf_counter() - t) / runs
    jax.profiler.stop_trace()
    trace, = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    with gzip.open(trace) as f:
      events = json.load(f)
  events = events["traceEvents"] if isinstance(events, dict) else events
  ops = sorted((e["ts"], e["dur"], e["name"]) for e in events
               if e.get("ph") == "X" and e["name"] in scopes)  # times in microseconds
  seconds, calls = collections.Counter(), collections.Counter()
  busy, end = 0.0, ops[0][0]
  for start, dur, name in ops:
    seconds[kind_of(scopes[name])] += dur / 1e6 / runs
    calls[kind_of(scopes[name])] += 1 / runs
    busy += max(0.0, start + dur - max(start, end))
    end = max(end, start + dur)
  idle = (end - ops[0][0] - busy) / 1e6 / runs  # from the first op to the last, no op running
  return dict(row=row, wall_s=wall, idle_s=idle, kinds=dict(seconds), calls=dict(calls),
              device=str(jax.devices()[0].device_kind))


def main(argv):
  del argv
  r = profile(_ROW.value, _FORWARDS.value, _GROUP_BYTES.value, _DTYPE.value, _HOLD.value)
  total = sum(r["kinds"].values())
  print(f"| {r['row']}: kind of op | s per forward | share |")
  print("|---|---|---|")
  for kind, _ in KINDS:
    s = r["kinds"].get(kind, 0.0)
    print(f"| {kind} | {s:.3f} | {100 * s / total:.0f}% |")
  print(f"ops {total:.3f} s per forward, wall {r['wall_s']:.3f} s, of which no op runs "
        f"{r['idle_s']:.3f} s; device: {r['device']}; load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
  app.run(main)
