"""``torchrl-ood bench-detector``: the command line of :mod:`torchrl_ood.benchmark.detector_speed`.

Example:
    $ torchrl-ood bench-detector --threads 1 --detector ResidualDetector --out docs/data/performance.json
"""
from __future__ import annotations


def _cli(args) -> int:
    from torchrl_ood.benchmark.detector_speed import run  # the benchmark sits above detectors/ (layers)

    run(args.threads, args.online_threads, args.reps, args.detector, args.out, args.note)
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("bench-detector", help="scoring, online-overhead and training speed benchmarks")
    p.add_argument("--threads", type=int, default=2, help="torch threads for scoring and training")
    p.add_argument("--online-threads", type=int, default=1, help="torch threads for the rollout comparison")
    p.add_argument("--reps", type=int, default=5, help="repetitions of each rollout (medians are reported)")
    p.add_argument("--detector", action="append", default=[], metavar="NAME",
                   help="also time OODTransform of this registered detector class (repeatable), fitted briefly")
    p.add_argument("--out", default=None, help="write the run's record as JSON here (docs: docs/data/performance.json)")
    p.add_argument("--note", default="", help="added to the record's machine description (e.g. what else ran)")
    p.set_defaults(func=_cli)
