"""The traps a new user met in the first hour (issue 18), each reproduced as the user met it.

Own policy (a module with parameters), own env (a raw gymnasium ``GymEnv``, a batched env), the documented
``fit`` spelling and its typos. Each test names, in its docstring, the mutation of the fix that makes it fail.
"""
import inspect
import json
import math

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_ood import PEDM, KNNDetector, OODDetector, OODEvalHook, protect
from torchrl_ood.cli import main
from torchrl_ood.envs import make_env
from torchrl_ood.trainers import load_policy, shipped_tasks


@pytest.fixture(scope="module")
def linear_policy():
    torch.manual_seed(0)
    return TensorDictModule(nn.Linear(4, 1), in_keys=["observation"], out_keys=["action"])


@pytest.fixture(scope="module")
def policy_rollouts(linear_policy):
    """Three cartpole episodes collected by a policy with parameters, outside ``torch.no_grad()``."""
    env = make_env("cartpole", seed=0)
    return torch.stack([env.rollout(40, linear_policy, break_when_any_done=False) for _ in range(3)])


def test_fit_on_data_from_a_policy_with_parameters(policy_rollouts):
    """Actions that carry ``requires_grad`` (a trained policy, no ``torch.no_grad()``) fit like any data.

    Mutation caught: dropping the ``.detach()`` in ``read_transitions`` -> "Trying to backward through the graph
    a second time" on PEDM's second batch (and a graph kept alive by every detector)."""
    assert policy_rollouts["action"].requires_grad  # the user's situation
    detector = PEDM.fit(policy_rollouts, hidden=(8,), max_epochs=2, batch_size=16, progress=False)
    assert detector.calibrate(policy_rollouts).score(policy_rollouts).isfinite().all()
    assert not KNNDetector.fit(policy_rollouts).score(policy_rollouts).requires_grad


def test_fit_signature_shows_the_constructor_options_and_typos_name_the_class():
    """``help(PEDM.fit)`` shows ``hidden``/``max_epochs``; ``hiden=`` is reported against ``PEDM.fit`` with the fix.

    Mutation caught: removing the ``__signature__`` of the class form (the signature falls back to
    ``(self, transitions, validation=None)``) or the option check (the error names ``OODDetector.fit()``)."""
    params = inspect.signature(PEDM.fit).parameters
    assert list(params)[:2] == ["transitions", "validation"]
    assert params["hidden"].default == (200, 200, 200, 200) and params["max_epochs"].kind is inspect.Parameter.KEYWORD_ONLY
    assert "PEDM(**options)" in PEDM.fit.__doc__
    with pytest.raises(TypeError, match=r"PEDM\.fit\(\) got an unexpected keyword argument 'hiden'; did you mean "
                                        r"'hidden'\?"):
        PEDM.fit(None, hiden=(8,))
    with pytest.raises(TypeError, match=r"'hidden' \(valid: validation\); constructor options go to PEDM\(\.\.\.\)"):
        PEDM().fit(None, hidden=(8,))
    assert list(inspect.signature(PEDM().fit).parameters) == ["transitions", "validation"]
    assert "(see thresholds.py)" not in PEDM.calibrate.__doc__ and '"quantile"' in PEDM.calibrate.__doc__


@pytest.mark.skipif("cartpole" not in shipped_tasks(), reason="no shipped cartpole policy")
def test_shipped_policy_acts_on_a_raw_float64_gym_env():
    """A shipped policy on ``GymEnv("InvertedPendulum-v5")`` (float64 observations, no ``make_env``) acts.

    Mutation caught: removing the cast of the observation in ``BoundedTanhActor.forward`` -> "mat1 and mat2 must
    have the same dtype"."""
    env = GymEnv("InvertedPendulum-v5")
    assert env.observation_spec["observation"].dtype == torch.float64
    env.set_seed(0)
    td = env.rollout(20, load_policy("cartpole", env=env))
    assert td["action"].dtype == env.action_spec.dtype and td.shape == (20,)


