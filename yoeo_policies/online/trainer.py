"""The online SAC loop on a vector env: collect, update, snapshot, checkpoint; then choose the behaviour policies.

One iteration steps every world once (``num_envs`` transitions) and then runs ``updates_per_iteration`` SAC
updates; everything stays on the training device. The run directory::

    config.json          the full OnlineTrainConfig, device, backend, spaces, versions
    curve.csv / .png     training-episode returns, losses, alpha, env-steps/s and gradient-steps/s
    snapshots/           actor-<env_steps>.safetensors every snapshot_interval env steps (and at each stop),
                         evaluations.json (their evaluated returns)
    archive/             every transition of the first archive_envs worlds (for medium-replay)
    checkpoint/          state.json + tensors.safetensors (+ replay.safetensors): an exact resume point
    evaluations.csv      evaluated return of every snapshot
    behaviour/           what dataset generation reads: behaviour.json (the medium and expert choice with the
                         returns behind it), policies.safetensors, medium_replay-*.safetensors, curves

Medium follows D4RL: the snapshot whose evaluated return (stochastic policy, the one that collects the data) is
closest to ``medium_fraction`` of the expert's, the expert being the best re-evaluated snapshot.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import io
import json
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
import torch
from safetensors.numpy import save as save_numpy
from tqdm.auto import tqdm

from .._io import atomic_write_bytes, atomic_write_json, atomic_write_text, write_figure_png
from ..trainer import resolve_device, seed_everything
from .archive import ARCHIVE_DIR, ReplayArchive, episodes_from_rows, read_rows
from .envs import TorchVectorEnv, device_stream, make_vector_env, resolve_backend
from .evaluate import MakeEnv, evaluate_actors
from .replay import ReplayBuffer
from .sac import GraphedUpdates, SACAgent, SACConfig
from .state_io import (RunStateError, file_entry, flatten, load_optimizer_state, optimizer_state, read_json,
                       read_tensors, replace_directory, unflatten, write_tensors)

CHECKPOINT_FORMAT = "yoeo-online-sac-checkpoint"
BEHAVIOUR_FORMAT = "yoeo-sac-behaviour"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoint"
SNAPSHOT_DIR = "snapshots"
BEHAVIOUR_DIR = "behaviour"
PART_BYTES = 15 * 2**20  # medium-replay part files stay below 16 MiB

# settings a resumed run may change; every other field must match the run's config.json
RESUMABLE_OVERRIDES = ("total_env_steps", "checkpoint_interval_s", "medium_replay_size")


@dataclass
class OnlineTrainConfig:
    """Everything an online SAC run depends on (written to ``config.json`` next to its outputs)."""

    env_id: str = "Hopper-v5"  # Gymnasium id of a task in evaluation.tasks (a label when a custom env is given)
    num_envs: int = 1024  # parallel worlds stepped together
    total_env_steps: int = 20_000_000  # transitions to collect over all worlds
    seed: int = 0  # torch, env resets (sub-env i starts with seed + i) and evaluation seeds derive from it
    backend: str = "auto"  # "warp" (MuJoCo Warp), "gymnasium" (MuJoCo C on the CPU), "auto": warp on CUDA
    max_episode_steps: int | None = None  # time limit (truncation); None: the task's (1000 for locomotion)
    sac: SACConfig = field(default_factory=SACConfig)
    log_interval: int = 25  # iterations between rows of curve.csv
    snapshot_interval: int = 250_000  # env steps between actor snapshots kept for the datasets
    checkpoint_interval_s: float = 120.0  # wall seconds between resumable checkpoints (and one at every stop)
    save_replay: bool = True  # put the replay buffer into checkpoints (an exact resume needs it)
    eval_episodes: int = 10  # episodes per snapshot in the evaluation of every snapshot
    final_eval_episodes: int = 50  # episodes in the re-evaluation of the expert and medium candidates
    final_eval_candidates: int = 5  # snapshots re-evaluated for each of the two roles
    medium_fraction: float = 1.0 / 3.0  # medium: return closest to this fraction of the expert's (D4RL)
    archive_envs: int = 512  # worlds whose every transition is archived for medium-replay
    archive_max_transitions: int = 20_000_000  # archiving stops after this many transitions
    medium_replay_size: int = 1_000_000  # at most this many archived transitions go to medium-replay

    def __post_init__(self) -> None:
        if isinstance(self.sac, Mapping):
            self.sac = SACConfig.from_dict(self.sac)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        checks = [
            (self.num_envs >= 1, "num_envs must be >= 1"),
            (self.total_env_steps >= 0, "total_env_steps must be >= 0"),
            (self.seed >= 0, "seed must be >= 0"),
            (self.backend in ("auto", "warp", "gymnasium"), "backend must be auto, warp or gymnasium"),
            (self.max_episode_steps is None or self.max_episode_steps >= 1, "max_episode_steps must be >= 1"),
            (self.log_interval >= 1, "log_interval must be >= 1"),
            (self.snapshot_interval >= 1, "snapshot_interval must be >= 1"),
            (self.checkpoint_interval_s > 0, "checkpoint_interval_s must be > 0"),
            (self.eval_episodes >= 1 and self.final_eval_episodes >= 1, "evaluation episodes must be >= 1"),
            (self.final_eval_candidates >= 1, "final_eval_candidates must be >= 1"),
            (0.0 < self.medium_fraction < 1.0, "medium_fraction must be in (0, 1)"),
            (self.archive_envs >= 0 and self.archive_max_transitions >= 0, "archive sizes must be >= 0"),
            (self.medium_replay_size >= 1, "medium_replay_size must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"invalid OnlineTrainConfig: {message}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "OnlineTrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown OnlineTrainConfig field(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**dict(data))


@dataclass
class OnlineRunResult:
    """What :func:`train_online` did."""

    out_dir: Path
    env_steps: int
    grad_steps: int
    iterations: int
    stop_reason: str  # "complete" (total_env_steps reached) or "time_limit"
    selection: dict[str, Any] | None
    behaviour_dir: Path | None
    timings: dict[str, float]


def train_online(
    config: OnlineTrainConfig,
    out_dir: str | Path,
    *,
    device: str | torch.device = "auto",
    resume: bool = False,
    time_limit: float | None = None,
    progress: bool = True,
    env: gym.vector.VectorEnv | None = None,
    make_eval_env: MakeEnv | None = None,
    finalize: bool = True,
) -> OnlineRunResult:
    """Train SAC online, checkpointing as it goes, then evaluate the snapshots and export the behaviour policies.

    Args:
        config: the run's settings. With ``resume``, the run's own ``config.json`` is used and only the fields in
            ``RESUMABLE_OVERRIDES`` may differ (a larger ``total_env_steps`` extends a finished run; one at or
            below the steps done just finalises it again).
        out_dir: the run directory.
        device: where networks, replay buffer and (for Warp) the worlds live; ``"auto"``: CUDA if available.
        resume: continue from ``out_dir/checkpoint`` (an error if there is none; without ``resume`` an
            existing checkpoint is an error too).
        time_limit: stop collecting after this many wall seconds of this call (a checkpoint is written, the run
            can be resumed), then finalise.
        progress: tqdm progress bar (rate and ETA).
        env: a vector env to train on instead of ``config.env_id``'s task (any autoreset mode; ``num_envs``
            must match). Its sub-envs are reset with ``seed + i``.
        make_eval_env: ``make_eval_env(n)`` -> a vector env of ``n`` sub-envs for snapshot evaluation
            (default: the task on the same backend).
        finalize: evaluate the snapshots and write ``behaviour/`` when training stops.
    """
    out = Path(out_dir)
    has_checkpoint = (out / CHECKPOINT_DIR / "state.json").is_file()
    if resume:
        if not has_checkpoint:
            raise FileNotFoundError(f"cannot resume: {out / CHECKPOINT_DIR} has no checkpoint (state.json)")
        config = _resumed_config(out, config)
    elif has_checkpoint:
        raise FileExistsError(f"{out} already holds a run (checkpoint/state.json); pass resume=True (--resume) "
                              "to continue it or choose another directory")
    trainer = OnlineTrainer(config, out, device=device, env=env, make_eval_env=make_eval_env, progress=progress)
    try:
        if resume:
            trainer.load_checkpoint()
        else:
            trainer.start()
        stop_reason = trainer.train(time_limit)
        selection, behaviour = (trainer.finalize() if finalize else (None, None))
    finally:
        trainer.close()
    return OnlineRunResult(out, trainer.env_steps, trainer.grad_steps, trainer.iteration, stop_reason, selection,
                           behaviour, dict(trainer.timings))


def _resumed_config(out: Path, requested: OnlineTrainConfig) -> OnlineTrainConfig:
    saved = OnlineTrainConfig.from_dict(read_json(out / CONFIG_FILE, "run config")["config"])
    mine, theirs = requested.to_dict(), saved.to_dict()
    for key in RESUMABLE_OVERRIDES:
        theirs[key] = mine[key]
    return OnlineTrainConfig.from_dict(theirs)


def check_resume_overrides(out: Path, requested: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` if ``requested`` (field -> value) changes a setting a resumed run must keep."""
    saved = read_json(Path(out) / CONFIG_FILE, "run config")["config"]
    for key, value in requested.items():
        if key in RESUMABLE_OVERRIDES or value is None:
            continue
        have = saved.get(key) if key in saved else saved["sac"].get(key)
        if have != value:
            raise ValueError(f"the run in {out} has {key}={have!r}; a resumed run keeps its configuration "
                             f"(only {', '.join(RESUMABLE_OVERRIDES)} may change), got {value!r}")


