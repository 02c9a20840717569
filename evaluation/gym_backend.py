"""The ``gymnasium`` backend (the reference): Gymnasium vector environments over MuJoCo C."""

from __future__ import annotations

import functools
import os
import time
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import mujoco
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from tqdm.auto import tqdm

from evaluation.policy import PolicyAdapter, check_action_shape, nonfinite_action_error
from evaluation.reference import ReferenceScore
from evaluation.results import EpisodeRecord
from evaluation.tasks.base import Task

_NONFINITE_WARNINGS = np.array([int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                                 mujoco.mjtWarning.mjWARN_BADQACC)])  # fmt: skip
_OVERFLOW_WARNINGS = np.array([int(w) for w in (mujoco.mjtWarning.mjWARN_CONTACTFULL,
                                                mujoco.mjtWarning.mjWARN_CNSTRFULL)])


class EvalInfo(gym.Wrapper):
    """Replaces every step's ``info`` with what the evaluation reads: ``eval_success``, ``eval_nonfinite`` and
    ``eval_overflow`` (the vector env merges every key of every sub-env's info in the main process, each step).

    ``eval_nonfinite``: MuJoCo C raised a bad qpos/qvel/qacc warning during the step (it then
    resets the state itself) or the observation/reward is not finite; ``eval_overflow``: the contact
    or constraint buffer was full.
    """

    def __init__(self, env: gym.Env, task: Task) -> None:
        super().__init__(env)
        self._task = task

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        # One read of the warning counters before and after (a live view of mjData.warning[*].number)
        # instead of a Python call per warning, about 8 us per step, a sixth of a HalfCheetah step.
        before = self.env.unwrapped.data.warning.number.copy()
        obs, reward, terminated, truncated, info = self.env.step(action)
        grown = self.env.unwrapped.data.warning.number - before
        return obs, reward, terminated, truncated, {
            "eval_success": bool(self._task.info_success(info)),
            "eval_nonfinite": bool(grown[_NONFINITE_WARNINGS].sum() > 0 or not _all_finite(obs)
                                   or not np.isfinite(reward)),
            "eval_overflow": bool(grown[_OVERFLOW_WARNINGS].sum() > 0),
        }


def _all_finite(obs: Any) -> bool:
    """Every number of a flat or (nested) dict observation is finite."""
    if isinstance(obs, Mapping):
        return all(_all_finite(value) for value in obs.values())
    return bool(np.isfinite(obs).all())


def make_eval_env(task: Task, max_episode_steps: int | None = None) -> gym.Env:
    """One reference env (built in the worker process) with :class:`EvalInfo`."""
    kwargs = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
    return EvalInfo(task.make_env(**kwargs), task)


def make_vector_env(
    task: Task, num_envs: int, mode: str = "async", max_episode_steps: int | None = None
) -> gym.vector.VectorEnv:
    """A Gymnasium vector env of ``num_envs`` reference envs (``mode`` ``"async"``: one worker
    process each; ``"sync"``: in this process), with autoreset disabled (the caller resets)."""
    fns = [functools.partial(make_eval_env, task, max_episode_steps) for _ in range(num_envs)]
    if mode == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.DISABLED)
    if mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.DISABLED)
    raise ValueError(f"vectorization mode must be 'async' or 'sync', got {mode!r}")


def run_gymnasium(
    task: Task,
    policies: Sequence[PolicyAdapter],
    episodes: int,
    seed: int,
    num_envs: int | None = None,
    mode: str = "async",
    max_episode_steps: int | None = None,
    references: Sequence[ReferenceScore] = (),
    progress: bool = True,
    on_progress: Callable[[list[int]], None] | None = None,
) -> tuple[list[list[EpisodeRecord]], dict[str, float], dict[str, object]]:
    """Evaluate each policy in turn on one vector env: (records per policy, timing, config).

    Episode ``i`` is reset with ``reset(seed=seed + i)`` on whichever sub-env takes it; sub-envs
    pick up the next episode as soon as they finish one. ``on_progress(done_per_policy)`` is
    called after every vector step. A policy that reads ``Dict`` observations gets the vector env's
    batched ``Dict`` as it is; the others its flat part (``Task.flat_env_observation``).
    """
    num_envs = min(episodes, num_envs or os.cpu_count() or 1)
    start = time.perf_counter()
    vec = make_vector_env(task, num_envs, mode=mode, max_episode_steps=max_episode_steps)
    init_s = time.perf_counter() - start
    horizons = [ref for ref in references if ref.episode_steps]
    # The policy answers a batch of num_envs observations while every core steps a worker: torch's
    # intra-op threads would only contend with the workers (4.3-4.7x slower on a 16-core host).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        start = time.perf_counter()
        records = [
            _run_policy(vec, task, policy, episodes, seed, horizons, progress,
                        on_progress and functools.partial(_report, on_progress, k, len(policies), episodes))
            for k, policy in enumerate(policies)
        ]
        run_s = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
        vec.close()
    timing = {"init_s": init_s, "run_s": run_s, "total_s": init_s + run_s}
    config = {"num_envs": num_envs, "vectorization": mode}
    return records, timing, config


