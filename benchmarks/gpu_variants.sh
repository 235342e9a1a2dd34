#!/usr/bin/env bash
# Speed variants of the bare ant_uni rollout (T=1000) on the GPU, one process per variant.
# Run from the repo root on the GPU machine after `source .gpu/install.sh`; results go to $OUT.
set -u
run() {  # label, XLA_FLAGS, then extra benchmark arguments
  local label=$1 flags=$2; shift 2
  XLA_FLAGS="$flags" python -m benchmarks.evaluators --tasks ant_uni --batch-sizes ${BATCH_SIZES:-128} --no-pool \
    --repeats 3 --label "$label" --out "$OUT/variant_$label.json" "$@" || echo "variant $label failed"
}
for variant in ${VARIANTS:-default cmdbuf_while no_cmdbuf unroll5 cg}; do
  case $variant in
    default) run default "" --substep-unroll 1 ;;
    cmdbuf_while) run cmdbuf_while "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1" ;;
    no_cmdbuf) run no_cmdbuf "--xla_gpu_enable_command_buffer=" ;;
    unroll5) run unroll5 "" --substep-unroll 5 ;;
    cg) run cg "" --solver cg ;;
  esac
done
