"""Faults (issue 10): a ParallelEnv worker dying mid-rollout is a clear error, never a hang; a benchmark job killed
mid-sweep resumes without recomputing or losing finished results; NaN observations inside a real rollout are flagged.
"""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_ood import OODTransform
from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.protocol import run_benchmark
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.envs import make_env
from torchrl_ood.transforms import SensorNoise

_WORKER_DEATH = textwrap.dedent("""
    import os, signal, sys, threading, time
    from functools import partial
    import torch
    from torchrl.envs import InitTracker, ParallelEnv, TransformedEnv
    from torchrl_ood import FallbackPolicy, NeutralAction, PEDM, OODTransform
    from torchrl_ood.envs import make_env

    if __name__ == "__main__":
        torch.set_num_threads(1)
        data = make_env("cartpole", seed=0).rollout(60, break_when_any_done=False)
        detector = PEDM.fit(data.unsqueeze(0).expand(2, -1).clone(), hidden=(8,), max_epochs=1, particles=4,
                            progress=False).calibrate(data)
        env = TransformedEnv(ParallelEnv(2, partial(make_env, "cartpole", "force", seed=1), num_threads=1),
                             OODTransform(detector))
        env.append_transform(InitTracker())
        spec = env.action_spec[0]
        policy = FallbackPolicy(NeutralAction(spec), NeutralAction(spec), mode="latch", env=env)
        try:
            env.reset()  # starts the workers
            victim = env.base_env._workers[1].pid
            threading.Timer(float(sys.argv[1]), os.kill, (victim, signal.SIGKILL)).start()
            started = time.monotonic()
            try:
                env.rollout(100_000, policy, break_when_any_done=False)
                print("NO ERROR")
            except Exception as e:
                print(f"ERROR after {time.monotonic() - started:.1f} s: {type(e).__name__}: {e}", flush=True)
        finally:  # an unclosed ParallelEnv makes the interpreter's exit wait for its workers
            closing = time.monotonic()
            try:
                env.close()
                print(f"CLOSED in {time.monotonic() - closing:.1f} s", flush=True)
            except Exception as e:
                print(f"CLOSED in {time.monotonic() - closing:.1f} s, raising {type(e).__name__}: {e}", flush=True)
""")


@pytest.mark.slow
def test_parallel_env_worker_killed_mid_rollout_is_a_clear_error(tmp_path):
    """SIGKILL one of two workers while a monitored, fallback-guarded rollout runs: the rollout raises within
    seconds naming the dead worker, and close() returns; the subprocess timeout bounds a hang."""
    script = tmp_path / "worker_death.py"
    script.write_text(_WORKER_DEATH)
    out = subprocess.run([sys.executable, str(script), "1.0"], capture_output=True, text=True, timeout=240,
                         cwd=Path(__file__).parent)
    lines = [line for line in out.stdout.splitlines() if line.startswith(("ERROR", "NO ERROR", "CLOSED"))]
    assert lines and lines[0].startswith("ERROR"), out.stdout + out.stderr[-2000:]
    assert "worker 1 dead" in lines[0]
    assert float(lines[0].split()[2]) < 30
    assert lines[1].startswith("CLOSED") and float(lines[1].split()[2]) < 30
    print("\n".join(lines))  # the figures quoted in docs/hardening.md (pytest -s)


def test_nan_observations_inside_a_real_rollout_are_flagged(fitted_pedm):
    """A sensor that returns NaN (a huge-noise sensor fault clipped to NaN here) is flagged at exactly those steps."""

    class NaNSensor(SensorNoise):
        def _corrupt(self, obs, active):
            return torch.full_like(obs, float("nan"))

    base = make_env("cartpole", seed=3)
    faulty = TransformedEnv(base, NaNSensor(dims=[1], seed=0, schedule=_schedule(3)), auto_unwrap=False)
    env = TransformedEnv(faulty, OODTransform(fitted_pedm, threshold=1e30), auto_unwrap=False)
    td = env.rollout(30, break_when_any_done=False)
    nan_next = torch.isnan(td["next", "observation"]).any(-1)
    nan_root = torch.isnan(td["observation"]).any(-1)
    flags = td["next", "ood_flag"].squeeze(-1)
    assert nan_next.any()
    assert torch.equal(flags, nan_next | nan_root)
    assert torch.isposinf(td["next", "ood_score"].squeeze(-1)[flags]).all()


def _schedule(step):
    from torchrl_ood.transforms import InjectionSchedule

    return InjectionSchedule(step=step)


# ------------------------------------------------------------------------------------------------------ benchmark resume
_TINY = dict(tasks=["cartpole"], scenarios=["force", "sensor_noise"], severities=["severe"], episodes=2,
             nominal_episodes=3, policy="random", detectors=["PEDM", "PEDM-mean", "GAUSSIAN", "KNN"],
             pedm={"hidden": [16], "max_epochs": 2, "particles": 8})
_CELLS = 3 * 4  # (nominal + 2 scenarios) x 4 detectors


def _snapshot(root: Path) -> dict[str, tuple[int, bytes]]:
    """Every stored result of a run: path -> (mtime_ns, bytes) of the episodes, models, cells and artifacts
    (temporary files excluded; tables and plots are rebuilt from the cells by every run)."""
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.read_bytes())
            for part in ("episodes", "models", "cells", "artifacts") for p in (root / part).rglob("*")
            if p.is_file() and not p.name.endswith(".tmp")}


def _metrics(root: Path) -> list[dict]:
    return [{k: v for k, v in cell.items() if not k.endswith("_s")} for cell in RunStore(root).cells()]


