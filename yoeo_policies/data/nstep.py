"""n-step SARSA tuples for YOEO's Y and Q targets, precomputed once and sampled with device-side ops only.

For a start state ``s_t`` of an episode of ``T`` steps, ``k = min(n, T - t)`` rewards are summed:

    R_t = sum_{j<k} gamma^j r_{t+j}
    discount_t = 0 if the episode is terminal and t + k == T, else gamma^k
    next state = s_{t+k} (the episode's final observation when t + k == T), next action = a_{t+k} if t + k < T

so a target is ``R_t + discount_t * V(s_{t+k})``.

- Terminal episodes: every start state is used; near the end the return stops at the terminal and the discount is 0
  (the authors' zero padding, ``reverb_replay_buffer.py``).
- Truncated (timeout) or unfinished episodes: never terminal and never bootstrapped across their end. With
  ``truncation="bootstrap"`` (default) start states closer than ``n`` to the end use the k-step return and bootstrap
  from the last observed state with ``gamma^k``. With ``truncation="drop"`` they are not sampled, as in the authors'
  code, which needs ``a_{t+n}`` to exist (so ``t + n < T``; an episode of fewer than ``n + 1`` steps gives none).

Tables are indexed by start state in dataset order (episode by episode, aligned with
``EpisodeDataset.state_action_pairs()``); ``sample_index`` lists those that are sampled.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .episodes import EpisodeDataset

TRUNCATION_MODES = ("bootstrap", "drop")


class NStepBatch(NamedTuple):
    """A batch of n-step tuples, one independent batch per ensemble member; leading dims ``(E, B)``.

    ``returns``, ``discounts`` and ``next_action_valid`` are ``(E, B)``; ``next_actions`` are zeros where
    ``next_action_valid`` is False (the episode ended before ``a_{t+k}``). ``indices`` are start-state indices into
    the sampler's tables (e.g. ``sampler.mc_returns[batch.indices]``).
    """

    observations: torch.Tensor
    actions: torch.Tensor
    returns: torch.Tensor
    discounts: torch.Tensor
    next_observations: torch.Tensor
    next_actions: torch.Tensor
    next_action_valid: torch.Tensor
    indices: torch.Tensor


class NStepTables(NamedTuple):
    """Per-start-state n-step tables in numpy (float64 returns), before they go to the device."""

    observations: np.ndarray  # (N + num_episodes, obs_dim): every observation, each episode's final one included
    state_index: np.ndarray  # (N,) row of s_t in ``observations``
    actions: np.ndarray  # (N, act_dim)
    returns: np.ndarray  # (N,) R_t over ``steps`` rewards
    steps: np.ndarray  # (N,) k, the number of rewards summed
    discounts: np.ndarray  # (N,)
    next_index: np.ndarray  # (N,) row of s_{t+k} in ``observations``
    next_action_index: np.ndarray  # (N,) row of a_{t+k} in ``actions``, N (a zero row) where it does not exist
    next_action_valid: np.ndarray  # (N,) bool
    mc_returns: np.ndarray  # (N,) discounted return to the episode end
    mc_truncated: np.ndarray  # (N,) bool: the episode did not end in a terminal, so the MC return is cut
    episode_index: np.ndarray  # (N,)
    timestep: np.ndarray  # (N,)
    sample_index: np.ndarray  # (size,) start states that are sampled


def _check_args(n: int, gamma: float, truncation: str) -> None:
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n (the number of steps) must be a positive int, got {n!r}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")
    if truncation not in TRUNCATION_MODES:
        raise ValueError(f"truncation must be one of {TRUNCATION_MODES}, got {truncation!r}")


def build_nstep_tables(
    dataset: EpisodeDataset, n: int = 10, gamma: float = 0.99, truncation: str = "bootstrap"
) -> NStepTables:
    """Compute the n-step tables of a dataset in numpy (see the module docstring for the rules)."""
    _check_args(n, gamma, truncation)
    lengths = np.array([len(ep) for ep in dataset], dtype=np.int64)
    num_starts = int(lengths.sum())
    first_start = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    first_obs = first_start + np.arange(len(lengths))
    episode = np.repeat(np.arange(len(lengths)), lengths)
    flat = np.arange(num_starts)
    t = flat - first_start[episode]
    length = lengths[episode]
    terminal = np.array([ep.terminal for ep in dataset], dtype=bool)[episode]

    rewards = np.concatenate([ep.rewards for ep in dataset]).astype(np.float64)
    steps = np.minimum(n, length - t)
    returns = np.zeros(num_starts)
    for j in range(n):
        returns += np.where(j < steps, gamma**j * rewards[np.minimum(flat + j, num_starts - 1)], 0.0)
    reaches_end = t + steps == length
    discounts = np.where(terminal & reaches_end, 0.0, np.float64(gamma) ** steps)
    next_action_valid = ~reaches_end
    next_action_index = np.where(next_action_valid, flat + steps, num_starts)

    # MC return by levels: starts within n of the end have G = R; others G_t = R_t + gamma^n G_{t+n}.
    mc_returns = returns.copy()
    level = (length - 1 - t) // n
    order = np.argsort(level, kind="stable")
    bounds = np.searchsorted(level[order], np.arange(1, int(level.max()) + 2))
    gamma_n = np.float64(gamma) ** n
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        idx = order[lo:hi]
        mc_returns[idx] += gamma_n * mc_returns[idx + n]

    if truncation == "bootstrap":
        sample_index = flat
    else:
        sample_index = flat[terminal | (t + n < length)]
    return NStepTables(
        observations=np.concatenate([ep.observations for ep in dataset]),
        state_index=first_obs[episode] + t,
        actions=np.concatenate([ep.actions for ep in dataset]),
        returns=returns,
        steps=steps,
        discounts=discounts,
        next_index=first_obs[episode] + t + steps,
        next_action_index=next_action_index,
        next_action_valid=next_action_valid,
        mc_returns=mc_returns,
        mc_truncated=~terminal,
        episode_index=episode,
        timestep=t,
        sample_index=sample_index,
    )


class NStepSampler:
    """Uniform n-step SARSA sampler over a dataset, with all tables on ``device``.

    Args:
        dataset: the episodes.
        n: number of reward steps (YOEO: 10).
        gamma: discount (YOEO: 0.99).
        truncation: ``"bootstrap"`` (default) or ``"drop"`` (the authors' behaviour); see the module docstring.
        device: where the tables live and sampling happens.
        dtype: floating dtype of observations, actions, returns and discounts.

    Attributes (tensors on ``device``, indexed by start state in dataset order): ``states``, ``actions``,
    ``returns``, ``steps``, ``discounts``, ``state_index`` and ``next_index`` (rows of ``s_t`` and ``s_{t+k}`` in
    ``observations``, which holds every observation including each episode's final one), ``next_action_valid``,
    ``mc_returns``, ``mc_truncated``, ``episode_index``, ``timestep``, ``sample_index``.

    A batch is one gather from a packed table holding each start state's tuple in one row,
    ``[s_t | a_t | R | discount | s_{t+k} | a_{t+k} | next_action_valid]`` (``dtype``; validity as 0/1), and
    views of its columns; the attributes above are separate tensors for everything else.
    """

    def __init__(
        self,
        dataset: EpisodeDataset,
        n: int = 10,
        gamma: float = 0.99,
        truncation: str = "bootstrap",
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        tables = build_nstep_tables(dataset, n=n, gamma=gamma, truncation=truncation)
        if tables.sample_index.size == 0:
            raise ValueError(
                f"dataset {dataset.dataset_id!r} gives no n-step start states with n={n} and "
                f"truncation={truncation!r}: every episode is non-terminal and shorter than n+1 steps "
                "(use truncation='bootstrap' or a smaller n)"
            )
        self.n = int(n)
        self.gamma = float(gamma)
        self.truncation = truncation
        self.device = torch.device(device)
        self.dtype = dtype

        def floats(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=self.device)

        def ints(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.int64, device=self.device)

        def flags(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.bool, device=self.device)

        self.observations = floats(tables.observations)
        self.state_index = ints(tables.state_index)
        self.states = floats(tables.observations[tables.state_index])
        self.actions = floats(tables.actions)
        self._actions_padded = torch.cat([self.actions, self.actions.new_zeros(1, self.actions.shape[1])])
        self.returns = floats(tables.returns)
        self.steps = ints(tables.steps)
        self.discounts = floats(tables.discounts)
        self.next_index = ints(tables.next_index)
        self._next_action_index = ints(tables.next_action_index)
        self.next_action_valid = flags(tables.next_action_valid)
        self.mc_returns = floats(tables.mc_returns)
        self.mc_truncated = flags(tables.mc_truncated)
        self.episode_index = ints(tables.episode_index)
        self.timestep = ints(tables.timestep)
        self.sample_index = ints(tables.sample_index)
        self._samples_all = tables.sample_index.size == tables.returns.size
        self._size = int(tables.sample_index.size)
        self._packed, self._columns = self._pack()

    def _pack(self) -> tuple[torch.Tensor, dict[str, slice]]:
        """The packed tuple table ``(N, width)`` and the column range of each ``NStepBatch`` field in it."""
        fields = {
            "observations": self.states,
            "actions": self.actions,
            "returns": self.returns.unsqueeze(1),
            "discounts": self.discounts.unsqueeze(1),
            "next_observations": self.next_observations,
            "next_actions": self.next_actions,
            "next_action_valid": self.next_action_valid.to(self.dtype).unsqueeze(1),
        }
        columns, start = {}, 0
        for name, values in fields.items():
            columns[name] = slice(start, start + values.shape[1])
            start += values.shape[1]
        return torch.cat(list(fields.values()), dim=1), columns

    @property
    def size(self) -> int:
        """Number of start states that can be sampled."""
        return self._size

    @property
    def num_states(self) -> int:
        """Number of start states in the tables (all (s, a) pairs of the dataset)."""
        return int(self.returns.shape[0])

    @property
    def next_actions(self) -> torch.Tensor:
        """``a_{t+k}`` per start state, zeros where it does not exist (see ``next_action_valid``)."""
        return self._actions_padded[self._next_action_index]

    @property
    def next_observations(self) -> torch.Tensor:
        """``s_{t+k}`` per start state."""
        return self.observations[self.next_index]

    def gather(self, indices: torch.Tensor) -> NStepBatch:
        """The tuples at the given start-state indices (any shape), as an ``NStepBatch`` of that leading shape.

        One gather of packed rows; the fields are views of its columns (not contiguous), except
        ``next_action_valid``, a comparison of its column.
        """
        rows = self._packed[indices]
        columns = self._columns
        return NStepBatch(
            observations=rows[..., columns["observations"]],
            actions=rows[..., columns["actions"]],
            returns=rows[..., columns["returns"].start],
            discounts=rows[..., columns["discounts"].start],
            next_observations=rows[..., columns["next_observations"]],
            next_actions=rows[..., columns["next_actions"]],
            next_action_valid=rows[..., columns["next_action_valid"].start] > 0.5,
            indices=indices,
        )

    def sample(
        self, batch_size: int, ensemble_size: int = 1, generator: torch.Generator | None = None
    ) -> NStepBatch:
        """Draw ``ensemble_size`` independent uniform batches (with replacement) of ``batch_size`` tuples each.

        Only device-side ops (``torch.randint`` and indexing), so the call can be captured in a CUDA graph. With
        ``generator=None`` torch's default generator for the device is used.
        """
        return self.gather(self.draw_indices(batch_size, ensemble_size, generator))

    def draw_indices(
        self, batch_size: int, ensemble_size: int = 1, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The ``(ensemble_size, batch_size)`` start-state indices that :meth:`sample` gathers: uniform draws, with
        replacement, over the sampled states (device-side, capture-safe)."""
        if batch_size < 1 or ensemble_size < 1:
            raise ValueError(f"batch_size and ensemble_size must be >= 1, got {batch_size}, {ensemble_size}")
        draws = torch.randint(
            self._size, (ensemble_size, batch_size), device=self.device, generator=generator
        )
        return draws if self._samples_all else self.sample_index[draws]
