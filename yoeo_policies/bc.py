"""Behaviour cloning (BC), the baseline YOEO is compared with: YOEO's actor network regressed onto the data's actions.

The policy is ``pi(s) = tanh(MLP((s - mu) / sigma))`` with YOEO's actor network (256-256, swish, tanh output;
:class:`~yoeo_policies.nn.DeterministicActor`). Each step draws a uniform minibatch of dataset pairs ``(s, a)`` and
takes one Adam step on

    L(phi) = mean_(s, a) |pi_phi(s) - a|^2

with the actions normalised to [-1, 1]^|A| by the action space's bounds, as YOEO's networks see them. This is CORL's
BC (``any_percent_bc.py`` with ``frac = 1``: all of the data, and its state standardisation; ``mu`` and ``sigma``
are kept in the network, so the policy reads raw observations). Where YOEO's actor configuration says something
(widths, learning rate, Adam epsilon) the defaults are YOEO's, so that the two differ in their objective only.

A BC checkpoint is a :mod:`yoeo_policies.checkpoint` directory whose ``config.json`` records ``"algorithm": "bc"``
and a ``bc_config``; load it with :class:`yoeo_policies.policies.BCPolicy` or ``load_policy``. YOEO's loaders
refuse it with :class:`~yoeo_policies.checkpoint.AlgorithmMismatchError`.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Mapping

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ._io import atomic_write_json
from .capture import should_capture
from .checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    OPTIMIZER_FILE,
    CheckpointError,
    CheckpointMetadata,
    DatasetRecord,
    check_storage_dtype,
    load_module_state,
    metadata_from_config,
    optimizer_payload,
    read_config,
    read_model_tensors,
    read_tensors,
    restore_optimizers,
    stored_tensors,
    write_checkpoint,
)
from .config import CAPTURE_MODES, ActorConfig, _from_dict, is_count
from .data.episodes import EpisodeDataset
from .nn import DeterministicActor
from .resume import resume_path
from .trainer import (DEFAULT_CHECKPOINT_INTERVAL_S, SNAPSHOT_STORAGE_DTYPE, STOP_COMPLETE, MetricsLog, StagedRun,
                      StepFn, action_bounds, normalise_actions, resolve_device, run_within_limits, seed_everything,
                      training_generator)

if TYPE_CHECKING:
    from .policies import BCPolicy

ALGORITHM = "bc"
_PREFIX = "bc"  # tensor names in model.safetensors: bc.actor.*, bc.obs_mean, bc.obs_std

#: BCConfig fields a resumed run may change (``steps``: raised, or lowered to no fewer than the steps done;
#: ``snapshot_interval``).
RESUMABLE_OVERRIDES = ("steps", "snapshot_interval")


@dataclass
class BCConfig:
    """Behaviour-cloning hyperparameters: YOEO's actor network and optimiser (paper, Table A.1), CORL's BC
    for the rest."""

    hidden: tuple[int, ...] = ActorConfig.hidden  # actor widths (swish), tanh output: YOEO's actor, (256, 256)
    lr: float = ActorConfig.lr  # Adam learning rate, 3e-4 (YOEO's actor and CORL's BC agree)
    adam_eps: float = ActorConfig.adam_eps  # Adam epsilon of YOEO's actor, 1e-7 (CORL keeps torch's 1e-8)
    batch_size: int = 256  # (s, a) pairs per step (CORL)
    steps: int = 1_000_000  # gradient steps (CORL's max_timesteps)
    normalize_observations: bool = True  # standardise states by the dataset's mean and std (CORL's normalize)
    observation_std_eps: float = 1e-3  # added to each feature's std before dividing (CORL)
    seed: int = 0  # seeds Python, NumPy and torch: initial weights and minibatches
    capture: Literal["auto", "cuda-graph", "none"] = "auto"  # CUDA-graph the training step on CUDA
    tf32: bool = True  # CUDA float32 matmuls on TF32 tensor cores, as TensorFlow (the authors') does by default
    log_interval: int = 1000  # steps between logged metrics (the only host reads of the loss)
    snapshot_interval: int = 0  # steps between float16 policy snapshots (OUT/snapshots/; 0: none)

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            self.hidden = tuple(self.hidden)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        checks = [
            (len(self.hidden) >= 1 and all(isinstance(w, int) and w >= 1 for w in self.hidden),
             "hidden must be a non-empty sequence of positive widths"),
            (self.lr > 0, "lr must be > 0"),
            (self.adam_eps > 0, "adam_eps must be > 0"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.steps >= 0, "steps must be >= 0"),
            (self.observation_std_eps > 0 or not self.normalize_observations,
             "observation_std_eps must be > 0 when normalize_observations is on (constant features have std 0)"),
            (self.capture in CAPTURE_MODES, "capture must be auto, cuda-graph or none"),
            (self.log_interval >= 1, "log_interval must be >= 1"),
            (is_count(self.snapshot_interval), "snapshot_interval must be an integer >= 0 (0: no snapshots)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"invalid BCConfig: {message}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "BCConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error, missing keys take defaults."""
        return _from_dict(cls, dict(data))