def test_protect_with_damping_on_a_batched_env(linear_policy, policy_rollouts):
    """``protect(SerialEnv, ..., fallback="damping")`` says what to pass, and ``fallback_kwargs`` passes it.

    Mutation caught: dropping the batched-env check (the error talks about physics perturbations and
    ``BodyMassFactor``) or not forwarding ``fallback_kwargs`` to ``make_fallback`` (the same error again)."""
    data = policy_rollouts.detach()
    detector = PEDM.fit(data, hidden=(8,), max_epochs=2, progress=False).calibrate(data, rule="mean")
    batched = lambda: SerialEnv(2, lambda: make_env("cartpole"))  # noqa: E731
    with pytest.raises(TypeError, match=r"batch size \[2\].*velocity_index=\[\.\.\.\].*fallback_kwargs") as err:
        protect(batched(), detector, linear_policy, fallback="damping")
    assert "BodyMassFactor" not in str(err.value)
    env, guarded = protect(batched(), detector, linear_policy, fallback="damping",
                           fallback_kwargs={"velocity_index": [2], "gain": 0.5})
    assert guarded.fallback.gain == 0.5
    env.set_seed(0)
    with torch.no_grad():
        td = env.rollout(30, guarded, break_when_any_done=False)
    assert td["fallback_active"].shape == (2, 30, 1) and td["fallback_active"].any()
    with pytest.raises(TypeError, match="fallback_kwargs configure a stock fallback"):
        protect(make_env("cartpole"), detector, linear_policy, fallback=linear_policy, fallback_kwargs={"gain": 1})


class _FlagStep(OODDetector):
    """Flags exactly transition ``t`` of every episode (a single false alarm); scores the step index otherwise."""

    def __init__(self, t=2):
        super().__init__()
        self.t = t
        self.observation_dim_, self.action_dim_, self.threshold_ = 4, 1, 0.5

    def init_state(self, batch_shape):
        return torch.zeros(batch_shape, dtype=torch.long)

    def reset_state(self, state, mask):
        return torch.where(mask, 0, state)

    def _score_step(self, data, state):
        step = state.reshape(-1)
        return (step == self.t).float(), state + 1

    def _score(self, data):
        return torch.zeros(len(data))


def _constant(value):
    return TensorDictModule(lambda o: torch.full((*o.shape[:-1], 1), value), in_keys=["observation"],
                            out_keys=["action"])


def test_eval_hook_early_in_training_logs_no_nan(policy_rollouts):
    """A young policy (5-6 step cartpole episodes, onsets drawn in [2, 200) before) gets defined metrics.

    Mutation caught: drawing the onsets in [2, horizon) again -> every episode ends before its onset, ``auroc`` /
    ``flag_rate`` are NaN and ``ood/auroc_mean`` is missing."""
    data = policy_rollouts.detach()
    detector = PEDM.fit(data, hidden=(8,), max_epochs=2, progress=False).calibrate(data)
    hook = OODEvalHook("cartpole", detector, every_n_frames=1, scenarios=["action_offset", "force"], episodes=2)
    values = hook.evaluate(_constant(0.5))
    assert values["ood/nominal/return"] < 10  # episodes of a few steps
    assert all(math.isfinite(v) for v in values.values()), values
    assert {"ood/action_offset/auroc", "ood/force/flag_rate", "ood/auroc_mean"} <= set(values)


def test_eval_hook_warns_and_skips_a_scenario_without_perturbed_steps(policy_rollouts):
    """A fixed onset after every episode's end: a ``RuntimeWarning``, and no NaN logged.

    Mutation caught: logging ``summarize``'s NaN auroc / flag_rate again, or dropping the warnings."""
    data = policy_rollouts.detach()
    detector = PEDM.fit(data, hidden=(8,), max_epochs=2, progress=False).calibrate(data)
    hook = OODEvalHook("cartpole", detector, every_n_frames=1, scenarios=["force"], episodes=1, injection=150)
    with pytest.warns(RuntimeWarning, match="'force' episodes ended before the onset") as record:
        values = hook.evaluate(_constant(0.5))
    assert any("auroc_mean is not logged" in str(w.message) for w in record)
    assert "ood/force/auroc" not in values and "ood/auroc_mean" not in values
    assert all(math.isfinite(v) for v in values.values())


def test_shadow_latch_does_not_turn_one_false_alarm_into_a_take_over():
    """One flagged step at t=2 of a nominal 200-step episode: the hook's default latch (n=3) never takes over;
    the plain latch (n=1) takes over 197 of 200 steps, as documented.

    Mutation caught: ``FallbackPolicy``'s latch ignoring ``n`` (the pre-issue-18 latch), or the hook's default
    back to ``n=1``: the nominal fallback rate jumps to ~0.99."""
    balance = TensorDictModule(lambda o: (o * torch.tensor([1.0, 10.0, 1.0, 1.0])).sum(-1, keepdim=True).clamp(-3, 3),
                               in_keys=["observation"], out_keys=["action"])
    values = OODEvalHook("cartpole", _FlagStep(2), every_n_frames=1, scenarios=[], episodes=1).evaluate(balance)
    assert values["ood/nominal/false_alarm_rate"] == pytest.approx(1 / 200)
    assert values["ood/nominal/fallback_rate"] == 0.0
    plain = OODEvalHook("cartpole", _FlagStep(2), every_n_frames=1, scenarios=[], episodes=1, n=1).evaluate(balance)
    assert plain["ood/nominal/fallback_rate"] == pytest.approx(197 / 200)


