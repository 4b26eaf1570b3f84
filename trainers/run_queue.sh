#!/usr/bin/env bash
# Train a queue of tasks one after the other (one torch thread each), shipping each policy when its run ends.
#   trainers/run_queue.sh DEADLINE_HHMM_UTC task:minutes[:frames[:hidden]] ...   (hidden like 64x64)
# "minutes" may be "rest" (= until DEADLINE); "frames" overrides the per-task total_frames. Runs resume from their checkpoints if relaunched.
# Example: nohup trainers/run_queue.sh 20:05 cartpole:8 reacher:25 halfcheetah:rest > runs/logs/queueA.log 2>&1 &
set -u
cd "$(dirname "$0")/.."
deadline=$(date -u -d "$1" +%s); shift
mkdir -p runs/logs
for item in "$@"; do
  IFS=: read -r task mins frames hidden <<< "$item"
  extra=(); if [ -n "${frames:-}" ]; then extra=(--frames "$frames"); fi
  out="runs/td3-$task-s0"
  if [ -n "${hidden:-}" ]; then extra+=(--hidden ${hidden//x/ }); out="runs/td3-$task-h$hidden-s0"; fi
  now=$(date -u +%s)
  left=$(( (deadline - now) / 60 ))
  if [ "$mins" = "rest" ] || [ "$mins" -gt "$left" ]; then mins=$left; fi
  if [ "$mins" -lt 2 ]; then echo "$(date -u) skip $task: no time left"; continue; fi
  echo "$(date -u) start $task for $mins min"
  OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 python -m torchrl_ood.cli train-policy --task "$task" \
      --max-minutes "$mins" --out "$out" --resume "${extra[@]}" >> "runs/logs/$task.log" 2>&1
  echo "$(date -u) $task exited rc=$?"
  OMP_NUM_THREADS=1 python -m torchrl_ood.apps.ship_policy --task "$task" --run "$out" \
      >> "runs/logs/$task.ship.log" 2>&1
  echo "$(date -u) shipped $task rc=$?"
done