class BCLearner(nn.Module):
    """The BC policy network in the normalised action box, its optimiser and its update.

    ``forward(obs) = tanh(MLP((obs - obs_mean) / obs_std))``; ``obs_mean`` and ``obs_std`` are buffers (saved with
    the weights), zeros and ones until :meth:`set_observation_statistics`.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: BCConfig) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.config = obs_dim, act_dim, config
        self.actor = DeterministicActor(obs_dim, act_dim, config.hidden)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self._optimizers: dict[str, torch.optim.Optimizer] = {}

    def set_observation_statistics(self, observations: np.ndarray) -> None:
        """Standardise inputs by the mean and std (+ ``observation_std_eps``) of ``observations (N, obs_dim)``;
        with ``normalize_observations`` off the inputs stay as they are."""
        if not self.config.normalize_observations:
            return
        observations = np.asarray(observations, dtype=np.float64)
        if observations.ndim != 2 or observations.shape[1] != self.obs_dim or observations.shape[0] == 0:
            raise ValueError(f"observation statistics need an (N, {self.obs_dim}) array, got {observations.shape}")
        mean = observations.mean(axis=0)
        std = observations.std(axis=0) + self.config.observation_std_eps
        with torch.no_grad():
            self.obs_mean.copy_(torch.from_numpy(mean))
            self.obs_std.copy_(torch.from_numpy(std))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1]^|A| for raw observations ``(..., obs_dim)``."""
        return self.actor((obs - self.obs_mean) / self.obs_std)

    # ------------------------------------------------------------------ optimiser
    def make_optimizers(self, capturable: bool = False) -> None:
        """(Re)create the Adam optimiser on the module's current device (fused and capturable for CUDA graphs)."""
        fused = {"capturable": True, "fused": True} if capturable else {}
        self._optimizers["actor"] = torch.optim.Adam(
            self.actor.parameters(), lr=self.config.lr, eps=self.config.adam_eps, **fused)

    @property
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """``{"actor": Adam}``, created on first use."""
        if not self._optimizers:
            self.make_optimizers()
        return self._optimizers

    # ------------------------------------------------------------------ update
    def loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``mean |pi(s) - a|^2`` over the batch and the action dimensions; ``actions`` normalised to [-1, 1]."""
        return (self(obs) - actions).square().mean()

    def update(self, obs: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """One Adam step on :meth:`loss`; device-side only, so it can be captured in a CUDA graph."""
        optimizer = self.optimizers["actor"]
        loss = self.loss(obs, actions)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return {"bc/loss": loss.detach()}


class StateActionSampler:
    """Uniform minibatches (with replacement) of a dataset's ``(s, a)`` pairs, kept and drawn on ``device``.

    Sampling is ``torch.randint`` and indexing only: no host synchronisation, capturable in a CUDA graph.
    """

    def __init__(self, observations: np.ndarray, actions: np.ndarray, device: torch.device | str = "cpu") -> None:
        if len(observations) != len(actions) or len(observations) == 0:
            raise ValueError(f"need as many observations as actions, at least one: got {len(observations)} and "
                             f"{len(actions)}")
        self.device = torch.device(device)
        self.observations = torch.as_tensor(np.ascontiguousarray(observations), dtype=torch.float32,
                                            device=self.device)
        self.actions = torch.as_tensor(np.ascontiguousarray(actions), dtype=torch.float32, device=self.device)

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(observations (B, obs_dim), actions (B, act_dim))`` drawn with ``generator`` (``None``: torch's default
        generator of the device)."""
        indices = torch.randint(len(self), (batch_size,), device=self.device, generator=generator)
        return self.observations[indices], self.actions[indices]


