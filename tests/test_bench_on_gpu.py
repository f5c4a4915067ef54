"""bench/on_gpu.sh: what it runs exists. It is only ever run on a lent card's short lease, where a
renamed row or flag would cost the whole lease, so every command it names is checked here."""

import pathlib
import re
import shlex
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "on_gpu.sh"
ROW_TABLES = {  # the rows each script accepts, read in a fresh process (flags defined at import)
    "attention.py": "bench.attention:ROWS",
    "train_step.py": "bench.train_step:TIMED",
    "pi3_forward.py": "bench.timing:PI3_ROWS",
    "pi3_vs_torch.py": "bench.timing:PI3_ROWS",
}


def commands() -> list[list[str]]:
  text = SCRIPT.read_text().replace("\\\n", " ")
  return [shlex.split(line.split("python3", 1)[1])
          for line in text.splitlines() if re.match(r"\s*step \w+ \d+ python3 bench/", line)]


def rows_of(table: str) -> list[str]:
  module, name = table.split(":")
  code = f"import {module} as m; print(' '.join(m.{name}))"
  return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                        check=True).stdout.split()


def test_the_script_parses_and_runs_every_gpu_step():
  subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
  scripts = [pathlib.Path(c[0]).name for c in commands()]
  assert {"attention.py", "train_step.py", "pi3_vs_torch.py", "pi3_forward.py"} <= set(scripts)


def test_every_script_flag_and_row_it_names_exists():
  for script, *args in commands():
    helpfull = subprocess.run([sys.executable, script, "--helpfull"], cwd=REPO,
                              capture_output=True, text=True).stdout
    for arg in args:
      flag = arg.split("=", 1)[0]
      assert f"{flag}:" in helpfull, f"{script} has no flag {flag}"
      if flag == "--rows":
        known = rows_of(ROW_TABLES[pathlib.Path(script).name])
        assert set(arg.split("=", 1)[1].split(",")) <= set(known), (script, arg, known)
