"""``evaluate`` and ``evaluate_many``: run policies for N episodes and report normalised scores."""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping, Sequence

import torch

from evaluation.policy import PolicyAdapter, probe
from evaluation.reference import D4RL_REFERENCES, ReferenceScore, dataset_references
from evaluation.results import EvaluationResult, format_table
from evaluation.tasks import get_task
from evaluation.tasks.base import Task, WarpSizes

BACKENDS = ("auto", "warp", "gymnasium")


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


def evaluate(
    policy: Any,
    task: str | Task,
    episodes: int = 100,
    backend: str = "auto",
    seed: int = 0,
    **options: Any,
) -> EvaluationResult:
    """Evaluate one policy for ``episodes`` episodes; episode ``i`` starts from
    ``gym.make(task).reset(seed=seed + i)``. See :func:`evaluate_many` for ``options``."""
    return evaluate_many([policy], task, episodes=episodes, backend=backend, seed=seed, **options)[0]


def evaluate_many(
    policies: Sequence[Any] | Mapping[str, Any],
    task: str | Task,
    episodes: int = 100,
    backend: str = "auto",
    seed: int = 0,
    *,
    device: str | None = None,
    progress: bool = True,
    output: str | os.PathLike[str] | None = None,
    references: Sequence[ReferenceScore] = (),
    max_episode_steps: int | None = None,
    num_envs: int | None = None,
    vectorization: str = "async",
    graph: bool | None = None,
    warp_sizes: WarpSizes | None = None,
    on_progress: Callable[[list[int]], None] | None = None,
) -> list[EvaluationResult]:
    """Evaluate several policies on the same episodes of one task.

    On the ``warp`` backend all policies share one batch of ``len(policies) * episodes`` worlds
    (one env step advances every policy's episodes); on ``gymnasium`` they run one after another on
    the same vector env. Input is checked before anything is simulated.

    Args:
        policies: objects with ``act(obs_batch)`` (or plain callables); a mapping names them.
        task: Gymnasium id (``"Hopper-v5"``), short name (``"hopper"``) or a ``Task``.
        episodes: episodes per policy (>= 1).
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
        warp_sizes: warp backend: contact/constraint buffer sizes (default: the task's).
        on_progress: called after every env step with the number of finished episodes of each
            policy (a list, in order); an exception it raises stops the evaluation and propagates
            (the evaluation service reports job progress and cancels jobs this way).

    Returns:
        One :class:`EvaluationResult` per policy, in order.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps!r}")
    backend = resolve_backend(backend)
    task = get_task(task)
    named = _named_policies(policies)
    adapters = [PolicyAdapter(p, name) for name, p in named]
    for adapter in adapters:
        adapter.check_spaces(task)

    refs_common = [D4RL_REFERENCES[task.env_id]] if task.env_id in D4RL_REFERENCES else []
    refs_common += list(references)
    refs_per_policy = [refs_common + dataset_references(p) for _, p in named]
    horizon_refs = [r for refs in refs_per_policy for r in refs if r.episode_steps]
    steps = int(max_episode_steps or task.max_episode_steps)

    if backend == "warp":
        import warp as wp

        from evaluation.warp_backend import run_warp
        from evaluation.warp_env import default_warp_device

        device = device or default_warp_device()
        torch_device = torch.device(wp.device_to_torch(device))
        for adapter in adapters:
            probe(adapter, task, episodes, torch_device)
        records, timing, config = run_warp(
            task, adapters, episodes, seed, device=device, max_episode_steps=max_episode_steps,
            graph=graph, sizes=warp_sizes, references=horizon_refs, progress=progress,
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

    notes = []
    if steps != task.max_episode_steps:
        notes.append(f"episode limit {steps} instead of {task.env_id}'s {task.max_episode_steps}: "
                     "scores are not comparable with the references")
    notes += [f"{ref.name}: {ref.note}" for ref in refs_common if ref.note]

    results = [
        EvaluationResult(
            task=task.env_id, policy=name, backend=backend, device=where, seed=seed,
            max_episode_steps=steps, records=recs, references=refs, timing=timing,
            packed_policies=len(adapters), config=config, notes=notes,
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
