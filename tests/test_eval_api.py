"""evaluate / evaluate_many end to end (Warp CPU device and Gymnasium), input checks, flags, JSON."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import evaluation
from evaluation import InvalidActionError, PolicyMismatchError, UnknownTaskError, evaluate, evaluate_many
from evaluation.policy import PolicyAdapter
from evaluation.reference import ReferenceScore
from evaluation.tasks import get_task
from evaluation.tasks.base import WarpSizes
from evaluation.vector import WarpVectorEnv
from evaluation.warp_backend import WarpRollout

FAST = {"progress": False, "device": "cpu"}


class LinearPolicy:
    """A fixed linear torch policy ``tanh(obs @ W)`` that answers in the kind it is asked in."""

    def __init__(self, obs_dim: int, act_dim: int, seed: int = 0, scale: float = 0.3) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.weight = scale * torch.randn(obs_dim, act_dim, generator=gen)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    def act(self, obs: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        if isinstance(obs, np.ndarray):
            return np.tanh(obs.astype(np.float32) @ self.weight.numpy())
        return torch.tanh(obs.to(torch.float32) @ self.weight.to(obs.device))


def hopper_policy(seed: int = 0) -> LinearPolicy:
    return LinearPolicy(11, 3, seed)


def test_warp_matches_gymnasium_backend(tmp_path: Path) -> None:
    policy = hopper_policy()
    common = dict(episodes=6, seed=3, max_episode_steps=150, progress=False)
    warp = evaluate(policy, "hopper", backend="warp", device="cpu", output=tmp_path / "w.json", **common)
    ref = evaluate(policy, "Hopper-v5", backend="gymnasium", vectorization="sync", num_envs=4, **common)
    assert [r.seed for r in warp.records] == [r.seed for r in ref.records] == list(range(3, 9))
    assert [r.length for r in warp.records] == [r.length for r in ref.records]
    assert [r.terminated for r in warp.records] == [r.terminated for r in ref.records]
    np.testing.assert_allclose([r.episode_return for r in warp.records],
                               [r.episode_return for r in ref.records], rtol=1e-4, atol=1e-3)
    assert warp.backend == "warp" and ref.backend == "gymnasium"
    saved = json.loads((tmp_path / "w.json").read_text())
    assert saved["summary"]["episodes"] == 6 and saved["task"] == "Hopper-v5"
    assert set(saved["summary"]["scores"]) == {"d4rl"}
    assert {"init_s", "run_s", "total_s"} <= set(saved["timing"])
    assert {"mujoco", "mujoco-warp", "warp-lang", "gymnasium", "torch"} <= set(saved["versions"])
    assert saved["episodes"][0]["scores"]["d4rl"] == pytest.approx(
        100 * (warp.records[0].episode_return + 20.272305) / (3234.3 + 20.272305))
    table = warp.table()
    assert "Hopper-v5" in table and "d4rl score" in table


def test_packed_policies_equal_separate_runs(tmp_path: Path) -> None:
    policies = {"a": hopper_policy(0), "b": hopper_policy(1), "c": hopper_policy(2)}
    packed = evaluate_many(policies, "hopper", episodes=4, backend="warp", max_episode_steps=60,
                           output=tmp_path / "packed.json", **FAST)
    assert [r.policy for r in packed] == ["a", "b", "c"]
    assert all(r.packed_policies == 3 and r.config["worlds"] == 12 for r in packed)
    alone = evaluate(policies["b"], "hopper", episodes=4, backend="warp", max_episode_steps=60, **FAST)
    assert [r.episode_return for r in packed[1].records] == [r.episode_return for r in alone.records]
    assert len(json.loads((tmp_path / "packed.json").read_text())["results"]) == 3
    assert "a" in evaluation.table(packed) and "c" in evaluation.table(packed)


def test_plain_callable_numpy_policy_and_dataset_reference() -> None:
    linear = hopper_policy()

    def numpy_policy(obs):  # a plain callable that always answers in NumPy
        obs = obs.cpu().numpy() if isinstance(obs, torch.Tensor) else obs
        return np.tanh(obs.astype(np.float32) @ linear.weight.numpy())

    numpy_policy.dataset = type("D", (), {"ref_min_score": -10.0, "ref_max_score": 10.0, "dataset_id": "toy"})()
    result = evaluate(numpy_policy, "hopper", episodes=2, backend="warp", max_episode_steps=30, **FAST)
    scores = result.summary["scores"]
    assert set(scores) == {"d4rl", "dataset:toy"}
    assert scores["dataset:toy"]["reference"]["min_return"] == -10.0
    assert scores["dataset:toy"]["mean"] == pytest.approx(100 * (result.summary["return"]["mean"] + 10) / 20)


@pytest.mark.parametrize("fuse_ops", [False, True])
def test_horizon_reference_scores_the_first_steps_only(fuse_ops: bool) -> None:
    """A reference measured with shorter episodes (like D4RL's 100-step pen) scores the prefix return."""
    policy = LinearPolicy(17, 6)
    short = ReferenceScore("h25", 0.0, 100.0, "test", episode_steps=25)
    full = evaluate(policy, "halfcheetah", episodes=2, backend="warp", max_episode_steps=40,
                    references=[short], fuse_ops=fuse_ops, **FAST)
    prefix = evaluate(policy, "halfcheetah", episodes=2, backend="warp", max_episode_steps=25, **FAST)
    for long_rec, short_rec in zip(full.records, prefix.records):
        assert long_rec.length == 40
        assert long_rec.horizon_returns["h25"] == pytest.approx(short_rec.episode_return, abs=1e-9)
        assert long_rec.to_dict([short])["scores"]["h25"] == pytest.approx(short_rec.episode_return)


@pytest.mark.parametrize("backend", ["warp", "gymnasium"])
def test_horizon_returns_of_packed_policies_count_each_step_once(backend: str) -> None:
    """Every policy of a packed evaluation carries the reference; the prefix return is still summed once."""
    policies = {name: LinearPolicy(17, 6, seed) for seed, name in enumerate("abc")}
    short = ReferenceScore("h25", 0.0, 100.0, "test", episode_steps=25)
    options = {"backend": backend, "episodes": 2, "progress": False}
    options.update(FAST if backend == "warp" else {"vectorization": "sync", "num_envs": 2})
    packed = evaluate_many(policies, "halfcheetah", max_episode_steps=40, references=[short], **options)
    for result in packed:
        prefix = evaluate(policies[result.policy], "halfcheetah", max_episode_steps=25, **options)
        assert [r.horizon_returns["h25"] for r in result.records] == pytest.approx(
            [r.episode_return for r in prefix.records], abs=1e-9)


def test_bad_input_is_refused_before_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_simulation(*args, **kwargs):
        raise AssertionError("simulation started")

    monkeypatch.setattr("evaluation.warp_backend.WarpRollout", no_simulation)
    monkeypatch.setattr("evaluation.gym_backend.make_vector_env", no_simulation)
    policy = hopper_policy()
    with pytest.raises(UnknownTaskError, match="known tasks: Hopper-v5"):
        evaluate(policy, "hoppper", **FAST)
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        evaluate(policy, "hopper", episodes=0, **FAST)
    with pytest.raises(ValueError, match="unknown backend"):
        evaluate(policy, "hopper", backend="mjx", **FAST)
    with pytest.raises(PolicyMismatchError, match=r"observation_space of shape \(17,\)"):
        evaluate(LinearPolicy(17, 6), "hopper", **FAST)
    bounded = hopper_policy()
    bounded.action_space = gym.spaces.Box(-2.0, 2.0, (3,), np.float32)
    with pytest.raises(PolicyMismatchError, match="action bounds"):
        evaluate(bounded, "hopper", **FAST)
    with pytest.raises(InvalidActionError, match=r"shape \(5, 2\).*needs \(5, 3\)"):
        evaluate(lambda obs: torch.zeros(obs.shape[0], 2), "hopper", episodes=5, backend="warp", **FAST)
    with pytest.raises(InvalidActionError, match="NaN or infinite"):
        evaluate(lambda obs: torch.full((obs.shape[0], 3), float("nan")), "hopper", backend="warp", **FAST)
    with pytest.raises(InvalidActionError, match="NaN or infinite"):
        evaluate(lambda obs: np.full((obs.shape[0], 3), np.inf), "hopper", backend="gymnasium", progress=False)
    with pytest.raises(TypeError, match="no act"):
        evaluate(object(), "hopper", **FAST)


@pytest.mark.parametrize("fuse_ops", [False, True])
def test_nan_actions_mid_episode_are_refused_before_that_step(fuse_ops: bool) -> None:
    calls = {"n": 0}
    policy = hopper_policy()

    def late_nan(obs: torch.Tensor) -> torch.Tensor:
        calls["n"] += 1
        actions = policy.act(obs)
        if calls["n"] > 4:  # the probe call, then steps 0..2 fine; step 3 goes bad for episode 1
            actions[1, 0] = float("nan")
        return actions

    with pytest.raises(InvalidActionError, match=r"at step 3 for episode\(s\) 1;"):
        evaluate(late_nan, "hopper", episodes=3, backend="warp", fuse_ops=fuse_ops, **FAST)


def test_nonfinite_world_is_flagged_and_the_others_finish() -> None:
    task = get_task("hopper")
    rollout = WarpRollout(task, [PolicyAdapter(hopper_policy(), "p")], episodes=4, device="cpu",
                          max_episode_steps=50)
    rollout.reset(seed=0)
    rollout.env.sim.qvel[2] = float("nan")
    records = rollout.run(progress=False)[0]
    bad = records[2]
    assert bad.nonfinite and bad.sim_error and bad.length == 1 and not bad.terminated
    assert np.isfinite(bad.episode_return)
    healthy = evaluate(hopper_policy(), "hopper", episodes=4, backend="warp", max_episode_steps=50, **FAST)
    for i in (0, 1, 3):
        assert not records[i].sim_error
        assert records[i].episode_return == healthy.records[i].episode_return
    json.dumps(records[2].to_dict(), allow_nan=False)


def test_overflowing_world_is_flagged() -> None:
    result = evaluate(hopper_policy(), "hopper", episodes=2, backend="warp", max_episode_steps=20,
                      warp_sizes=WarpSizes(nconmax=48, njmax=2), **FAST)
    assert all(r.overflow and "NEFC" in r.overflow_flags for r in result.records)
    assert result.summary["overflow_episodes"] == 2
    assert "overflow 2" in result.table()


def test_warp_vector_env_follows_gymnasium_vector_semantics() -> None:
    """Same seeds, actions and NEXT_STEP autoresets as gymnasium.vector.SyncVectorEnv."""
    n, steps = 3, 60
    venv = WarpVectorEnv("hopper", n, device="cpu")
    ref = gym.vector.SyncVectorEnv([lambda: gym.make("Hopper-v5") for _ in range(n)])
    assert isinstance(venv, gym.vector.VectorEnv)
    obs, _ = venv.reset(seed=5)
    ref_obs, _ = ref.reset(seed=5)
    np.testing.assert_allclose(obs.numpy(), ref_obs, atol=1e-6)
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(steps):
        action = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        obs, reward, term, trunc, info = venv.step(action)
        ref_obs, ref_reward, ref_term, ref_trunc, _ = ref.step(action)
        np.testing.assert_allclose(obs.numpy(), ref_obs, atol=2e-3)
        np.testing.assert_allclose(reward.numpy(), ref_reward, atol=2e-3)
        assert term.tolist() == ref_term.tolist() and trunc.tolist() == ref_trunc.tolist()
        resets += int(ref_term.sum())
    assert resets >= n  # every sub-env went through at least one autoreset
    assert set(info) == {"success", "nonfinite", "overflow"}


def test_gymnasium_backend_with_worker_processes() -> None:
    result = evaluate(hopper_policy(), "hopper", episodes=3, backend="gymnasium", num_envs=2,
                      max_episode_steps=40, progress=False)
    assert [r.seed for r in result.records] == [0, 1, 2] and result.config["num_envs"] == 2
    sync = evaluate(hopper_policy(), "hopper", episodes=3, backend="gymnasium", num_envs=2,
                    vectorization="sync", max_episode_steps=40, progress=False)
    assert [r.episode_return for r in result.records] == [r.episode_return for r in sync.records]


def test_gymnasium_backend_runs_the_policy_on_one_torch_thread_and_restores_the_setting() -> None:
    """While the workers step, torch's intra-op threads would only contend with them."""
    seen: list[int] = []
    policy = hopper_policy()

    def counting(obs):
        seen.append(torch.get_num_threads())
        return policy.act(obs)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate(counting, "hopper", episodes=2, backend="gymnasium", num_envs=2, vectorization="sync",
                 max_episode_steps=5, progress=False)
        # The first call is the probe that checks the policy's answer before anything is simulated.
        assert len(seen) == 6 and set(seen[1:]) == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_auto_backend_is_warp_only_on_cuda() -> None:
    import warp as wp

    expected = "warp" if wp.is_cuda_available() else "gymnasium"
    assert evaluation.resolve_backend("auto") == expected


def test_gymnasium_eval_info_flags_mujoco_warnings_raised_during_the_step() -> None:
    """A bad qvel (MuJoCo warns and resets the state itself) and a full contact buffer are flagged on the step
    they happen in, and only there."""
    import mujoco

    from evaluation.gym_backend import EvalInfo, make_eval_env

    task = get_task("hopper")
    env = make_eval_env(task)
    env.reset(seed=0)
    action = np.zeros(task.act_dim, dtype=np.float32)
    assert not env.step(action)[4]["eval_nonfinite"]
    env.unwrapped.data.qvel[0] = 1e12  # beyond mjMAXVAL: mj_checkVel warns and resets
    info = env.step(action)[4]
    assert info["eval_nonfinite"] and not info["eval_overflow"]
    assert not env.step(action)[4]["eval_nonfinite"]

    class FullContacts(gym.Wrapper):
        def step(self, action):
            out = self.env.step(action)
            self.env.unwrapped.data.warning[int(mujoco.mjtWarning.mjWARN_CONTACTFULL)].number += 1
            return out

    full = EvalInfo(FullContacts(task.make_env()), task)
    full.reset(seed=0)
    info = full.step(action)[4]
    assert info["eval_overflow"] and not info["eval_nonfinite"]


def test_fused_env_steps_give_the_same_episodes() -> None:
    plain = evaluate(hopper_policy(), "hopper", episodes=3, backend="warp", max_episode_steps=30, **FAST)
    fused = evaluate(hopper_policy(), "hopper", episodes=3, backend="warp", max_episode_steps=30, fuse_ops=True, **FAST)
    assert fused.config["fuse_ops"] and not plain.config["fuse_ops"]
    assert [r.length for r in fused.records] == [r.length for r in plain.records]
    np.testing.assert_allclose([r.episode_return for r in fused.records],
                               [r.episode_return for r in plain.records], rtol=1e-5)


def test_fused_ops_compile_before_the_run_and_change_nothing() -> None:
    import torch._dynamo.utils as dynamo_utils

    task = get_task("hopper")
    adapters = [PolicyAdapter(hopper_policy(), "p")]
    plain = WarpRollout(task, adapters, 3, device="cpu", max_episode_steps=30)
    plain.reset(0)
    expected = plain.run(progress=False)

    fused = WarpRollout(task, adapters, 3, device="cpu", max_episode_steps=30, fuse_ops=True)
    with pytest.raises(RuntimeError, match="reset"):
        fused.env.compile_fused_ops()
    init_before = fused.init_seconds
    fused.compile_fused_ops(0)
    assert fused.init_seconds > init_before
    env = fused.env
    state_before = {name: view.clone() for name, view in env._state_views.items()}
    obs_before, t_before = env.obs.clone(), env.t.clone()
    out = env.compile_fused_ops()  # compiled now: an inactive step leaves every world as it was
    assert not out.reward.any() and not out.terminated.any() and not out.truncated.any()
    for name, view in env._state_views.items():
        torch.testing.assert_close(view, state_before[name], rtol=0, atol=0)
    assert torch.equal(env.obs, obs_before) and torch.equal(env.t, t_before)

    graphs = dict(dynamo_utils.counters["stats"]).get("unique_graphs", 0)
    fused.reset(0)
    records = fused.run(progress=False)
    assert dict(dynamo_utils.counters["stats"]).get("unique_graphs", 0) == graphs  # nothing compiled in the run
    assert [r.length for r in records[0]] == [r.length for r in expected[0]]
    np.testing.assert_allclose([r.episode_return for r in records[0]], [r.episode_return for r in expected[0]],
                               rtol=1e-5)


def test_noslip_kernel_block_size_is_set_on_the_warp_model_and_recorded() -> None:
    from evaluation.warp_env import NOSLIP_BLOCK_DIM, WarpBatchEnv

    task = get_task("hopper")
    assert NOSLIP_BLOCK_DIM == 1  # one world per thread block (bench/profile_physics.py)
    assert WarpBatchEnv(task, 1, device="cpu").m.block_dim.noslip_solve == 1
    assert WarpBatchEnv(task, 1, device="cpu", noslip_block_dim=8).m.block_dim.noslip_solve == 8
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="noslip_block_dim must be an integer >= 1"):
            WarpBatchEnv(task, 1, device="cpu", noslip_block_dim=bad)
    result = evaluate(hopper_policy(), "hopper", episodes=1, backend="warp", max_episode_steps=3, **FAST)
    assert result.config["noslip_block_dim"] == 1
    chosen = evaluate(hopper_policy(), "hopper", episodes=1, backend="warp", max_episode_steps=3, noslip_block_dim=4,
                      **FAST)
    assert chosen.config["noslip_block_dim"] == 4
