"""The task suite: tasks, horizons and perturbation scenarios (installed as ``torchrl_ood.envs``)."""
from torchrl_ood.envs.make import make_env
from torchrl_ood.envs.observation import observation_vector
from torchrl_ood.envs.scenarios import SCENARIOS, ARNoiseScenario, Scenario, get_ar_scenario, get_scenario, list_scenarios
from torchrl_ood.envs.tasks import TASKS, Task, get_task

__all__ = ["TASKS", "Task", "get_task", "make_env", "SCENARIOS", "Scenario", "get_scenario", "list_scenarios",
           "observation_vector", "ARNoiseScenario", "get_ar_scenario"]
