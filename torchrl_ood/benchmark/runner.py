"""Run independent benchmark jobs in-process, in a local process pool, or on a Ray cluster.

Each job is ``func(*args)`` for a module-level ``func`` and picklable ``args``; jobs write their results to the run
directory themselves, so the three paths produce the same files. Pool workers and Ray tasks pin torch to one
thread (the results of a seeded fit depend on the thread count, and the machine is shared).

Example:
    >>> from torchrl_ood.benchmark.runner import run_jobs
    >>> run_jobs(pow, [(2, 3), (3, 2)], workers=1, progress=False)
    [8, 9]
"""
from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Sequence

import torch
from tqdm.auto import tqdm


def init_worker(threads: int = 1) -> None:
    """Pin torch's intra-op threads in a worker process."""
    torch.set_num_threads(threads)


def _pinned_call(func: Callable, args: tuple):
    init_worker(1)
    return func(*args)


def run_jobs(func: Callable, jobs: Sequence[tuple], workers: int = 1, ray_address: str | None = None,
             desc: str = "jobs", progress: bool = True) -> list:
    """``[func(*args) for args in jobs]``, in-process (``workers <= 1``), in a ``workers``-process pool, or on Ray.

    Args:
        ray_address: a Ray cluster address (``"auto"``, ``"ray://host:10001"``) or ``"local"`` to start a local Ray
            instance; needs the optional ``ray`` extra. Takes precedence over ``workers``.
    """
    if not jobs:
        return []
    if ray_address is not None:
        return _run_ray(func, jobs, ray_address, desc, progress)
    bar = tqdm(total=len(jobs), desc=desc, disable=not progress)
    if workers <= 1:
        results = []
        for args in jobs:
            results.append(func(*args))
            bar.update()
        bar.close()
        return results
    results = [None] * len(jobs)
    # fork (where available) spares each worker the imports; torch is pinned to one thread before any job runs
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=init_worker) as pool:
        futures = {pool.submit(func, *args): i for i, args in enumerate(jobs)}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            bar.update()
    bar.close()
    return results


def _run_ray(func: Callable, jobs: Sequence[tuple], address: str, desc: str, progress: bool) -> list:
    try:
        import ray  # optional extra torchrl-ood[ray]: imported only for --ray-address
    except ImportError:
        raise RuntimeError("--ray-address needs Ray: pip install 'torchrl-ood[ray]'") from None
    if not ray.is_initialized():
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(_pinned_call)
    refs = [remote.remote(func, args) for args in jobs]
    index = {ref: i for i, ref in enumerate(refs)}
    results, pending = [None] * len(refs), list(refs)
    with tqdm(total=len(refs), desc=desc, disable=not progress) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            results[index[done[0]]] = ray.get(done[0])
            bar.update()
    return results
