"""What the processes of a multi-host run do together besides their collectives: hear where one
of them failed. A process that raises alone leaves the others waiting in the next collective or
barrier until JAX's coordinator aborts them all, minutes later and without the reason; so every
process calls `where`, `together` and `on_host_0` at the same points, and all stop there, each
saying why. Anywhere else, a command line's process that fails stops the others as it exits
(`watch_for_failures`, `stop_others_on_failure`)."""

import contextlib
import os
import sys
import time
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


class FailedElsewhereError(RuntimeError):
  """What `together` raises on the processes where fn did not fail."""


def together(fn: Callable[[], Any], says: Callable[[list[int]], str],
             on_host_0_only: bool = False) -> Any:
  """fn()'s value, every process hearing whether it raised (every process calls it): where it
  raised it is raised, on the others a FailedElsewhereError of says(the processes it raised on).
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
    raise FailedElsewhereError(says(failed))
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
# command line watches a key of its own in the coordination service's store, in a thread; one
# that failed writes the others' keys as it exits, and each of them prints the reason, gives its
# own error (if it has one coming) GRACE_S to surface, and exits too. Process 0, which holds the
# service, leaves last: were it gone, the others would abort on its absence, reason unprinted.

_STOP, _LEFT = "satjax/stop/{}", "satjax/left/{}"
GRACE_S = 5
_WAIT_MS = 2**31 - 1  # a watcher's longest wait (~25 days), then it asks again
_state: dict[str, Any] = {}  # the watcher, the exiting event, this process's failure (code, why)


def _client():
  from jax._src import distributed  # the coordination service's client (what Orbax uses too)
  return distributed.global_state.client


def watch_for_failures(program: str) -> None:
  """After jax.distributed.initialize, in a command line: this process exits (status 1), saying
  which host failed and why, once another one leaves failed (`stop_others_on_failure`)."""
  import atexit
  import threading
  me = jax.process_index()

  def watch():
    while True:
      try:
        message = _client().blocking_key_value_get(_STOP.format(me), _WAIT_MS)
        break
      except Exception as e:
        if "DEADLINE_EXCEEDED" not in str(e):  # the service shut down
          return
    if message:  # (empty: woken by this process's own exit)
      print(f"{program}: stopping: {message}", file=sys.stderr, flush=True)
      if not _state["exiting"].wait(GRACE_S):
        _leave(1)

  _state.update(thread=threading.Thread(target=watch, daemon=True), exiting=threading.Event())
  _state["thread"].start()
  atexit.register(exit_now)  # after JAX's own handler, so it runs before JAX shuts down


def _leave(code: int) -> None:
  """os._exit(code) without JAX's shutdown barrier (it would wait for hosts that left), process 0
  after the others have said they leave (or GRACE_S and a little more)."""
  client, me = _client(), jax.process_index()
  sys.stdout.flush()
  sys.stderr.flush()
  try:
    if me:  # then only the exit: process 0 may leave a moment after it reads this
      client.key_value_set(_LEFT.format(me), "", allow_overwrite=True)
    else:
      for other in range(1, jax.process_count()):
        client.blocking_key_value_get(_LEFT.format(other), (GRACE_S + 5) * 1000)
      time.sleep(1)  # their exits, which follow their word (their own error may be printing)
  except Exception:  # the service is gone, or a host did not say: leave all the same
    pass
  os._exit(code)


def exit_now(code: int | None = None) -> None:
  """This process's exit, at exit (or called before an os._exit, with its `code`). Where it failed
  inside `stop_others_on_failure`, the others hear why and it leaves with its failure's code (or
  `code`); else its watcher is woken and joined (a thread blocked in the client when JAX shuts
  it down aborts the process) and it exits with `code`, or returns to JAX's shutdown."""
  failure = _state.get("failure")
  if "thread" in _state:
    _state["exiting"].set()
    client, me = _client(), jax.process_index()
    if failure:
      for other in range(jax.process_count()) if failure[1] else ():
        if other != me:
          try:
            client.key_value_set(_STOP.format(other), failure[1], allow_overwrite=True)
          except Exception:  # the service is gone, and so are the others
            pass
      _leave(failure[0] if code is None else code)
    try:
      client.key_value_set(_STOP.format(me), "", allow_overwrite=True)
    except Exception:
      pass
    _state["thread"].join(timeout=5)
  if failure or code is not None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(failure[0] if code is None else code)


@contextlib.contextmanager
def stop_others_on_failure():
  """Whatever leaves the block raising (but a clean exit) is this process's failure: as it exits
  it stops every other process that `watch_for_failures` (a FailedElsewhereError says nothing
  they have not heard from the host it names); a no-op in a single process."""
  try:
    yield
  except BaseException as e:
    if not (isinstance(e, SystemExit) and e.code in (None, 0)):
      code = 130 if isinstance(e, KeyboardInterrupt) else 1
      why = (None if isinstance(e, FailedElsewhereError) else
             f"host {jax.process_index()} failed: {str(e) or type(e).__name__}")
      _state.setdefault("failure", (code, why))
    raise
