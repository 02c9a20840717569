"""The warp backend's recorded loop step (``rollout_graph``): when it is used, and that it computes what the eager
loop computes. Recording needs CUDA; on the CPU a stand-in recorder that replays by calling the recorded function
checks the loop's own buffers (observations in, observations out, Dict leaves) against the eager loop."""

from __future__ import annotations

import weakref

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation import evaluate
from evaluation.policy import PolicyAdapter
from evaluation.tasks import get_task
from evaluation.warp_backend import _SYNC_EVERY, RECORD_DECLARED_BY_DEFAULT, WarpRollout
from kitchen_support import tiny_policy
from test_policies import ACTION_SPACE, OBS_SPACE, small_learner, toy_dataset
from yoeo_policies.policies import BCPolicy, NonParametricPolicy, policies_from_learner


class LinearPolicy:
    """``tanh(obs @ W)`` in torch; declares nothing about graph safety."""

    def __init__(self, obs_dim: int, act_dim: int, seed: int = 0) -> None:
        self.weight = 0.3 * torch.randn(obs_dim, act_dim, generator=torch.Generator().manual_seed(seed))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

        self._on: dict[torch.device, torch.Tensor] = {}

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.device not in self._on:  # one upload, on the first (eager) call: a copy is not recordable
            self._on[obs.device] = self.weight.to(obs.device)
        return torch.tanh(obs.to(torch.float32) @ self._on[obs.device])


class Replayer:
    """Stands in for a CUDA graph on the CPU: replaying calls the recorded function again.

    Like a CUDA graph, it holds no reference to what it was recorded from (a real graph keeps writing to the
    addresses of freed buffers, which the allocator has handed to other tensors meanwhile): a rollout that lets
    the recorded function and its buffers go fails here.
    """

    def __init__(self, fn) -> None:
        self.fn, self.replays = weakref.ref(fn), 0

    def replay(self) -> None:
        fn = self.fn()
        assert fn is not None, "the recorded loop step (and the buffers it replays on) was freed while replayed"
        self.replays += 1
        fn()


def records_of(rollout: WarpRollout, seed: int = 2) -> list[list[tuple]]:
    rollout.reset(seed)
    return [[(r.episode_return, r.length, r.terminated, r.truncated, r.success_steps) for r in records]
            for records in rollout.run(progress=False)]


def stand_in_recorder(monkeypatch: pytest.MonkeyPatch, rollout: WarpRollout) -> list[Replayer]:
    recorded: list[Replayer] = []

    def capture_steps(fn):
        recorded.append(Replayer(fn))
        return recorded[-1], None

    monkeypatch.setattr(rollout.env, "capture_steps", capture_steps)
    monkeypatch.setattr(rollout.env, "replay", lambda graph: graph.replay())
    rollout._want_rollout_graph = True
    return recorded


def test_rollout_graph_needs_cuda() -> None:
    adapter = PolicyAdapter(LinearPolicy(11, 3), "linear")
    with pytest.raises(ValueError, match="rollout_graph=True needs a CUDA device"):
        WarpRollout(get_task("hopper"), [adapter], 2, device="cpu", rollout_graph=True)
    result = evaluate(LinearPolicy(11, 3), "hopper", episodes=2, backend="warp", device="cpu", max_episode_steps=3,
                      progress=False)
    assert result.config["rollout_graph"] is False and result.config["rollout_graph_error"] is None


CPU = torch.device("cpu")


def test_policies_declare_whether_they_can_be_recorded() -> None:
    dataset = toy_dataset()
    actor, nonparametric, critic = policies_from_learner(small_learner(), dataset, "Toy-v0", OBS_SPACE, ACTION_SPACE)
    assert PolicyAdapter(actor, "actor").graph_safe_on(CPU)
    exact = NonParametricPolicy(nonparametric.learner, dataset, metadata=nonparametric.metadata, index="exact")
    assert PolicyAdapter(exact, "exact").graph_safe_on(CPU)
    assert nonparametric.index_kind == "auto"  # faiss IVF on the CPU, whose search goes through NumPy on the host
    assert not PolicyAdapter(nonparametric, "ivf").graph_safe_on(CPU)
    assert PolicyAdapter(tiny_policy(), "bc").graph_safe_on(CPU) and isinstance(tiny_policy(), BCPolicy)
    assert not PolicyAdapter(LinearPolicy(11, 3), "linear").graph_safe_on(CPU)
    assert not PolicyAdapter(lambda obs: obs[:, :3], "lambda").graph_safe_on(CPU)
    # a policy whose networks live elsewhere than the simulator copies through the host
    assert not PolicyAdapter(actor, "actor").graph_safe_on(torch.device("cuda", 0))


