"""Labels and per-sub-env schedules under SerialEnv / ParallelEnv with partial resets; seeded determinism."""
import functools

import torch
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

from torchrl_ood.envs import make_env
from torchrl_ood.transforms import ActionOffset, BodyMassFactor, InjectionSchedule, SensorNoise

torch.set_num_threads(1)

STEPS = 40


def expected_labels(done, onset_of):
    """Ground truth from the episode structure: transition k of episode e of sub-env b is OOD iff k >= onset_of(b, e).

    Returns the expected ("next", "ood_label") and root "ood_label" ([T, B] bool each).
    """
    T, B = done.shape
    nxt = torch.zeros(T, B, dtype=torch.bool)
    root = torch.zeros(T, B, dtype=torch.bool)
    for b in range(B):
        e = k = 0
        for t in range(T):
            onset = onset_of(b, e)
            root[t, b] = k > onset  # label of the previous transition of this episode (False right after reset)
            nxt[t, b] = k >= onset
            k += 1
            if done[t, b]:
                e, k = e + 1, 0
    return nxt, root


def run(env, seed=0):
    env.set_seed(seed)
    torch.manual_seed(seed)
    return env.rollout(STEPS, break_when_any_done=False)  # random actions: cartpole episodes end at different steps


def assert_partial_resets(done):
    ends = [tuple(done[:, b].nonzero()[:, 0].tolist()) for b in range(done.shape[1])]
    assert all(ends) and len(set(ends)) == len(ends), ends  # several episodes, reset at different steps


def check(out, onset_of):
    """``out``: a batched rollout, [B, T]."""
    done = out["next", "done"][..., 0].T
    assert_partial_resets(done)
    nxt, root = expected_labels(done, onset_of)
    assert torch.equal(out["next", "ood_label"][..., 0].T, nxt)
    assert torch.equal(out["ood_label"][..., 0].T, root)
    assert nxt.any() and not nxt.all()


def test_serial_outer_transform_partial_resets():
    schedule = InjectionSchedule(low=0, horizon=6, seed=1)
    env = TransformedEnv(SerialEnv(3, functools.partial(make_env, "cartpole")), ActionOffset(0.1, schedule=schedule))
    out = run(env)
    check(out, lambda b, e: schedule.onsets(torch.tensor([b]), torch.tensor([e])).item())
    assert torch.equal(out["ood_label"], run(TransformedEnv(SerialEnv(3, functools.partial(make_env, "cartpole")),
                                                            ActionOffset(0.1, schedule=schedule)))["ood_label"])


def _worker(i, transform):
    schedule = InjectionSchedule(low=0, horizon=6, seed=100 + i)
    kwargs = {"seed": i} if transform is SensorNoise else {}
    return TransformedEnv(make_env("cartpole"), transform(*((0.0, 1.0) if transform is SensorNoise else (1.5,)),
                                                          schedule=schedule, **kwargs), auto_unwrap=False)


def worker_onset(b, e):
    return InjectionSchedule(low=0, horizon=6, seed=100 + b).onsets(torch.tensor([0]), torch.tensor([e])).item()


def test_serial_inner_sensor_per_worker_schedules():
    env = SerialEnv(3, [functools.partial(_worker, i, SensorNoise) for i in range(3)])
    check(run(env), worker_onset)


def test_parallel_inner_physics_per_worker_schedules():
    """Physics perturbations live inside each worker's env factory; each worker has its own schedule."""
    env = ParallelEnv(2, [functools.partial(_worker, i, BodyMassFactor) for i in range(2)])
    try:
        out = run(env)
        check(out, worker_onset)
        assert worker_onset(0, 0) != worker_onset(1, 0) or worker_onset(0, 1) != worker_onset(1, 1)
    finally:
        env.close()
