#!/usr/bin/env bash
# The GPU measurements, one entry point. Set-up, once per checkout, here (a machine with pip and the index):
#   bash benchmarks/gpu_bundle.sh          # builds .gpu/ (~50 MiB): what the GPU machine's image lacks
# then on the GPU machine, from the repo root, with .gpu/ carried:
#   bash benchmarks/gpu.sh JOB [JOB ...]
#
# Every JOB writes what it measured under $OUT (the device tool's output folder; ./gpu-out elsewhere), with
# its log, and a failed JOB does not stop the next. DEADLINE (seconds since the start, default 540) bounds the
# jobs that can stop early: they start nothing that would end after it. Commit what comes back to
# benchmarks/results/.
#
#   parity              QDax 0.5.0's PGA-ME beside this project's, ant_uni at the paper's sizes (B = 128,
#                       T = 1000, 1024 cells), 60 generations, SEEDS (default "0 1") each: parity_gpu.json;
#                       runs already in benchmarks/results/parity_gpu.json are kept (it goes on over calls)
#   evaluators          the rollout, bare and through the pool: evaluators.json (TASKS, BATCH_SIZES)
#   evaluator_variants  XLA flags, sub-step unrolling and the CG solver on the bare ant rollout
#   rollout_sweep       the bare rollout at large batches (TASKS, default "ant_uni humanoid_uni"; SWEEP, default
#                       "4096 8192 16384 32768"; one timed run each), with the device's peak memory: rollout_sweep.json
#   learner             TD3/SAC/DroQ (ALGORITHMS) critic steps/s, train() and vary(): learner.json
#   learner_variants    XLA variants of TD3's critic steps: learner_variant_LABEL.json
#   time_to_quality     QD-score at wall-clock marks and equal evaluations (TASKS, CONFIGS, G, SEEDS, MARKS; runs
#                       stop at the last mark or at EVALUATIONS): time_to_quality.json and .png
#   one_program         the one-program generation beside sync and QDax on one GPU: ant_uni, T = 1000, G = 150 per
#                       128 evaluations, seed 0, QD-score at 30/60/120 s, each configuration in its own process and
#                       refused unless it ran on the GPU (CONFIGS, default "device:16384:150 sync:4096 qdax:4096"):
#                       one_program.json and .png; a configuration that would end past DEADLINE is left out
#   checkpoint_cost     a checkpoint's seconds and bytes against the generation's, ant_uni, T = 1000, the device
#                       pipeline at B = 128 and 16,384 (CONFIGS, default "paper:device large:device"): checkpoint_cost.json
#   runs                the PGA-ME presets on ant_uni, GENERATIONS each: runs.tar.gz
#   crossq              PGA-ME (CrossQ) beside PGA-ME (TD3) at the paper's sizes (ant_uni, T = 1000, CrossQ's
#                       2048-wide critics, 300 critic steps a generation, EVALUATIONS each (default 1,280: ten
#                       generations), seeds 0-2: the `crossq` study, with its TD3 control), after the critic
#                       update's FLOPs and seconds and the two learners' critic steps/s on ant: critic_cost.json,
#                       learner_crossq.json, reproduce.tar.gz
#   critic_cost         one critic update's FLOPs, bytes, HLO ops and seconds: TD3 [256, 256], CrossQ [2048, 2048] and
#                       [256, 256] (benchmarks/critic_cost.py): critic_cost.json
#   reproduce           one call of a reproduction study (STUDY: baselines, main, g_sweep, crossq or
#                       crossq_baselines; SETTINGS: KEY=VALUE ... for every run): reproduce.tar.gz (earlier exports
#                       in benchmarks/results/reproduce/ skipped)
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/gpu-out}
DEADLINE=${DEADLINE:-540}
mkdir -p "$OUT"
# shellcheck disable=SC1091
source .gpu/install.sh || { echo "gpu.sh: .gpu/install.sh failed (build .gpu with benchmarks/gpu_bundle.sh)" >&2; exit 1; }
export GACQD_JAX_CACHE=/tmp/jax-cache PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
  python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
  python3 -c "import importlib.util as u; print({m: bool(u.find_spec(m)) for m in ('ray', 'mujoco', 'mujoco.mjx', 'brax',
    'qdax', 'tensorboardX', 'matplotlib', 'scipy', 'PIL', 'psutil', 'grpc', 'msgpack')})"; } > "$OUT/machine.txt" 2>&1
mkdir -p "$OUT/logs"  # one file back for all the logs (the device tool returns at most 8 files)

left() { echo $((DEADLINE - SECONDS)); }

job_parity() {
  [ -f benchmarks/results/parity_gpu.json ] && cp benchmarks/results/parity_gpu.json "$OUT/parity_gpu.json"
  # shellcheck disable=SC2086
  python3 -m benchmarks.parity --episode-length 1000 --evaluations 7680 --seeds ${SEEDS:-0 1} \
    --deadline "$(left)" --out "$OUT/parity_gpu.json"
}

job_evaluators() {
  # shellcheck disable=SC2086
  python3 -m benchmarks.evaluators --tasks ${TASKS:-ant_uni humanoid_uni} --batch-sizes ${BATCH_SIZES:-128 1024 4096} \
    --episode-length 1000 --repeats 3 --out "$OUT/evaluators.json"
}

job_evaluator_variants() {
  variant() {  # label, XLA_FLAGS, then extra benchmark arguments
    local label=$1 flags=$2; shift 2
    XLA_FLAGS="$flags" python3 -m benchmarks.evaluators --tasks ant_uni --batch-sizes 128 --no-pool --repeats 3 \
      --label "$label" --out "$OUT/variant_$label.json" "$@" || echo "variant $label failed"
  }
  variant default "" --substep-unroll 1
  variant cmdbuf_while "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1"
  variant no_cmdbuf "--xla_gpu_enable_command_buffer="
  variant unroll5 "" --substep-unroll 5
  variant cg "" --solver cg
}

