"""Device meshes and the placement of parameters, optimiser state and batches on them.

The mesh has two axes: `data` (batch only) and `fsdp` (batch, and the parameters are split along
it). Parameters are placed by an ordered list of (regex over 'a/b/c' paths, rule), first match wins:
"replicated", or "fsdp": split the largest axis that the fsdp size divides (replicated if none does).
Batches are split over both axes. With one device every rule is replication, so the same code runs
on 1 CPU, N local devices and N hosts.
"""

import re
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec as P

from satjax import optim

AXES = ("data", "fsdp")
BATCH_AXES = AXES  # the batch dimension is split over both


def make_mesh(shape: Sequence[int] = (-1, 1)) -> jax.sharding.Mesh:
  """A (data, fsdp) mesh; one -1 in `shape` takes the devices the others leave.

  A shape without -1 may ask for fewer devices than there are (say (1, 1) to debug on one): the
  mesh then takes the first ones, on a single host only.
  """
  shape = list(shape)
  n = jax.device_count()
  if shape.count(-1) > 1 or len(shape) != 2:
    raise ValueError(f"mesh shape must be (data, fsdp) with at most one -1, got {tuple(shape)}")
  if -1 not in shape and 0 < int(np.prod(shape)) < n and jax.process_count() == 1:
    devices = np.asarray(jax.devices()[:int(np.prod(shape))]).reshape(shape)
    return jax.sharding.Mesh(devices, AXES, axis_types=(jax.sharding.AxisType.Auto,) * 2)
  if -1 in shape:
    rest = int(np.prod([s for s in shape if s != -1]))
    if n % rest:
      raise ValueError(f"mesh {tuple(shape)}: {n} devices are not divisible by {rest}")
    shape[shape.index(-1)] = n // rest
  if int(np.prod(shape)) != n:
    raise ValueError(f"mesh {tuple(shape)} needs {int(np.prod(shape))} devices, there are {n}")
  return jax.make_mesh(tuple(shape), AXES, axis_types=(jax.sharding.AxisType.Auto,) * 2)


def batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(BATCH_AXES))


def check_batch(field: str, size: int, mesh: jax.sharding.Mesh) -> None:
  """A batch of `size` (config.`field`) splits over the mesh's devices, or a ValueError says so."""
  devices = mesh.devices.size
  if int(size) < 1:  # 0 % devices == 0: an empty or negative batch would pass the split
    raise ValueError(f"config.{field} must be >= 1 samples, got {size}")
  if int(size) % devices:
    raise ValueError(f"config.{field} ({size}) must be divisible by the {devices} devices of the "
                     f"mesh {dict(mesh.shape)}: the batch is split over them")


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def _spec(rule: str, shape: tuple[int, ...], fsdp: int, path: str) -> P:
  if rule == "replicated" or fsdp == 1:
    return P()
  if rule != "fsdp":
    raise ValueError(f"sharding rule for {path!r} must be 'replicated' or 'fsdp', got {rule!r}")
  axes = [i for i in np.argsort(shape)[::-1] if shape[i] % fsdp == 0]
  if not axes:
    return P()
  spec = [None] * len(shape)
  spec[axes[0]] = "fsdp"
  return P(*spec)


def param_shardings(mesh: jax.sharding.Mesh, params: Any,
                    rules: Sequence[tuple[str, str]]) -> Any:
  """NamedShardings for a params pytree (arrays or ShapeDtypeStructs) by the regex rules."""
  compiled = [(re.compile(r), rule) for r, rule in rules]
  fsdp = mesh.shape["fsdp"]
  out = {}
  for path, leaf in optim.flat(params).items():
    rule = next((rule for r, rule in compiled if r.search(path)), None)
    if rule is None:
      raise ValueError(f"no sharding rule matches parameter {path!r}; add one to "
                       "config.sharding_rules")
    out[path] = NamedSharding(mesh, _spec(rule, tuple(leaf.shape), fsdp, path))
  return optim.unflat(out)


def opt_state_shardings(mesh: jax.sharding.Mesh, tx: optax.GradientTransformation,
                        opt_state_shapes: Any, params_shardings: Any) -> Any:
  """The optimiser state placed like the params it mirrors (moments), scalars replicated."""
  masked = lambda x: isinstance(x, optax.transforms.MaskedNode)  # another group's slot
  return optax.tree_utils.tree_map_params(
      tx, lambda leaf, sharding: leaf if masked(leaf) else sharding, opt_state_shapes,
      params_shardings, transform_non_params=lambda _: replicated(mesh), is_leaf=masked)