def test_recorded_loop_step_computes_what_the_eager_loop_computes(monkeypatch: pytest.MonkeyPatch) -> None:
    task = get_task("hopper")
    adapters = [PolicyAdapter(LinearPolicy(11, 3, seed), f"p{seed}") for seed in range(2)]
    eager = records_of(WarpRollout(task, adapters, 3, device="cpu", max_episode_steps=60))
    rollout = WarpRollout(task, adapters, 3, device="cpu", max_episode_steps=60)
    recorded = stand_in_recorder(monkeypatch, rollout)
    assert records_of(rollout) == eager
    assert rollout.uses_rollout_graph and rollout.rollout_graph_error is None
    # recorded once, at the third step; every later step replays (up to the sync after the last episode ends)
    longest = max(length for records in eager for _, length, *_ in records)
    assert len(recorded) == 1 and recorded[0].replays == -(-longest // _SYNC_EVERY) * _SYNC_EVERY - 2


def test_recorded_loop_step_carries_dict_observations(monkeypatch: pytest.MonkeyPatch) -> None:
    task = get_task("FrankaKitchen-v1")
    adapters = [PolicyAdapter(tiny_policy(seed=3), "bc")]
    assert adapters[0].reads_dict
    eager = records_of(WarpRollout(task, adapters, 2, device="cpu", max_episode_steps=12))
    rollout = WarpRollout(task, adapters, 2, device="cpu", max_episode_steps=12)
    stand_in_recorder(monkeypatch, rollout)
    assert records_of(rollout) == eager and rollout.uses_rollout_graph


def test_a_loop_step_that_cannot_be_recorded_runs_eagerly(monkeypatch: pytest.MonkeyPatch) -> None:
    task = get_task("hopper")
    adapters = [PolicyAdapter(LinearPolicy(11, 3), "linear")]
    eager = records_of(WarpRollout(task, adapters, 2, device="cpu", max_episode_steps=30))
    rollout = WarpRollout(task, adapters, 2, device="cpu", max_episode_steps=30)
    stand_in_recorder(monkeypatch, rollout)

    def refuse(fn):
        raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(rollout.env, "capture_steps", refuse)
    assert records_of(rollout) == eager
    assert not rollout.uses_rollout_graph
    assert rollout.rollout_graph_error == "RuntimeError: operation not permitted when stream is capturing"


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="recording a CUDA graph needs CUDA")


class HostReadingPolicy(LinearPolicy):
    """Declares graph safety falsely: it reads a device value on the host at every call."""

    cuda_graph_safe = True

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        scale = float(obs.abs().max()) > -1.0  # a host read: cannot be recorded
        return super().act(obs) * scale


@cuda
def test_cuda_rollout_graph_matches_the_eager_loop() -> None:
    hopper = get_task("hopper")
    # on CUDA the non-parametric policy built beside the actor uses the exact index (no faiss needed)
    actor = policies_from_learner(small_learner(11, 3).to("cuda"), toy_dataset(11, np.full(3, -1.0), np.ones(3)),
                                  "Hopper-v5", hopper.observation_space, hopper.action_space)[0]
    # 40 steps span several of the host's every-8-step checks, and this untrained actor's hopper falls after 23-26
    # steps. (On an H100 the first version's world 0 diverged after the first check and fell 2 steps later: its
    # observation buffer had been freed and reused by the check.)
    runs = {mode: evaluate(actor, "hopper", episodes=8, backend="warp", max_episode_steps=40, progress=False,
                           rollout_graph=mode) for mode in (True, False, None)}
    assert runs[True].config["rollout_graph"] and not runs[False].config["rollout_graph"]
    assert runs[None].config["rollout_graph"] is RECORD_DECLARED_BY_DEFAULT
    assert [r.length for r in runs[True].records] == [r.length for r in runs[False].records]
    np.testing.assert_allclose([r.episode_return for r in runs[True].records],
                               [r.episode_return for r in runs[False].records], rtol=1e-4)
    undeclared = evaluate(LinearPolicy(11, 3), "hopper", episodes=4, backend="warp", max_episode_steps=20,
                          progress=False)
    assert not undeclared.config["rollout_graph"]
    vouched = evaluate(LinearPolicy(11, 3), "hopper", episodes=4, backend="warp", max_episode_steps=20,
                       progress=False, rollout_graph=True)
    assert vouched.config["rollout_graph"]
    np.testing.assert_allclose([r.episode_return for r in vouched.records],
                               [r.episode_return for r in undeclared.records], rtol=1e-4)


@cuda
def test_cuda_rollout_graph_records_the_nonparametric_policy_and_matches_the_eager_loop() -> None:
    hopper = get_task("hopper")
    nonparametric = policies_from_learner(small_learner(11, 3).to("cuda"),
                                          toy_dataset(11, np.full(3, -1.0), np.ones(3)), "Hopper-v5",
                                          hopper.observation_space, hopper.action_space)[1]
    assert nonparametric.cuda_graph_safe  # the exact index, on the networks' device
    runs = {mode: evaluate(nonparametric, "hopper", episodes=8, backend="warp", max_episode_steps=40,
                           progress=False, rollout_graph=mode) for mode in (None, False)}
    assert runs[None].config["rollout_graph"] and not runs[False].config["rollout_graph"]
    assert [r.length for r in runs[None].records] == [r.length for r in runs[False].records]
    np.testing.assert_allclose([r.episode_return for r in runs[None].records],
                               [r.episode_return for r in runs[False].records], rtol=1e-4)


@cuda
def test_cuda_policy_that_reads_the_host_falls_back_to_eager() -> None:
    result = evaluate(HostReadingPolicy(11, 3), "hopper", episodes=4, backend="warp", max_episode_steps=20,
                      progress=False, rollout_graph=True)
    assert not result.config["rollout_graph"] and result.config["rollout_graph_error"]
    assert all(r.length > 0 for r in result.records)


def test_a_policy_away_from_the_simulator_is_warned_about() -> None:
    policy = LinearPolicy(11, 3)
    policy.device = torch.device("meta")  # not where the warp backend simulates (here: the CPU)
    with pytest.warns(UserWarning, match="lives on meta but the warp backend simulates on cpu"):
        evaluate(policy, "hopper", episodes=2, backend="warp", device="cpu", max_episode_steps=3, progress=False)
