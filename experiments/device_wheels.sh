#!/usr/bin/env bash
# Download, here, the wheels that experiments/device_train.sh needs on a lent accelerator machine
# (its image has jax, flax, optax, orbax, opencv, h5py, tqdm, absl, etils, protobuf... but not
# these; it has no internet). Into .whl/ (git-ignored), for its Python 3.12, at the versions of
# this checkout's .venv. The wheels and the working tree travel together: 64 MiB at most
# (these ~48 MB; `du -sh .whl`).
#   experiments/device_wheels.sh [PYTHON]        # default .venv/bin/python
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
mkdir -p .whl
for pkg in ml_collections tensorboardX grain array_record portpicker pycolmap; do
  v=$($PY -m pip show "$pkg" 2>/dev/null | awk '/^Version:/{print $2}')
  $PY -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl "$pkg${v:+==$v}"
done
ls -la .whl && du -sh .whl
