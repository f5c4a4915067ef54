"""What the processes of a multi-host run do together besides their collectives: hear where one
of them failed. A process that raises alone leaves the others waiting in the next collective or
barrier until JAX's coordinator aborts them all, minutes later and without the reason; so every
process calls `where`, `together` and `on_host_0` at the same points, and all stop there, each
saying why. Anywhere else, a command line's process that fails stops the others as it exits
(`watch_for_failures`, `stop_others_on_failure`)."""

import contextlib
import os
import sys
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


# ---------------------------------------------------------------------------------------------
# A process that stops alone, anywhere: the others hear it and stop too.
#
# Where a failure is not at one of the points above (a bad sample in one host's shard, a restore
# or an evaluation's statistics failing on one host, Ctrl-C on one), the others wait in their next
# collective, and the failed process itself in JAX's shutdown barrier, until the coordination
# service gives up on them (minutes), the reason in one host's log only. So each process of a
# command line watches a key of its own in the coordination service's store, in a thread, and a
# process that failed writes the others' keys as it exits: they print its reason and exit too.

_STOP_KEY = "satjax/stop/{}"
_watch: dict[str, Any] = {}  # the watching thread; this process's failure, once it has one


def _client():
  from jax._src import distributed  # the coordination service's client (what Orbax uses too)
  return distributed.global_state.client


def watch_for_failures(program: str) -> None:
  """After jax.distributed.initialize, in a command line: this process exits (status 1), saying
  which host failed and why, as soon as another one leaves failed (`stop_others_on_failure`)."""
  import atexit
  import threading
  me = jax.process_index()

  def watch():
    try:
      message = _client().blocking_key_value_get(_STOP_KEY.format(me), 2**31 - 1)
    except Exception:  # the service shut down
      return
    if message:  # (empty: woken by this process's own exit)
      print(f"{program}: stopping: {message}", file=sys.stderr, flush=True)
      os._exit(1)

  _watch["thread"] = threading.Thread(target=watch, daemon=True)
  _watch["thread"].start()
  atexit.register(exit_now)  # after JAX's own handler, so it runs before JAX shuts down


def exit_now(code: int | None = None) -> None:
  """Where this process failed (`stop_others_on_failure`), tells the others why and exits with
  `code` (default: its failure's) without JAX's shutdown barrier, which would wait for the hosts
  it just stopped; else wakes and joins the watcher (a thread blocked in the client when JAX
  shuts it down aborts the process) and returns, or exits with `code` if one is given. Runs at
  exit; call it for an exit that skips atexit (os._exit)."""
  failure = _watch.get("failure")
  if "thread" in _watch:
    me = jax.process_index()
    keys = ([_STOP_KEY.format(p) for p in range(jax.process_count()) if p != me] if failure
            else [_STOP_KEY.format(me)])
    try:
      for key in keys:
        _client().key_value_set(key, failure[1] if failure else "", allow_overwrite=True)
    except Exception:  # the service is gone, and so are the others
      pass
    if not failure:
      _watch["thread"].join(timeout=5)
  if failure or code is not None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(failure[0] if code is None else code)


@contextlib.contextmanager
def stop_others_on_failure():
  """Whatever leaves the block raising (but a clean exit) is this process's failure: as it exits
  it stops every other process that `watch_for_failures`; a no-op in a single process."""
  try:
    yield
  except BaseException as e:
    if not (isinstance(e, SystemExit) and e.code in (None, 0)):
      code = 130 if isinstance(e, KeyboardInterrupt) else 1
      _watch.setdefault("failure", (code, f"host {jax.process_index()} failed: "
                                          f"{str(e) or type(e).__name__}"))
    raise
