#!/usr/bin/env bash
# Set up the project in a virtual environment with the pinned versions (constraints.txt):
#   bash scripts/setup.sh            # .venv, CPU torch
#   VENV=path bash scripts/setup.sh  # another folder
#   TORCH=skip bash scripts/setup.sh # keep the torch already in the venv (e.g. a CUDA build)
# The CPU build of torch comes first, from PyTorch's CPU wheel index, so that the project's
# dependencies do not pull the multi-GB CUDA build from PyPI on a machine without a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${VENV:-.venv}
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
pip=("$venv/bin/python" -m pip install --disable-pip-version-check -q)
if [ "${TORCH:-cpu}" != skip ]; then
  # One try at the CPU index: where it cannot be reached, the same pinned release may still be
  # found on the configured indexes, and pip moves on at once.
  "${pip[@]}" --retries 0 --extra-index-url https://download.pytorch.org/whl/cpu -c constraints.txt torch
fi
"${pip[@]}" -c constraints.txt -e ".[test]"
"$venv/bin/python" -c "import torch, torchrl, mujoco, ogbench; print('torch', torch.__version__, '| torchrl', torchrl.__version__, '| mujoco', mujoco.__version__, '| ogbench ready')"
