"""Gymnasium-ready YOEO policies and critic: ``ActorPolicy`` (pi_phi), ``NonParametricPolicy`` (pi~), ``Critic``,
and the behaviour-cloning baseline ``BCPolicy`` (:mod:`yoeo_policies.bc`).

All of them share the input handling: an observation (flat NumPy/torch vector, or a gymnasium ``Dict`` observation
flattened by the stored adapter) is checked for shape, dtype and finiteness before anything is computed, and a bad
one raises ``ValueError`` naming the problem. NumPy in gives NumPy out (actions of the action space's dtype);
torch in gives torch out (float32, on the input's device). The networks act in [-1, 1]^|A|; actions are mapped to
the action space's bounds by ``a_env = low + (a + 1) / 2 (high - low)`` and back for the critic.

Policies built by :func:`policies_from_learner` share the learner's modules: they see its live weights, and
``.to(device)`` moves those modules in place.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Hashable, Mapping, Sequence, TypeVar

import gymnasium as gym
import numpy as np
import torch

from .algorithm import YOEOLearner
from .bc import BCLearner, load_bc_checkpoint, save_bc_checkpoint
from .checkpoint import CheckpointMetadata, DatasetRecord, load_checkpoint, require_modules, save_checkpoint
from .data.adapters import IdentityAdapter, ObservationAdapter, adapter_for_space, adapter_from_json
from .data.episodes import EpisodeDataset
from .neighbours import ExactIndex, NeighbourIndex, build_index

Array = np.ndarray | torch.Tensor
_P = TypeVar("_P", bound="_LearnerPolicy")


class DatasetError(ValueError):
    """The dataset a non-parametric policy draws its candidates from is missing or is not the recorded one."""


def _dtype_kind(x: Array) -> str:
    if isinstance(x, torch.Tensor):
        if x.dtype == torch.bool:
            return "b"
        if x.is_complex():
            return "c"
        if x.is_floating_point():
            return "f"
        return "u" if x.dtype == torch.uint8 else "i"
    return np.asarray(x).dtype.kind


def _dtype_name(x: Array) -> str:
    return str(x.dtype).replace("torch.", "")


def _check_dtype(x: Array, space_dtype: np.dtype, what: str) -> None:
    allowed = {"f"} if np.dtype(space_dtype).kind == "f" else {"f", "i", "u"}
    kind = _dtype_kind(x)
    if kind not in allowed:
        need = "floating-point" if allowed == {"f"} else "numeric"
        raise ValueError(
            f"{what} has dtype {_dtype_name(x)}, but the observation space is {np.dtype(space_dtype).name}: "
            f"pass {need} values"
        )


def _as_array(x: Any, what: str) -> Array:
    if isinstance(x, torch.Tensor):
        return x
    try:
        return np.asarray(x)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{what} cannot be read as an array: {exc}") from exc


class _ActionBox:
    """The affine map between the normalised box [-1, 1]^|A| and a finite ``Box`` action space."""

    def __init__(self, space: gym.spaces.Box) -> None:
        self.space = space
        self.dtype = np.dtype(space.dtype)
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        self.low_out = np.asarray(space.low, dtype=self.dtype)
        self.high_out = np.asarray(space.high, dtype=self.dtype)
        low32, high32 = self.low.astype(np.float32), self.high.astype(np.float32)
        # float32 bounds for torch outputs, rounded inwards so that clamped actions stay inside the float64 box
        low32 = np.where(low32 < self.low, np.nextafter(low32, np.float32(np.inf)), low32)
        high32 = np.where(high32 > self.high, np.nextafter(high32, np.float32(-np.inf)), high32)
        self._torch = {"low": torch.from_numpy(self.low.astype(np.float32)),
                       "high": torch.from_numpy(self.high.astype(np.float32)),
                       "low_in": torch.from_numpy(low32), "high_in": torch.from_numpy(high32)}
        self._on_device: dict[tuple[str, torch.device], torch.Tensor] = {}
        # [-1, 1] bounds (the locomotion and Adroit tasks): the affine map is the identity, only the clamp remains
        self._unit_box = bool(np.all(self.low == -1.0) and np.all(self.high == 1.0))

    def _t(self, name: str, like: torch.Tensor) -> torch.Tensor:
        """Bound ``name`` on ``like``'s device, copied there once (a per-call copy would make every CUDA step
        wait on a host transfer, and could not be recorded in a CUDA graph)."""
        key = (name, like.device)
        cached = self._on_device.get(key)
        if cached is None:
            cached = self._on_device[key] = self._torch[name].to(like.device)
        return cached

    def to_env_numpy(self, normalised: np.ndarray) -> np.ndarray:
        actions = self.low + (normalised.astype(np.float64) + 1.0) / 2.0 * (self.high - self.low)
        return self.clip_numpy(actions)

    def clip_numpy(self, actions: np.ndarray) -> np.ndarray:
        if self.dtype.kind in "iu":
            actions = np.rint(actions)
        return np.clip(actions.astype(self.dtype), self.low_out, self.high_out)

    def to_env_torch(self, normalised: torch.Tensor) -> torch.Tensor:
        if self._unit_box:
            return self.clip_torch(normalised)
        low, high = self._t("low", normalised), self._t("high", normalised)
        return self.clip_torch(low + (normalised.float() + 1.0) / 2.0 * (high - low))

    def clip_torch(self, actions: torch.Tensor) -> torch.Tensor:
        return torch.clamp(actions.float(), self._t("low_in", actions), self._t("high_in", actions))

    def to_normalised(self, actions: Array) -> torch.Tensor:
        if isinstance(actions, torch.Tensor):
            low, high = self._t("low", actions), self._t("high", actions)
            return 2.0 * (actions.float() - low) / (high - low) - 1.0
        normalised = 2.0 * (actions.astype(np.float64) - self.low) / (self.high - self.low) - 1.0
        return torch.from_numpy(normalised.astype(np.float32))


def _default_spaces(obs_dim: int, act_dim: int) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    return (gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32))


def _first(*spaces: gym.Space | None) -> gym.Space:
    return next(space for space in spaces if space is not None)


class _LearnerPolicy:
    """Shared state and input handling of the policies and the critic: spaces, adapter, device, checkpointing."""

    #: The networks this class reads; the YOEO classes refuse a BC network (whose actor expects standardised input).
    _learner_type: type = YOEOLearner
    #: The YOEO networks it uses; a learner from a slim checkpoint without one of them is refused.
    _required_modules: tuple[str, ...] = ()

    def __init__(
        self,
        learner: YOEOLearner | BCLearner,
        *,
        env_id: str | None = None,
        observation_space: gym.Space | None = None,
        action_space: gym.Space | None = None,
        adapter: ObservationAdapter | Mapping[str, Any] | None = None,
        metadata: CheckpointMetadata | Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(learner, self._learner_type):
            other = "BCPolicy" if isinstance(learner, BCLearner) else "ActorPolicy, NonParametricPolicy or Critic"
            raise TypeError(f"{type(self).__name__} needs a {self._learner_type.__name__}, got "
                            f"{type(learner).__name__}; use {other}")
        require_modules(learner, self._required_modules, type(self).__name__)
        meta = CheckpointMetadata.coerce(metadata)
        default_obs, default_act = _default_spaces(learner.obs_dim, learner.act_dim)
        self.learner = learner
        self.env_id = env_id if env_id is not None else meta.env_id
        self.observation_space = _first(observation_space, meta.observation_space, default_obs)
        self.action_space = _first(action_space, meta.action_space, default_act)
        if adapter is None:
            adapter = meta.adapter
        self.adapter = adapter if isinstance(adapter, ObservationAdapter) else adapter_from_json(adapter)
        if isinstance(self.observation_space, gym.spaces.Dict) and isinstance(self.adapter, IdentityAdapter):
            self.adapter = adapter_for_space(self.observation_space)
        self._check_spaces()
        self._actions = _ActionBox(self.action_space)
        self.metadata = CheckpointMetadata(
            env_id=self.env_id, observation_space=self.observation_space, action_space=self.action_space,
            adapter=self.adapter.to_json(), dataset=meta.dataset, training=dict(meta.training),
            extra=dict(meta.extra), versions=dict(meta.versions),
        )

    def _check_spaces(self) -> None:
        obs_dim, act_dim = self.learner.obs_dim, self.learner.act_dim
        space = self.action_space
        if not isinstance(space, gym.spaces.Box) or tuple(space.shape) != (act_dim,):
            raise ValueError(f"action_space must be a Box of shape ({act_dim},), got {space}")
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high)) and np.all(space.high > space.low)):
            raise ValueError(f"action_space needs finite bounds with high > low to rescale actions, got {space}")
        if self.adapter.flat_dim not in (None, obs_dim):
            raise ValueError(
                f"the observation adapter gives {self.adapter.flat_dim} features, the networks read {obs_dim}"
            )
        obs_space = self.observation_space
        if isinstance(obs_space, gym.spaces.Box):
            if tuple(obs_space.shape) != (obs_dim,):
                raise ValueError(f"observation_space must be a Box of shape ({obs_dim},), got {obs_space}")
            if not isinstance(self.adapter, IdentityAdapter):
                raise ValueError(f"a flat Box observation space needs the identity adapter, got {self.adapter}")
        elif not isinstance(obs_space, gym.spaces.Dict):
            raise ValueError(f"observation_space must be a Box or a Dict of Boxes, got {type(obs_space).__name__}")

    # ------------------------------------------------------------------ device
    @property
    def device(self) -> torch.device:
        """The device of the networks."""
        return next(self.learner.parameters()).device

    def to(self: _P, device: str | torch.device) -> _P:
        """Move the networks (shared with the learner) to ``device``; returns ``self``."""
        self.learner.to(device)
        return self

    def reset(self) -> None:
        """Start of an episode; the YOEO policies are memoryless, so this does nothing."""

    # ------------------------------------------------------------------ inputs
    def _leaf_dtypes(self, obs: Mapping[str, Any], space: gym.spaces.Dict, prefix: str) -> None:
        for key, sub in space.spaces.items():
            if key not in obs:
                continue  # the adapter reports missing keys with the full list
            name = f"{prefix}/{key}" if prefix else str(key)
            if isinstance(sub, gym.spaces.Dict):
                if isinstance(obs[key], Mapping):
                    self._leaf_dtypes(obs[key], sub, name)
            elif isinstance(sub, gym.spaces.Box):
                _check_dtype(_as_array(obs[key], f"observation leaf {name!r}"), sub.dtype, f"observation leaf {name!r}")

    def _observations(self, obs: Any, batched: bool | None,
                      check_finite: bool = True) -> tuple[torch.Tensor, bool, torch.device | None]:
        """Checked flat float32 observations ``(B, obs_dim)`` on the networks' device.

        Returns the tensor, whether the input was a batch, and the input's torch device (``None`` for NumPy).
        ``check_finite=False`` leaves out the NaN/inf check (for a CUDA tensor it waits for the GPU).
        """
        obs_dim = self.learner.obs_dim
        if isinstance(obs, Mapping):
            if isinstance(self.observation_space, gym.spaces.Dict):
                self._leaf_dtypes(obs, self.observation_space, "")
            try:
                flat = self.adapter(obs)
            except (KeyError, TypeError) as exc:
                raise ValueError(f"observation does not match the observation space: {exc}") from exc
            in_device = next((v.device for v in _leaves(obs) if isinstance(v, torch.Tensor)), None)
        else:
            if not isinstance(self.adapter, IdentityAdapter):
                raise ValueError(
                    f"this policy reads dict observations with keys {self.adapter.to_json().get('leaves')!r}; "
                    f"got {type(obs).__name__}"
                )
            flat = _as_array(obs, "observation")
            _check_dtype(flat, self.observation_space.dtype, "observation")
            in_device = flat.device if isinstance(flat, torch.Tensor) else None
        if flat.ndim not in (1, 2) or flat.shape[-1] != obs_dim:
            raise ValueError(
                f"observation has shape {tuple(flat.shape)} after flattening; expected ({obs_dim},) for one "
                f"observation or (B, {obs_dim}) for a batch"
            )
        is_batch = flat.ndim == 2
        if batched is True and not is_batch:
            raise ValueError(
                f"expected a batch of shape (B, {obs_dim}), got one observation of shape {tuple(flat.shape)}"
            )
        if batched is False and is_batch:
            raise ValueError(
                f"expected one observation of shape ({obs_dim},), got a batch of shape {tuple(flat.shape)}; "
                "use act() or predict() for batches"
            )
        if isinstance(flat, torch.Tensor):
            tensor = flat.detach().to(device=self.device, dtype=torch.float32)
            finite = not check_finite or bool(torch.isfinite(tensor).all())
        else:
            array = np.asarray(flat, dtype=np.float32)
            finite = not check_finite or bool(np.isfinite(array).all())
            tensor = torch.from_numpy(array).to(self.device)
        if not finite:
            raise ValueError("observation contains NaN or infinite values (after conversion to float32)")
        return (tensor if is_batch else tensor.unsqueeze(0)), is_batch, in_device

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, directory: str | os.PathLike[str], include_optimizer: bool = False) -> Path:
        """Write the learner and this object's metadata as a checkpoint directory (see :mod:`.checkpoint`); a
        learner loaded from a slim checkpoint is written slim again (the networks it has)."""
        return save_checkpoint(directory, self.learner, self.metadata, include_optimizer=include_optimizer)


def _leaves(obs: Mapping[str, Any]) -> list[Any]:
    out: list[Any] = []
    for value in obs.values():
        out.extend(_leaves(value) if isinstance(value, Mapping) else [value])
    return out


class _Policy(_LearnerPolicy):
    """The policy interface: ``__call__``, ``act``, SB3-style ``predict``."""

    #: ``act(batch, check_finite=False)`` on a CUDA tensor is a fixed sequence of device ops (no host reads, no
    #: host-side state), so the warp evaluation backend may record it in a CUDA graph with the env step.
    cuda_graph_safe = True

    def _act(self, obs: torch.Tensor, as_torch: bool) -> Array:
        """Actions ``(B, act_dim)`` for checked observations: torch float32 or NumPy of the space's dtype."""
        raise NotImplementedError

    def _env_actions(self, normalised: torch.Tensor, as_torch: bool) -> Array:
        """Network actions in [-1, 1]^|A| mapped to the action space: torch float32, or NumPy of its dtype."""
        if as_torch:
            return self._actions.to_env_torch(normalised)
        return self._actions.to_env_numpy(normalised.cpu().numpy())

    def _run(self, obs: Any, batched: bool | None, check_finite: bool = True) -> Array:
        tensor, is_batch, in_device = self._observations(obs, batched, check_finite)
        with torch.no_grad():
            actions = self._act(tensor, as_torch=in_device is not None)
        if isinstance(actions, torch.Tensor):
            actions = actions.to(in_device)
        return actions if is_batch else actions[0]

    def __call__(self, obs: Any) -> Array:
        """The action for one observation (NumPy in, NumPy action of ``action_space.dtype`` out)."""
        return self._run(obs, batched=False)

    def act(self, obs_batch: Any, *, check_finite: bool = True) -> Array:
        """Actions ``(B, act_dim)`` for a batch; torch in gives float32 torch out on the input's device.

        Shape and dtype are always checked. ``check_finite=False`` skips the NaN/inf check of the observations,
        which for a CUDA tensor makes the host wait for the GPU; the warp evaluation backend passes it, since it
        only hands out finite observations (a world that goes non-finite is frozen at its last finite one).
        """
        return self._run(obs_batch, batched=True, check_finite=check_finite)

    @property
    def stack_key(self) -> Hashable | None:
        """Equal for policies that :meth:`stack` can evaluate as one batched pass (a packed evaluation on the warp
        backend uses it); ``None``: this policy does not stack. Actor and BC policies of one network shape, device,
        action space and adapter stack with each other (:func:`yoeo_policies.stacking.stack_key`)."""
        from .stacking import stack_key

        return stack_key(self)

    def stack(self, policies: Sequence["_Policy"]) -> Any:
        """``policies`` (this one among them, all of one :attr:`stack_key`) as one policy acting on their blocks of
        observations one after another (:class:`yoeo_policies.stacking.StackedActorPolicies`)."""
        from .stacking import StackedActorPolicies

        return StackedActorPolicies(policies)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Array, Any]:
        """Stable-Baselines3 interface: one observation or a batch; returns ``(action, state)``.

        The policies are deterministic and memoryless: ``deterministic`` and ``episode_start`` are accepted
        for compatibility and ``state`` is handed back unchanged.
        """
        return self._run(observation, batched=None), state

    @classmethod
    def from_pretrained(cls: type[_P], directory: str | os.PathLike[str], device: str | torch.device = "cpu",
                        **kwargs: Any) -> _P:
        """Load a checkpoint directory written by ``save_pretrained`` or the trainer."""
        learner, metadata = load_checkpoint(directory, device=device)
        return cls(learner, metadata=metadata, **kwargs)


