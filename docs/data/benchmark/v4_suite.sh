#!/usr/bin/env bash
# The v4 candidate (fit_monitor's statistics less the MEWMA) on each task's stored full-protocol run: the monitor's
# calibrated-alarm cells moved aside, recomputed at 100 calibration episodes with the candidate's statistics (the
# code under test had them as fit_monitor's default), exported, then the default's cells restored and the candidate's
# entry of timing.jsonl moved to RUN/v4/ with its cells. Resumable.
#
#   OUT=runs/full EXPORTS=runs/export-v4 ../shared/bin/cpujob v4-suite -- bash docs/data/benchmark/v4_suite.sh
#   python docs/data/benchmark/v4_candidate.py docs/data runs/export-v4 cartpole dm-cartpole pusher reacher hopper halfcheetah
set -uo pipefail
OUT=${OUT:-runs/full}
EXPORTS=${EXPORTS:-runs/export-v4}
COMMON="--nominal-episodes 50 --episodes 100 --magnitudes 0 0.05 0.1 0.25 0.5 1 1.5 --workers 1 --threads 1 --no-progress"
for task in ${TASKS:-cartpole dm-cartpole pusher reacher hopper halfcheetah}; do
  run=$OUT/$task
  if [ ! -e "$run/v3" ]; then mkdir -p "$run/v3/cells" && mv "$run/cells/$task/monitor" "$run/v3/cells/"; fi
  echo "=== $task $(date -u +%FT%TZ) load $(cut -d' ' -f1-3 /proc/loadavg)"
  torchrl-ood benchmark --tasks "$task" $COMMON --detectors monitor --calibration-episodes 100 --out "$run" \
      || { echo "FAILED $task"; continue; }
  mkdir -p "$EXPORTS/$task" && torchrl-ood benchmark --out "$run" --export "$EXPORTS/$task"
  mkdir -p "$run/v4/cells" && mv "$run/cells/$task/monitor" "$run/v4/cells/" && mv "$run/v3/cells/monitor" "$run/cells/$task/"
  # the candidate's run entry goes with its cells: the default record's runs are the default's invocations only
  tail -n 1 "$run/timing.jsonl" >> "$run/v4/timing.jsonl" && sed -i '$d' "$run/timing.jsonl"
  rm -r "$run/v3"
done
