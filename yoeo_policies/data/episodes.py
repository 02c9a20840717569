"""The one in-memory episode format that every dataset source converts to.

It mirrors Minari's storage: an episode of ``T`` steps holds ``T + 1`` observations and
``T`` actions, rewards, terminations and truncations.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Sequence

import numpy as np


@dataclass(frozen=True)
class Episode:
    """One episode as Minari stores it.

    Attributes:
        observations: ``(T + 1, obs_dim)`` float array; row ``t`` is the observation before action ``t``
            and row ``T`` the observation after the last action.
        actions: ``(T, act_dim)`` float array.
        rewards: ``(T,)`` float array.
        terminations: ``(T,)`` bool array; only the last entry may be True.
        truncations: ``(T,)`` bool array; only the last entry may be True.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray

    def __post_init__(self) -> None:
        obs, act = np.asarray(self.observations), np.asarray(self.actions)
        rew = np.asarray(self.rewards)
        term = np.asarray(self.terminations, dtype=bool)
        trunc = np.asarray(self.truncations, dtype=bool)
        if obs.ndim != 2:
            raise ValueError(f"observations must be 2-D (T+1, obs_dim), got shape {obs.shape}")
        if act.ndim != 2:
            raise ValueError(f"actions must be 2-D (T, act_dim), got shape {act.shape}")
        steps = act.shape[0]
        if steps < 1:
            raise ValueError("an episode needs at least one action")
        if obs.shape[0] != steps + 1:
            raise ValueError(
                f"an episode of {steps} actions needs {steps + 1} observations, got {obs.shape[0]}"
            )
        for name, arr in (("rewards", rew), ("terminations", term), ("truncations", trunc)):
            if arr.shape != (steps,):
                raise ValueError(f"{name} must have shape ({steps},), got {arr.shape}")
        if term[:-1].any() or trunc[:-1].any():
            raise ValueError("only the last step of an episode may be terminal or truncated")
        if not (np.isfinite(obs).all() and np.isfinite(act).all() and np.isfinite(rew).all()):
            raise ValueError("episode contains NaN or infinite values")
        object.__setattr__(self, "observations", obs)
        object.__setattr__(self, "actions", act)
        object.__setattr__(self, "rewards", rew)
        object.__setattr__(self, "terminations", term)
        object.__setattr__(self, "truncations", trunc)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def terminal(self) -> bool:
        """True when the episode ended in a terminal state (no bootstrapping past its end)."""
        return bool(self.terminations[-1])


@dataclass
class EpisodeDataset:
    """An ordered collection of episodes with the metadata needed to rebuild it.

    Attributes:
        episodes: the episodes, in dataset order.
        env_id: Gymnasium id of the environment the data came from (``None`` if unknown).
        dataset_id: a name for the data (Minari id, file name, or a user label).
        adapter: JSON description of the observation adapter applied (see ``adapters``).
        ref_min_score / ref_max_score: reference returns for normalised scores, if the source has them.
        metadata: free-form JSON-serialisable provenance.
    """

    episodes: list[Episode]
    env_id: str | None = None
    dataset_id: str = "in-memory"
    adapter: dict[str, Any] = field(default_factory=lambda: {"type": "identity"})
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.episodes:
            raise ValueError(f"dataset {self.dataset_id!r} has no episodes")
        obs_dim = self.episodes[0].observations.shape[1]
        act_dim = self.episodes[0].actions.shape[1]
        for i, ep in enumerate(self.episodes):
            if ep.observations.shape[1] != obs_dim or ep.actions.shape[1] != act_dim:
                raise ValueError(
                    f"episode {i} has obs/act dims {ep.observations.shape[1]}/{ep.actions.shape[1]}, "
                    f"expected {obs_dim}/{act_dim}"
                )

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def __getitem__(self, index: int) -> Episode:
        return self.episodes[index]

    @property
    def obs_dim(self) -> int:
        return int(self.episodes[0].observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.episodes[0].actions.shape[1])

    @property
    def num_transitions(self) -> int:
        return sum(len(ep) for ep in self.episodes)

    def state_action_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """All (s_t, a_t) pairs, concatenated over episodes: the candidate set of the non-parametric policy."""
        states = np.concatenate([ep.observations[:-1] for ep in self.episodes]).astype(np.float32)
        actions = np.concatenate([ep.actions for ep in self.episodes]).astype(np.float32)
        return states, actions

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode."""
        return np.array([float(ep.rewards.sum()) for ep in self.episodes])

    def sha256(self) -> str:
        """Content hash of the episodes (float32 observations/actions/rewards, flags); stable across sources."""
        digest = hashlib.sha256()
        for ep in self.episodes:
            for arr in (ep.observations, ep.actions, ep.rewards):
                digest.update(np.ascontiguousarray(arr, dtype=np.float32).tobytes())
            digest.update(ep.terminations.tobytes())
            digest.update(ep.truncations.tobytes())
        return digest.hexdigest()


def from_arrays(
    observations: Sequence[np.ndarray] | np.ndarray,
    actions: Sequence[np.ndarray] | np.ndarray,
    rewards: Sequence[np.ndarray] | np.ndarray,
    terminations: Sequence[np.ndarray] | np.ndarray,
    truncations: Sequence[np.ndarray] | np.ndarray,
    **dataset_kwargs: Any,
) -> EpisodeDataset:
    """Build a dataset from per-episode arrays (lists of arrays, one entry per episode)."""
    parts = [observations, actions, rewards, terminations, truncations]
    lengths = {len(p) for p in parts}
    if len(lengths) != 1:
        raise ValueError(f"per-episode lists have different lengths: {[len(p) for p in parts]}")
    episodes = [Episode(*items) for items in zip(*parts)]
    return EpisodeDataset(episodes, **dataset_kwargs)


def concatenate(datasets: Iterable[EpisodeDataset], dataset_id: str) -> EpisodeDataset:
    """Concatenate datasets of the same spaces (medium-expert = medium + expert)."""
    datasets = list(datasets)
    if not datasets:
        raise ValueError("nothing to concatenate")
    first = datasets[0]
    return EpisodeDataset(
        [ep for ds in datasets for ep in ds.episodes],
        env_id=first.env_id,
        dataset_id=dataset_id,
        adapter=first.adapter,
        ref_min_score=first.ref_min_score,
        ref_max_score=first.ref_max_score,
        metadata={"concatenated_from": [ds.dataset_id for ds in datasets]},
    )
