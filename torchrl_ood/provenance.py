"""Where and with what a result was made: the machine, the library versions and the load, for every data file.

Float results of float32 networks and of a chaotic simulator are not bit-identical across CPUs, so each committed
record says which CPU (model, widest vector ISA, cores) and which versions produced it; the tests compare a
recollection with a record within tolerances measured between machines (``tests/test_benchmark_data.py``).

Example:
    >>> info = provenance()
    >>> sorted(info), sorted(info["machine"])
    (['load_average', 'machine', 'versions'], ['cores', 'cpu', 'isa', 'system'])
    >>> "torch" in info["versions"]
    True
"""
from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path

#: distributions whose versions change results: recorded in every data file (and pinned in .ci/constraints.txt)
RECORDED_DISTRIBUTIONS = ("torch", "numpy", "mujoco", "dm-control", "gymnasium", "torchrl", "tensordict",
                          "scikit-learn", "scipy")

# widest first: the first one the CPU reports names its vector ISA
_ISA_LEVELS = (("avx512f", "x86-64 AVX-512"), ("avx2", "x86-64 AVX2"), ("avx", "x86-64 AVX"), ("sse2", "x86-64 SSE2"))


def _cpuinfo() -> tuple[str, set[str]]:
    path = Path("/proc/cpuinfo")
    model, flags = platform.processor() or platform.machine(), set()
    if path.is_file():
        for line in path.read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() == "model name":
                model = value.strip()
            elif name.strip() == "flags":
                flags = set(value.split())
            if flags and model:
                break
    return model, flags


def machine() -> dict:
    """The CPU model, its widest vector ISA, the core count and the OS.

    Example:
        >>> machine()["cores"] == os.cpu_count()
        True
    """
    model, flags = _cpuinfo()
    isa = next((name for flag, name in _ISA_LEVELS if flag in flags), platform.machine())
    return {"cpu": model, "isa": isa, "cores": os.cpu_count(), "system": f"{platform.system()} {platform.machine()}"}


def versions() -> dict:
    """Python's version and those of :data:`RECORDED_DISTRIBUTIONS` that are installed (``None`` otherwise)."""
    found = {"python": platform.python_version()}
    for name in RECORDED_DISTRIBUTIONS:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def provenance() -> dict:
    """:func:`machine`, :func:`versions` and the 1-, 5- and 15-minute load averages now: a data file's record."""
    return {"machine": machine(), "versions": versions(), "load_average": [round(x, 2) for x in os.getloadavg()]}


class HostSteal:
    """Of the time this machine's CPUs wanted to run (not idle) while the ``with`` block ran, the share that its
    hypervisor gave to other guests ("steal" in ``/proc/stat``); a virtual machine's timings are inflated by about
    that share, thread CPU time included. ``share`` is None where ``/proc/stat`` has no steal column (not Linux).

    Example:
        >>> with HostSteal() as steal:
        ...     _ = sum(range(10_000))
        >>> steal.share is None or 0.0 <= steal.share <= 1.0
        True
    """

    def __init__(self, stat: str = "/proc/stat"):
        self._stat = Path(stat)
        self.share: float | None = None

    def _times(self) -> tuple[int, int] | None:
        """(steal, steal + busy) jiffies of all CPUs since boot."""
        try:
            fields = self._stat.read_text().splitlines()[0].split()
        except OSError:
            return None
        if fields[0] != "cpu" or len(fields) < 9:
            return None
        values = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
        return values[7], sum(values) - values[3] - values[4]

    def __enter__(self) -> HostSteal:
        self._start = self._times()
        return self

    def __exit__(self, *exc) -> None:
        end = self._times()
        if self._start is not None and end is not None and end[1] > self._start[1]:
            self.share = (end[0] - self._start[0]) / (end[1] - self._start[1])
