#!/usr/bin/env bash
# The paper's full protocol, one task at a time, resumable: rerunning skips stored episodes, fits and cells, so an
# interrupted run continues where it stopped (on the same machine; elsewhere it recollects from the recorded seeds).
# Per task: the 18 paper detectors and the peers DEXTER (catch22) and EpisodeMeanRBF, then the four calibrated alarms
# on 100 more nominal episodes (monitor, PEDM per-step and PEDM + CUSUM on the PEDM fit, DEXTER+C on DEXTER's), then
# the visibility oracle; each finished task is exported to docs/data/benchmark/TASK.json: commit it as
# soon as it is written.
#
#   TASKS="halfcheetah hopper" ../shared/bin/cpujob full-protocol -- bash docs/data/benchmark/full-protocol.sh
#
# WORKERS=2 runs each phase's jobs in two processes: the configuration for a 2-core machine with nothing else on it
# (the results do not depend on it: every job seeds itself). Hold the second core's cpujob slot meanwhile.
#
# Then list the new records in docs/data/results-full.json, results-summary.json and results-alarms.json (tasks,
# policies, timing), rerun python docs/data/benchmark/results_figures.py docs/data (Figs. 1-4) and run
# torchrl-ood docs-pages.
set -uo pipefail
cd "$(dirname "$0")/../../.."
OUT=${OUT:-runs/full}
DETECTORS="PEDM PEDM-pdf PEDM-cdf PEDM-var PEDM-mean PEDM-median PEDM-max PEDM-1det PEDM-1prob PEDM-ensdet GAUSSIAN GMM
IFOREST KNN KNN+ LSTM LSTM+ RIQN DEXTER EpisodeMeanRBF"
COMMON="--nominal-episodes 50 --episodes 100 --magnitudes 0 0.05 0.1 0.25 0.5 1 1.5 --workers ${WORKERS:-1} --threads 1 --no-progress"
stamp() { echo "=== $1 $(date -u +%FT%TZ) load $(cut -d' ' -f1-3 /proc/loadavg)"; }
for task in ${TASKS:-cartpole dm-cartpole pusher reacher reacher3d halfcheetah hopper}; do
  stamp "$task paper detectors"
  torchrl-ood benchmark --tasks "$task" $COMMON --detectors $DETECTORS --out "$OUT/$task" || { echo "FAILED $task"; continue; }
  stamp "$task calibrated alarms"
  torchrl-ood benchmark --tasks "$task" $COMMON --detectors monitor "PEDM per-step" "PEDM + CUSUM" DEXTER+C \
      --calibration-episodes 100 --out "$OUT/$task" || { echo "FAILED alarms $task"; continue; }
  [ -e "$OUT/$task/visibility/$task.json" ] || torchrl-ood benchmark --out "$OUT/$task" --tasks "$task" --visibility 5
  torchrl-ood benchmark --out "$OUT/$task" --export docs/data
  stamp "done $task"
done
