"""Seeding of the perturbations: an unseeded one leaves the user's torch random stream where it was."""
import pytest
import torch

from torchrl_ood.envs import make_env
from torchrl_ood.trainers import load_policy
from torchrl_ood.transforms import ActionNoise, InjectionSchedule, SensorNoise
from torchrl_ood.transforms.perturbations.ar_noise import ARObservationNoise

UNSEEDED = {
    "InjectionSchedule": lambda: InjectionSchedule(horizon=100),
    "ActionNoise": lambda: ActionNoise(0.1),
    "SensorNoise": lambda: SensorNoise(0.0, 1.0),
    "ARObservationNoise": lambda: ARObservationNoise((0.95,), scale=0.1),
}


@pytest.mark.parametrize("name", list(UNSEEDED))
def test_seed_none_does_not_draw_from_torch_global_generator(name):
    """Mutation caught (checked): ``seed=None`` resolved with ``torch.randint`` (the global generator) instead of
    ``resolve_seed``'s OS entropy: the user's next draw then differs from the one without the perturbation."""
    torch.manual_seed(0)
    expected = torch.rand(4)
    torch.manual_seed(0)
    first, second = UNSEEDED[name](), UNSEEDED[name]()
    assert torch.equal(torch.rand(4), expected)
    seeds = [s.seed if isinstance(s, InjectionSchedule) else s.generator.initial_seed() for s in (first, second)]
    assert seeds[0] != seeds[1]  # still a fresh seed each time


@pytest.mark.parametrize("scenario", ["action_noise", "sensor_noise", "sensor_shutdown"])
def test_set_seed_replays_a_perturbed_env(scenario):
    """Two rollouts after the same ``env.set_seed`` are equal, and they do perturb steps.

    The shipped cartpole policy keeps episodes long enough (up to 200 steps) to reach the suite's onsets, drawn in
    [2, 200): a random policy's episodes end after about 6 steps, before every onset, and would perturb nothing.
    Mutation caught (checked): ``ReseedingEnv.set_seed`` not reseeding the perturbations (TorchRL's own
    ``set_seed`` only seeds the base env: noise generators and onset draws then carry on and the second rollout
    differs)."""
    policy = load_policy("cartpole")
    env, nominal = make_env("cartpole", scenario, "severe", seed=0), make_env("cartpole", seed=0)
    runs = []
    with torch.no_grad():
        for e in (env, env, nominal):
            e.set_seed(7)
            torch.manual_seed(0)
            td = e.rollout(400, policy, break_when_any_done=False)
            runs.append((td["next", "observation"], td["next", "ood_label"] if e is env else None))
    (obs_a, label_a), (obs_b, label_b), (obs_nominal, _) = runs
    assert int(label_a.sum()) >= 5, "the rollout never reached an onset: nothing was perturbed"
    assert not torch.equal(obs_a, obs_nominal)  # the perturbation acted
    assert torch.equal(label_a, label_b) and torch.equal(obs_a, obs_b)


def test_hand_built_env_replays_only_after_reseeding_its_perturbations_as_the_docs_say():
    """``set_seed`` on a hand-built ``TransformedEnv(base, ActionNoise(seed=0))`` does not replay (TorchRL seeds only
    the base env, and gives transforms no seeding hook); ``reseed`` on the perturbation does. Catches: the
    perturbations page promising that any seeded run replays exactly, without that condition."""
    from pathlib import Path

    from torchrl.envs import TransformedEnv

    noise = ActionNoise(1.0, seed=0)
    env = TransformedEnv(make_env("cartpole"), noise, auto_unwrap=False)

    def run(reseed: bool):
        env.set_seed(7)
        if reseed:
            noise.reseed(7)
        torch.manual_seed(0)
        return env.rollout(20, break_when_any_done=False)["next", "observation"]

    assert not torch.equal(run(False), run(False))
    assert torch.equal(run(True), run(True))
    page = " ".join((Path(__file__).parents[1] / "docs" / "perturbations.md").read_text().split())
    sentence = next(s for s in page.split(". ") if "replays exactly" in s)
    assert "make_env" in sentence and "reseed(s)" in sentence, sentence