@dataclass
class BCResult:
    """What :func:`train_bc` produced.

    Attributes:
        learner: the trained network (on the training device).
        metadata: environment, spaces, adapter, dataset and training record, as in the checkpoint.
        out_dir: the output directory, or ``None`` when nothing was written.
        timings: ``bc_seconds``, the wall time of the updates (over all calls of a resumed run).
        history: the logged metrics (``step``, ``steps_per_second``, ``bc/loss``).
        dataset_mse: the final policy's mean squared error over every pair of the dataset (normalised actions);
            NaN for a stopped run.
        stop_reason: ``"complete"`` (checkpoint written), ``"time_limit"`` or ``"step_limit"`` (stopped early: a
            resume point was written and no checkpoint; continue with ``resume=True``).
        steps_done: gradient steps done.
        resume_point: the resume point directory of a stopped run, else ``None``.
    """

    learner: BCLearner
    metadata: CheckpointMetadata
    out_dir: Path | None
    timings: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    dataset_mse: float = float("nan")
    stop_reason: str = STOP_COMPLETE
    steps_done: int = 0
    resume_point: Path | None = None

    @property
    def finished(self) -> bool:
        """Whether all ``steps`` ran (and the checkpoint was written, with an out dir)."""
        return self.stop_reason == STOP_COMPLETE

    @cached_property
    def policy(self) -> "BCPolicy":
        """The Gymnasium-ready policy; it shares :attr:`learner`'s live weights."""
        from .policies import BCPolicy

        return BCPolicy(self.learner, metadata=self.metadata)


class BCRun(StagedRun):
    """One behaviour-cloning run, advanced in chunks (one stage, ``bc``); the interface of
    :class:`~yoeo_policies.trainer.YOEORun` with :func:`train_bc`'s arguments.

    Raises:
        as :class:`~yoeo_policies.trainer.YOEORun`.
    """

    algorithm = ALGORITHM
    stages = ("bc",)
    step_fields = {"bc": "steps"}
    resumable_overrides = RESUMABLE_OVERRIDES

    def __init__(
        self,
        dataset: EpisodeDataset,
        config: BCConfig | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        device: str | torch.device | None = "auto",
        observation_space: gym.Space | None = None,
        action_space: gym.Space | None = None,
        env_id: str | None = None,
        progress: bool = True,
        *,
        resume: bool = False,
        overwrite: bool = False,
    ) -> None:
        saved = self._open(Path(out_dir) if out_dir is not None else None, resume, overwrite)
        config = self._resolve_config(config, saved, BCConfig)
        self.config, self.progress = config, progress
        self.device = device = resolve_device(device)
        capture = should_capture(config.capture, device)
        low, high = action_bounds(dataset, action_space)
        self.record = record = DatasetRecord.from_dataset(dataset)
        self.env_id = env_id if env_id is not None else dataset.env_id
        self.dataset, self.observation_space, self.action_space = dataset, observation_space, action_space
        out_path = self.out_path
        self.identity = {}
        tensors = None
        if out_path is not None:
            self.identity = {"dataset_sha256": record.sha256, "env_id": self.env_id,
                             "action_low": low.tolist(), "action_high": high.tolist()}
            if saved is not None:
                tensors = self._check(saved, config.to_dict())
            out_path.mkdir(parents=True, exist_ok=True)
            atomic_write_json(out_path / "train_config.json", {
                "algorithm": ALGORITHM, "bc": config.to_dict(), "dataset_id": dataset.dataset_id,
                "env_id": self.env_id, "device": str(device), "dataset_sha256": record.sha256,
            })
        seed_everything(config.seed)
        observations, actions = normalise_actions(dataset, low, high).state_action_pairs()
        self.learner: BCLearner = BCLearner(dataset.obs_dim, dataset.act_dim, config)
        self.learner.set_observation_statistics(observations)
        self.learner.to(device)
        self.learner.make_optimizers(capturable=capture)
        self.sampler = StateActionSampler(observations, actions, device)
        self.generator = training_generator(config.seed, device)
        self.log = MetricsLog(out_path)
        self._begin(saved, tensors)

    def _step_fn(self, stage: str) -> StepFn:
        learner, sampler, batch = self.learner, self.sampler, self.config.batch_size
        generator = self.generator
        return lambda: learner.update(*sampler.sample(batch, generator))

    def _metadata(self, mse: float | None, snapshot_step: int | None = None) -> CheckpointMetadata:
        if snapshot_step is None:
            training = {"steps": self.config.steps, "bc_seconds": self.timings["bc_seconds"], "dataset_mse": mse}
        else:
            training = {"steps": snapshot_step, "snapshot": True}
        return CheckpointMetadata(
            env_id=self.env_id, observation_space=self.observation_space, action_space=self.action_space,
            adapter=dict(self.dataset.adapter), dataset=self.record, training=training,
        )

    def _save_snapshot(self, path: Path, step: int) -> None:
        save_bc_checkpoint(path, self.learner, self._metadata(None, step), storage_dtype=SNAPSHOT_STORAGE_DTYPE)

    def _result(self, mse: float, reason: str, resume_point: Path | None) -> BCResult:
        return BCResult(self.learner, self._metadata(mse), self.out_path, {"bc_seconds": self.timings["bc_seconds"]},
                        self.log.history.get("bc", []), mse, reason, self.steps_done, resume_point)

    def stopped(self, reason: str) -> BCResult:
        """The result of a run stopped early (``reason``: ``"time_limit"`` or ``"step_limit"``)."""
        return self._result(float("nan"), reason, resume_path(self.out_path) if self.out_path is not None else None)

    def finish(self) -> BCResult:
        """The dataset MSE and ``checkpoint/`` of a done run; marks its resume point finished."""
        if not self.done:
            raise RuntimeError(f"the run is not done (step {self.steps_done} of {self.config.steps}); advance it")
        mse = dataset_mse(self.learner, self.sampler)
        result = self._result(mse, STOP_COMPLETE, None)
        if self.out_path is not None:
            save_bc_checkpoint(self.out_path / "checkpoint", self.learner, result.metadata)
            self._mark_finished()
        return result


