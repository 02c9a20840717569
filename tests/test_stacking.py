"""Actor and BC policies stacked into one batched pass, and the packed warp evaluation that uses it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation import evaluate_many
from evaluation.policy import PolicyAdapter, stack_policies, zero_observation
from evaluation.tasks.kitchen import FrankaKitchen
from kitchen_support import tiny_policy
from yoeo_policies import BCConfig, YOEOConfig
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.bc import BCLearner
from yoeo_policies.data.adapters import IdentityAdapter
from yoeo_policies.data.episodes import from_arrays
from yoeo_policies.policies import ActorPolicy, BCPolicy, NonParametricPolicy
from yoeo_policies.stacking import StackedActorPolicies, stack_key

OBS, ACT = 11, 3
SPACES = {"env_id": "Hopper-v5", "observation_space": gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float64),
          "action_space": gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)}


def actor(seed: int, hidden: tuple[int, ...] = (32, 32), **spaces: object) -> ActorPolicy:
    torch.manual_seed(seed)
    config = YOEOConfig()
    config.actor.hidden = hidden
    return ActorPolicy(YOEOLearner(OBS, ACT, config), **{**SPACES, **spaces})


def bc(seed: int) -> BCPolicy:
    torch.manual_seed(seed)
    learner = BCLearner(OBS, ACT, BCConfig(hidden=(32, 32)))
    learner.set_observation_statistics(np.random.default_rng(seed).normal(3.0, 2.0, size=(50, OBS)))
    return BCPolicy(learner, **SPACES)


def test_stacked_actions_equal_each_policys_own() -> None:
    policies = [actor(0), bc(1), actor(2), bc(3)]
    obs = torch.randn(4 * 6, OBS) * 3.0
    expected = torch.cat([p.act(obs[6 * k: 6 * k + 6]) for k, p in enumerate(policies)])
    stacked = policies[0].stack(policies)
    torch.testing.assert_close(stacked.act(obs), expected, rtol=0, atol=1e-5)
    as_numpy = stacked.act(obs.numpy())
    assert isinstance(as_numpy, np.ndarray) and as_numpy.dtype == np.float32
    np.testing.assert_allclose(as_numpy, expected.numpy(), atol=1e-5)
    # the BC policies' standardisation is applied per block: without it, block 1 would differ
    assert not torch.allclose(policies[1].learner.actor(obs[6:12]), expected[6:12], atol=1e-3)


def test_stacked_policies_with_a_non_unit_action_box_rescale_per_block() -> None:
    box = gym.spaces.Box(np.array([-2.0, 0.0, -0.5], np.float32), np.array([2.0, 1.0, 0.5], np.float32))
    policies = [actor(0, action_space=box), actor(1, action_space=box)]
    obs = torch.randn(10, OBS)
    stacked = StackedActorPolicies(policies)
    expected = torch.cat([policies[0].act(obs[:5]), policies[1].act(obs[5:])])
    torch.testing.assert_close(stacked.act(obs), expected, rtol=0, atol=1e-5)
    assert float(stacked.act(obs)[:, 1].min()) >= 0.0


def test_dict_observation_policies_stack_through_their_adapter() -> None:
    policies = [tiny_policy(seed=0), tiny_policy(seed=1)]
    task = FrankaKitchen()
    obs = zero_observation(task, 6, PolicyAdapter(policies[0], "p").layout, torch.device("cpu"))
    obs["observation"] = torch.randn(6, obs["observation"].shape[1])
    halves = [{key: value[rows] if isinstance(value, torch.Tensor) else
               {k: v[rows] for k, v in value.items()} for key, value in obs.items()}
              for rows in (slice(0, 3), slice(3, 6))]
    expected = torch.cat([p.act(h) for p, h in zip(policies, halves)])
    torch.testing.assert_close(policies[0].stack(policies).act(obs), expected, rtol=0, atol=1e-5)


def test_what_does_not_stack() -> None:
    a, b = actor(0), actor(1)
    assert stack_key(a) == stack_key(b) == stack_key(bc(2))
    assert stack_key(actor(0, hidden=(32, 16))) != stack_key(a)
    assert stack_key(actor(0, adapter=IdentityAdapter(OBS))) == stack_key(a)  # (an identity adapter's recorded dim)
    other_box = gym.spaces.Box(-2.0, 2.0, (ACT,), np.float32)
    assert stack_key(actor(0, action_space=other_box)) != stack_key(a)
    with pytest.raises(ValueError, match="do not stack"):
        StackedActorPolicies([a, actor(0, hidden=(32, 16))])
    with pytest.raises(ValueError, match="at least one"):
        StackedActorPolicies([])
    with pytest.raises(ValueError, match=r"\(2 \* n, 11\)"):
        StackedActorPolicies([a, b]).act(torch.zeros(5, OBS))

    rng = np.random.default_rng(0)
    truncated = np.zeros(20, bool)
    truncated[-1] = True
    dataset = from_arrays([rng.normal(size=(21, OBS))], [rng.uniform(-1, 1, size=(20, ACT))], [rng.normal(size=20)],
                          [np.zeros(20, bool)], [truncated], dataset_id="toy", env_id="Hopper-v5")
    learner = YOEOLearner(OBS, ACT, YOEOConfig())
    assert NonParametricPolicy(learner, dataset, index="exact", **SPACES).stack_key is None


def test_stack_policies_groups_consecutive_runs_only() -> None:
    class Plain:
        def act(self, obs):  # noqa: ANN001, ANN202
            return obs[:, :ACT]

    adapters = [PolicyAdapter(p, f"p{k}") for k, p in enumerate([actor(0), bc(1), Plain(), actor(2), actor(0, (8,))])]
    groups = stack_policies(adapters)
    assert [(g.first, g.count) for g in groups] == [(0, 2), (2, 1), (3, 1), (4, 1)]
    assert groups[0].adapter.name == "p0+p1" and isinstance(groups[0].adapter.policy, StackedActorPolicies)
    assert groups[1].adapter is adapters[2]
    assert [(g.first, g.count) for g in stack_policies(adapters, stack=False)] == [(k, 1) for k in range(5)]


def test_packed_warp_evaluation_with_stacking_equals_one_call_per_policy() -> None:
    policies = {"a": actor(0), "b": bc(1), "c": actor(2)}
    common = dict(episodes=3, backend="warp", device="cpu", max_episode_steps=40, progress=False)
    stacked = evaluate_many(policies, "hopper", **common)
    separate = evaluate_many(policies, "hopper", stack_policies=False, **common)
    assert stacked[0].config["policy_calls_per_step"] == 1
    assert separate[0].config["policy_calls_per_step"] == 3
    for one, other in zip(stacked, separate):
        assert [r.length for r in one.records] == [r.length for r in other.records]
        np.testing.assert_allclose([r.episode_return for r in one.records],
                                   [r.episode_return for r in other.records], rtol=1e-4)
