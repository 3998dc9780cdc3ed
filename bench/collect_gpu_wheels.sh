#!/usr/bin/env bash
# Downloads (here, with network) the wheels bench/bench_train_gpu.py needs besides a CUDA
# torch, for a GPU machine without network. Carry bench/wheels/ along, then there:
#   python -m pip install --no-index --find-links bench/wheels bench/wheels/*.whl
#   python bench/bench_train_gpu.py
# PY_VERSION is the GPU machine's Python (default: this one's), e.g. PY_VERSION=3.12.
# The default set is 55 MB (numpy 17, onnxruntime 28, onnx 9): it fits a 64 MiB carry. Part 2
# of the bench (the real training loop on tar shards) also needs OpenCV, a 64 MB wheel:
# EXTRA=opencv-python-headless adds it where the transfer allows (113 MB in all).
# --no-deps: only what is listed, so nothing pulls a second torch; the list is onnx's and
# onnxruntime's own requirements (protobuf, ml_dtypes, typing_extensions, flatbuffers,
# packaging, sympy/mpmath come with torch).
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-../.venv/bin/python}
PY_VERSION=${PY_VERSION:-$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')}
mkdir -p wheels && echo "*" > wheels/.gitignore  # never committed
"$PY" -m pip download --no-deps --only-binary=:all: --python-version "$PY_VERSION" \
    --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
    -d wheels numpy onnx onnxruntime protobuf ml_dtypes typing_extensions flatbuffers packaging \
    tqdm ${EXTRA:-}
ls -l wheels
du -sh wheels
