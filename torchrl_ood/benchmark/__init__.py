"""The evaluation protocol of the paper (§6) as a resumable, parallel benchmark (``torchrl-ood benchmark``).

Example:
    >>> from torchrl_ood.benchmark import BenchmarkConfig, run_benchmark
    >>> BenchmarkConfig().nominal_episodes
    20
"""
from torchrl_ood.benchmark.config import BenchmarkConfig, ScenarioCell
from torchrl_ood.benchmark.protocol import run_benchmark, write_reports
from torchrl_ood.benchmark.registry import register_detector, registered_detectors

__all__ = ["BenchmarkConfig", "ScenarioCell", "run_benchmark", "write_reports", "register_detector",
           "registered_detectors"]
