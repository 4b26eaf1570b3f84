#!/usr/bin/env bash
# The DEXTER comparison behind docs/dexter.md and docs/data/dexter.json, resumable: bench-dexter caches episodes,
# fitted detectors, DEXTER's features and rows under $OUT, so rerunning skips what is stored.
#
#   ../shared/bin/cpujob dexter-grid -- bash docs/data/dexter-grid.sh
#
# 1. every task's light groups and the paper's severe scenarios ("clean"), then the medium and strong AR strengths;
# 2. the per-step costs measured again from the cache, apart from the grid (on a machine as quiet as you have:
#    the run prints the hypervisor's steal; rerun this step alone with STEP=recost);
# 3. tsfresh DEXTER (the original features) against catch22 on the first 5 episodes of Reacher ARNO-light;
# 4. the export, then `torchrl-ood docs-pages`.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/dexter}
T="torchrl-ood bench-dexter --out $OUT"
ALL="clean arno-light arns-light arno-medium arns-medium arno-strong arns-strong"
stamp() { echo "=== $1 $(date -u +%FT%TZ) load $(cut -d' ' -f1-3 /proc/loadavg)"; }
export OMP_NUM_THREADS=1
if [ "${STEP:-all}" = all ]; then
  for t in halfcheetah reacher cartpole; do stamp "$t light"; $T --tasks $t --groups clean arno-light arns-light; done
  for s in medium strong; do
    for t in cartpole reacher halfcheetah; do stamp "$t $s"; $T --tasks $t --groups arno-$s arns-$s; done
  done
fi
stamp recost; $T --recost --tasks cartpole reacher halfcheetah --groups $ALL
[ "${STEP:-all}" = all ] && { stamp tsfresh; $T --tasks reacher --groups arno-light --tsfresh 5; }
stamp export
$T --tasks --export docs/data/dexter.json --machine "${MACHINE:-2-core shared CPU, 1 torch thread}" --command "bash docs/data/dexter-grid.sh (bench-dexter defaults: \
--episodes 20 10 20 20 --episodes-halfcheetah 10 10 20 10 --features catch22 --pedm-epochs 30 --seed 0)"
stamp done
