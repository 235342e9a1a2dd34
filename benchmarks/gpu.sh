#!/usr/bin/env bash
# The GPU measurements, one entry point: on the GPU machine, from the repo root, with .gpu/ carried
# (built here by `bash benchmarks/gpu_bundle.sh`):
#
#   bash benchmarks/gpu.sh JOB [JOB ...]
#
# Every JOB writes what it measured under $OUT (the device tool's output folder; ./gpu-out elsewhere), with
# its log, and a failed JOB does not stop the next. DEADLINE (seconds since the start, default 540) bounds the
# jobs that can stop early (they start nothing that would end after it).
#
#   parity   QDax 0.5.0's PGA-ME beside this project's on ant_uni at the paper's sizes (B = 128, T = 1000,
#            1024 CVT cells), 60 generations (7,680 evaluations), SEEDS (default "0 1") each:
#            $OUT/parity_gpu.json. Runs already in benchmarks/results/parity_gpu.json are kept and not run
#            again, so the job continues over several calls (commit the file between them).
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/gpu-out}
DEADLINE=${DEADLINE:-540}
mkdir -p "$OUT"
# shellcheck disable=SC1091
source .gpu/install.sh || { echo "gpu.sh: .gpu/install.sh failed (build .gpu with benchmarks/gpu_bundle.sh)" >&2; exit 1; }
export GACQD_JAX_CACHE=/tmp/jax-cache PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
  python3 -c "import jax; print('jax', jax.__version__, jax.devices())"; } > "$OUT/machine.txt" 2>&1

left() { echo $((DEADLINE - SECONDS)); }

job_parity() {
  [ -f benchmarks/results/parity_gpu.json ] && cp benchmarks/results/parity_gpu.json "$OUT/parity_gpu.json"
  # shellcheck disable=SC2086
  python3 -m benchmarks.parity --episode-length 1000 --evaluations 7680 --seeds ${SEEDS:-0 1} \
    --deadline "$(left)" --out "$OUT/parity_gpu.json"
}

status=0
for job in "$@"; do
  if ! declare -F "job_$job" > /dev/null; then
    echo "gpu.sh: no job $job (jobs: $(declare -F | sed -n 's/^declare -f job_//p' | tr '\n' ' '))" >&2
    status=2
    continue
  fi
  echo "== $job ($(left) s left)"
  "job_$job" 2>&1 | grep -v -i warning | tee "$OUT/$job.log"
  [ "${PIPESTATUS[0]}" -eq 0 ] || { echo "gpu.sh: job $job failed; going on" >&2; status=1; }
done
ls -la "$OUT"
exit $status