class OnlineTrainer:
    """State and loop of one SAC run; see :func:`train_online` for the arguments."""

    def __init__(self, config: OnlineTrainConfig, out_dir: Path, device: str | torch.device = "auto",
                 env: gym.vector.VectorEnv | None = None, make_eval_env: MakeEnv | None = None,
                 progress: bool = True) -> None:
        config.validate()
        self.config, self.out, self.progress = config, Path(out_dir), progress
        self.device = resolve_device(device)
        self.backend = "custom" if env is not None else resolve_backend(config.backend, self.device)
        if self.device.type == "cuda" and config.sac.tf32:
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        seed_everything(config.seed)
        start = time.perf_counter()
        if env is None:
            env = make_vector_env(config.env_id, config.num_envs, self.backend, self.device,
                                  config.max_episode_steps)
        if env.num_envs != config.num_envs:
            raise ValueError(f"the env has {env.num_envs} sub-envs, config.num_envs is {config.num_envs}")
        self.env = TorchVectorEnv(env, self.device)
        self.make_eval_env: MakeEnv = make_eval_env or functools.partial(
            _task_env, config.env_id, self.backend, self.device, config.max_episode_steps)
        self.obs_dim, self.act_dim = self.env.obs_dim, self.env.act_dim
        self.agent = SACAgent(self.obs_dim, self.act_dim, config.sac).to(self.device)
        self.capture = config.sac.capture == "auto" and self.device.type == "cuda"
        self.agent.make_optimizers(capturable=self.capture)
        self.replay = ReplayBuffer(config.sac.buffer_size, self.obs_dim, self.act_dim, self.device)
        self.updater = GraphedUpdates(self.agent, lambda: self.replay.sample(config.sac.batch_size), self.capture)
        worlds = min(config.archive_envs, config.num_envs)
        self.archive = ReplayArchive(self.out / ARCHIVE_DIR, worlds, self.obs_dim, self.act_dim, self.device,
                                     config.archive_max_transitions)
        n = config.num_envs
        self.obs = torch.zeros(n, self.obs_dim, device=self.device)
        self.ep_return = torch.zeros(n, dtype=torch.float64, device=self.device)
        self.ep_length = torch.zeros(n, dtype=torch.int64, device=self.device)
        self.window = torch.zeros(3, dtype=torch.float64, device=self.device)  # return sum, length sum, episodes
        self.iteration = self.env_steps = self.grad_steps = self.episodes = 0
        self.wall_s = 0.0
        self.curve: list[dict[str, Any]] = []
        self.snapshots: list[dict[str, Any]] = []
        self.metrics: dict[str, torch.Tensor] = {}
        self.exact_resume = True
        _synchronize(self.device)  # the loop runs on the env's stream; the set-up above ran on the default one
        self.timings: dict[str, float] = {"init_s": time.perf_counter() - start}

    # ---- start / resume -------------------------------------------------------------------------------

    def start(self) -> None:
        """A fresh run: write config.json and reset the worlds."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._write_config()
        with device_stream(self.env.env):
            self.obs = self.env.reset(seed=self.config.seed)

    def _write_config(self) -> None:
        from ..checkpoint import package_versions

        atomic_write_json(self.out / CONFIG_FILE, {
            "format": {"name": "yoeo-online-sac-run", "version": FORMAT_VERSION},
            "config": self.config.to_dict(),
            "device": str(self.device),
            "backend": self.backend,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_low": self.env.action_low.tolist(),
            "action_high": self.env.action_high.tolist(),
            "actor_spec": self.agent.actor.spec(),
            "versions": package_versions(),
        })

    # ---- the loop ---------------------------------------------------------------------------------------

    def train(self, time_limit: float | None = None) -> str:
        """Collect and update until ``total_env_steps`` (``"complete"``) or ``time_limit`` seconds
        (``"time_limit"``); writes a checkpoint (and a snapshot) at the stop."""
        cfg = self.config
        n = cfg.num_envs
        started = last_ckpt = time.monotonic()
        bar = tqdm(total=cfg.total_env_steps, initial=min(self.env_steps, cfg.total_env_steps), unit="step",
                   unit_scale=True, desc=f"SAC {cfg.env_id}", disable=not self.progress, dynamic_ncols=True,
                   mininterval=1.0 if sys.stderr.isatty() else 30.0)
        self._log_mark = (time.monotonic(), self.env_steps, self.grad_steps)
        stop_reason = "complete"
        next_snapshot = (self.env_steps // cfg.snapshot_interval + 1) * cfg.snapshot_interval
        with device_stream(self.env.env):
            while self.env_steps < cfg.total_env_steps:
                if time_limit is not None and time.monotonic() - started >= time_limit:
                    stop_reason = "time_limit"
                    break
                self._iterate(n)
                bar.update(min(self.env_steps, cfg.total_env_steps) - bar.n)
                if self.env_steps >= next_snapshot:
                    self._snapshot("interval")
                    next_snapshot = (self.env_steps // cfg.snapshot_interval + 1) * cfg.snapshot_interval
                if self.iteration % cfg.log_interval == 0:
                    row = self._log_row(started)
                    bar.set_postfix({k: f"{row[k]:.3g}" for k in ("train_return", "alpha", "grad_steps_per_s")
                                     if row.get(k) is not None}, refresh=False)
                if time.monotonic() - last_ckpt >= cfg.checkpoint_interval_s:
                    self.save_checkpoint(started)
                    last_ckpt = time.monotonic()
            bar.close()
            if not self.snapshots or self.snapshots[-1]["env_steps"] != self.env_steps:
                self._snapshot("stop")
            self.save_checkpoint(started)
        self.timings["train_s"] = time.monotonic() - started
        self.wall_s += self.timings["train_s"]
        return stop_reason

    def _iterate(self, n: int) -> None:
        sac = self.config.sac
        if self.env_steps < sac.learning_starts:
            actions = torch.rand(n, self.act_dim, device=self.device) * 2.0 - 1.0
        else:
            actions = self.agent.act(self.obs)
        env_actions = self.env.scale_actions(actions)
        step = self.env.step(env_actions)
        self.replay.add(self.obs, actions, step.reward, step.next_obs, step.terminated.float(), step.valid)
        self.archive.add(self.obs, env_actions, step.reward, step.next_obs, step.terminated, step.truncated,
                         step.valid)
        valid = step.valid
        self.ep_return += torch.where(valid, step.reward.to(torch.float64), 0.0)
        self.ep_length += valid.long()
        done = step.done
        done_f = done.to(torch.float64)
        self.window[0] += (self.ep_return * done_f).sum()
        self.window[1] += (self.ep_length.to(torch.float64) * done_f).sum()
        self.window[2] += done_f.sum()
        self.ep_return = torch.where(done, 0.0, self.ep_return)
        self.ep_length = torch.where(done, 0, self.ep_length)
        self.obs = step.obs
        self.iteration += 1
        self.env_steps += n
        if self.env_steps >= sac.learning_starts and self.replay.size > 0:
            for _ in range(sac.updates_per_iteration):
                update_actor = self.grad_steps % sac.actor_update_interval == 0
                self.metrics.update(self.updater(update_actor))
                self.grad_steps += 1

    def _log_row(self, started: float) -> dict[str, Any]:
        now = time.monotonic()
        t0, steps0, grads0 = self._log_mark
        ret_sum, len_sum, count = self.window.tolist()
        self.window.zero_()
        self.episodes += int(count)
        elapsed = max(now - t0, 1e-9)
        row: dict[str, Any] = {
            "env_steps": self.env_steps, "iteration": self.iteration, "grad_steps": self.grad_steps,
            "wall_s": round(self.wall_s + now - started, 3), "episodes": self.episodes,
            "train_return": ret_sum / count if count else None,
            "train_length": len_sum / count if count else None,
            "env_steps_per_s": (self.env_steps - steps0) / elapsed,
            "grad_steps_per_s": (self.grad_steps - grads0) / elapsed,
        }
        for key in ("q_loss", "q_mean", "actor_loss", "entropy", "alpha"):
            row[key] = float(self.metrics[key]) if key in self.metrics else None
        self.curve.append(row)
        self._log_mark = (now, self.env_steps, self.grad_steps)
        write_curve_csv(self.out / "curve.csv", self.curve)
        return row

    def _snapshot(self, kind: str) -> None:
        name = f"actor-{self.env_steps:012d}.safetensors"
        state = {k: v.detach().cpu() for k, v in self.agent.actor.state_dict().items()}
        entry = write_tensors(self.out / SNAPSHOT_DIR / name, state)
        self.snapshots.append({"file": name, "env_steps": self.env_steps, "iteration": self.iteration,
                               "grad_steps": self.grad_steps, "kind": kind, **entry})

    # ---- checkpoint ---------------------------------------------------------------------------------------

    def save_checkpoint(self, started: float | None = None) -> None:
        """Write ``checkpoint/`` atomically (archive chunks first, then the state that lists them)."""
        self.archive.flush()
        tensors: dict[str, torch.Tensor] = {}
        skeleton = {
            "agent": flatten(self.agent.state_dict(), "agent", tensors),
            "optimizers": {k: flatten(optimizer_state(o), f"opt.{k}", tensors)
                           for k, o in self.agent.optimizers.items()},
            "loop": flatten({"obs": self.obs, "ep_return": self.ep_return, "ep_length": self.ep_length,
                             "window": self.window}, "loop", tensors),
            "metrics": flatten(dict(self.metrics), "metrics", tensors),
        }
        tensors["rng.cpu"] = torch.get_rng_state()
        if self.device.type == "cuda":
            tensors["rng.cuda"] = torch.cuda.get_rng_state(self.device)
        env_state = self.env.capture_state()
        env_meta = None
        if env_state is not None:
            env_tensors, env_meta = env_state
            tensors.update({f"env.{k}": v for k, v in env_tensors.items()})
        wall = self.wall_s + (time.monotonic() - started if started is not None else 0.0)
        replay_tensors, replay_meta = self.replay.state() if self.config.save_replay else ({}, None)

        def fill(staging: Path) -> None:
            files = {"tensors.safetensors": write_tensors(staging / "tensors.safetensors", tensors)}
            if replay_meta is not None:
                files["replay.safetensors"] = write_tensors(staging / "replay.safetensors", replay_tensors)
            atomic_write_json(staging / "state.json", {
                "format": {"name": CHECKPOINT_FORMAT, "version": FORMAT_VERSION},
                "config": self.config.to_dict(),
                "counters": {"iteration": self.iteration, "env_steps": self.env_steps,
                             "grad_steps": self.grad_steps, "episodes": self.episodes, "wall_s": wall},
                "skeleton": skeleton,
                "replay": replay_meta,
                "env_state": env_meta,
                "archive": self.archive.state(),
                "snapshots": self.snapshots,
                "curve": self.curve,
                "files": files,
            })

        replace_directory(self.out / CHECKPOINT_DIR, fill)

    def load_checkpoint(self) -> None:
        """Restore the state of ``checkpoint/`` (the worlds too, for Warp and Gymnasium MuJoCo envs)."""
        with device_stream(self.env.env):
            self._load_checkpoint()
        _synchronize(self.device)

    def _load_checkpoint(self) -> None:
        directory = self.out / CHECKPOINT_DIR
        state = read_json(directory / "state.json", "checkpoint")
        fmt = state.get("format", {})
        if fmt.get("name") != CHECKPOINT_FORMAT or fmt.get("version") != FORMAT_VERSION:
            raise RunStateError(f"{directory} is not a {CHECKPOINT_FORMAT} v{FORMAT_VERSION} checkpoint ({fmt!r})")
        tensors = read_tensors(directory / "tensors.safetensors", state["files"].get("tensors.safetensors"))
        skeleton = state["skeleton"]
        self.agent.load_state_dict(unflatten(skeleton["agent"], tensors))
        for name, optimizer in self.agent.optimizers.items():
            load_optimizer_state(optimizer, unflatten(skeleton["optimizers"][name], tensors, int_keys=True))
        loop = unflatten(skeleton["loop"], tensors)
        self.obs, self.ep_return = loop["obs"].to(self.device), loop["ep_return"].to(self.device)
        self.ep_length, self.window = loop["ep_length"].to(self.device), loop["window"].to(self.device)
        self.metrics = {k: v.to(self.device) for k, v in unflatten(skeleton["metrics"], tensors).items()}
        counters = state["counters"]
        self.iteration, self.env_steps = int(counters["iteration"]), int(counters["env_steps"])
        self.grad_steps, self.episodes = int(counters["grad_steps"]), int(counters["episodes"])
        self.wall_s = float(counters["wall_s"])
        if state["replay"] is not None:
            replay = read_tensors(directory / "replay.safetensors", state["files"].get("replay.safetensors"))
            self.replay.load_state(replay, state["replay"])
        else:
            self.exact_resume = False
            warnings.warn(f"{directory} holds no replay buffer (save_replay was off): training resumes with an "
                          "empty buffer refilled by the current policy, not an exact continuation", stacklevel=3)
        self.archive.load_state(state["archive"])
        self.snapshots = list(state["snapshots"])
        self.curve = list(state["curve"])
        self._write_config()
        self.env.reset(seed=self.config.seed)
        if state["env_state"] is not None and self.env.state_supported:
            env_tensors = {k[len("env."):]: v for k, v in tensors.items() if k.startswith("env.")}
            self.env.restore_state(env_tensors, state["env_state"])
        else:
            self.exact_resume = False
            warnings.warn("the state of this env type cannot be saved: the resumed run starts fresh episodes "
                          "(seeded from the iteration), not an exact continuation", stacklevel=3)
            self.obs = self.env.reset(seed=self.config.seed + 1_000_003 * self.iteration)
            self.ep_return.zero_()
            self.ep_length.zero_()
        torch.set_rng_state(tensors["rng.cpu"])
        if self.device.type == "cuda" and "rng.cuda" in tensors:
            torch.cuda.set_rng_state(tensors["rng.cuda"], self.device)

    # ---- after training ---------------------------------------------------------------------------------

    def finalize(self) -> tuple[dict[str, Any], Path]:
        """Evaluate new snapshots, choose expert and medium, write evaluations, curves and ``behaviour/``."""
        start = time.perf_counter()
        selection = select_behaviour_policies(self.out, self.snapshots, self.config, self.agent.actor.spec(),
                                              self.make_eval_env, self.device, self.progress)
        rows = snapshot_rows(self.out, self.snapshots, self.config)
        write_rows_csv(self.out / "evaluations.csv", rows)
        png = write_curve_png(self.out / "curve.png", self.curve, rows, selection, self.config.env_id)
        behaviour = export_behaviour(self, selection, png)
        self.timings["finalize_s"] = time.perf_counter() - start
        return selection, behaviour

    def close(self) -> None:
        self.env.close()


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _task_env(env_id: str, backend: str, device: torch.device, max_episode_steps: int | None,
              num_envs: int) -> gym.vector.VectorEnv:
    return make_vector_env(env_id, num_envs, backend, device, max_episode_steps)


# ---- evaluation and the choice of medium and expert ----------------------------------------------------------


def _eval_key(episodes: int, seed: int) -> str:
    return f"{episodes}@{seed}"


def _load_evaluations(out: Path) -> dict[str, dict[str, Any]]:
    path = out / SNAPSHOT_DIR / "evaluations.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _evaluate_missing(out: Path, snapshots: list[dict[str, Any]], episodes: int, seed: int,
                      spec: Mapping[str, Any], make_env: MakeEnv, device: torch.device, progress: bool,
                      pack: int = 256) -> dict[str, dict[str, Any]]:
    """Evaluations (cached in snapshots/evaluations.json, keyed by file sha256) of ``snapshots``."""
    cache = _load_evaluations(out)
    key = _eval_key(episodes, seed)
    todo = [s for s in snapshots if key not in cache.get(s["sha256"], {})]
    for i in range(0, len(todo), pack):
        group = todo[i:i + pack]
        states = [read_tensors(out / SNAPSHOT_DIR / s["file"], s) for s in group]
        result = evaluate_actors(make_env, states, spec, episodes, seed, device, stochastic=True,
                                 progress=progress, desc=f"evaluate {len(group)} snapshots x {episodes}")
        for k, snap in enumerate(group):
            cache.setdefault(snap["sha256"], {})[key] = result.summary(k)
        atomic_write_json(out / SNAPSHOT_DIR / "evaluations.json", cache)
    return {s["sha256"]: cache[s["sha256"]][key] for s in snapshots}


def select_behaviour_policies(out: Path, snapshots: list[dict[str, Any]], config: OnlineTrainConfig,
                              spec: Mapping[str, Any], make_env: MakeEnv, device: torch.device,
                              progress: bool = False) -> dict[str, Any]:
    """Evaluate all snapshots, re-evaluate the best ``final_eval_candidates`` and take the best as the expert;
    then re-evaluate the candidates closest to ``medium_fraction`` of its return (among snapshots up to the
    expert's) and take the closest as medium. Returns the choice with every number behind it."""
    if not snapshots:
        raise RunStateError(f"{out} has no policy snapshots to choose from")
    first_seed, final_seed = config.seed + 10_000, config.seed + 20_000
    first = _evaluate_missing(out, snapshots, config.eval_episodes, first_seed, spec, make_env, device, progress)
    c = config.final_eval_candidates
    by_return = sorted(snapshots, key=lambda s: (first[s["sha256"]]["return_mean"], s["env_steps"]), reverse=True)
    expert_candidates = by_return[:c]
    final = _evaluate_missing(out, expert_candidates, config.final_eval_episodes, final_seed, spec, make_env,
                              device, progress)
    expert = max(expert_candidates, key=lambda s: (final[s["sha256"]]["return_mean"], s["env_steps"]))
    expert_return = final[expert["sha256"]]["return_mean"]
    target = config.medium_fraction * expert_return
    earlier = [s for s in snapshots if s["env_steps"] <= expert["env_steps"]]
    medium_candidates = sorted(earlier, key=lambda s: (abs(first[s["sha256"]]["return_mean"] - target),
                                                       s["env_steps"]))[:c]
    final_medium = _evaluate_missing(out, medium_candidates, config.final_eval_episodes, final_seed, spec,
                                     make_env, device, progress)
    medium = min(medium_candidates, key=lambda s: (abs(final_medium[s["sha256"]]["return_mean"] - target),
                                                   s["env_steps"]))

    def described(snap: dict[str, Any], finals: Mapping[str, Any]) -> dict[str, Any]:
        return {"file": snap["file"], "sha256": snap["sha256"], "env_steps": snap["env_steps"],
                "iteration": snap["iteration"], "grad_steps": snap["grad_steps"],
                "evaluation": first[snap["sha256"]], "final_evaluation": finals[snap["sha256"]]}

    return {
        "rule": (f"expert: best mean return of the {c} best snapshots re-evaluated for "
                 f"{config.final_eval_episodes} episodes; medium: among snapshots up to the expert's, the one whose "
                 f"re-evaluated return is closest to {config.medium_fraction:.4g} x the expert's (candidates: the "
                 f"{c} closest by the {config.eval_episodes}-episode evaluation); returns of the stochastic "
                 "policy that collects the data"),
        "target_medium_return": target,
        "expert": described(expert, final),
        "medium": described(medium, final_medium),
        "expert_candidates": [{"env_steps": s["env_steps"], **final[s["sha256"]]} for s in expert_candidates],
        "medium_candidates": [{"env_steps": s["env_steps"], **final_medium[s["sha256"]]} for s in medium_candidates],
        "evaluation_seeds": {"first": first_seed, "final": final_seed},
    }


def snapshot_rows(out: Path, snapshots: list[dict[str, Any]], config: OnlineTrainConfig) -> list[dict[str, Any]]:
    """One row per snapshot with its evaluated return (for evaluations.csv and the curve)."""
    cache = _load_evaluations(out)
    key = _eval_key(config.eval_episodes, config.seed + 10_000)
    rows = []
    for s in snapshots:
        ev = cache.get(s["sha256"], {}).get(key, {})
        rows.append({"env_steps": s["env_steps"], "iteration": s["iteration"], "grad_steps": s["grad_steps"],
                     "file": s["file"], "return_mean": ev.get("return_mean"), "return_std": ev.get("return_std"),
                     "length_mean": ev.get("length_mean"), "episodes": ev.get("episodes")})
    return rows


# ---- curves ---------------------------------------------------------------------------------------------------


def write_rows_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Atomic CSV of dict rows (the union of their keys as header, blanks for missing values)."""
    fields: list[str] = []
    for row in rows:
        fields += [k for k in row if k not in fields]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, restval="")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    atomic_write_text(path, buffer.getvalue())


write_curve_csv = write_rows_csv


def write_curve_png(path: Path, curve: list[dict[str, Any]], evaluations: list[dict[str, Any]],
                    selection: Mapping[str, Any] | None, title: str) -> Path | None:
    """The return curve: training-episode returns and snapshot evaluations against env steps, with the medium
    and expert choice. Returns ``None`` (and writes nothing) where matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        warnings.warn("matplotlib is not installed: curve.png not written (curve.csv has the numbers)",
                      stacklevel=2)
        return None
    fig, ax = plt.subplots(figsize=(8, 4.5))
    train = [(r["env_steps"], r["train_return"]) for r in curve if r.get("train_return") is not None]
    if train:
        ax.plot(*zip(*train), lw=1, alpha=0.7, label="training episodes (mean per log interval)")
    ev = [(r["env_steps"], r["return_mean"], r["return_std"]) for r in evaluations if r.get("return_mean") is not None]
    if ev:
        x, m, s = map(np.asarray, zip(*ev))
        ax.errorbar(x, m, yerr=s, fmt="o", ms=3, lw=0.8, label="snapshot evaluation (stochastic policy)")
    if selection:
        for role, marker in (("medium", "s"), ("expert", "*")):
            chosen = selection[role]
            ax.plot(chosen["env_steps"], chosen["final_evaluation"]["return_mean"], marker, ms=12,
                    label=f"{role}: {chosen['final_evaluation']['return_mean']:.0f} at {chosen['env_steps']:,}")
        ax.axhline(selection["target_medium_return"], ls="--", lw=0.8, color="gray", label="medium target")
    ax.set_xlabel("env steps (all worlds)")
    ax.set_ylabel("episode return")
    ax.set_title(f"SAC {title}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return write_figure_png(fig, path)


# ---- the export that dataset generation reads -----------------------------------------------------------------


def export_behaviour(trainer: OnlineTrainer, selection: dict[str, Any], png: Path | None) -> Path:
    """Write ``behaviour/``: the two actors, the medium-replay episodes (split in parts below 16 MiB), the
    curves, and ``behaviour.json`` with the choice, the evaluations and every file's sha256."""
    out, cfg = trainer.out, trainer.config
    medium_iteration = int(selection["medium"]["iteration"])
    archive_state = trainer.archive.state()
    recorded = sum(c["iterations"] for c in archive_state["chunks"])
    iterations = min(medium_iteration, recorded)
    worlds = 0
    episodes: list = []
    dropped = 0
    if archive_state["worlds"] and iterations:
        worlds = max(1, min(archive_state["worlds"], cfg.medium_replay_size // iterations))
        rows = read_rows(out / ARCHIVE_DIR, archive_state, iterations)
        episodes, dropped = episodes_from_rows(rows, trainer.obs_dim, trainer.act_dim, range(worlds))

    def fill(staging: Path) -> None:
        files: dict[str, Any] = {}
        policies = {}
        for role in ("medium", "expert"):
            snap = selection[role]
            state = read_tensors(out / SNAPSHOT_DIR / snap["file"], snap)
            policies.update({f"{role}.{k}": v for k, v in state.items()})
        files["policies.safetensors"] = write_tensors(staging / "policies.safetensors", policies)
        parts = _write_medium_replay(staging, episodes)
        for part in parts:
            files[part["file"]] = {"sha256": part["sha256"], "bytes": part["bytes"]}
        for name in ("curve.csv", "evaluations.csv"):
            if (out / name).is_file():
                atomic_write_bytes(staging / name, (out / name).read_bytes())
                files[name] = file_entry(staging / name)
        if png is not None and png.is_file():
            atomic_write_bytes(staging / "curve.png", png.read_bytes())
            files["curve.png"] = file_entry(staging / "curve.png")
        from evaluation.reference import D4RL_REFERENCES

        ref = D4RL_REFERENCES.get(cfg.env_id)
        atomic_write_json(staging / "behaviour.json", {
            "format": {"name": BEHAVIOUR_FORMAT, "version": FORMAT_VERSION},
            "env_id": cfg.env_id,
            "algorithm": "SAC (cleanrl-style, automatic entropy tuning), squashed-Gaussian actor",
            "run": {"config": cfg.to_dict(), "device": str(trainer.device), "backend": trainer.backend,
                    "env_steps": trainer.env_steps, "iterations": trainer.iteration,
                    "grad_steps": trainer.grad_steps, "wall_s": trainer.wall_s,
                    "exact_resume": trainer.exact_resume},
            "actor_spec": trainer.agent.actor.spec(),
            "action_low": trainer.env.action_low.tolist(),
            "action_high": trainer.env.action_high.tolist(),
            "selection": selection,
            "medium_replay": {
                "parts": parts,
                "episodes": len(episodes),
                "transitions": int(sum(len(e.episode) for e in episodes)),
                "worlds": worlds,
                "iterations": iterations,
                "medium_iteration": medium_iteration,
                "archive_covers_medium": recorded >= medium_iteration,
                "cut_episodes": int(sum(e.cut for e in episodes)),
                "dropped_nonfinite_episodes": dropped,
                "rule": (f"every transition of worlds 0..{max(worlds - 1, 0)} collected before the medium snapshot "
                         f"(iterations 0..{max(iterations - 1, 0)}), worlds chosen so that at most "
                         f"{cfg.medium_replay_size} transitions are kept; episodes still running at the cut are "
                         "unfinished (neither terminated nor truncated)"),
            },
            "reference": None if ref is None else ref.to_dict(),
            "files": files,
        })

    target = out / BEHAVIOUR_DIR
    replace_directory(target, fill)
    return target


def _write_medium_replay(directory: Path, episodes: list) -> list[dict[str, Any]]:
    parts: list[dict[str, Any]] = []
    group: list = []
    size = 0

    def emit() -> None:
        if not group:
            return
        name = f"medium_replay-{len(parts):03d}.safetensors"
        eps = [g.episode for g in group]
        arrays = {
            "observations": np.concatenate([e.observations for e in eps]).astype(np.float32),
            "actions": np.concatenate([e.actions for e in eps]).astype(np.float32),
            "rewards": np.concatenate([e.rewards for e in eps]).astype(np.float32),
            "terminations": np.concatenate([e.terminations for e in eps]).astype(np.uint8),
            "truncations": np.concatenate([e.truncations for e in eps]).astype(np.uint8),
            "lengths": np.asarray([len(e) for e in eps], dtype=np.int64),
            "worlds": np.asarray([g.world for g in group], dtype=np.int64),
            "start_iterations": np.asarray([g.start_iteration for g in group], dtype=np.int64),
            "cut": np.asarray([g.cut for g in group], dtype=np.uint8),
        }
        data = save_numpy(arrays)
        atomic_write_bytes(directory / name, data)
        parts.append({"file": name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
                      "episodes": len(eps), "transitions": int(arrays["lengths"].sum())})

    for item in episodes:
        e = item.episode
        need = 4 * (e.observations.size + e.actions.size + e.rewards.size) + 2 * len(e) + 40
        if group and size + need > PART_BYTES:
            emit()
            group, size = [], 0
        group.append(item)
        size += need
    emit()
    return parts


def plot_run(run_dir: str | Path) -> Path | None:
    """Redraw ``curve.png`` of a run directory (or of its ``behaviour/`` export) from its CSV files and
    ``behaviour.json`` (for runs made where matplotlib was missing)."""
    run = Path(run_dir)
    base = run / BEHAVIOUR_DIR if (run / BEHAVIOUR_DIR).is_dir() else run

    def rows(name: str) -> list[dict[str, Any]]:
        path = base / name
        if not path.is_file():
            return []
        with open(path, newline="") as handle:
            return [{k: (float(v) if v not in ("", None) and k != "file" else (v or None)) for k, v in r.items()}
                    for r in csv.DictReader(handle)]

    behaviour = base / "behaviour.json"
    meta = json.loads(behaviour.read_text()) if behaviour.is_file() else {}
    return write_curve_png(base / "curve.png", rows("curve.csv"), rows("evaluations.csv"), meta.get("selection"),
                           meta.get("env_id", run.name))

