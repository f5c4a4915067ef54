#!/usr/bin/env bash
# The GPU rows bench/RESULTS.md lacks, in one run that fits a short lease of a card (at most
# 8.8 minutes: 500 s of step limits and 10 s of kill-after each; each step has its own limit, so
# one that fails or hangs leaves the others theirs):
# the attention backends, the bf16 train step with its MFU, and the Pi3 forward against upstream
# torch on the same card (or satjax's side alone, without an upstream checkout).
#
#   bash bench/on_gpu.sh OUT_DIR [WHEELS_DIR [UPSTREAM_PI3_DIR]]
#
# WHEELS_DIR: wheels installed into /tmp/site first, for a machine with jax (CUDA) but without the
# rest of the project's dependencies and no network; pass "" for none. Made where pip works, e.g.
# for Python 3.12 (grain, ml-collections and tensorboardX are what a stock jax + flax + optax +
# orbax + torch image lacks):
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#     --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
#     -d .whl grain==0.2.19 array-record==0.10.0 portpicker ml-collections==1.1.0 \
#     tensorboardX==2.6.5
# UPSTREAM_PI3_DIR: a yyfz/Pi3 checkout for the torch side (the python running this needs torch).
# Each step's whole output goes to OUT_DIR/<step>.log and its table lines to OUT_DIR/summary.md.
set -uo pipefail
out=${1:?usage: bash bench/on_gpu.sh OUT_DIR [WHEELS_DIR [UPSTREAM_PI3_DIR]]}
wheels=${2:-}
upstream=${3:-}
cd "$(dirname "$0")/.."  # the repo root: the scripts import bench/, configs/ and satjax/ from it
mkdir -p "$out"
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
if [[ -n $wheels ]]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site "$wheels"/*.whl || exit 1
  export PYTHONPATH=/tmp/site:$PYTHONPATH
fi

step() {  # name, limit in seconds, command...
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit} s): $*" >> "$out/summary.md"
  local t0=$SECONDS
  timeout --kill-after=10 "$limit" "$@" > "$out/$name.log" 2>&1
  local rc=$?
  grep -E '^(\||Pi3 compute|device|torch |load average|satjax |no )' "$out/$name.log" \
    >> "$out/summary.md"
  echo "(exit $rc after $((SECONDS - t0)) s)" >> "$out/summary.md"
  if ((rc)); then tail -n 5 "$out/$name.log" >> "$out/summary.md"; fi
}

{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  python3 -c 'import jax, flax; print("jax", jax.__version__, "flax", flax.__version__,
                                     jax.devices())'
} > "$out/summary.md" 2>&1
step attention 60 python3 bench/attention.py --dtype=bfloat16
step train_step 240 python3 bench/train_step.py --dtype=bfloat16 \
  --rows=large_224_n1,large_224_b8_n3_remat
if [[ -n $upstream ]]; then
  step pi3_vs_torch 200 python3 bench/pi3_vs_torch.py --torch_python="$(command -v python3)" \
    --upstream_dir="$upstream" --rows=large_224_n1,large_224_n2 --alternations=1 \
    --dtype=bfloat16 --threads="$(nproc)"
else
  step pi3_forward 200 python3 bench/pi3_forward.py --dtypes=bfloat16,float32 \
    --rows=large_224_n1,large_224_n2
fi
cat "$out/summary.md"
