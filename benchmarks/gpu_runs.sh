#!/usr/bin/env bash
# The PGA-ME presets on ant_uni at the paper's sizes (B=128, T=1000) for 50 generations each, on one GPU.
# Run from the repo root on the GPU machine after `source .gpu/install.sh`; $OUT/runs.tar.gz holds each
# run's config.toml, metrics.jsonl, metrics.csv and plots.
set -u
GENERATIONS=${GENERATIONS:-50}
mkdir -p /tmp/runs
for preset in ${PRESETS:-pga-me-td3 pga-me-sac pga-me-droq-reg pga-me-droq-reg-cutd}; do
  python -m services.cli run --preset "$preset" --task ant_uni --generations "$GENERATIONS" --quiet \
    --run-dir "/tmp/runs/${preset}_ant_uni" 2>&1 | grep -v Warning \
    || echo "run $preset failed"
done
tar -czf "$OUT/runs.tar.gz" -C /tmp/runs --exclude=checkpoints --exclude=archive .