class ActorPolicy(_Policy):
    """The parametric policy ``pi_phi(s)``: the deterministic actor, rescaled to the action space.

    Args:
        learner: holds the actor (``learner.actor``).
        env_id / observation_space / action_space / adapter: override the values in ``metadata``.
        metadata: environment, spaces, adapter, dataset and progress, as stored in a checkpoint.

    A slim checkpoint (``q`` and ``actor``, or ``actor`` alone) is enough; one without the actor is refused with
    :class:`~yoeo_policies.checkpoint.MissingModuleError`.
    """

    _required_modules = ("actor",)

    def _act(self, obs: torch.Tensor, as_torch: bool) -> Array:
        return self._env_actions(self.learner.actor(obs), as_torch)


class BCPolicy(_Policy):
    """The behaviour-cloning baseline: ``tanh(MLP((s - mu) / sigma))`` (:class:`~yoeo_policies.bc.BCLearner`),
    rescaled to the action space.

    The interface is :class:`ActorPolicy`'s: ``__call__`` for one observation, ``act`` for a batch, ``predict``,
    ``reset``, NumPy or torch in and out, ``Dict`` observations through the stored adapter, ``env_id`` and the
    spaces. It loads BC checkpoints only (YOEO's loaders refuse them, and it refuses YOEO's).

    Args:
        learner: the BC network.
        env_id / observation_space / action_space / adapter / metadata: as for :class:`ActorPolicy`.
    """

    _learner_type = BCLearner

    def _act(self, obs: torch.Tensor, as_torch: bool) -> Array:
        return self._env_actions(self.learner(obs), as_torch)

    def save_pretrained(self, directory: str | os.PathLike[str], include_optimizer: bool = False) -> Path:
        """Write the network and this object's metadata as a BC checkpoint directory."""
        return save_bc_checkpoint(directory, self.learner, self.metadata, include_optimizer=include_optimizer)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike[str], device: str | torch.device = "cpu",
                        **kwargs: Any) -> "BCPolicy":
        """Load a BC checkpoint directory (``train_bc``'s ``checkpoint/`` or ``save_pretrained``'s).

        Raises:
            AlgorithmMismatchError: a YOEO checkpoint.
            CheckpointError: a missing or damaged checkpoint.
        """
        learner, metadata = load_bc_checkpoint(directory, device=device)
        return cls(learner, metadata=metadata, **kwargs)


