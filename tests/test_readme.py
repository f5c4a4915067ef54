"""Every snippet in README.md runs as written.

The python blocks run one after another, each in a fresh namespace (so each stands on its own), in one
process; every bash block runs in its own shell, in order. Both from a scratch folder that sees the
repo's files under their own names (tests/fixtures, configs, checkpoints, train.py, eval.py), so what
the snippets write stays out of the repo. The two install commands (the demo and the test command,
after their markers) are what CI and the demo run; they are left out here.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
MARKERS = ("<!-- demo-command -->", "<!-- test-command -->")


def blocks(language: str) -> list[str]:
  text = (REPO / "README.md").read_text()
  out = []
  for m in re.finditer(r"(<!-- [a-z-]+ -->\n)?```" + language + r"\n(.*?)```", text, re.S):
    if m.group(1) is None or m.group(1).strip() not in MARKERS:
      out.append(m.group(2))
  return out


def scratch(tmp_path: pathlib.Path) -> pathlib.Path:
  for name in ("tests", "configs", "checkpoints", "train.py", "eval.py"):
    if (REPO / name).exists():
      (tmp_path / name).symlink_to(REPO / name)
  return tmp_path


RUN_BLOCKS = """
import json, sys
for i, code in enumerate(json.load(open(sys.argv[1]))):
  try:
    exec(compile(code, f"README python block {i}", "exec"), {"__name__": "__readme__"})
  except Exception:
    print(f"README python block {i} failed:\\n{code}", file=sys.stderr)
    raise
"""


def _env():
  """The user's environment: the repo importable, one CPU device (not the suite's 8 fake ones),
  and `python` the interpreter running the suite, as in the activated venv the README sets up."""
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
  path = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")])
  return {**os.environ, "PYTHONPATH": str(REPO), "XLA_FLAGS": " ".join(flags), "PATH": path}


def test_the_install_commands_are_marked():
  text = (REPO / "README.md").read_text()
  for marker in MARKERS:
    assert re.search(re.escape(marker) + r"\n```bash\n.*pip install", text), marker
  assert text.index(MARKERS[0]) < text.index(MARKERS[1]) < text.index("## What is where")


def test_python_snippets_run(tmp_path):
  code = blocks("python")
  assert code, "README.md has no python block"
  path = tmp_path / "blocks.json"
  path.write_text(json.dumps(code))
  run = subprocess.run([sys.executable, "-c", RUN_BLOCKS, str(path)], cwd=scratch(tmp_path),
                       env=_env(), capture_output=True, text=True, timeout=900)
  assert run.returncode == 0, run.stderr[-4000:]


def test_bash_snippets_run(tmp_path):
  cwd = scratch(tmp_path)
  commands = blocks("bash")
  assert commands, "README.md has no bash block besides the install commands"
  for command in commands:
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", command], cwd=cwd, env=_env(),
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, f"{command}\n{run.stdout[-2000:]}\n{run.stderr[-4000:]}"