def train_bc(
    dataset: EpisodeDataset,
    config: BCConfig | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    device: str | torch.device | None = "auto",
    observation_space: gym.Space | None = None,
    action_space: gym.Space | None = None,
    env_id: str | None = None,
    progress: bool = True,
    *,
    time_limit_s: float | None = None,
    resume: bool = False,
    checkpoint_interval_s: float = DEFAULT_CHECKPOINT_INTERVAL_S,
    overwrite: bool = False,
    stop_after_steps: int | None = None,
) -> BCResult:
    """Train the behaviour-cloning baseline on an offline dataset; with an ``out_dir``, resumably.

    Args:
        dataset: the episodes (see :mod:`yoeo_policies.data`); every ``(s_t, a_t)`` pair is a training example.
        config: hyperparameters; the defaults (YOEO's actor, CORL's BC) when ``None`` (with ``resume``: the
            run's own). A resumed run may change only :data:`RESUMABLE_OVERRIDES`.
        out_dir: where to write ``train_config.json``, ``bc_metrics.csv``, the resume point ``resume/`` and at the
            end ``checkpoint/``; nothing is written when ``None``.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, ...
        observation_space / action_space: the environment's spaces (recorded in the checkpoint; the action
            space's bounds define the normalised action box, as for YOEO).
        env_id: the Gymnasium id recorded in the checkpoint (default: the dataset's).
        progress: show a progress bar.
        time_limit_s: stop after this many wall seconds of this call (set-up included), write a resume point and
            return a result with ``stop_reason="time_limit"`` (no checkpoint).
        resume: continue the run in ``out_dir`` from its resume point (refused when the dataset's sha256, the env
            id, the action bounds or a config field other than ``steps`` differ).
        checkpoint_interval_s: wall seconds between resume points (``math.inf``: only at a stop).
        overwrite: discard an unfinished run's resume point in ``out_dir`` and start again.
        stop_after_steps: stop, as the time limit does, after this many steps of this call
            (``stop_reason="step_limit"``).

    Raises:
        ValueError: an invalid configuration, dataset actions outside the action bounds, or (resuming) another
            dataset or configuration (:class:`~yoeo_policies.resume.ResumeMismatchError`, naming the field).
        FileExistsError / FileNotFoundError / ResumeError: see :class:`~yoeo_policies.trainer.YOEORun`.
    """
    return run_within_limits(
        lambda: BCRun(dataset, config, out_dir, device, observation_space, action_space, env_id, progress,
                      resume=resume, overwrite=overwrite),
        out_dir, time_limit_s=time_limit_s, checkpoint_interval_s=checkpoint_interval_s,
        stop_after_steps=stop_after_steps)


