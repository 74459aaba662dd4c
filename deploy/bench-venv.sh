#!/usr/bin/env bash
# Makes (once) the venv the benchmarks compare against: Stable-Baselines3's TD3 on PyTorch
# (CPU), with MuJoCo for its runs on Gymnasium's Reacher-v5 (`awet bench train`). Prints the
# venv's python. PyPI's torch wheel is large (it brings CUDA libraries it will not use here);
# this is for the benchmarks only, never the tests.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${AWET_BENCH_VENV:-$root/.venv-bench}"
stamp="$venv/.complete-sb3-2.9.2-torch-2.15.0-mujoco-3.17.0-imageio-2.37.0-packaging-25.0"
if [[ ! -f "$stamp" ]]; then
  # Made or completed in place (pip skips what is there): a new pin does not fetch PyTorch again.
  echo "bench-venv: installing into $venv (once; downloads PyTorch)" >&2
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
    "torch==2.15.0" "stable-baselines3==2.9.2" "gymnasium==1.4.0" "mujoco==3.17.0" "imageio==2.37.0" "packaging==25.0" >&2
  touch "$stamp"
fi
echo "$venv/bin/python"
