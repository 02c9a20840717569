"""``evaluate`` and ``evaluate_many``: run policies for N episodes and report normalised scores."""

from __future__ import annotations

import os
import warnings
from typing import Any, Callable, Mapping, Sequence

import torch

from evaluation.policy import PolicyAdapter, observation_layout, probe
from evaluation.reference import D4RL_REFERENCES, ReferenceScore, dataset_references
from evaluation.results import EvaluationResult, format_table
from evaluation.tasks import get_task, task_class
from evaluation.tasks.base import Task, WarpSizes
from yoeo_policies.config import is_count

BACKENDS = ("auto", "warp", "gymnasium")


def warp_devices(device: str | None = None) -> tuple[str, torch.device]:
    """The warp backend's Warp device (``device``, default: CUDA when Warp sees one, else the CPU) and the torch
    device of the same processor, where the policies it evaluates should live (a policy elsewhere makes every
    step copy observations and actions through the host)."""
    import warp as wp

    from evaluation.warp_env import default_warp_device

    warp_device = device or default_warp_device()
    return warp_device, torch.device(wp.device_to_torch(warp_device))


def resolve_backend(backend: str) -> str:
    """``"auto"`` -> ``"warp"`` when Warp sees a CUDA device, else ``"gymnasium"``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend != "auto":
        return backend
    try:
        from evaluation.warp_env import default_warp_device
    except ImportError:
        return "gymnasium"
    return "warp" if default_warp_device().startswith("cuda") else "gymnasium"


def policy_task_kwargs(policy: Any, task: str | type[Task]) -> tuple[dict[str, Any], str] | None:
    """The env keyword arguments a policy was trained under, and where they were found, or ``None``.

    Looked for, in order: ``policy.env_kwargs``; ``env_kwargs`` in ``policy.metadata`` (a mapping, or
    the ``extra`` mapping of a checkpoint's metadata); ``policy.dataset.metadata["env_kwargs"]`` (our
    generated datasets record it); then the policy's ``Dict`` observation layout
    (:func:`evaluation.policy.observation_layout`; kitchen: the tasks under ``achieved_goal``). Only the
    keyword arguments the task takes (``Task.env_kwarg_names``) are kept.
    """
    cls = task_class(task) if isinstance(task, str) else task
    if not cls.env_kwarg_names:
        return None
    metadata = getattr(policy, "metadata", None)
    extra = metadata if isinstance(metadata, Mapping) else getattr(metadata, "extra", None)
    dataset_meta = getattr(getattr(policy, "dataset", None), "metadata", None)
    candidates = [
        (getattr(policy, "env_kwargs", None), "its env_kwargs"),
        (extra.get("env_kwargs") if isinstance(extra, Mapping) else None, "its metadata"),
        (dataset_meta.get("env_kwargs") if isinstance(dataset_meta, Mapping) else None, "its dataset's metadata"),
    ]
    for declared, where in candidates:
        if isinstance(declared, Mapping):
            kept = {key: declared[key] for key in cls.env_kwarg_names if key in declared}
            if kept:
                return kept, where
    layout = observation_layout(policy)
    if layout is not None:
        inferred = cls.env_kwargs_for_observation(layout.leaves)
        if inferred:
            return inferred, f"its Dict observation layout, read from its {layout.source}"
    return None


def choose_task(
    task: str | Task,
    task_kwargs: Mapping[str, Any] | None,
    policies: Sequence[tuple[str, Any]] = (),
) -> tuple[Task, list[str]]:
    """The task to evaluate on, and notes on how its env keyword arguments were chosen.

    A ``Task`` instance is used as it is; a name with ``task_kwargs`` builds the task with them;
    a name without them takes the env keyword arguments the policies were trained under
    (:func:`policy_task_kwargs`; they must agree), else the task's defaults (kitchen: D4RL's four tasks).

    Raises:
        ValueError: ``task_kwargs`` with a ``Task`` instance, keyword arguments the task does not take,
            or policies trained under different env keyword arguments.
    """
    if isinstance(task, Task) or task_kwargs is not None:
        chosen = get_task(task, **dict(task_kwargs or {}))
        notes = []
        for name, policy in policies:
            declared = policy_task_kwargs(policy, type(chosen))
            if declared is not None and type(chosen)(**declared[0]).config_key() != chosen.config_key():
                notes.append(f"policy {name!r} was trained with {declared[0]} ({declared[1]}); evaluated on "
                             f"{chosen.label}")
        return chosen, notes
    cls = task_class(task)
    found = [(name, policy_task_kwargs(policy, cls)) for name, policy in policies]
    found = [(name, declared) for name, declared in found if declared is not None]
    if not found:
        return cls(), []
    tasks = [(name, declared, cls(**declared[0])) for name, declared in found]
    keys = {t.config_key() for _, _, t in tasks}
    if len(keys) > 1:
        listing = "; ".join(f"{name!r}: {declared[0]} ({declared[1]})" for name, declared, _ in tasks)
        raise ValueError(f"the policies were trained under different {cls.env_id} settings ({listing}); evaluate "
                         "them separately, or pass task_kwargs to evaluate all on one")
    name, declared, chosen = tasks[0]
    return chosen, [f"{cls.env_id} env kwargs {declared[0]} taken from policy {name!r} ({declared[1]})"]


def evaluate(
    policy: Any,
    task: str | Task,
    episodes: int = 100,
    backend: str = "auto",
    seed: int = 0,
    **options: Any,
) -> EvaluationResult:
    """Evaluate one policy for ``episodes`` episodes; episode ``i`` starts from
    ``gym.make(task, **task_kwargs).reset(seed=seed + i)``. See :func:`evaluate_many` for ``options``."""
    return evaluate_many([policy], task, episodes=episodes, backend=backend, seed=seed, **options)[0]


def evaluate_many(
    policies: Sequence[Any] | Mapping[str, Any],
    task: str | Task,
    episodes: int = 100,
    backend: str = "auto",
    seed: int = 0,
    *,
    task_kwargs: Mapping[str, Any] | None = None,
    device: str | None = None,
    progress: bool = True,
    output: str | os.PathLike[str] | None = None,
    references: Sequence[ReferenceScore] = (),
    max_episode_steps: int | None = None,
    num_envs: int | None = None,
    vectorization: str = "async",
    graph: bool | None = None,
    step_graph: bool | None = None,
    fuse_ops: bool = False,
    rollout_graph: bool | None = None,
    stack_policies: bool = True,
    warp_sizes: WarpSizes | None = None,
    on_progress: Callable[[list[int]], None] | None = None,
    noslip_block_dim: int | None = None,
) -> list[EvaluationResult]:
    """Evaluate several policies on the same episodes of one task.

    On the ``warp`` backend all policies share one batch of ``len(policies) * episodes`` worlds
    (one env step advances every policy's episodes); on ``gymnasium`` they run one after another on
    the same vector env. Input is checked before anything is simulated.

    Args:
        policies: objects with ``act(obs_batch)`` (or plain callables); a mapping names them.
        task: Gymnasium id (``"Hopper-v5"``), short name (``"hopper"``) or a ``Task``.
        episodes: episodes per policy (>= 1).
        task_kwargs: the env's ``gym.make`` keyword arguments (with a task name), e.g.
            ``{"tasks_to_complete": [...]}`` for ``FrankaKitchen-v1``. Without them the policies' own
            (their metadata, their dataset's, or their ``Dict`` observation layout; see
            :func:`choose_task`), else the task's defaults: for kitchen D4RL's four tasks (microwave,
            kettle, light switch, slide cabinet), the env its D4RL score counts. Other kitchen task sets
            get no D4RL score (``EvaluationResult.not_applicable`` and a note say why).
        backend: ``"warp"``, ``"gymnasium"`` or ``"auto"`` (warp on CUDA, otherwise gymnasium).
        seed: episode ``i`` resets with ``seed + i``.
        device: Warp device for the ``warp`` backend (default: CUDA when available, else CPU).
        progress: show a tqdm progress bar (rate and ETA).
        output: write the results as JSON (atomically) to this path.
        references: extra reference scores to report next to D4RL's (and the dataset's, when a
            policy exposes them; see :func:`evaluation.reference.dataset_references`).
        max_episode_steps: override the episode limit (for quick runs; the scores are then not
            comparable with D4RL's, which the result notes).
        num_envs: gymnasium backend: sub-envs (default: one per CPU core, at most ``episodes``).
        vectorization: gymnasium backend: ``"async"`` (worker processes) or ``"sync"``.
        graph: warp backend: capture the physics substeps as a graph (default: where supported).
        step_graph: warp backend on CUDA: capture the whole env step (physics, rewards, observations,
            freezing) as one torch CUDA graph (default: on CUDA; falls back to eager launches, with the
            reason in the result's config, where a task's step cannot be captured).
        fuse_ops: warp backend: compile the torch work of each env step and the rollout's per-step bookkeeping
            with ``torch.compile`` (fewer, fused kernels; see :class:`evaluation.warp_env.WarpBatchEnv`). Off by
            default.
        rollout_graph: warp backend on CUDA: ``True`` records each whole loop step (policies, env step,
            bookkeeping) as one CUDA graph (for a policy that does not declare ``cuda_graph_safe``, as
            yoeo-policies' do, you vouch that it makes no host reads); falls back to eager, with the reason in the
            result's config. Default ``None``: recorded when every policy declares ``cuda_graph_safe``
            (:data:`evaluation.warp_backend.RECORD_DECLARED_BY_DEFAULT`); ``False``: never.
        stack_policies: warp backend: policies that declare they stack (yoeo-policies' actor and BC policies
            of one network shape, next to each other in ``policies``) act in one batched call per step instead
            of one call each; the result's config counts the calls (``policy_calls_per_step``). ``False``: one
            call per policy.
        warp_sizes: warp backend: contact/constraint buffer sizes (default: the task's).
        noslip_block_dim: warp backend: threads per block of MuJoCo Warp's no-slip kernel (default 1: one world
            per block; Relocate's physics ran 3.5x faster than with MuJoCo Warp's 32; see
            :class:`evaluation.warp_env.WarpBatchEnv`).
        on_progress: called after every env step with the number of finished episodes of each
            policy (a list, in order); an exception it raises stops the evaluation and propagates
            (the evaluation service reports job progress and cancels jobs this way).

    Returns:
        One :class:`EvaluationResult` per policy, in order.
    """
    if not is_count(episodes, 1):
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if not is_count(seed):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps!r}")
    backend = resolve_backend(backend)
    named = _named_policies(policies)
    task, task_notes = choose_task(task, task_kwargs, named)
    adapters = [PolicyAdapter(p, name) for name, p in named]
    for adapter in adapters:
        adapter.check_spaces(task)

    not_applicable: dict[str, str] = {}
    d4rl_reason = task.d4rl_inapplicable_reason() if task.env_id in D4RL_REFERENCES else None
    if d4rl_reason is not None:
        not_applicable["d4rl"] = d4rl_reason
    refs_common = [D4RL_REFERENCES[task.env_id]] if task.env_id in D4RL_REFERENCES and d4rl_reason is None else []
    refs_common += list(references)
    refs_per_policy = [refs_common + dataset_references(p) for _, p in named]
    horizon_refs = _distinct_horizon_references(refs_per_policy)
    steps = int(max_episode_steps or task.max_episode_steps)

    if backend == "warp":
        from evaluation.warp_backend import run_warp

        device, torch_device = warp_devices(device)
        for adapter in adapters:
            probe(adapter, task, episodes, torch_device)
            if adapter.home is not None and adapter.home != torch_device:
                warnings.warn(f"policy {adapter.name!r} lives on {adapter.home} but the warp backend simulates on "
                              f"{torch_device}: every step copies observations and actions through the host; move "
                              f"it first (policy.to({str(torch_device)!r}))", stacklevel=2)
        records, timing, config = run_warp(
            task, adapters, episodes, seed, device=device, max_episode_steps=max_episode_steps,
            graph=graph, step_graph=step_graph, fuse_ops=fuse_ops, rollout_graph=rollout_graph, sizes=warp_sizes,
            stack=stack_policies, noslip_block_dim=noslip_block_dim,
            references=horizon_refs,
            progress=progress,
            on_progress=on_progress,
        )
        where = device
    else:
        from evaluation.gym_backend import run_gymnasium

        for adapter in adapters:
            probe(adapter, task, min(episodes, num_envs or os.cpu_count() or 1), None)
        records, timing, config = run_gymnasium(
            task, adapters, episodes, seed, num_envs=num_envs, mode=vectorization,
            max_episode_steps=max_episode_steps, references=horizon_refs, progress=progress,
            on_progress=on_progress,
        )
        where = f"cpu ({config['num_envs']} {'processes' if vectorization == 'async' else 'envs in-process'})"

    notes = list(task_notes)
    notes += [f"{name} score not applicable: {reason}" for name, reason in not_applicable.items()]
    if steps != task.max_episode_steps:
        notes.append(f"episode limit {steps} instead of {task.env_id}'s {task.max_episode_steps}: "
                     "scores are not comparable with the references")
    notes += [f"{ref.name}: {ref.note}" for ref in refs_common if ref.note]

    results = [
        EvaluationResult(
            task=task.env_id, policy=name, backend=backend, device=where, seed=seed,
            max_episode_steps=steps, records=recs, references=refs, timing=timing,
            packed_policies=len(adapters), config=config, notes=notes,
            env_kwargs=dict(task.make_kwargs), not_applicable=dict(not_applicable),
        )
        for (name, _), recs, refs in zip(named, records, refs_per_policy)
    ]
    if output is not None:
        _save(results, output)
    return results


def _named_policies(policies: Sequence[Any] | Mapping[str, Any]) -> list[tuple[str, Any]]:
    if isinstance(policies, Mapping):
        named = [(str(name), p) for name, p in policies.items()]
    else:
        if not isinstance(policies, Sequence) or isinstance(policies, (str, bytes)):
            raise TypeError("policies must be a sequence or a mapping of name -> policy")
        named = [(getattr(p, "name", None) or f"policy{k}", p) for k, p in enumerate(policies)]
    if not named:
        raise ValueError("no policies to evaluate")
    names = [n for n, _ in named]
    if len(set(names)) != len(names):
        named = [(f"{n}#{k}", p) for k, (n, p) in enumerate(named)]
    return named


def _save(results: Sequence[EvaluationResult], path: str | os.PathLike[str]) -> None:
    from yoeo_policies._io import atomic_write_json

    if len(results) == 1:
        atomic_write_json(path, results[0].to_dict())
    else:
        atomic_write_json(path, {"results": [r.to_dict() for r in results]})


def table(results: Sequence[EvaluationResult] | EvaluationResult) -> str:
    """The terminal table for one result or a packed run's results."""
    return format_table([results] if isinstance(results, EvaluationResult) else list(results))


def _distinct_horizon_references(refs_per_policy: Sequence[Sequence[ReferenceScore]]) -> list[ReferenceScore]:
    """The references measured over a prefix of each episode (``episode_steps``), once each by name: every packed
    policy carries the task's references, but the backends sum each prefix return once per name."""
    distinct: dict[str, ReferenceScore] = {}
    for ref in (r for refs in refs_per_policy for r in refs if r.episode_steps):
        seen = distinct.setdefault(ref.name, ref)
        if seen.episode_steps != ref.episode_steps:
            raise ValueError(f"two references named {ref.name!r} score different episode prefixes "
                             f"({seen.episode_steps} and {ref.episode_steps} steps)")
    return list(distinct.values())
