#!/usr/bin/env bash
# Speed variants of the learner's critic steps (TD3, ant_uni sizes) on the GPU, one process per variant,
# then the record still missing from benchmarks/results/learner.json (droq on humanoid_uni).
# Run from the repo root on the GPU machine after `source .gpu/install.sh`; results go to $OUT.
set -u
variant() {  # label, then benchmark arguments
  local label=$1; shift
  python -m benchmarks.learner --algorithms td3 --tasks ant_uni --repeats 2 --critic-loops 300 \
    --out "$OUT/learner_variant_$label.json" "$@" || echo "variant $label failed"
}
variant default
variant unroll4 --unroll 4
variant rbg --prng rbg
variant unroll4_rbg --unroll 4 --prng rbg
python -m benchmarks.learner --algorithms droq --tasks humanoid_uni --repeats 2 --critic-loops 300 \
  --out "$OUT/learner_droq_humanoid.json"
