#!/usr/bin/env bash
# Whole runs, sync against async, on one GPU: one part per device call (each fits the 10-minute limit);
# every part writes what it measured under $OUT and goes on when a configuration fails. From the repo root:
#   source .gpu/install.sh && PART=g150 bash benchmarks/gpu_end_to_end.sh
#
# g150:     ant_uni, pga-me-td3 at B = 128, T = 1000, G = 150: sync, and async with N = 128, 1024, 4096
# g5000:    ant_uni at G = 5,000: sync, and async with N = 1024 (the evaluators hidden behind the learner?)
# humanoid: humanoid_uni at G = 150: sync, and async with N = 1024 (compiles are long: one task per call)
# quality:  3 seeds each of sync and async (N = $SLOTS) on ant_uni to $EVALUATIONS evaluations, compared
set -u
PART=${PART:-g150}
DEADLINE=${DEADLINE:-480}
SECONDS_PER=${SECONDS_PER:-45}
mkdir -p "$OUT"
export GACQD_JAX_CACHE=/tmp/jax-cache PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; python -c "import jax; print('jax', jax.__version__, jax.devices())"; } > "$OUT/machine_$PART.txt" 2>&1
e2e() {  # benchmark arguments
  python -m benchmarks.end_to_end --seconds "$SECONDS_PER" --deadline "$DEADLINE" --runs /tmp/e2e-runs "$@" 2>&1 \
    | grep -v Warning | tee -a "$OUT/end_to_end_$PART.log" || echo "end_to_end ($PART) failed"
}
case $PART in
  g150) e2e --task ant_uni --G 150 --slots 128 1024 4096 --out "$OUT/end_to_end_g150.json" ;;
  g5000) e2e --task ant_uni --G 5000 --slots 1024 --out "$OUT/end_to_end_g5000.json" ;;
  humanoid) e2e --task humanoid_uni --G 150 --slots 1024 --out "$OUT/end_to_end_humanoid.json" ;;
  quality)
    e2e --task ant_uni --G 150 --slots "${SLOTS:-1024}" --quality 3 --evaluations "${EVALUATIONS:-50000}" \
      --out "$OUT/end_to_end_quality.json"
    tar -C /tmp/e2e-runs -czf "$OUT/quality_runs.tar.gz" . 2>/dev/null || true ;;
  *) echo "PART must be g150, g5000, humanoid or quality" >&2; exit 2 ;;
esac
ls -la "$OUT"