job_rollout_sweep() {
  # shellcheck disable=SC2086
  python3 -m benchmarks.evaluators --tasks ${TASKS:-ant_uni humanoid_uni} --batch-sizes ${SWEEP:-4096 8192 16384 32768} \
    --episode-length 1000 --repeats 1 --no-pool --deadline $(( $(left) - 60 )) --out "$OUT/rollout_sweep.json"
}

job_time_to_quality() {
  local marks=${MARKS:-30 60 120}
  # shellcheck disable=SC2086
  python3 -m benchmarks.time_to_quality --tasks ${TASKS:-ant_uni} --configs ${CONFIGS:-device:128 sync:128 device:1024} \
    --G ${G:-150} --seeds ${SEEDS:-0} --marks $marks --deadline $(( $(left) - ${marks##* } - 90 )) \
    ${EVALUATIONS:+--evaluations "$EVALUATIONS"} --runs /tmp/ttq-runs --out "$OUT/time_to_quality.json" \
    --plot "$OUT/time_to_quality.png"
}

job_one_program() {
  # shellcheck disable=SC2086
  python3 -m benchmarks.time_to_quality --tasks ant_uni --configs ${CONFIGS:-device:16384:150 sync:4096 qdax:4096} \
    --G 150 --batch-size 128 --seeds 0 --marks 30 60 120 --episode-length 1000 --require-backend gpu \
    --deadline $(( $(left) - 150 )) --runs /tmp/one-program-runs --out "$OUT/one_program.json" \
    --plot "$OUT/one_program.png"
}

job_checkpoint_cost() {
  # shellcheck disable=SC2086
  timeout "$(left)" python3 -m benchmarks.checkpoint_cost --configs ${CONFIGS:-paper:device large:device} \
    --generations 5 --label gpu --out "$OUT/checkpoint_cost.json"
}

job_learner() {
  # shellcheck disable=SC2086
  timeout "$(left)" python3 -m benchmarks.learner --repeats 2 --critic-loops 300 ${ALGORITHMS:+--algorithms $ALGORITHMS} \
    --out "$OUT/learner.json"
}

job_critic_cost() {
  timeout "$(left)" python3 -m benchmarks.critic_cost --out "$OUT/critic_cost.json"
}

job_crossq() {
  job_critic_cost
  timeout "$(left)" python3 -m benchmarks.learner --repeats 2 --critic-loops 300 --algorithms td3 crossq \
    --tasks ant_uni --out "$OUT/learner_crossq.json"
  STUDY=crossq EVALUATIONS=${EVALUATIONS:-1280} SECONDS_PER_RUN=${SECONDS_PER_RUN:-150} job_reproduce
}

job_learner_variants() {
  variant() {  # label, then benchmark arguments
    local label=$1; shift
    timeout 120 python3 -m benchmarks.learner --algorithms td3 --tasks ant_uni --repeats 3 --critic-loops 500 \
      --critic-only --out "$OUT/learner_variant_$label.json" "$@" || echo "variant $label failed"
  }
  variant defaults
  XLA_FLAGS=--xla_gpu_triton_gemm_any=true variant triton_gemm_any
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL" variant command_buffer_while
}

job_runs() {
  mkdir -p /tmp/runs
  for preset in ${PRESETS:-pga-me-td3 pga-me-sac pga-me-droq-reg pga-me-droq-reg-cutd}; do
    [ "$(left)" -gt 30 ] || break
    timeout "$(left)" python3 -m services.cli run --preset "$preset" --task ant_uni --generations "${GENERATIONS:-50}" \
      --quiet --run-dir "/tmp/runs/${preset}_ant_uni" > "/tmp/runs/${preset}_ant_uni.log" 2>&1 \
      || echo "run $preset stopped early (rc $?)"
    tail -4 "/tmp/runs/${preset}_ant_uni.log"
  done
  tar -czf "$OUT/runs.tar.gz" -C /tmp/runs --exclude=checkpoints --exclude=archive .
}

job_reproduce() {
  mkdir -p "$OUT/reproduce"
  cp -r benchmarks/results/reproduce/. "$OUT/reproduce/" 2>/dev/null || true
  PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} python3 benchmarks/reproduce/studies.py "${STUDY:?set STUDY to baselines, main, g_sweep, crossq or crossq_baselines}" --root /tmp/reproduce \
    --export "$OUT/reproduce" --deadline "$(left)" --seconds-per-run "${SECONDS_PER_RUN:-420}" ${ONLY:+--only "$ONLY"} \
    $(for s in ${SETTINGS:-}; do printf -- '--set %s ' "$s"; done)
  # one file back: the runs are folders two levels down, deeper than the device tool returns
  tar -czf "$OUT/reproduce.tar.gz" -C "$OUT" reproduce && rm -r "$OUT/reproduce"
}

status=0
for job in "$@"; do
  if ! declare -F "job_$job" > /dev/null; then
    echo "gpu.sh: no job $job (jobs: $(declare -F | sed -n 's/^declare -f job_//p' | tr '\n' ' '))" >&2
    status=2
    continue
  fi
  echo "== $job ($(left) s left)"
  "job_$job" 2>&1 | grep -v -i warning | tee "$OUT/logs/$job.log"
  [ "${PIPESTATUS[0]}" -eq 0 ] || { echo "gpu.sh: job $job failed; going on" >&2; status=1; }
done
mv "$OUT/machine.txt" "$OUT/logs/"
tar -czf "$OUT/logs.tar.gz" -C "$OUT" logs && rm -r "$OUT/logs"
ls -la "$OUT"
exit $status
