"""The pretrained policies shipped in ``yoeo_policies/pretrained``: every revision verifies, loads, acts inside its
action space, and says in its model card and results what it was trained and evaluated on."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from yoeo_policies import load_policy
from yoeo_policies.registry import Registry, shipped_registry_dir
from yoeo_policies.suite_report import PAPER_TABLE1, d4rl_name

SHIPPED = Registry(shipped_registry_dir(), read_only=True)
ENTRIES = SHIPPED.entries(latest_only=True)


def test_yoeo_and_its_baseline_are_shipped_for_each_dataset():
    names = {entry.id.name for entry in ENTRIES}
    yoeo = {n for n in names if n.endswith("-gen")}
    assert len(yoeo) >= 10
    assert {f"{n}-bc" for n in yoeo} <= names, "every YOEO policy ships with its BC baseline"


@pytest.mark.parametrize("entry", ENTRIES, ids=lambda e: str(e.id))
def test_each_revision_verifies_loads_and_acts_in_bounds(entry, monkeypatch, tmp_path):
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "empty"))
    assert SHIPPED.resolve(entry.id) == entry  # checksums of every file
    kind = "bc" if entry.policy_kind == "bc" else "actor"
    policy = load_policy(str(entry.id), kind=kind)
    assert policy.env_id == entry.task
    space = policy.observation_space
    space.seed(0)
    singles = [policy(space.sample()) for _ in range(3)]  # one observation at a time, Dict ones (kitchen) too
    assert all(policy.action_space.contains(a) for a in singles)
    if isinstance(space, gym.spaces.Box):
        actions = policy.act(np.stack([space.sample() for _ in range(3)]))
        assert actions.shape == (3, *policy.action_space.shape) and actions.dtype == policy.action_space.dtype
        assert all(policy.action_space.contains(a) for a in actions)


@pytest.mark.parametrize("entry", ENTRIES, ids=lambda e: str(e.id))
def test_each_card_records_training_evaluation_and_the_paper(entry):
    results = json.loads(entry.eval_results.read_text())
    assert len(results["episodes"]) == 100 and results["backend"] in ("warp", "gymnasium")
    assert results["task"] == entry.task and entry.score_mean is not None
    assert "/tmp/" not in entry.eval_results.read_text() and "/root" not in entry.model_card.read_text()
    card = entry.model_card.read_text()
    config = json.loads((entry.path / "config.json").read_text())
    if entry.policy_kind == "bc":
        assert f"steps {config['training']['steps']}" in card
    else:
        assert f"stage1_steps {config['training']['stage1_steps']}" in card
        assert f"stage2_steps {config['training']['stage2_steps']}" in card
    name = d4rl_name(entry.dataset)
    if name in PAPER_TABLE1:
        assert "Table 1" in card and name in card
    if entry.policy_kind == "nonparametric":
        assert f"yoeo datasets generate {entry.dataset}" in card
