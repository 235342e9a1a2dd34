#!/usr/bin/env bash
# One device call of a reproduction study (docs/REPRODUCTION.md): STUDY=baselines|main|g_sweep, from the repo root
# on the GPU machine after `source .gpu/install.sh`. The runs already in benchmarks/results/reproduce are skipped;
# the others run one after another while a whole run still fits before DEADLINE (a run left unfinished is lost
# with the machine: its archive is too large to carry back). $OUT/reproduce gets every finished run's metrics
# and plots, and the study's comparison once all of its runs are in: commit it to benchmarks/results/reproduce.
set -u
STUDY=${STUDY:?set STUDY to baselines, main or g_sweep}
mkdir -p "$OUT/reproduce"
cp -r benchmarks/results/reproduce/. "$OUT/reproduce/" 2>/dev/null || true
nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT/card.txt" 2>&1 || true
python benchmarks/reproduce/studies.py "$STUDY" --root /tmp/reproduce --export "$OUT/reproduce" \
  --deadline "${DEADLINE:-560}" --seconds-per-run "${SECONDS_PER_RUN:-420}" ${ONLY:+--only "$ONLY"} \
  2>&1 | tee "$OUT/${STUDY}_$(date +%H%M%S).log"
