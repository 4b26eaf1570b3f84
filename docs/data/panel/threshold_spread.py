"""How far one calibration split moves the monitor's threshold: ``fit_monitor`` refitted on one panel pair's
stored calibration episodes with several split seeds, printing each threshold and the per-statistic maxima (in the
statistics' reduced Gumbel units) of the three threshold episodes that reach highest.

usage: threshold_spread.py RUN_DIR ENV POLICY [SEED ...]   (RUN_DIR: a ``torchrl-ood panel --out`` run)

A threshold far above the others, set by one statistic of a few threshold episodes, says that the standardisation
half missed a rare nominal mode that the threshold half holds (the law of that statistic was fitted without it).
"""
import sys

import torch

from torchrl_ood import PEDM, fit_monitor
from torchrl_ood.data import episode_steps, read_transitions
from torchrl_ood.monitor import split_calibration

torch.set_num_threads(1)
root, env, policy = sys.argv[1:4]
seeds = [int(s) for s in sys.argv[4:]] or [0, 1, 2, 3]
calibration = torch.load(f"{root}/episodes/{env}/{policy}/nominal-cal.pt", weights_only=False)["data"]
pedm = PEDM.load(f"{root}/models/{env}/{policy}/pedm.pt")
for seed in seeds:
    monitor = fit_monitor(None, calibration, 0.05, base=pedm, seed=seed)
    transitions = read_transitions(split_calibration(calibration, 0.05, seed=seed)[1], monitor.keys)
    statistics = monitor._statistics(monitor._states(transitions))
    episode, _ = episode_steps(transitions.episode)
    maxima = torch.stack([statistics[episode == e].amax(0) for e in range(int(episode.max()) + 1)])
    print(f"{env}/{policy} split seed {seed}: threshold {monitor.threshold_:.2f}; highest threshold episodes "
          f"({', '.join(monitor.statistic_names)}):")
    for e in maxima.amax(1).argsort(descending=True)[:3]:
        print("   ", " ".join(f"{float(x):5.1f}" for x in maxima[e]))