def _run_policy(
    vec: gym.vector.VectorEnv,
    task: Task,
    policy: PolicyAdapter,
    episodes: int,
    seed: int,
    horizons: Sequence[ReferenceScore],
    progress: bool,
    report: Callable[[int], None] | None = None,
) -> list[EpisodeRecord]:
    n_env = vec.num_envs
    slot = np.arange(n_env)  # episode each sub-env runs; -1 once the queue is empty
    next_episode = n_env
    obs, _ = vec.reset(seed=[seed + i for i in range(n_env)])
    acc = _Accumulators(n_env, horizons)
    records: dict[int, EpisodeRecord] = {}
    bar = tqdm(total=episodes, unit="episode", desc=f"{task.env_id} [{policy.name}]",
               disable=not progress, dynamic_ncols=True, leave=False)
    while len(records) < episodes:
        active = slot >= 0
        actions = policy.act_numpy(obs if policy.reads_dict else task.flat_env_observation(obs))
        check_action_shape(actions, n_env, task.act_dim, policy.name, task)
        bad = active & ~np.isfinite(actions).all(axis=1)
        if bad.any():
            raise nonfinite_action_error(policy.name, task, int(acc.length[bad].max()),
                                         sorted(int(e) for e in slot[bad]))
        obs, reward, terminated, truncated, info = vec.step(actions)
        nonfinite = np.asarray(info["eval_nonfinite"], dtype=bool) & active
        acc.add(active, reward, nonfinite, np.asarray(info["eval_success"], dtype=bool),
                np.asarray(info["eval_overflow"], dtype=bool))
        finished = active & (terminated | truncated | nonfinite)
        ended = terminated | truncated | nonfinite
        for j in np.flatnonzero(finished):
            records[int(slot[j])] = acc.record(j, int(slot[j]), seed + int(slot[j]),
                                               bool(terminated[j]), bool(truncated[j]))
            bar.update(1)
        if report is not None:
            report(len(records))
        if ended.any():
            seeds: list[int | None] = [None] * n_env
            for j in np.flatnonzero(ended):
                if finished[j] and next_episode < episodes:
                    slot[j], seeds[j] = next_episode, seed + next_episode
                    next_episode += 1
                else:
                    slot[j] = -1  # idle: reset (autoreset is off) and ignored from now on
                acc.clear(j)
            obs, _ = vec.reset(seed=seeds, options={"reset_mask": ended})
    bar.close()
    return [records[i] for i in range(episodes)]


def _report(on_progress: Callable[[list[int]], None], k: int, n_policies: int, episodes: int, done: int) -> None:
    """Policies before ``k`` are finished, ``k`` has ``done`` episodes, those after it none yet."""
    on_progress([episodes] * k + [done] + [0] * (n_policies - k - 1))


class _Accumulators:
    """Per-sub-env running sums of the episode in progress."""

    def __init__(self, n_env: int, horizons: Sequence[ReferenceScore]) -> None:
        self.horizon_steps = {ref.name: int(ref.episode_steps) for ref in horizons}  # one prefix sum per name
        self.returns = np.zeros(n_env)
        self.horizon_returns = {name: np.zeros(n_env) for name in self.horizon_steps}
        self.length = np.zeros(n_env, dtype=np.int64)
        self.success_steps = np.zeros(n_env, dtype=np.int64)
        self.nonfinite = np.zeros(n_env, dtype=bool)
        self.overflow = np.zeros(n_env, dtype=bool)

    def add(self, active: np.ndarray, reward: np.ndarray, nonfinite: np.ndarray,
            success: np.ndarray, overflow: np.ndarray) -> None:
        reward = np.where(active & ~nonfinite & np.isfinite(reward), reward, 0.0)
        self.returns += reward
        self.length += active
        for name, steps in self.horizon_steps.items():
            self.horizon_returns[name] += np.where(self.length <= steps, reward, 0.0)
        self.success_steps += active & success
        self.nonfinite |= nonfinite
        self.overflow |= active & overflow

    def record(self, j: int, episode: int, seed: int, terminated: bool, truncated: bool) -> EpisodeRecord:
        nonfinite = bool(self.nonfinite[j])
        return EpisodeRecord(
            episode=episode,
            seed=seed,
            episode_return=float(self.returns[j]),
            length=int(self.length[j]),
            terminated=terminated and not nonfinite,
            truncated=truncated and not nonfinite,
            success=bool(self.success_steps[j] > 0),
            success_steps=int(self.success_steps[j]),
            nonfinite=nonfinite,
            overflow=bool(self.overflow[j]),
            overflow_flags=["CONTACTFULL/CNSTRFULL"] if self.overflow[j] else [],
            horizon_returns={name: float(v[j]) for name, v in self.horizon_returns.items()},
        )

    def clear(self, j: int) -> None:
        self.returns[j] = 0.0
        self.length[j] = 0
        self.success_steps[j] = 0
        self.nonfinite[j] = False
        self.overflow[j] = False
        for v in self.horizon_returns.values():
            v[j] = 0.0
