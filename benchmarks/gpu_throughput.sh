#!/usr/bin/env bash
# Throughput measurements on one GPU, one part per device call (each fits the 10-minute limit); every part
# writes what it measured under $OUT and goes on when a step fails. From the repo root on the GPU machine:
#   source .gpu/install.sh && PART=streaming bash benchmarks/gpu_throughput.sh
#   source .gpu/install.sh && PART=learner bash benchmarks/gpu_throughput.sh
#
# streaming: benchmarks/streaming.py on ant_uni and humanoid_uni, N = 128, 1024, 4096 slots, T = 1000,
#            beside the fixed rollout of the same policies (batches of 128 and of N).
# learner:   TD3 critic steps/s (ant sizes) with today's defaults and with XLA variants, then the whole
#            learner table (benchmarks/learner.py) with today's defaults.
set -u
PART=${PART:-streaming}
DEADLINE=${DEADLINE:-520}
mkdir -p "$OUT"
export GACQD_JAX_CACHE=/tmp/jax-cache PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; python -c "import jax; print('jax', jax.__version__, jax.devices())"; } > "$OUT/machine_$PART.txt" 2>&1
case $PART in
  streaming)
    python -m benchmarks.streaming --tasks ${TASKS:-ant_uni humanoid_uni} --slots ${SLOTS:-128 1024 4096} \
      --chunk "${CHUNK:-25}" --with-rows --deadline $((DEADLINE - 90)) --out "$OUT/streaming.json" 2>&1 \
      | grep -v Warning | tee "$OUT/streaming.log" || echo "streaming benchmark failed"
    ;;
  learner)
    variant() {  # label, then benchmark arguments
      local label=$1; shift
      timeout 120 python -m benchmarks.learner --algorithms td3 --tasks ant_uni --repeats 3 --critic-loops 500 \
        --critic-only --out "$OUT/learner_variant_$label.json" "$@" 2>&1 | grep -v Warning || echo "variant $label failed"
    }
    variant defaults
    XLA_FLAGS=--xla_gpu_triton_gemm_any=true variant triton_gemm_any
    XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL" variant command_buffer_while
    left=$((DEADLINE - SECONDS))
    timeout "$left" python -m benchmarks.learner --repeats 2 --critic-loops 300 --out "$OUT/learner.json" 2>&1 \
      | grep -v Warning || echo "learner table stopped early (rc $?)"
    ;;
  *) echo "PART must be streaming or learner" >&2; exit 2 ;;
esac
ls -la "$OUT"
