"""The traps a new user met in the first hour (issue 18), each reproduced as the user met it.

Own policy (a module with parameters), own env (a raw gymnasium ``GymEnv``, a batched env), the documented
``fit`` spelling and its typos. Each test names, in its docstring, the mutation of the fix that makes it fail.
"""
import inspect

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import GymEnv, SerialEnv

from torchrl_ood import PEDM, KNNDetector, protect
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