@torch.no_grad()
def dataset_mse(learner: BCLearner, sampler: StateActionSampler, chunk: int = 1 << 16) -> float:
    """``mean |pi(s) - a|^2`` over every pair of the sampler (normalised actions), in chunks of ``chunk`` pairs."""
    total = torch.zeros((), dtype=torch.float64, device=sampler.device)
    for start in range(0, len(sampler), chunk):
        predicted = learner(sampler.observations[start:start + chunk])
        total += (predicted - sampler.actions[start:start + chunk]).square().sum(dtype=torch.float64)
    return float(total) / (len(sampler) * learner.act_dim)


# --------------------------------------------------------------------------------------------------- checkpoints


def save_bc_checkpoint(
    directory: str | os.PathLike[str],
    learner: BCLearner,
    metadata: CheckpointMetadata | Mapping[str, Any] | None = None,
    include_optimizer: bool = False,
    storage_dtype: str = "float32",
) -> Path:
    """Write a BC checkpoint directory, atomically (see :func:`yoeo_policies.checkpoint.write_checkpoint`).

    Args:
        directory: the checkpoint directory; an existing checkpoint there is replaced, any other non-empty
            directory is refused.
        learner: the network (and, with ``include_optimizer``, its optimiser) to save.
        metadata: environment, spaces, adapter, dataset and progress (a dict of ``CheckpointMetadata`` fields is
            accepted).
        include_optimizer: also write ``optimizer.safetensors``.
        storage_dtype: ``"float16"`` stores the network in half precision (not with ``include_optimizer``).

    Returns:
        the directory.
    """
    check_storage_dtype(storage_dtype)
    entries = {
        "algorithm": ALGORITHM,
        "bc_config": learner.config.to_dict(),
        "dims": {"obs_dim": int(learner.obs_dim), "act_dim": int(learner.act_dim)},
        **CheckpointMetadata.coerce(metadata).to_json(),
    }
    tensors = stored_tensors({f"{_PREFIX}.{key}": value.detach().to("cpu").contiguous()
                              for key, value in learner.state_dict().items()}, storage_dtype, Path(directory),
                             include_optimizer)
    if storage_dtype != "float32":
        entries["storage_dtype"] = storage_dtype
    return write_checkpoint(directory, entries, tensors, optimizer_payload(learner) if include_optimizer else None)


def load_bc_checkpoint(
    directory: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    load_optimizer: bool = False,
    capturable: bool = False,
) -> tuple[BCLearner, CheckpointMetadata]:
    """Rebuild a BC network and its metadata from a checkpoint directory.

    Args:
        directory: a directory written by :func:`save_bc_checkpoint` (or ``train_bc``'s ``checkpoint/``).
        device: where the network goes.
        load_optimizer: also restore the optimiser from ``optimizer.safetensors`` (which must exist).
        capturable: create the restored optimiser capturable (CUDA-graph training).

    Raises:
        AlgorithmMismatchError: a YOEO checkpoint.
        CheckpointError: missing or damaged files (sha256 or size mismatch), an invalid configuration, tensors
            that do not fit the configured network.
    """
    directory = Path(directory)
    config = read_config(directory, algorithm=ALGORITHM)
    metadata = metadata_from_config(config, directory)
    try:
        bc_config = BCConfig.from_dict(config["bc_config"])
        obs_dim, act_dim = int(config["dims"]["obs_dim"]), int(config["dims"]["act_dim"])
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{directory / CONFIG_FILE} has an invalid configuration: {exc}") from exc
    tensors = read_model_tensors(directory, config)
    stray = sorted(key for key in tensors if not key.startswith(f"{_PREFIX}."))
    if stray:
        raise CheckpointError(f"{directory / MODEL_FILE} holds tensors of no known network: {stray[:5]}")
    learner = BCLearner(obs_dim, act_dim, bc_config)
    load_module_state(learner, _PREFIX, tensors, directory / MODEL_FILE)
    learner.to(device)
    if load_optimizer:
        optimizer_tensors = read_tensors(directory, OPTIMIZER_FILE, config["files"])
        restore_optimizers(learner, config, optimizer_tensors, directory / OPTIMIZER_FILE, capturable)
    return learner, metadata
