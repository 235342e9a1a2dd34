#!/usr/bin/env bash
# The one install step for the GPU machine, run here (a machine with pip and the package index) from the repo
# root:   bash benchmarks/gpu_bundle.sh
# It builds .gpu/ (git-ignored, ~50 MiB): wheels of what the GPU machine's image lacks for its CPython 3.12 on
# x86_64 (ray, mujoco, mujoco-mjx, brax for its model files, and QDax 0.5.0 with jaxopt for the parity
# benchmark), and .gpu/install.sh, which `benchmarks/gpu.sh` sources there. Carry `.gpu` with the call:
#   bash benchmarks/gpu.sh JOB [JOB ...]
# Versions: RAY_VERSION, MUJOCO_VERSION, MJX_VERSION, BRAX_VERSION, QDAX_VERSION, TENSORBOARDX_VERSION,
# PROTOBUF_VERSION.
set -euo pipefail
RAY_VERSION=${RAY_VERSION:-2.61.0}
MUJOCO_VERSION=${MUJOCO_VERSION:-4.0.1}
MJX_VERSION=${MJX_VERSION:-3.17.0}
BRAX_VERSION=${BRAX_VERSION:-0.14.2}
QDAX_VERSION=${QDAX_VERSION:-0.5.0}
TENSORBOARDX_VERSION=${TENSORBOARDX_VERSION:-2.6.5}  # every run writes TensorBoard scalars
PROTOBUF_VERSION=${PROTOBUF_VERSION:-7.37.0}
FLATBUFFERS_VERSION=${FLATBUFFERS_VERSION:-26.12.11}  # jax.export's serialization (learner/runtime/programs.py)
out=.gpu
grep -qxF '/.gpu/' .git/info/exclude 2>/dev/null || grep -qxF '/.gpu/' .gitignore || echo '/.gpu/' >> .git/info/exclude
rm -rf "$out" && mkdir -p "$out/whl"
dl() {  # destination, requirement
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$1" "$2"
}
for p in "mujoco==$MUJOCO_VERSION" "mujoco-core==$MUJOCO_VERSION" "mujoco-mjx==$MJX_VERSION" trimesh jsonschema \
         jsonschema-specifications referencing rpds-py "brax==$BRAX_VERSION" jaxopt "qdax==$QDAX_VERSION" \
         "tensorboardX==$TENSORBOARDX_VERSION" "protobuf==$PROTOBUF_VERSION" "flatbuffers==$FLATBUFFERS_VERSION"; do
  dl "$out/whl" "$p"
done
# Ray's wheel is too large to travel whole: unpacked, without what a Python driver and its workers never load
# (Java jars, RLlib, LLM code, dashboard source maps), and recompressed.
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
dl "$tmp" "ray==$RAY_VERSION"
mkdir "$tmp/ray"
python3 -m zipfile -e "$tmp"/ray-*.whl "$tmp/ray"
rm -rf "$tmp/ray/ray/jars" "$tmp/ray/ray/rllib" "$tmp/ray/ray/llm"
find "$tmp/ray" -name '*.js.map' -delete
tar -C "$tmp/ray" -cf - . | xz -T0 -6 > "$out/ray.tar.xz"
cat > "$out/install.sh" <<'EOF'
# Sourced on the GPU machine (benchmarks/gpu.sh does): installs the carried packages into /tmp/site once per
# machine, puts them on PYTHONPATH, and keeps every port Ray opens on loopback.
_gpu_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
if [ ! -f /tmp/site/.gpu-ready ]; then
  mkdir -p /tmp/site
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
    "$_gpu_dir"/whl/*.whl || return 1
  xz -dc "$_gpu_dir/ray.tar.xz" | tar xf - -C /tmp/site || return 1
  chmod +x /tmp/site/ray/core/src/ray/raylet/raylet /tmp/site/ray/core/src/ray/gcs/gcs_server 2>/dev/null
  touch /tmp/site/.gpu-ready
fi
export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
export PATH=/tmp/site/bin:$PATH
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
export XLA_PYTHON_CLIENT_PREALLOCATE=false
EOF
du -sh "$out"
