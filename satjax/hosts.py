"""What the processes of a multi-host run do together besides their collectives: hear where one
of them failed. A process that raises alone leaves the others waiting in the next collective or
barrier until JAX's coordinator aborts them all, minutes later and without the reason; so every
process calls these at the same points, and all stop there, each saying why."""

from typing import Any, Callable

import jax
import numpy as np


def where(flag: bool) -> list[int]:
  """The process indices whose `flag` is True (every process calls it). The processes meet in a
  barrier first: the gather is a collective, and a CPU one over gloo fails on a peer 30 s late
  (one host may read, restore, compile or draw that much longer than another)."""
  if jax.process_count() == 1:
    return [0] if flag else []
  from jax.experimental import multihost_utils
  from satjax import checkpoint  # its barrier waits on the coordination service, not in gloo
  checkpoint.wait_for_every_process()
  flags = np.asarray(multihost_utils.process_allgather(np.int32(flag))).reshape(-1)
  return np.flatnonzero(flags).tolist()


def together(fn: Callable[[], Any], says: Callable[[list[int]], str],
             on_host_0_only: bool = False) -> Any:
  """fn()'s value, every process hearing whether it raised (every process calls it): where it
  raised it is raised, on the others a RuntimeError of says(the processes it raised on).
  on_host_0_only: fn runs on process 0 alone (the others get None)."""
  value, error = None, None
  if not on_host_0_only or jax.process_index() == 0:
    try:
      value = fn()
    except Exception as e:  # raised below, once every process knows
      error = e
  failed = where(error is not None)
  if error is not None:
    raise error
  if failed:
    raise RuntimeError(says(failed))
  return value


def on_host_0(what: str, fn: Callable[[], Any]) -> None:
  """fn() on process 0 alone (pictures, tables, logs), every process stopping if it raised."""
  together(fn, lambda _: f"{what} failed on host 0 (its log says why)", on_host_0_only=True)
