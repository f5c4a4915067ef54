"""satjax.hosts across two real processes: a process that fails alone stops the other, saying
which and why, and neither waits in JAX's shutdown; a run that ends well exits cleanly. (Where
`together` and `on_host_0` stop every host at once: tests/test_trainer.py's two-process test.)"""

import os
import pathlib
import subprocess
import sys
import textwrap

import pytest
from conftest import free_port

REPO = pathlib.Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {repo!r})
    from jax.experimental import multihost_utils
    from satjax import hosts, trainer
    me, failing, together = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "together"
    trainer.initialize_distributed("127.0.0.1:{port}", 2, me)
    hosts._WAIT_MS = 200  # the watchers' waits run out and start again before anything fails
    hosts.watch_for_failures("two.py")
    multihost_utils.sync_global_devices("started")
    time.sleep(1)
    def read():
      if me == failing:
        raise ValueError("kitti[7]: image_02/0000000071.png: truncated")
    with hosts.stop_others_on_failure():
      if together:  # both hear it at once: one raises its error, the other says where it was
        hosts.together(read, lambda failed: f"host(s) {{failed}} could not read")
      read()
      if failing >= 0:  # waits for the failed host, which will not come
        multihost_utils.sync_global_devices("never")
    multihost_utils.sync_global_devices("finished")
    print("finished", me, flush=True)
""")


def _two_processes(failing: int, together: bool) -> list[subprocess.CompletedProcess]:
  port = free_port()
  env = {**os.environ, "XLA_FLAGS": " ".join(
      f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)}
  script = SCRIPT.format(repo=str(REPO), port=port)
  procs = [subprocess.Popen([sys.executable, "-c", script, str(i), str(failing),
                             "together" if together else "alone"], env=env,
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
           for i in range(2)]
  try:  # (it was: the other host waited ~100 s for JAX to give up, then aborted unsaid)
    outs = [p.communicate(timeout=600) for p in procs]
  finally:
    for p in procs:
      p.kill()
  return [subprocess.CompletedProcess(p.args, p.returncode, *out) for p, out in zip(procs, outs)]


@pytest.mark.parametrize("failing, together", [(0, False), (1, False), (1, True), (-1, False)],
                         ids=["host0", "host1", "together", "none"])
def test_a_process_failing_alone_stops_the_other_saying_why(failing, together):
  runs = _two_processes(failing, together)
  if failing < 0:  # the watchers let JAX shut down as ever
    for i, run in enumerate(runs):
      assert run.returncode == 0, run.stderr[-3000:]
      assert run.stdout.splitlines()[-1] == f"finished {i}", run.stdout[-3000:]
    return
  failed, other = runs[failing], runs[1 - failing]
  assert failed.returncode == 1, failed.stderr[-3000:]
  assert failed.stderr.strip().splitlines()[-1] == (
      "ValueError: kitti[7]: image_02/0000000071.png: truncated"), failed.stderr[-3000:]
  assert other.returncode == 1 and "finished" not in other.stdout, other.stderr[-3000:]
  if together:  # its own error, not lost to the watcher
    assert "hosts.FailedElsewhereError: host(s) [1] could not read" in other.stderr, \
        other.stderr[-3000:]
  else:  # (then, on gloo, its own collective may fail as the other host leaves)
    assert (f"two.py: stopping: host {failing} failed: kitti[7]: image_02/0000000071.png: "
            "truncated") in other.stderr.splitlines(), other.stderr[-3000:]