def test_td3_trainer_passes_the_ood_eval_options_and_a_young_policy_gets_defined_metrics(tmp_path):
    """``train-policy --ood-eval-every ... --ood-eval-hidden 8 --ood-eval-scenarios force --ood-eval-episodes 1``.

    Mutation caught: the trainer building the hook without these options (the task's 3x500 PEDM, nine scenarios:
    the run takes minutes, the logged scenarios differ) or onsets drawn in [2, 200) (NaN ``auroc``)."""
    out = tmp_path / "run"
    argv = ["train-policy", "--task", "cartpole", "--frames", "100", "--hidden", "8", "--logger", "csv",
            "--no-progress", "--out", str(out), "--ood-eval-every", "100", "--ood-eval-hidden", "8",
            "--ood-eval-scenarios", "force", "--ood-eval-episodes", "1"]
    assert main(argv) == 0
    config = json.loads((out / "config.json").read_text())
    assert (config["ood_eval_hidden"], config["ood_eval_scenarios"], config["ood_eval_episodes"]) == ([8], ["force"], 1)
    scalars = next((out / "logs").rglob("scalars"))
    logged = {str(p.relative_to(scalars).with_suffix("")): p.read_text() for p in (scalars / "ood").rglob("*.csv")}
    assert {"ood/force/auroc", "ood/force/flag_rate", "ood/auroc_mean", "ood/nominal/fallback_rate"} <= set(logged)
    assert not any(k.startswith("ood/") and k.split("/")[1] not in ("nominal", "force", "auroc_mean") for k in logged)
    values = [float(line.split(",")[-1]) for text in logged.values() for line in text.splitlines() if line.strip()]
    assert values and all(math.isfinite(v) for v in values), logged


def test_an_onset_after_the_episode_end_warns_instead_of_labelling_nothing_silently():
    """Trap 4a. Mutation caught: dropping the end-of-episode check in ScheduledPerturbation._reset (an onset at step
    500 of a 20-step episode then labels nothing, and every detection metric becomes NaN without a word). A reset
    of an episode that did not end (``check_env_specs``' 3-step rollout) does not warn: that warning misled a
    user of the dm-control page. Mutation caught: warning on any reset (dropping the ``_done`` condition)."""
    import warnings as _w

    from torchrl.envs import StepCounter

    from torchrl_ood import ActionFactor, InjectionSchedule
    from torchrl_ood.envs import make_env as _make

    def short(env):  # 20-step episodes: the time limit ends them (done) long before step 500
        return TransformedEnv(env, StepCounter(max_steps=20))

    env = TransformedEnv(short(_make("halfcheetah", seed=0)), ActionFactor(0.5, schedule=InjectionSchedule(step=500)))
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        env.rollout(20)
        env.reset()
    assert any("before its onset step 500" in str(w.message) for w in caught)
    env = TransformedEnv(_make("halfcheetah", seed=0), ActionFactor(0.5, schedule=InjectionSchedule(step=500)))
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        check_env_specs(env)
        env.rollout(3)
        env.reset()
    assert not any("before its onset" in str(w.message) for w in caught)


def test_a_perturbation_in_the_same_compose_as_the_monitor_warns():
    """Trap 4b. Mutation caught: OODTransform.set_container not looking at its Compose (the detector then silently
    judges the perturbed action)."""
    import warnings as _w

    from torchrl.envs import Compose as _Compose

    from torchrl_ood import ActionFactor, OODTransform, PEDM
    from torchrl_ood.envs import make_env as _make

    base = _make("cartpole", seed=0)
    data = base.rollout(40, break_when_any_done=False)
    detector = PEDM.fit(data, hidden=[8], max_epochs=1, members=1).calibrate(data, rule="max")
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        TransformedEnv(base, _Compose(ActionFactor(0.5), OODTransform(detector)), auto_unwrap=False)
    assert any("shares a Compose with a perturbation" in str(w.message) for w in caught)
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        TransformedEnv(TransformedEnv(base, ActionFactor(0.5)), OODTransform(detector), auto_unwrap=False)
    assert not any("shares a Compose" in str(w.message) for w in caught)