def test_interrupted_sweep_resumes_without_recomputing(tmp_path, monkeypatch):
    """In-process: the run dies (KeyboardInterrupt) after its 5th cell; the rerun writes only the missing cells,
    leaves the finished ones byte-identical, and ends with the metrics of an uninterrupted run."""
    import torchrl_ood.benchmark.jobs as jobs

    config = BenchmarkConfig(**_TINY)
    real_write = RunStore.write_cell
    written = []

    def dying_write(self, *args):
        if len(written) == 5:
            raise KeyboardInterrupt("killed mid-sweep")
        real_write(self, *args)
        written.append(args[:3])

    monkeypatch.setattr(jobs.RunStore, "write_cell", dying_write)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(config, tmp_path / "run", progress=False)
    monkeypatch.setattr(jobs.RunStore, "write_cell", real_write)
    before = _snapshot(tmp_path / "run")
    assert len(RunStore(tmp_path / "run").cells()) == 5
    summary = run_benchmark(config, tmp_path / "run", progress=False)
    assert summary["cells_computed"] == _CELLS - 5
    after = _snapshot(tmp_path / "run")
    assert {k: v for k, v in after.items() if k in before} == before  # nothing finished was rewritten
    run_benchmark(config, tmp_path / "reference", progress=False)
    assert _metrics(tmp_path / "run") == _metrics(tmp_path / "reference")


def _start(out: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "torchrl_ood.cli", "benchmark", "--out", str(out), "--no-progress",
            "--tasks", *_TINY["tasks"], "--scenarios", *_TINY["scenarios"], "--severities", *_TINY["severities"],
            "--detectors", *_TINY["detectors"], "--episodes", "2", "--nominal-episodes", "3", "--policy", "random",
            "--pedm-hidden", "16", "--pedm-max-epochs", "2", "--pedm-particles", "8"]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _kill_when(proc: subprocess.Popen, ready, timeout: float = 300) -> bool:
    """SIGKILL ``proc`` as soon as ``ready()``; False if it finished first."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        if ready():
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(30)
            return True
        time.sleep(0.02)
    if proc.poll() is None:
        proc.kill()
        raise AssertionError("benchmark subprocess hung")
    return False


@pytest.mark.slow
def test_sigkilled_benchmark_cli_resumes_without_recomputing(tmp_path):
    """``torchrl-ood benchmark`` SIGKILLed twice (while collecting episodes, then while writing cells); each rerun
    keeps every finished file byte-identical, and the last one completes the sweep with only the missing cells."""
    out = tmp_path / "run"
    store = RunStore(out)
    assert _kill_when(_start(out), lambda: any((out / "episodes").rglob("*.safetensors")))
    first = _snapshot(out)
    assert not store.cells()
    # finished cells only: rglob would also match a cell being written (.NAME.<random>.tmp/NAME), a race seen
    # under load (killed while writing the first cell: 0 finished)
    assert _kill_when(_start(out), lambda: len(list((out / "cells").glob("*/*/*.json"))) >= 1)
    second = _snapshot(out)
    done = len(store.cells())
    assert 1 <= done < _CELLS, f"{done} cells at the kill: not mid-sweep"
    assert {k: v for k, v in second.items() if k in first} == first
    proc = _start(out)
    log = proc.communicate(timeout=600)[0]
    assert proc.returncode == 0, log[-3000:]
    assert f"{_CELLS - done} cells computed" in log
    final = _snapshot(out)
    assert {k: v for k, v in final.items() if k in second} == second
    assert len(store.cells()) == _CELLS
    timing = [json.loads(line) for line in (out / "timing.jsonl").read_text().splitlines()]
    assert [t["cells_computed"] for t in timing] == [_CELLS - done]  # only the completed run logs its timing


def test_regression_run_store_files_are_not_private(tmp_path):
    """Found here: the run store's mkstemp files kept their 0o600 through os.replace, so a shared benchmark
    directory's cells, episodes and models were unreadable for other users."""
    store = RunStore(tmp_path)
    store.write_cell("cartpole", "PEDM", "force-severe", {"auroc": 0.5})
    umask = os.umask(0o022)
    os.umask(umask)
    path = tmp_path / "cells" / "cartpole" / "PEDM" / "force-severe.json"
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in path.parent.iterdir()] == ["force-severe.json"]  # no temporary file left


def test_nan_sensor_hands_control_to_the_fallback_at_the_next_step(fitted_pedm):
    """End to end: a NaN observation at step t is flagged at t, and the fallback acts from t+1 (latch mode)."""
    from torchrl.envs import InitTracker

    from torchrl_ood import FallbackPolicy, NeutralAction
    from tensordict.nn import TensorDictModule

    class NaNSensor(SensorNoise):
        def _corrupt(self, obs, active):
            return torch.full_like(obs, float("nan"))

    faulty = TransformedEnv(make_env("cartpole", seed=4), NaNSensor(dims=[0], seed=0, schedule=_schedule(3)),
                            auto_unwrap=False)
    env = TransformedEnv(faulty, OODTransform(fitted_pedm, threshold=1e30), auto_unwrap=False)
    env.append_transform(InitTracker())
    primary = TensorDictModule(lambda o: torch.full_like(o[..., :1], 0.01), in_keys=["observation"],
                               out_keys=["action"])
    policy = FallbackPolicy(primary, NeutralAction(env.action_spec), mode="latch", env=env)
    td = env.rollout(8, policy)  # one episode: an episode restart would (correctly) release the latch
    flags = td["next", "ood_flag"].squeeze(-1)
    assert len(td) > int(flags.nonzero()[0]) + 2, "the episode ended too early to see the hand-over"
    active = td["fallback_active"].squeeze(-1)
    first = int(flags.nonzero()[0])
    assert not active[: first + 1].any() and active[first + 1 :].all()
    assert td["action"][first + 1 :].eq(0).all() and td["action"][: first + 1].eq(0.01).all()
