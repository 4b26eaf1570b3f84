#!/usr/bin/env bash
# The paper's full protocol, one task at a time, resumable: rerunning skips stored episodes, fits and cells, so an
# interrupted run continues where it stopped (on the same machine; elsewhere it recollects from the recorded seeds).
# Each finished task is exported to docs/data/benchmark/TASK.json; commit it as soon as it is written.
#
#   TASKS="halfcheetah hopper" ../shared/bin/cpujob full-protocol -- bash docs/data/benchmark/full-protocol.sh
#
# Then list the new records in docs/data/results-full.json (tasks, policies, timing), rerun
# python docs/data/benchmark/results_figures.py docs/data (the figures block, Figs. 1-4) and run torchrl-ood docs-pages.
set -uo pipefail
cd "$(dirname "$0")/../../.."
OUT=${OUT:-runs/full}
DETECTORS="PEDM PEDM-pdf PEDM-cdf PEDM-var PEDM-mean PEDM-median PEDM-max PEDM-1det PEDM-1prob PEDM-ensdet GAUSSIAN GMM
IFOREST KNN KNN+ LSTM LSTM+ RIQN"
for task in ${TASKS:-cartpole dm-cartpole pusher reacher halfcheetah hopper}; do
  echo "=== $task $(date -u +%FT%TZ) load $(cut -d' ' -f1-3 /proc/loadavg)"
  torchrl-ood benchmark --tasks "$task" --nominal-episodes 50 --episodes 100 \
      --magnitudes 0 0.05 0.1 0.25 0.5 1 1.5 --detectors $DETECTORS --workers 1 --threads 1 --no-progress \
      --out "$OUT/$task" || { echo "FAILED $task"; continue; }
  torchrl-ood benchmark --out "$OUT/$task" --export docs/data
  echo "=== done $task $(date -u +%FT%TZ)"
done
