"""Seeding of the perturbations: an unseeded one leaves the user's torch random stream where it was."""
import pytest
import torch

from torchrl_ood.transforms import ActionNoise, InjectionSchedule, SensorNoise
from torchrl_ood.transforms.ar_noise import ARObservationNoise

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
