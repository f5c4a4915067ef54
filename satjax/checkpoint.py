"""Checkpoints on disk, and Orbax's barrier across processes. The only module that imports orbax.

Two kinds:
* a params folder (`save_params` / `restore_params`): one pytree, e.g. a converted Pi3 or a trained
  base, what `convert.py` writes and what a config's `init.pi3_checkpoint` names;
* a training run (`Checkpointer`): one Orbax `CheckpointManager` step per save, holding the
  trainable `params`, the optimiser state `opt_state`, the small `train` state (step, rng, ...), the
  grain iterator state of this host's input pipeline under `data`, and a JSON `meta` item (config,
  stage, the frozen base's path and `fingerprint`). Frozen parameters are not written: `meta` says
  where they come from. Saves are asynchronous; Orbax writes into a temporary folder and renames it
  when complete, so a process killed mid-save leaves the previous step as the latest usable one.
"""

import hashlib
import itertools
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import grain
import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp


def save_params(directory: str | os.PathLike, params, overwrite: bool = False) -> None:
  """Writes a params pytree as an Orbax checkpoint at `directory` (which must not exist, unless
  `overwrite`)."""
  directory = os.path.abspath(directory)
  if os.path.exists(directory) and not overwrite:
    raise FileExistsError(f"{directory} already exists; pass overwrite=True to replace it")
  # Uncompressed: float32 weights shrink by under a tenth with zstd, and decompressing them made
  # restoring Pi3-large ~1.4x slower (bench/RESULTS.md).
  with ocp.Checkpointer(ocp.PyTreeCheckpointHandler(use_compression=False)) as checkpointer:
    checkpointer.save(directory, args=ocp.args.PyTreeSave(params), force=overwrite)


def restore_params(directory: str | os.PathLike, target=None):
  """Reads a params pytree written by `save_params`. `target` (arrays or ShapeDtypeStructs with
  shardings) restores straight onto devices; without it, arrays land on this process's first
  device, whatever devices and hosts wrote them."""
  directory = os.path.abspath(directory)
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"no params checkpoint at {directory}")
  checkpointer = ocp.StandardCheckpointer()
  target = _on_this_device(directory) if target is None else target
  try:
    return checkpointer.restore(directory, jax.tree.map(ocp.utils.to_shape_dtype_struct, target))
  except Exception as e:
    if (cause := _read_error(e)) is None:
      raise
    raise IncompleteCheckpointError(f"{directory} cannot be read ({cause}): a file of it is cut "
                                    "short or damaged; copy or write it again") from None


def _read_error(error: Exception) -> str | None:
  """The first line of what TensorStore said under Orbax's bare Exception for an array it cannot
  read (a data file cut short or damaged: a multi-page message of its spec), else None."""
  if type(error) is not Exception or not str(error).startswith("Encountered error while reading"):
    return None
  return str(error.__cause__ or error).splitlines()[0]


def _on_this_device(directory: str) -> Any:
  """ShapeDtypeStructs of the pytree saved at `directory`, on this process's first device
  (Orbax alone would place an untargeted restore as saved: on devices that may not be here)."""
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  saved = ocp.PyTreeCheckpointHandler().metadata(pathlib.Path(directory)).tree
  return jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device),
                      saved)


def fingerprint(params) -> str:
  """A digest of a params pytree's values, computed where the arrays live (sharded, every host
  alike): per leaf its path, shape, dtype and two position-weighted sums of its bit patterns
  (uint32, wrapping), hashed together. Equal values give equal digests whatever file they came
  from (an Orbax folder's bytes are not stable: its files are named at random); a changed value
  changes it but for odds of 2^-64. A run's meta records it of its frozen base."""
  leaves = jax.tree_util.tree_leaves_with_path(params)
  # One leaf at a time: many small sharded programs in flight at once can starve XLA:CPU's
  # in-process collectives of threads (a rendezvous that never completes).
  sums = [jax.device_get(_bit_sums(x)) for _, x in leaves]
  h = hashlib.sha256()
  for (path, x), (a, b) in zip(leaves, sums):
    h.update(f"{jax.tree_util.keystr(path)} {x.shape} {x.dtype} {int(a)} {int(b)};".encode())
  return h.hexdigest()


@jax.jit
def _bit_sums(x: jax.Array) -> jax.Array:
  """(2,) uint32: sum_i bits_i (2i + 1) and sum_i bits_i (i K + 12345) (mod 2^32, K odd)."""
  unsigned = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32}[x.dtype.itemsize]
  bits = jax.lax.bitcast_convert_type(x, unsigned).astype(jnp.uint32).reshape(-1)
  i = jax.lax.iota(jnp.uint32, bits.size)
  return jnp.stack([jnp.sum(bits * (2 * i + 1)),
                    jnp.sum(bits * (i * jnp.uint32(2654435761) + jnp.uint32(12345)))])


_BARRIERS = itertools.count()  # every process passes the same barriers in the same order


