#!/usr/bin/env bash
# Speed variants of the bare ant_uni rollout (B=128, T=1000) on the GPU, one process per XLA_FLAGS value.
# Run from the repo root on the GPU machine after `source .gpu/install.sh`; results go to $OUT.
set -u
run() {  # label, then XLA_FLAGS
  XLA_FLAGS="$2" python -m benchmarks.evaluators --tasks ant_uni --batch-sizes ${BATCH_SIZES:-128} --no-pool \
    --repeats 3 --label "$1" --out "$OUT/variant_$1.json" || echo "variant $1 failed"
}
run default ""
run cmdbuf_while "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1"
run no_cmdbuf "--xla_gpu_enable_command_buffer="
