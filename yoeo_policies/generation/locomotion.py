"""D4RL's locomotion recipes (hopper, halfcheetah, walker2d) on the SAC behaviour policies trained here.

* ``random``: uniform random actions (the issue's recipe; D4RL rolled out a randomly initialised policy).
* ``medium``: the SAC snapshot whose evaluated return is about a third of the expert's, actions sampled from
  its squashed Gaussian (as D4RL sampled its SAC policies).
* ``expert``: the best snapshot (the fully trained policy), sampled likewise.
* ``medium-replay``: the transitions collected during training up to the medium snapshot (the archived
  streams of a fixed set of worlds, see :mod:`yoeo_policies.online.archive`); the size is a cap.
* ``medium-expert``: ``medium`` followed by ``expert`` (half the size each), the same data as the two datasets
  of the same seed.

Where the SAC run is. The five datasets of a task share one SAC run, found at the first of:
``params["sac_run"]``; ``$YOEO_SAC_RUNS_DIR/<env_id>-seed<sac_seed>``; ``<work_dir>/sac/...``;
``<work_dir>/../sac/...`` (the generation work root's ``<family>/sac/``, shared by the family's datasets); and
last the behaviour policies shipped with the package (``datasets/locomotion/behaviour/<env_id>-seed<N>/``: the
actors of the run that made the published datasets, without its medium-replay archive). Only its ``behaviour/``
export is read. When there is none, the run is trained there first if ``device`` is CUDA
(minutes on MuJoCo Warp) or ``params["train_if_missing"]`` is true (tiny runs); otherwise the recipe stops
with the ``yoeo online-train`` command that makes it. ``params["sac"]`` overrides
:class:`~yoeo_policies.online.trainer.OnlineTrainConfig` fields of that run (the run directory's name then
carries a hash of them, so a small test run never stands in for the real one).

Other parameters: ``episode_steps`` (time limit, truncation), ``sac_seed``, ``num_envs`` (rollout worlds),
``backend`` (``auto``: MuJoCo Warp on CUDA, Gymnasium's MuJoCo C on the CPU).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Mapping

import torch

from ..data.episodes import EpisodeDataset
from ..online.behaviour import BehaviourPolicies, load_behaviour
from ..online.envs import TorchVectorEnv, make_vector_env, resolve_backend
from ..online.rollout import collect_episodes
from ..online.trainer import BEHAVIOUR_DIR, OnlineTrainConfig, train_online

SAC_RUNS_ENV = "YOEO_SAC_RUNS_DIR"
"""Environment variable naming the directory of the SAC runs (``<env_id>-seed<N>[-<hash>]`` inside)."""

SHIPPED_BEHAVIOUR_DIR = Path(__file__).resolve().parent / "manifests" / "locomotion" / "behaviour"
"""The SAC behaviour exports shipped with the package (actors and provenance, no medium-replay archive)."""

DEFAULT_SIZE = 1_000_000
LOCOMOTION_TASKS = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5")


class BehaviourRunMissingError(FileNotFoundError):
    """No SAC run with a ``behaviour/`` export where the recipe looks, and it may not train one itself."""


# ---- the five recipes --------------------------------------------------------------------------------------


def generate_random(manifest: Any, *, size: int | None, seed: int, device: str, progress: bool,
                    work_dir: Path) -> EpisodeDataset:
    """Uniform random actions in the action box, ``size`` transitions (default 1M)."""
    params, size = _params(manifest), _size(manifest, size)
    env, info = _rollout_env(manifest, params, device)
    generator = torch.Generator(device=env.device).manual_seed(int(seed))

    def policy(obs: torch.Tensor) -> torch.Tensor:
        u = torch.rand(obs.shape[0], env.act_dim, generator=generator, device=env.device)
        return env.scale_actions(u * 2.0 - 1.0)

    start = time.perf_counter()
    try:
        episodes, stats = collect_episodes(env, policy, size, seed, progress, f"{manifest.dataset_id} (random)")
    finally:
        env.close()
    metadata = _metadata(manifest, "random", seed, info, stats.to_dict(), time.perf_counter() - start,
                         {"description": "uniform random actions in the action space (torch generator seeded "
                                         "with the generation seed)"})
    return _dataset(manifest, episodes, metadata)


def generate_medium(manifest: Any, *, size: int | None, seed: int, device: str, progress: bool,
                    work_dir: Path) -> EpisodeDataset:
    """The medium SAC snapshot, actions sampled from the policy, ``size`` transitions (default 1M)."""
    return _policy_dataset(manifest, "medium", _size(manifest, size), seed, device, progress, work_dir)


def generate_expert(manifest: Any, *, size: int | None, seed: int, device: str, progress: bool,
                    work_dir: Path) -> EpisodeDataset:
    """The expert SAC snapshot, actions sampled from the policy, ``size`` transitions (default 1M)."""
    return _policy_dataset(manifest, "expert", _size(manifest, size), seed, device, progress, work_dir)


def generate_medium_expert(manifest: Any, *, size: int | None, seed: int, device: str, progress: bool,
                           work_dir: Path) -> EpisodeDataset:
    """``medium`` (the first ``size // 2`` transitions) then ``expert`` (the rest), both with ``seed``;
    default 2M as D4RL's."""
    total = _size(manifest, size, default=2 * DEFAULT_SIZE)
    if total < 2:
        raise ValueError(f"medium-expert needs at least 2 transitions (one of each policy), got {total}")
    medium = _policy_dataset(manifest, "medium", total // 2, seed, device, progress, work_dir)
    expert = _policy_dataset(manifest, "expert", total - total // 2, seed, device, progress, work_dir)
    metadata = {
        "recipe": "locomotion.medium-expert",
        "generated_by": "yoeo-policies",
        "concatenated": ["medium", "expert"],
        "parts": {"medium": medium.metadata, "expert": expert.metadata},
        "seeds": {"generation": seed},
        "transitions": {"medium": medium.num_transitions, "expert": expert.num_transitions},
    }
    return _dataset(manifest, medium.episodes + expert.episodes, metadata)


def generate_medium_replay(manifest: Any, *, size: int | None, seed: int, device: str, progress: bool,
                           work_dir: Path) -> EpisodeDataset:
    """The training data up to the medium snapshot, at most ``size`` transitions: whole worlds' streams are
    taken in world order while they fit (at least one), episodes in chronological order. ``seed`` plays no
    part (the data were collected during training)."""
    params = _params(manifest)
    cap = _size(manifest, size)
    behaviour, run_dir, trained = _behaviour(manifest, params, device, progress, work_dir)
    archived = behaviour.medium_replay()
    if not archived:
        raise ValueError(f"the SAC run in {run_dir} archived no transitions before its medium snapshot "
                         "(archive_envs was 0, or the medium snapshot is the first iteration)")
    per_world: dict[int, int] = {}
    for episode, info in archived:
        per_world[info["world"]] = per_world.get(info["world"], 0) + len(episode)
    chosen, total = [], 0
    for world in sorted(per_world):
        if chosen and total + per_world[world] > cap:
            break
        chosen.append(world)
        total += per_world[world]
    keep = set(chosen)
    picked = [(e, i) for e, i in archived if i["world"] in keep]
    episodes = [e for e, _ in picked]
    if total > cap:  # a single world's stream is larger than the cap: cut it chronologically
        episodes, left = [], cap
        for episode, _ in picked:
            if left <= 0:
                break
            if len(episode) > left:
                episode = _cut(episode, left)
            episodes.append(episode)
            left -= len(episode)
    meta = behaviour.meta["medium_replay"]
    stats = {
        "episodes": len(episodes), "transitions": sum(len(e) for e in episodes),
        "worlds": chosen, "worlds_available": meta["worlds"],
        "transitions_available": meta["transitions"], "archive_iterations": meta["iterations"],
        "medium_iteration": meta["medium_iteration"], "archive_covers_medium": meta["archive_covers_medium"],
        "terminated_episodes": sum(bool(e.terminations[-1]) for e in episodes),
        "truncated_episodes": sum(bool(e.truncations[-1]) for e in episodes),
        "unfinished_episodes": sum(not (e.terminations[-1] or e.truncations[-1]) for e in episodes),
        "dropped_nonfinite_episodes": meta["dropped_nonfinite_episodes"],
        "rule": meta["rule"],
    }
    metadata = {
        "recipe": "locomotion.medium-replay",
        "generated_by": "yoeo-policies",
        "behaviour_policy": behaviour.describe("medium"),
        "behaviour_run": _run_info(run_dir, behaviour, trained),
        "data": stats,
        "seeds": {"generation": seed, "sac": behaviour.meta["run"]["config"]["seed"],
                  "note": "the data come from the SAC run's own collection; the generation seed is unused"},
        "sampling": "SAC's training-time actions (uniform random during learning_starts, then sampled from the "
                    "policy of the moment)",
    }
    return _dataset(manifest, episodes, metadata)


# ---- shared machinery ---------------------------------------------------------------------------------------


def _params(manifest: Any) -> dict[str, Any]:
    env_id = getattr(manifest, "env_id", None)
    if env_id not in LOCOMOTION_TASKS:
        raise ValueError(f"the locomotion recipes cover {', '.join(LOCOMOTION_TASKS)}; the manifest says {env_id!r}")
    return dict(getattr(manifest, "params", None) or {})


def _size(manifest: Any, size: int | None, default: int = DEFAULT_SIZE) -> int:
    value = size if size is not None else (getattr(manifest, "target_transitions", None) or default)
    if int(value) < 1:
        raise ValueError(f"size must be >= 1, got {value}")
    return int(value)


def _rollout_env(manifest: Any, params: Mapping[str, Any], device: str) -> tuple[TorchVectorEnv, dict[str, Any]]:
    torch_device = torch.device(device)
    backend = resolve_backend(str(params.get("backend", "auto")), torch_device)
    num_envs = int(params.get("num_envs") or (1000 if backend == "warp" and torch_device.type == "cuda" else 16))
    steps = params.get("episode_steps")
    vec = make_vector_env(manifest.env_id, num_envs, backend, torch_device, int(steps) if steps else None)
    adapter = TorchVectorEnv(vec, torch_device)
    info = {"backend": backend, "device": str(torch_device), "num_envs": num_envs,
            "episode_steps": int(steps) if steps else None,
            "simulator": "MuJoCo Warp (float32)" if backend == "warp" else "MuJoCo C via Gymnasium"}
    return adapter, info


def _policy_dataset(manifest: Any, role: str, size: int, seed: int, device: str, progress: bool,
                    work_dir: Path) -> EpisodeDataset:
    params = _params(manifest)
    behaviour, run_dir, trained = _behaviour(manifest, params, device, progress, work_dir)
    env, info = _rollout_env(manifest, params, device)
    actor = behaviour.actor(role, env.device)
    generator = torch.Generator(device=env.device).manual_seed(int(seed))

    def policy(obs: torch.Tensor) -> torch.Tensor:
        return env.scale_actions(actor.sample(obs, generator)[0])

    start = time.perf_counter()
    try:
        episodes, stats = collect_episodes(env, policy, size, seed, progress, f"{manifest.dataset_id} ({role})")
    finally:
        env.close()
    metadata = _metadata(manifest, role, seed, info, stats.to_dict(), time.perf_counter() - start,
                         behaviour.describe(role))
    metadata["behaviour_run"] = _run_info(run_dir, behaviour, trained)
    metadata["seeds"]["sac"] = behaviour.meta["run"]["config"]["seed"]
    return _dataset(manifest, episodes, metadata)


def _metadata(manifest: Any, role: str, seed: int, env_info: Mapping[str, Any], stats: Mapping[str, Any],
              seconds: float, behaviour: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "recipe": f"locomotion.{role}",
        "generated_by": "yoeo-policies",
        "behaviour_policy": dict(behaviour),
        "sampling": ("uniform" if role == "random" else
                     "actions sampled from the squashed-Gaussian policy (torch generator seeded with the "
                     "generation seed), as D4RL sampled its SAC policies"),
        "seeds": {"generation": seed, "episode_reset": "numpy SeedSequence([seed, episode]) for episode j"},
        "rollout": dict(env_info),
        "data": dict(stats),
        "rollout_seconds": round(seconds, 3),
    }


def _dataset(manifest: Any, episodes: list, metadata: dict[str, Any]) -> EpisodeDataset:
    from evaluation.reference import D4RL_REFERENCES

    ref = D4RL_REFERENCES[manifest.env_id]
    return EpisodeDataset(episodes, env_id=manifest.env_id, dataset_id=manifest.dataset_id,
                          ref_min_score=ref.min_return, ref_max_score=ref.max_return, metadata=metadata)


def _cut(episode: Any, length: int) -> Any:
    import numpy as np

    from ..data.episodes import Episode

    return Episode(episode.observations[:length + 1], episode.actions[:length], episode.rewards[:length],
                   np.zeros(length, bool), np.zeros(length, bool))


# ---- finding (or training) the SAC run -------------------------------------------------------------------------


def _run_name(env_id: str, sac_seed: int, overrides: Mapping[str, Any]) -> str:
    name = f"{env_id}-seed{sac_seed}"
    if overrides:
        digest = hashlib.sha256(json.dumps(overrides, sort_keys=True).encode()).hexdigest()[:8]
        name += f"-{digest}"
    return name


def sac_run_candidates(manifest: Any, work_dir: Path) -> list[Path]:
    """Where the recipes look for the SAC run of ``manifest``, in order (see the module docstring)."""
    params = _params(manifest)
    overrides = dict(params.get("sac") or {})
    name = _run_name(manifest.env_id, int(params.get("sac_seed", 0)), overrides)
    found = []
    if params.get("sac_run"):
        found.append(Path(params["sac_run"]).expanduser())
    if os.environ.get(SAC_RUNS_ENV):
        found.append(Path(os.environ[SAC_RUNS_ENV]).expanduser() / name)
    work = Path(work_dir)
    found += [work / "sac" / name, work.parent / "sac" / name]
    if not params.get("sac_run"):
        found.append(SHIPPED_BEHAVIOUR_DIR / name)
    return found


def _behaviour(manifest: Any, params: Mapping[str, Any], device: str, progress: bool,
               work_dir: Path) -> tuple[BehaviourPolicies, Path, bool]:
    candidates = sac_run_candidates(manifest, work_dir)
    for run in candidates:
        if (run / BEHAVIOUR_DIR / "behaviour.json").is_file() or (run / "behaviour.json").is_file():
            behaviour = load_behaviour(run)
            if behaviour.env_id != manifest.env_id:
                raise ValueError(f"the SAC run in {run} is of {behaviour.env_id}, not {manifest.env_id}")
            return behaviour, run, False
    writable = [c for c in candidates if SHIPPED_BEHAVIOUR_DIR not in c.parents]
    target = writable[0] if params.get("sac_run") or os.environ.get(SAC_RUNS_ENV) else writable[-1]
    overrides = dict(params.get("sac") or {})
    sac_seed = int(params.get("sac_seed", 0))
    can_train = torch.device(device).type == "cuda" or bool(params.get("train_if_missing", False))
    if not can_train:
        looked = "\n  ".join(str(c) for c in candidates)
        raise BehaviourRunMissingError(
            f"{manifest.dataset_id} needs the SAC behaviour policies of {manifest.env_id}, and no SAC run with a "
            f"behaviour/ export was found in:\n  {looked}\nTrain it on a GPU (about 8 minutes with MuJoCo Warp), "
            f"for example:\n  yoeo online-train --env {manifest.env_id} --out {target} --device cuda "
            f"--seed {sac_seed}\nor generate with --device cuda (the recipe then trains it there), or copy a run's "
            f"behaviour/ directory to {target / BEHAVIOUR_DIR}. Training on the CPU takes many hours; set the "
            "manifest parameter train_if_missing to do it anyway."
        )
    if (target / "checkpoint" / "state.json").is_file():
        raise BehaviourRunMissingError(
            f"{target} holds an unfinished SAC run (a checkpoint but no behaviour/ export); finish it with "
            f"yoeo online-train --env {manifest.env_id} --out {target} --resume")
    config = OnlineTrainConfig.from_dict({**OnlineTrainConfig(env_id=manifest.env_id, seed=sac_seed).to_dict(),
                                          **overrides, "env_id": manifest.env_id, "seed": sac_seed})
    train_online(config, target, device=device, progress=progress)
    return load_behaviour(target), target, True


def recorded_run_directory(run_dir: Path) -> str:
    """How a generation records where its SAC run was: a shipped run as ``yoeo_policies:<path in the package>``
    (the same on every machine), any other as its path (the manifest writer then writes the home directory as
    ``~``)."""
    try:
        inside = Path(run_dir).resolve().relative_to(SHIPPED_BEHAVIOUR_DIR.resolve())
    except ValueError:
        return str(run_dir)
    return f"yoeo_policies:generation/manifests/locomotion/behaviour/{inside.as_posix()}"


def _run_info(run_dir: Path, behaviour: BehaviourPolicies, trained: bool) -> dict[str, Any]:
    run = behaviour.meta["run"]
    return {"directory": recorded_run_directory(run_dir), "trained_by_this_generation": trained,
            "env_steps": run["env_steps"], "grad_steps": run["grad_steps"], "wall_s": run["wall_s"], "device": run["device"],
            "backend": run["backend"], "config": run["config"], "exact_resume": run["exact_resume"],
            "behaviour_json_sha256": hashlib.sha256(
                (behaviour.directory / "behaviour.json").read_bytes()).hexdigest()}


__all__ = [
    "BehaviourRunMissingError", "SAC_RUNS_ENV", "generate_expert", "generate_medium", "generate_medium_expert",
    "generate_medium_replay", "generate_random", "recorded_run_directory", "sac_run_candidates",
]