class NonParametricPolicy(_Policy):
    """The non-parametric policy pi~: the dataset action with the highest ``min_e Q_e(s, a)`` among the actions
    of the ``num_neighbours`` dataset states nearest to ``s`` (raw-state Euclidean).

    All candidates of a batch are scored in one Q pass (in chunks of ``max_candidates_per_pass`` pairs). The
    returned action is the dataset action itself (clipped to the action space's bounds, which leaves actions
    inside them unchanged).

    Args:
        learner: holds the Q ensemble (``learner.q``).
        dataset: the candidates: ``dataset.state_action_pairs()``; its observations are the adapter's output.
        num_neighbours: k; default ``learner.config.nonparametric.num_neighbours`` (100).
        index: ``"auto"`` (exact on CUDA, approximate IVF on the CPU), ``"exact"``, ``"ivf"`` or ``"hnsw"``;
            default ``learner.config.nonparametric.index``.
        env_id / observation_space / action_space / adapter / metadata: as for :class:`ActorPolicy`; the
            adapter defaults to the dataset's.

    It uses only the Q ensemble: a slim checkpoint holding ``q`` is enough.
    """

    max_candidates_per_pass = 1 << 16
    _required_modules = ("q",)

    def __init__(
        self,
        learner: YOEOLearner,
        dataset: EpisodeDataset,
        *,
        num_neighbours: int | None = None,
        index: str | None = None,
        env_id: str | None = None,
        observation_space: gym.Space | None = None,
        action_space: gym.Space | None = None,
        adapter: ObservationAdapter | Mapping[str, Any] | None = None,
        metadata: CheckpointMetadata | Mapping[str, Any] | None = None,
        dataset_record: DatasetRecord | None = None,
    ) -> None:
        if adapter is None and metadata is None:
            adapter = dataset.adapter
        super().__init__(learner, env_id=env_id or dataset.env_id, observation_space=observation_space,
                         action_space=action_space, adapter=adapter, metadata=metadata)
        if (dataset.obs_dim, dataset.act_dim) != (learner.obs_dim, learner.act_dim):
            raise DatasetError(
                f"dataset {dataset.dataset_id!r} has obs/act dims {dataset.obs_dim}/{dataset.act_dim}, the networks "
                f"{learner.obs_dim}/{learner.act_dim}"
            )
        dataset_adapter = adapter_from_json(dataset.adapter)
        same_kind = type(dataset_adapter) is type(self.adapter)
        if not same_kind or dataset_adapter.flat_dim not in (None, self.adapter.flat_dim):
            raise DatasetError(f"dataset {dataset.dataset_id!r} was flattened by {dataset_adapter}, the policy uses "
                               f"{self.adapter}")
        config = learner.config.nonparametric
        self.num_neighbours = int(num_neighbours or config.num_neighbours)
        self.index_kind = index or config.index
        self.metadata.dataset = dataset_record or DatasetRecord.from_dataset(dataset)
        self.candidate_dataset: DatasetRecord | None = None
        """The dataset the candidates come from when it is not the recorded one (``verify_dataset=False``)."""
        states, actions = dataset.state_action_pairs()
        self._states = states
        self._actions_np = actions
        self._place(self.device)

    @property
    def dataset_record(self) -> DatasetRecord:
        """Id, sha256, size and source of the dataset the candidates come from."""
        assert self.metadata.dataset is not None
        return self.metadata.dataset

    def _place(self, device: torch.device) -> None:
        # a CPU-only index kind asked for explicitly stays on the CPU and its answers move to ``device``
        index_device = device if self.index_kind in ("auto", "exact") else torch.device("cpu")
        self.index: NeighbourIndex = build_index(self._states, self.index_kind, index_device)  # type: ignore[arg-type]
        self._candidates = self._actions.to_normalised(self._actions_np).to(device)
        self._actions_t = torch.from_numpy(self._actions_np).to(device)

    def to(self, device: str | torch.device) -> "NonParametricPolicy":
        """Move the networks (shared with the learner) and the candidates to ``device``; rebuilds the index."""
        previous = self.device
        super().to(device)
        if self.device != previous:
            self._place(self.device)
        return self

    @property
    def cuda_graph_safe(self) -> bool:  # type: ignore[override]
        """True when the exact index searches on the networks' device (faiss and hnswlib go through the host)."""
        return isinstance(self.index, ExactIndex) and self.index.device == self.device

    def candidate_indices(self, obs: torch.Tensor) -> torch.Tensor:
        """Dataset indices ``(B, k)`` of the nearest states to checked flat observations ``(B, obs_dim)``."""
        return self.index.search(obs, self.num_neighbours).to(obs.device)

    def select(self, obs: torch.Tensor) -> torch.Tensor:
        """Dataset indices ``(B,)`` of the chosen actions: argmax over the candidates of ``min_e Q_e(s, a)``."""
        neighbours = self.candidate_indices(obs)
        batch, k = neighbours.shape
        rows = max(1, self.max_candidates_per_pass // k)
        chosen = []
        for start in range(0, batch, rows):
            idx = neighbours[start:start + rows]
            states = obs[start:start + rows].unsqueeze(1).expand(-1, k, -1)
            q_min = self.learner.q.min_members(states, self._candidates[idx])
            chosen.append(idx.gather(1, q_min.argmax(dim=1, keepdim=True)).squeeze(1))
        return torch.cat(chosen)

    def _act(self, obs: torch.Tensor, as_torch: bool) -> Array:
        chosen = self.select(obs)
        if as_torch:
            return self._actions.clip_torch(self._actions_t[chosen])
        return self._actions.clip_numpy(self._actions_np[chosen.cpu().numpy()])

    @classmethod
    def from_pretrained(  # type: ignore[override]
        cls,
        directory: str | os.PathLike[str],
        dataset: EpisodeDataset | None = None,
        device: str | torch.device = "cpu",
        verify_dataset: bool = True,
        **kwargs: Any,
    ) -> "NonParametricPolicy":
        """Load a checkpoint and rebuild the candidate index from the recorded dataset.

        Args:
            directory: a checkpoint directory.
            dataset: the training dataset; when ``None`` the recorded source is loaded (a local Minari dataset,
                or the recorded D4RL HDF5 file).
            device: where the networks and the index go.
            verify_dataset: require the dataset's sha256 to be the recorded one. ``False`` also accepts another
                generation of the same dataset id and size (``yoeo datasets generate`` on another machine gives
                data that differ in floating point, see :data:`REGENERATION_NOTE`), with a warning;
                :attr:`candidate_dataset` then records what the candidates come from.
            **kwargs: ``num_neighbours``, ``index``.

        Raises:
            DatasetError: no dataset given and the recorded one cannot be found, a dataset whose sha256 differs
                from the recorded one (with ``verify_dataset=False``: of another id or size).
        """
        learner, metadata = load_checkpoint(directory, device=device)
        record = metadata.dataset
        unverified: DatasetRecord | None = None
        if record is None:
            if dataset is None:
                raise DatasetError(f"checkpoint {directory} records no dataset; pass the training dataset with "
                                   "NonParametricPolicy.from_pretrained(directory, dataset=...)")
        else:
            if dataset is None:
                dataset = _load_recorded_dataset(record, Path(directory))
            digest = dataset.sha256()
            if digest != record.sha256:
                unverified = _accept_other_generation(dataset, digest, record, Path(directory), verify_dataset)
        policy = cls(learner, dataset, metadata=metadata, dataset_record=record, **kwargs)
        policy.candidate_dataset = unverified
        return policy


REGENERATION_NOTE = (
    "A dataset generated by this project is reproducible bit for bit only with the same CPU and package versions: "
    "generated on another machine it holds the same number of transitions from the same recipe and behaviour "
    "policy, but its floating-point values (and so its sha256) differ.")
"""Why a regenerated dataset can fail the non-parametric policy's sha256 check, and what ``verify_dataset`` is for."""


def _accept_other_generation(dataset: EpisodeDataset, digest: str, record: DatasetRecord, directory: Path,
                             verify: bool) -> DatasetRecord:
    """The record of ``dataset`` when ``verify`` is off and it is another generation of the recorded dataset (same
    id and size), with a warning; otherwise the ``DatasetError`` that says what differs."""
    found = (f"dataset {dataset.dataset_id!r} (sha256 {digest}, {dataset.num_transitions} transitions) is not the "
             f"one checkpoint {directory} was trained on: {record.id!r} (sha256 {record.sha256}, "
             f"{record.num_transitions} transitions)")
    if verify:
        raise DatasetError(f"{found}. {REGENERATION_NOTE} To draw the candidates from such a regeneration, load "
                           "with verify_dataset=False (yoeo quickstart/evaluate: --unverified-dataset).")
    if (dataset.dataset_id, dataset.num_transitions) != (record.id, record.num_transitions):
        raise DatasetError(f"{found}; verify_dataset=False accepts only another generation of the same dataset "
                           "(the same id and number of transitions)")
    warnings.warn(f"{found}: using it as another generation of the same dataset (verify_dataset=False)",
                  UnverifiedDatasetWarning, stacklevel=3)
    return DatasetRecord.from_dataset(dataset)


class UnverifiedDatasetWarning(UserWarning):
    """The non-parametric policy draws its candidates from another generation of its training dataset."""


def _load_recorded_dataset(record: DatasetRecord, directory: Path) -> EpisodeDataset:
    """The dataset a checkpoint records, from its local source, or a ``DatasetError`` that says how to pass it."""
    source = record.source or {}
    attempts: list[str] = []
    fmt = source.get("format")
    if fmt == "d4rl_hdf5" and source.get("path"):
        path = Path(source["path"])
        if path.is_file():
            from .data.sources import load_d4rl_hdf5

            filler = source.get("terminal_next_observation")
            return load_d4rl_hdf5(path, env_id=source.get("env_id"), dataset_id=record.id,
                                  terminal_next_observation=filler if filler in ("copy", "zeros") else "copy")
        attempts.append(f"D4RL file {path} does not exist")
    minari_id = source.get("id") if fmt == "minari" else (record.id if not source and "/" in record.id else None)
    if minari_id:
        try:
            from .data.sources import load_minari

            return load_minari(minari_id, download=False)
        except (ImportError, OSError, ValueError) as exc:
            attempts.append(f"Minari dataset {minari_id!r}: {exc}")
    tried = "; ".join(attempts) if attempts else f"the checkpoint records no loadable source ({source or None})"
    loader = f"load_minari({minari_id!r})" if minari_id else "load_minari(id) or load_d4rl_hdf5(path)"
    from .generation.manifest import regenerate_command

    command = regenerate_command(record.id)
    make = (f"It is a dataset generated by this project: make it again with `{command}` (it lands in the local "
            "Minari store, where this loader finds it), or pass it explicitly: " if command else
            "Pass that dataset explicitly: ")
    raise DatasetError(
        f"the non-parametric policy in {directory} draws its candidates from dataset {record.id!r} "
        f"(sha256 {record.sha256}, {record.num_transitions} transitions), which could not be loaded: {tried}. "
        f"{make}NonParametricPolicy.from_pretrained({str(directory)!r}, dataset=ds) (or load_policy(..., "
        f"kind='nonparametric', dataset=ds)) with ds from yoeo_policies.data.{loader}, a pack "
        "(yoeo_policies.data.pack.read_pack) or any EpisodeDataset of the same content."
    )


class Critic(_LearnerPolicy):
    """YOEO's value estimates: per-member ``Q_e(s, a)``, ``min_e Q_e(s, a)`` and the quantiles of ``Y_e(s)``.

    Observations are handled as by the policies; actions are in the action space's units (mapped to the
    normalised box before the Q networks). NumPy in gives float32 NumPy out, torch in gives torch out on the
    input's device. For one observation the batch dimension is dropped.

    A slim checkpoint (published without the value ensemble) gives the Q values; :meth:`value_quantiles` then
    raises :class:`~yoeo_policies.checkpoint.MissingModuleError`, which says where the full checkpoint is.
    """

    _required_modules = ("q",)

    def _actions_in(self, actions: Any, batch: int, is_batch: bool) -> torch.Tensor:
        act_dim = self.learner.act_dim
        arr = _as_array(actions, "actions")
        kind = _dtype_kind(arr)
        if kind not in "fiu":
            raise ValueError(f"actions have dtype {_dtype_name(arr)}; pass floating-point values")
        expected = (batch, act_dim) if is_batch else (act_dim,)
        if tuple(arr.shape) != expected:
            raise ValueError(f"actions have shape {tuple(arr.shape)}, expected {expected} for these observations")
        normalised = self._actions.to_normalised(arr if isinstance(arr, torch.Tensor) else np.asarray(arr))
        normalised = normalised.to(self.device).reshape(batch, act_dim)
        if not bool(torch.isfinite(normalised).all()):
            raise ValueError("actions contain NaN or infinite values")
        return normalised

    def _out(self, values: torch.Tensor, is_batch: bool, in_device: torch.device | None, batch_axis: int) -> Array:
        if not is_batch:
            values = values.select(batch_axis, 0)
        if in_device is not None:
            return values.to(in_device)
        return values.cpu().numpy()

    @torch.no_grad()
    def q_values(self, obs: Any, actions: Any) -> Array:
        """Every member's ``Q_e(s, a)``: ``(E, B)`` for a batch, ``(E,)`` for one observation."""
        tensor, is_batch, in_device = self._observations(obs, None)
        normalised = self._actions_in(actions, tensor.shape[0], is_batch)
        return self._out(self.learner.q.all_members(tensor, normalised), is_batch, in_device, 1)

    @torch.no_grad()
    def min_q(self, obs: Any, actions: Any) -> Array:
        """The ensemble's pessimistic estimate ``min_e Q_e(s, a)``: ``(B,)`` or a scalar array."""
        tensor, is_batch, in_device = self._observations(obs, None)
        normalised = self._actions_in(actions, tensor.shape[0], is_batch)
        return self._out(self.learner.q.min_members(tensor, normalised), is_batch, in_device, 0)

    @torch.no_grad()
    def value_quantiles(self, obs: Any, taus: Sequence[float] | Array) -> Array:
        """``Y_e(s; tau)`` for every member and level: ``(E, B, N)`` for a batch, ``(E, N)`` for one observation.

        Raises:
            MissingModuleError: the critic was loaded from a slim checkpoint, which has no value ensemble.
        """
        require_modules(self.learner, ("value",), "Critic.value_quantiles")
        tensor, is_batch, in_device = self._observations(obs, None)
        levels = torch.as_tensor(np.asarray(taus.detach().cpu() if isinstance(taus, torch.Tensor) else taus,
                                            dtype=np.float64))
        if levels.ndim != 1 or levels.numel() == 0 or not bool(((levels >= 0) & (levels <= 1)).all()):
            raise ValueError(f"taus must be a non-empty 1-D sequence of levels in [0, 1], got {taus!r}")
        members, batch = self.learner.value.ensemble_size, tensor.shape[0]
        grid = levels.to(device=self.device, dtype=torch.float32).expand(members, batch, -1)
        states = tensor.unsqueeze(0).expand(members, -1, -1)
        return self._out(self.learner.value(states, grid), is_batch, in_device, 1)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike[str], device: str | torch.device = "cpu") -> "Critic":
        """Load a checkpoint directory."""
        learner, metadata = load_checkpoint(directory, device=device)
        return cls(learner, metadata=metadata)


def policies_from_learner(
    learner: YOEOLearner,
    dataset: EpisodeDataset,
    env_id: str | None,
    observation_space: gym.Space | None,
    action_space: gym.Space | None,
) -> tuple[ActorPolicy, NonParametricPolicy, Critic]:
    """The actor policy, the non-parametric policy and the critic of a (trained) learner, sharing its modules."""
    metadata = CheckpointMetadata(env_id=env_id or dataset.env_id, observation_space=observation_space,
                                  action_space=action_space, adapter=dict(dataset.adapter),
                                  dataset=DatasetRecord.from_dataset(dataset))
    nonparametric = NonParametricPolicy(learner, dataset, metadata=metadata, dataset_record=metadata.dataset)
    actor = ActorPolicy(learner, metadata=nonparametric.metadata)
    critic = Critic(learner, metadata=nonparametric.metadata)
    return actor, nonparametric, critic
