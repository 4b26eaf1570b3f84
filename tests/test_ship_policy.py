"""Shipping a fine-tuned robust run: its card records the init policy, the randomised returns and the primary's."""
from __future__ import annotations

import json
import shutil

from torchrl_ood.apps.ship_policy import ship, write_docs
from torchrl_ood.envs import make_env
from torchrl_ood.trainers import TD3Config
from torchrl_ood.trainers.evaluation import export_actor
from torchrl_ood.trainers.loader import POLICY_DIR, policy_sha256
from torchrl_ood.trainers.networks import build_actor
from torchrl_ood.trainers.td3 import train


def test_ship_fine_tuned_robust_variant(tmp_path):
    spec = make_env("cartpole").action_spec.space
    policies = tmp_path / "policies"
    policies.mkdir()
    primary = policies / "cartpole.safetensors"
    export_actor(primary, build_actor(4, 1, (8,), spec.low, spec.high).state_dict(),
                 TD3Config(task="cartpole", hidden_sizes=(8,)), 4, 1)
    init = tmp_path / "init.safetensors"
    shutil.copy(primary, init)
    cfg = TD3Config.for_task("cartpole", total_frames=100, init_random_frames=0, frames_per_batch=50, batch_size=16,
                             hidden_sizes=(8,), eval_episodes=1, progress=False, logger="none",
                             randomise=("force",), init_actor=str(init), critic_warmup_updates=20,
                             out_dir=str(tmp_path / "run"))
    train(cfg)
    card = ship("cartpole", tmp_path / "run", policy_dir=policies, variant="robust")
    assert card["fine_tuned_from"] == {"policy": str(init), "critic_warmup_updates": 20,
                                       "sha256": policy_sha256(path=init)}
    robust = card["randomised_eval"]
    assert robust["scenarios"] == ["force"] and robust["primary_sha256"] == policy_sha256(path=primary)
    assert {"return_mean", "primary_return_mean"} <= set(robust) and "load_average" in card["provenance"]
    write_docs(policies, tmp_path / "policies.md")
    page = (tmp_path / "policies.md").read_text()
    assert f"Fine-tuned from `{init}`" in page and "the primary's under the same draws" in page
    assert " min (loaded) |" not in page  # only a card that says its run exceeded the cores is marked
    card_file = policies / "cartpole-robust.json"
    card_file.write_text(json.dumps({**json.loads(card_file.read_text()), "wall_time_loaded": True}))
    write_docs(policies, tmp_path / "policies.md")
    assert f"| {card['wall_time_min']} min (loaded) |" in (tmp_path / "policies.md").read_text()


def test_policies_page_says_a_fallback_was_hand_over_trained(tmp_path):
    """Catches: a hand-over-trained fallback's card shown as if trained under randomisation only (mutation seen to
    fail it: the hand-over bullet dropped), or the bullet on a card without hand-over training."""
    policies = tmp_path / "policies"
    policies.mkdir()
    card = json.loads((POLICY_DIR / "cartpole-robust.json").read_text())
    card["config"] |= {"handover_from": None, "handover_probability": 0.5}  # as TD3Config writes no hand-over
    (policies / "cartpole-robust.json").write_text(json.dumps(card))
    write_docs(policies, tmp_path / "policies.md")
    assert "Hand-over training" not in (tmp_path / "policies.md").read_text()
    card["config"] |= {"handover_from": "cartpole", "handover_probability": 0.75}
    (policies / "cartpole-robust.json").write_text(json.dumps(card))
    write_docs(policies, tmp_path / "policies.md")
    assert "Hand-over training: `cartpole` started 75% of the training episodes" in (tmp_path / "policies.md").read_text()