def wait_for_every_process(timeout_s: int = 3600) -> None:
  """Blocks until every process of the run gets here (a no-op in a single process). It waits on
  the coordination service, not in a collective: a CPU collective over gloo fails when a peer is
  30 s late, and one host may well compile 30 s longer than another."""
  ocp.multihost.get_barrier_sync_fn()(key=f"satjax_{next(_BARRIERS)}", timeout_ms=timeout_s * 1000)


class IncompleteCheckpointError(ValueError):
  """A step's folder without the items a save writes (copied in part, or made by hand), or a
  checkpoint with a file that cannot be read."""


class Checkpointer:
  """A training run's checkpoints under `directory`; every process calls every method.

  keep: the last `keep` steps are kept, and every step in `keep_steps` (e.g. the end of stage 1,
  which stage-2 ablations start from).
  """

  def __init__(self, directory: str | os.PathLike, keep: int = 2, keep_steps: Sequence[int] = (),
               read_only: bool = False):
    """read_only: for readers (evaluation, a sweep asking what is done): writes nothing, not even
    a missing folder, nor deletes a torn save's folder: a writable one starts that deletion in the
    background, and two at once on one folder race (the second fails on what the first removed).
    """
    policy = pp.AnyPreservationPolicy([pp.LatestN(max(int(keep), 1)),
                                       pp.CustomSteps([int(s) for s in keep_steps])])
    options = ocp.CheckpointManagerOptions(preservation_policy=policy,
                                           save_interval_steps=0 if read_only else 1,
                                           cleanup_tmp_directories=not read_only,
                                           read_only=read_only, create=not read_only)
    self.directory = os.path.abspath(directory)
    self._manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> int | None:
    return self._manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self._manager.all_steps())

  def save(self, step: int, params, opt_state, train_state, data_iterator, meta: dict) -> None:
    """Starts an asynchronous save; device buffers are copied before it returns, so the next
    (donating) train step may run at once."""
    items = dict(params=ocp.args.StandardSave(params), opt_state=ocp.args.StandardSave(opt_state),
                 train=ocp.args.StandardSave(train_state), meta=ocp.args.JsonSave(meta))
    if data_iterator is not None:
      items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    self._manager.save(int(step), args=ocp.args.Composite(**items), force=True)

  def restore(self, step: int, params, opt_state, train_state, data_iterator=None
              ) -> tuple[Any, Any, Any, dict]:
    """(params, opt_state, train_state, meta) of `step`; targets are arrays or ShapeDtypeStructs
    with shardings. With `data_iterator` its position is restored in place."""
    abstract = lambda t: jax.tree.map(ocp.utils.to_shape_dtype_struct, t)
    items = dict(params=ocp.args.StandardRestore(abstract(params)),
                 opt_state=ocp.args.StandardRestore(abstract(opt_state)),
                 train=ocp.args.StandardRestore(abstract(train_state)), meta=ocp.args.JsonRestore())
    if data_iterator is not None:
      items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    out = self._restore(step, **items)
    return out["params"], out["opt_state"], out["train"], out["meta"]

  def meta(self, step: int) -> dict:
    """The JSON `meta` item of `step` alone (what a resume checks before reading any array)."""
    return self._restore(step, meta=ocp.args.JsonRestore())["meta"]

  def restore_params(self, step: int, params=None) -> tuple[Any, dict]:
    """(trainable params, meta) of `step` alone: what evaluation needs. Without `params` (arrays
    or ShapeDtypeStructs with shardings) they land on this process's first device."""
    if params is None:
      params = _on_this_device(os.path.join(self.directory, str(step), "params"))
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, params)
    out = self._restore(step, params=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore())
    return out["params"], out["meta"]

  def _restore(self, step: int, **items) -> Any:
    try:
      return self._manager.restore(int(step), args=ocp.args.Composite(**items))
    except KeyError as e:  # a folder named like a step that lacks what a save writes
      raise IncompleteCheckpointError(
          f"{os.path.join(self.directory, str(int(step)))} is not a complete checkpoint "
          f"({e.args[0] if e.args else e}): delete that folder, or pick another step") from None
    except Exception as e:  # a file of it cut short or damaged (copied in part, say)
      if (cause := _read_error(e)) is None:
        raise
      raise IncompleteCheckpointError(
          f"{os.path.join(self.directory, str(int(step)))} cannot be read ({cause}): delete "
          "that folder, or pick another step") from None

  def wait(self) -> None:
    self._manager.wait_until_finished()

  def close(self) -> None:
    """Waits for the saves in flight and for the deletion of torn saves' folders that opening a
    writable one started: Orbax's close waits for the former alone, and a Checkpointer opened
    next on this folder (the rerun of a run that stopped before its first save, in this process)
    started the same deletion beside it, the second failing on what the first removed."""
    self._manager._maybe_await_cleanup_tmp_directory()  # (no public call waits for it)
    self._manager.close()
