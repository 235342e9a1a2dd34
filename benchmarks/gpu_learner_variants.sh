#!/usr/bin/env bash
# Speed variants of the learner's critic steps (TD3, ant_uni sizes) on the GPU, one process per variant,
# then the full learner benchmark (every algorithm and task) with the defaults.
# Run from the repo root on the GPU machine after `source .gpu/install.sh`; results go to $OUT.
set -u
variant() {  # label, then benchmark arguments
  local label=$1; shift
  python -m benchmarks.learner --algorithms td3 --tasks ant_uni --repeats 3 --critic-loops 500 --critic-only \
    --out "$OUT/learner_variant_$label.json" "$@" 2>&1 | grep -v Warning || echo "variant $label failed"
}
variant presampled --unroll 1
variant presampled_rbg --unroll 1 --prng rbg
variant presampled_unroll5 --unroll 5
variant presampled_unroll10 --unroll 10
XLA_FLAGS=--xla_gpu_triton_gemm_any=true variant presampled_unroll5_triton_gemm_any --unroll 5
python -m benchmarks.learner --repeats 2 --critic-loops 300 --out "$OUT/learner.json" 2>&1 | grep -v Warning
