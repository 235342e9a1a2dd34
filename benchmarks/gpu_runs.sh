#!/usr/bin/env bash
# The PGA-ME presets on ant_uni at the paper's sizes (B=128, T=1000) for 50 generations each, on one GPU,
# one after another until DEADLINE seconds have passed. Run from the repo root on the GPU machine after
# `source .gpu/install.sh`; $OUT/runs.tar.gz holds each run's config, metrics, plots and log.
set -u
GENERATIONS=${GENERATIONS:-50}
DEADLINE=${DEADLINE:-560}
mkdir -p /tmp/runs
for preset in ${PRESETS:-pga-me-td3 pga-me-sac pga-me-droq-reg pga-me-droq-reg-cutd}; do
  left=$((DEADLINE - SECONDS))
  [ "$left" -gt 30 ] || break
  timeout "$left" python -m services.cli run --preset "$preset" --task ant_uni --generations "$GENERATIONS" \
    --quiet --run-dir "/tmp/runs/${preset}_ant_uni" > "/tmp/runs/${preset}_ant_uni.log" 2>&1 \
    || echo "run $preset stopped early (rc $?)"
  grep -v Warning "/tmp/runs/${preset}_ant_uni.log" | tail -4
done
tar -czf "$OUT/runs.tar.gz" -C /tmp/runs --exclude=checkpoints --exclude=archive .
