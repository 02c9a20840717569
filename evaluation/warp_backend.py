"""The ``warp`` backend: K policies x N episodes as one MuJoCo Warp batch, one episode per world."""

from __future__ import annotations

import contextlib
import time
from typing import Callable, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from evaluation.policy import (PolicyAdapter, check_action_shape, map_observation, nonfinite_action_error,
                               stack_policies)
from evaluation.reference import ReferenceScore
from evaluation.results import EpisodeRecord
from evaluation.tasks.base import Task, WarpSizes
from evaluation.warp_env import WarpBatchEnv, compiled_if, overflow_names


_SYNC_EVERY = 8
#: Whether ``rollout_graph=None`` records the loop step of policies that declare themselves capturable. On since
#: the recorded loop matched the eager loop on an H100 (2026-12-14: the CUDA test over 40 steps, and the mean
#: returns of the benchmark rows with and without it on seven tasks; Pen's vary as much between batch sizes of one
#: loop as between the loops). Its first version, run on an H100 the day
#: before, let the buffers the graph reads its observations from be freed and reused by the host's every-8-step
#: checks, which corrupted the first worlds' observations.
RECORD_DECLARED_BY_DEFAULT = True


class WarpRollout:
    """Runs ``len(policies) * episodes`` worlds; world ``k * episodes + i`` is policy ``k``'s episode
    ``i``, which resets with ``seed + i`` for every policy (the policies see the same episodes).

    Finished worlds are frozen; the loop ends when every world is done. Construction uploads the
    model and compiles/captures the physics (``init_seconds``); :meth:`reset` then :meth:`run` do
    the evaluation. Policies that read ``Dict`` observations (``PolicyAdapter.reads_dict``) get the
    env's ``Dict`` (torch tensors on the device), the others the flat observation.

    ``rollout_graph``: on CUDA, record one whole loop step (every policy's call, the action screen,
    the env step and the bookkeeping) in one CUDA graph from the third step on, so that a step is
    one launch. ``True`` records it (for a policy that does not declare itself capturable with
    ``cuda_graph_safe``, as yoeo-policies' policies do, you vouch that it makes no host reads and keeps
    no host-side state). ``None`` (default) records it when every policy declares itself capturable
    (:data:`RECORD_DECLARED_BY_DEFAULT`); ``False`` never records. A loop step that cannot be recorded runs
    eagerly and :attr:`rollout_graph_error` says why.

    ``stack``: consecutive policies that declare they stack (``stack_key``, ``stack``; yoeo-policies' actor and BC
    policies of one network shape) act in one batched call for all their worlds instead of one call each
    (:func:`evaluation.policy.stack_policies`; :attr:`groups`). ``False``: one call per policy.

    ``noslip_block_dim``: threads per block of MuJoCo Warp's no-slip kernel (:class:`WarpBatchEnv`; ``None``: 1).
    """

    def __init__(
        self,
        task: Task,
        policies: Sequence[PolicyAdapter],
        episodes: int,
        device: str | None = None,
        max_episode_steps: int | None = None,
        graph: bool | None = None,
        sizes: WarpSizes | None = None,
        references: Sequence[ReferenceScore] = (),
        step_graph: bool | None = None,
        fuse_ops: bool = False,
        rollout_graph: bool | None = None,
        stack: bool = True,
        noslip_block_dim: int | None = None,
    ) -> None:
        self.task = task
        self.policies = list(policies)
        self.episodes = int(episodes)
        self.groups = stack_policies(self.policies, stack)
        """The calls of one loop step: each acts for one or more consecutive policies."""
        self.references = [ref for ref in references if ref.episode_steps]
        self.env = WarpBatchEnv(task, len(self.policies) * self.episodes, device=device, graph=graph,
                                sizes=sizes, max_episode_steps=max_episode_steps, step_graph=step_graph,
                                fuse_ops=fuse_ops, dict_observations=any(p.reads_dict for p in self.policies),
                                noslip_block_dim=noslip_block_dim)
        self.seed = 0
        self._first_obs: torch.Tensor | None = None
        self._tally = _Tally(self.env.nworld, self.env.device, [ref.episode_steps for ref in self.references],
                             [ref.name for ref in self.references])
        self._screen = compiled_if(fuse_ops, self._tally.screen)
        self._accumulate = compiled_if(fuse_ops, self._tally.add)
        cuda_step = self.env.can_record_steps and step_graph is not False
        if rollout_graph and not cuda_step:
            raise ValueError("rollout_graph=True needs a CUDA device, a captured physics graph and step_graph "
                             "not False")
        declared = all(g.adapter.graph_safe_on(self.env.device) for g in self.groups)
        self._want_rollout_graph = cuda_step and (
            rollout_graph is True or (rollout_graph is None and declared and RECORD_DECLARED_BY_DEFAULT))
        self._actions = torch.zeros(self.env.nworld, task.act_dim, dtype=torch.float32, device=self.env.device)
        self._compile_seconds = 0.0
        self.rollout_graph_error: str | None = None
        """Why the loop step could not be recorded in a CUDA graph (``None``: recorded, or not tried)."""
        self.uses_rollout_graph = False
        """Whether the last :meth:`run` replayed recorded loop steps."""

    @property
    def init_seconds(self) -> float:
        """Model upload, kernel compile/load and graph capture time, and the ``fuse_ops`` compilation of
        :meth:`compile_fused_ops`."""
        return self.env.init_seconds + self._compile_seconds

    def compile_fused_ops(self, seed: int = 0) -> None:
        """With ``fuse_ops``, compile the env step's fused torch work and the per-step bookkeeping now instead of in
        the first steps of :meth:`run` (its time goes to :attr:`init_seconds`): a reset, one step in which every
        world is inactive and the physics is skipped (:meth:`WarpBatchEnv.compile_fused_ops`), and the
        bookkeeping of that step, then the sums are cleared. Nothing the evaluation computes changes; call
        :meth:`reset` afterwards as usual. Without ``fuse_ops`` it does nothing."""
        if not self.env.fuses_ops:
            return
        start = time.perf_counter()
        self.reset(seed)
        env = self.env
        out = env.compile_fused_ops()
        with env.stream_scope():
            self._screen(self._actions)  # finite (zero) actions: records nothing
            inactive = torch.zeros(env.nworld, dtype=torch.bool, device=env.device)
            self._accumulate(out.reward, out.terminated, out.truncated, out.success, out.nonfinite, out.overflow,
                             inactive, env.t)
        env.synchronize()
        self._tally.clear()
        self._compile_seconds += time.perf_counter() - start

    def _bad_action_error(self, bad_step: torch.Tensor) -> Exception:
        """The error for the first step at which a policy returned NaN/inf actions."""
        steps = bad_step.cpu()
        first = int(steps[steps >= 0].min())
        worlds = torch.nonzero(steps == first).flatten().tolist()
        k = worlds[0] // self.episodes
        episodes = [w % self.episodes for w in worlds if w // self.episodes == k]
        return nonfinite_action_error(self.policies[k].name, self.task, first, episodes)

    def reset(self, seed: int) -> None:
        """Reset every world; episode ``i`` of each policy starts from ``reset(seed=seed + i)``."""
        self.seed = int(seed)
        samples = [self.task.reset_model(np.random.default_rng(self.seed + i)) for i in range(self.episodes)]
        self._first_obs = self.env.reset(samples=samples * len(self.policies))

    def run(
        self, progress: bool = True, on_progress: Callable[[list[int]], None] | None = None
    ) -> list[list[EpisodeRecord]]:
        """Step until every episode is done; one list of records per policy.

        ``on_progress(done_per_policy)`` is called every ``_SYNC_EVERY`` steps and once at the end.
        """
        env, task, n = self.env, self.task, self.episodes
        w = env.nworld
        tally = self._tally
        tally.clear()
        if self._first_obs is None:
            raise RuntimeError("call reset(seed) before run()")
        obs, obs_dict = self._first_obs, env.obs_dict
        recorded: _RecordedLoopStep | None = None
        self.uses_rollout_graph = False

        bar = tqdm(total=env.max_episode_steps, unit="step", desc=task.env_id, disable=not progress,
                   dynamic_ncols=True, leave=False)
        # The host reads device state only every _SYNC_EVERY steps (end of the batch, bad actions,
        # progress), so that queuing step t+1 overlaps the GPU's work on step t. Worlds whose policy
        # returned NaN/inf are not simulated with it: they are frozen and reported at the next sync.
        step, n_active = 0, w
        while True:
            if step % _SYNC_EVERY == 0:
                active_now = ~tally.done
                counts = torch.cat([active_now.view(-1, n).sum(dim=1), (tally.bad_step >= 0).sum().view(1)]).tolist()
                if counts[-1]:
                    raise self._bad_action_error(tally.bad_step)
                n_active = sum(counts[:-1])
                if on_progress is not None:
                    on_progress([n - int(a) for a in counts[:-1]])
                if n_active == 0:
                    break
            if recorded is None and step == 2 and self._want_rollout_graph:
                recorded = self._record_loop_step(obs, obs_dict)
            if recorded is not None:
                env.replay(recorded.graph)
            else:
                # Before recording, one loop step runs on the env's stream, where the graph will be recorded, so
                # that what the policies set up lazily per stream (e.g. cuBLAS workspaces) exists by then.
                with env.stream_scope() if step == 1 and self._want_rollout_graph else contextlib.nullcontext():
                    out = self._loop_step(obs, obs_dict)
                obs, obs_dict = out.obs, out.obs_dict
                if env.uses_step_graph:  # the captured step's outputs are overwritten by the next step
                    obs = obs.clone()
                    obs_dict = None if obs_dict is None else map_observation(obs_dict, torch.clone)
            step += 1
            bar.set_postfix_str(f"episodes done {w - n_active}/{w}", refresh=False)
            bar.update(1)
        bar.close()
        env.synchronize()

        host = {name: getattr(tally, name).cpu().numpy() for name in (
            "returns", "length", "success_steps", "terminated", "truncated", "nonfinite", "overflow")}
        capacity = env.capacity_overflow(tally.overflow).cpu().numpy()
        horizon_host = {name: t.cpu().numpy() for name, t in tally.horizon.items()}
        per_policy = []
        for k in range(len(self.policies)):
            records = []
            for i in range(n):
                j = k * n + i
                records.append(EpisodeRecord(
                    episode=i,
                    seed=self.seed + i,
                    episode_return=float(host["returns"][j]),
                    length=int(host["length"][j]),
                    terminated=bool(host["terminated"][j]),
                    truncated=bool(host["truncated"][j]),
                    success=bool(host["success_steps"][j] > 0),
                    success_steps=int(host["success_steps"][j]),
                    nonfinite=bool(host["nonfinite"][j]),
                    overflow=bool(capacity[j]),
                    overflow_flags=overflow_names(int(host["overflow"][j])),
                    horizon_returns={name: float(v[j]) for name, v in horizon_host.items()},
                ))
            per_policy.append(records)
        return per_policy

    def _loop_step(self, obs: torch.Tensor, obs_dict: dict | None):  # -> StepOutput
        """Every policy's actions for its worlds, the action screen, one env step and its bookkeeping."""
        env, task, n = self.env, self.task, self.episodes
        for group in self.groups:
            policy = group.adapter
            rows = slice(group.first * n, (group.first + group.count) * n)
            chunk = policy.act_torch(map_observation(obs_dict, lambda x, rows=rows: x[rows]) if policy.reads_dict
                                     else obs[rows])
            check_action_shape(chunk, group.count * n, task.act_dim, policy.name, task)
            self._actions[rows] = chunk
        active = self._screen(self._actions)
        out = env.step(self._actions, active)
        self._accumulate(out.reward, out.terminated, out.truncated, out.success, out.nonfinite, out.overflow,
                         active, env.t)
        return out

    def _record_loop_step(self, obs: torch.Tensor, obs_dict: dict | None) -> "_RecordedLoopStep | None":
        """A CUDA graph of :meth:`_loop_step` that reads the observations the previous replay left in
        buffers of its own (filled with ``obs`` now), with what keeps those buffers alive; ``None`` when
        recording failed (the reason is kept)."""
        obs_in = obs.clone()
        dict_in = None if obs_dict is None else map_observation(obs_dict, torch.clone)

        def loop_step() -> None:
            out = self._loop_step(obs_in, dict_in)
            obs_in.copy_(out.obs)
            if dict_in is not None:
                _copy_leaves(dict_in, out.obs_dict)

        try:
            graph, _ = self.env.capture_steps(loop_step)
        except Exception as exc:  # noqa: BLE001 - the eager loop computes the same, only slower
            self._want_rollout_graph = False
            self.rollout_graph_error = f"{type(exc).__name__}: {exc}"
            return None
        self.uses_rollout_graph = True
        return _RecordedLoopStep(graph, loop_step)


class _RecordedLoopStep:
    """A recorded loop step and the function it was recorded from.

    A CUDA graph replays on fixed addresses but holds no reference to the tensors behind them: the function's
    closure (the observation buffers the graph reads and writes) must live as long as the graph is replayed, or
    the allocator hands their memory to other tensors while the graph keeps writing into it.
    """

    def __init__(self, graph: torch.cuda.CUDAGraph, step_fn: Callable[[], None]) -> None:
        self.graph, self.step_fn = graph, step_fn


def _copy_leaves(dst: dict, src: dict) -> None:
    """Copy every tensor of the nested dict ``src`` into the same place of ``dst``, in place."""
    for key, value in dst.items():
        if isinstance(value, dict):
            _copy_leaves(value, src[key])
        else:
            value.copy_(src[key])


class _Tally:
    """The running per-world sums of a batch of episodes, updated in place by two fixed sequences of device ops
    (compiled together with the env step under ``fuse_ops``)."""

    def __init__(self, nworld: int, device: torch.device, horizon_steps: Sequence[int],
                 horizon_names: Sequence[str]) -> None:
        def zeros(dtype: torch.dtype) -> torch.Tensor:
            return torch.zeros(nworld, dtype=dtype, device=device)

        self.done, self.terminated, self.truncated, self.nonfinite = (zeros(torch.bool) for _ in range(4))
        self.returns = zeros(torch.float64)
        self.length, self.success_steps = zeros(torch.int64), zeros(torch.int64)
        self.overflow = zeros(torch.int32)
        self.bad_step = zeros(torch.int64)
        self.step = torch.zeros((), dtype=torch.int64, device=device)
        self.horizon_steps = list(horizon_steps)
        self.horizon = {name: zeros(torch.float64) for name in horizon_names}

    def clear(self) -> None:
        for t in (self.done, self.terminated, self.truncated, self.nonfinite, self.returns, self.length,
                  self.success_steps, self.overflow, self.step, *self.horizon.values()):
            t.zero_()
        self.bad_step.fill_(-1)

    def screen(self, actions: torch.Tensor) -> torch.Tensor:
        """The worlds to step: not done, and given finite actions (the others are frozen, the first bad step
        of each recorded)."""
        bad = ~self.done & ~torch.isfinite(actions).all(dim=1)
        self.bad_step.copy_(torch.where(bad & (self.bad_step < 0), self.step, self.bad_step))
        self.done.logical_or_(bad)
        return ~self.done

    def add(self, reward: torch.Tensor, terminated: torch.Tensor, truncated: torch.Tensor, success: torch.Tensor,
            nonfinite: torch.Tensor, overflow: torch.Tensor, active: torch.Tensor, t: torch.Tensor) -> None:
        """Add one env step's outcome of the ``active`` worlds (``t``: their step counters after it)."""
        reward = torch.where(nonfinite, 0.0, reward.to(torch.float64))
        self.returns.add_(reward)
        for steps, total in zip(self.horizon_steps, self.horizon.values()):
            total.add_(torch.where(t <= steps, reward, 0.0))
        self.length.add_(active)
        self.success_steps.add_(success)
        self.terminated.logical_or_(terminated & ~nonfinite)
        self.truncated.logical_or_(truncated & ~nonfinite)
        self.nonfinite.logical_or_(nonfinite)
        self.overflow.bitwise_or_(overflow)
        self.done.logical_or_(terminated | truncated | nonfinite)
        self.step.add_(1)


def run_warp(
    task: Task,
    policies: Sequence[PolicyAdapter],
    episodes: int,
    seed: int,
    device: str | None = None,
    max_episode_steps: int | None = None,
    graph: bool | None = None,
    sizes: WarpSizes | None = None,
    references: Sequence[ReferenceScore] = (),
    progress: bool = True,
    step_graph: bool | None = None,
    fuse_ops: bool = False,
    on_progress: Callable[[list[int]], None] | None = None,
    rollout_graph: bool | None = None,
    stack: bool = True,
    noslip_block_dim: int | None = None,
) -> tuple[list[list[EpisodeRecord]], dict[str, float], dict[str, object]]:
    """Evaluate the policies on one Warp batch: (records per policy, timing, config)."""
    rollout = WarpRollout(task, policies, episodes, device=device, max_episode_steps=max_episode_steps,
                          graph=graph, sizes=sizes, references=references, step_graph=step_graph,
                          fuse_ops=fuse_ops, rollout_graph=rollout_graph, stack=stack,
                          noslip_block_dim=noslip_block_dim)
    rollout.compile_fused_ops(seed)
    start = time.perf_counter()
    rollout.reset(seed)
    records = rollout.run(progress=progress, on_progress=on_progress)
    run_s = time.perf_counter() - start
    timing = {"init_s": rollout.init_seconds, "run_s": run_s, "total_s": rollout.init_seconds + run_s}
    env = rollout.env
    config = {"worlds": env.nworld, "graph": env.uses_graph, "step_graph": env.uses_step_graph,
              "step_graph_error": env.step_graph_error, "rollout_graph": rollout.uses_rollout_graph,
              "rollout_graph_error": rollout.rollout_graph_error, "fuse_ops": env.fuses_ops,
              "policy_calls_per_step": len(rollout.groups),
              "frame_skip": env.frame_skip,
              "nconmax": env.sizes.nconmax, "njmax": env.sizes.njmax,
              "noslip_block_dim": env.m.block_dim.noslip_solve}
    return records, timing, config
