"""Adroit recipes (pen, door, hammer, relocate), after D4RL's ``scripts/generation/hand_dapg_*.py``.

* ``expert`` (:func:`generate_expert`): rollouts of the DAPG expert policy, actions sampled from its
  Gaussian (``mean + exp(log_std) * N(0, 1)``) and clipped to [-1, 1], as ``hand_dapg_policies.py`` did;
  D4RL made 5000 episodes of the env's length: 200 steps (door, hammer, relocate), 100 steps (pen, whose
  D4RL env ran 100 steps; ``AdroitHandPen-v1`` runs 200, so pen episodes are truncated at 100 here).
* ``human`` (:func:`generate_human`, door only): the 25 demonstrations replayed from their recorded start
  states (``reset(options={"initial_state_dict": ...})``, i.e. ``set_env_state``), recording what the env
  produces, with clipped actions and a timeout at each demonstration's last step (``hand_dapg_demos.py``).
* ``cloned`` (:func:`generate_cloned`, door only): a behaviour-cloning policy trained on the replayed
  demonstrations, rolled out, then ``hand_dapg_combined.py``'s mixture: the rollouts up to the first
  episode end at or after half the size, then the demonstrations repeated to fill the rest.

Pen, hammer and relocate have no demonstrations in this project, so their ``human`` and ``cloned``
recipes raise :class:`RecipeNotAvailableError` instead of inventing data.

Rollouts run on the Gymnasium environments (MuJoCo C, the reference physics) in a Gymnasium vector env.
Measured on this project's 2-core CPU machine with random actions: a MuJoCo C door step takes ~0.32 ms,
the MuJoCo Warp batch on the CPU device ~1.6 ms per transition (16 worlds), so the C envs are the faster
choice without a GPU (and MuJoCo Warp's door contacts differ from C's at contact onset). Each episode has
its own reset seed and noise generator, so the data do not depend on the number of envs.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
from tqdm.auto import tqdm

from .._io import atomic_write_bytes, atomic_write_json, sha256_file
from ..data.adapters import IdentityAdapter
from ..data.episodes import Episode, EpisodeDataset
from .manifest import DatasetManifest
from .recipes import RecipeNotAvailableError

__all__ = [
    "ADROIT_ENV_IDS",
    "DAPG_DIR_ENV",
    "BehaviourCloningConfig",
    "DapgDataMissingError",
    "Demonstration",
    "GaussianMLPPolicy",
    "RolloutSettings",
    "dapg_dir",
    "dapg_file",
    "generate_cloned",
    "generate_expert",
    "generate_human",
    "load_demonstrations",
    "mix_cloned",
    "replay_demonstrations",
    "rollout_policy",
    "train_behaviour_cloning",
]

ADROIT_ENV_IDS: dict[str, str] = {
    "pen": "AdroitHandPen-v1",
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "relocate": "AdroitHandRelocate-v1",
}
"""D4RL task name -> the Gymnasium-Robotics env the data come from."""

DAPG_DIR_ENV = "YOEO_DAPG_DIR"
"""Environment variable naming the directory of the DAPG policies and demonstrations (``*.npz``)."""

HUMAN_DEMONSTRATIONS: dict[str, str] = {"door": "door-human-demos.npz"}
"""Tasks with human demonstrations in this project -> their file in the DAPG directory."""

NO_HUMAN_DATA = (
    "not available: no human demonstrations in this project (the DAPG data here has door demonstrations only)"
)


class DapgDataMissingError(FileNotFoundError):
    """A DAPG policy or demonstration file is not where the recipe looks for it."""


# --------------------------------------------------------------------------------------------------- files


def dapg_dir() -> Path:
    """The directory holding ``<task>-expert-policy.npz`` and ``door-human-demos.npz``.

    ``$YOEO_DAPG_DIR`` when set; otherwise ``../shared/data/dapg`` next to the repository, when it exists.

    Raises:
        DapgDataMissingError: neither is a directory.
    """
    override = os.environ.get(DAPG_DIR_ENV)
    if override:
        path = Path(override).expanduser()
        if not path.is_dir():
            raise DapgDataMissingError(f"{DAPG_DIR_ENV}={override} is not a directory")
        return path
    repo = Path(__file__).resolve().parents[2]
    checkout = (repo / "pyproject.toml").is_file()
    default = repo.parent / "shared" / "data" / "dapg"
    if checkout and default.is_dir():
        return default
    raise DapgDataMissingError(
        f"the DAPG policies and demonstrations are not available: set {DAPG_DIR_ENV} to the directory holding "
        "<task>-expert-policy.npz and door-human-demos.npz (NumPy archives converted from aravindr93/hand_dapg, "
        "see their README)" + (f", or place them in {default}" if checkout else "")
    )


def dapg_file(name: str) -> Path:
    """Path of one file of the DAPG directory.

    Raises:
        DapgDataMissingError: the directory or the file is missing (the message names both and the variable).
    """
    directory = dapg_dir()
    path = directory / name
    if not path.is_file():
        present = sorted(p.name for p in directory.glob("*.npz"))
        raise DapgDataMissingError(
            f"{name} is missing from {directory} (holding {present or 'no .npz files'}); provide it there or set "
            f"{DAPG_DIR_ENV} to a directory that has it"
        )
    return path


# --------------------------------------------------------------------------------------------------- policy


@dataclass(frozen=True)
class GaussianMLPPolicy:
    """A Gaussian MLP policy (mjrl's ``MLP``): mean from the network, state-independent log-std.

    ``x = (obs - in_shift) / (in_scale + 1e-8)``; hidden layers ``activation(W x + b)``; last layer linear;
    ``mean = y * out_scale + out_shift``; a sampled action is ``mean + exp(log_std) * N(0, 1)``.

    Attributes:
        weights: ``(out, in)`` matrices of the layers, first to last.
        biases: the layers' bias vectors.
        log_std: ``(act_dim,)`` log standard deviations.
        in_shift / in_scale: observation normalisation, ``(obs_dim,)`` or length 1.
        out_shift / out_scale: action de-normalisation, ``(act_dim,)`` or length 1.
        activation: ``"tanh"`` (DAPG) or ``"relu"``.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    log_std: np.ndarray
    in_shift: np.ndarray
    in_scale: np.ndarray
    out_shift: np.ndarray
    out_scale: np.ndarray
    activation: Literal["tanh", "relu"] = "tanh"

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("a Gaussian MLP needs as many bias vectors as weight matrices (at least one)")
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ValueError(f"layer {k}: weight {w.shape} and bias {b.shape} do not fit")
            if k and w.shape[1] != self.weights[k - 1].shape[0]:
                previous = self.weights[k - 1].shape[0]
                raise ValueError(f"layer {k} takes {w.shape[1]} inputs, layer {k - 1} gives {previous}")
        if self.log_std.shape != (self.act_dim,):
            raise ValueError(f"log_std has shape {self.log_std.shape}, expected ({self.act_dim},)")
        if self.activation not in ("tanh", "relu"):
            raise ValueError(f"activation must be 'tanh' or 'relu', got {self.activation!r}")

    @property
    def obs_dim(self) -> int:
        """Observation width."""
        return int(self.weights[0].shape[1])

    @property
    def act_dim(self) -> int:
        """Action width."""
        return int(self.weights[-1].shape[0])

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """Widths of the hidden layers."""
        return tuple(int(w.shape[0]) for w in self.weights[:-1])

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str]) -> "GaussianMLPPolicy":
        """Read a policy archive: ``W0,b0,...,in_shift,in_scale,out_shift,out_scale,log_std`` and an optional
        ``activation`` string (``tanh`` when absent, as in the DAPG expert archives). Nothing is unpickled.

        Raises:
            KeyError: a key is missing (the message lists the archive's keys).
        """
        with np.load(path, allow_pickle=False) as archive:
            keys = set(archive.files)
            layers = sum(1 for k in keys if k.startswith("W"))
            needed = [f"{p}{i}" for i in range(layers) for p in ("W", "b")]
            needed += ["in_shift", "in_scale", "out_shift", "out_scale", "log_std"]
            missing = [k for k in needed if k not in keys]
            if missing or layers == 0:
                raise KeyError(f"{path} lacks {missing or ['W0']} for a Gaussian MLP; it has {sorted(keys)}")
            arrays = {k: np.asarray(archive[k], dtype=np.float64) for k in needed}
            activation = str(archive["activation"]) if "activation" in keys else "tanh"
        return cls(
            weights=tuple(arrays[f"W{i}"] for i in range(layers)),
            biases=tuple(arrays[f"b{i}"] for i in range(layers)),
            log_std=arrays["log_std"],
            in_shift=arrays["in_shift"],
            in_scale=arrays["in_scale"],
            out_shift=arrays["out_shift"],
            out_scale=arrays["out_scale"],
            activation=activation,  # type: ignore[arg-type]
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The parameters (and the activation name) under the archive's key names, for ``np.savez``."""
        out = {f"W{i}": w for i, w in enumerate(self.weights)} | {f"b{i}": b for i, b in enumerate(self.biases)}
        return out | {"in_shift": self.in_shift, "in_scale": self.in_scale, "out_shift": self.out_shift,
                      "out_scale": self.out_scale, "log_std": self.log_std, "activation": np.array(self.activation)}

    def mean(self, observations: np.ndarray) -> np.ndarray:
        """Mean actions of a ``(N, obs_dim)`` batch (float64, not clipped)."""
        x = (np.asarray(observations, dtype=np.float64) - self.in_shift) / (self.in_scale + 1e-8)
        act = np.tanh if self.activation == "tanh" else (lambda v: np.maximum(v, 0.0))
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            x = act(x @ w.T + b)
        y = x @ self.weights[-1].T + self.biases[-1]
        return y * self.out_scale + self.out_shift

    def sample(self, observations: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """``mean + exp(log_std) * noise`` for standard-normal ``noise`` of shape ``(N, act_dim)``."""
        return self.mean(observations) + np.exp(self.log_std) * noise


# --------------------------------------------------------------------------------------------------- rollouts


@dataclass(frozen=True)
class RolloutSettings:
    """How rollouts are batched (the data do not depend on it)."""

    num_envs: int = 8  # sub-environments stepped together
    # "sync": all envs in this process; "async": a worker process per env; "auto": async on >= 4 cores
    vectorization: Literal["auto", "sync", "async"] = "auto"

    def resolved(self) -> tuple[int, str]:
        """``(num_envs, "sync" | "async")``."""
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        mode = self.vectorization
        if mode == "auto":
            mode = "async" if (os.cpu_count() or 1) >= 4 else "sync"
        if mode not in ("sync", "async"):
            raise ValueError(f"vectorization must be 'auto', 'sync' or 'async', got {mode!r}")
        return self.num_envs, mode


def _reset_seed(seed: int, episode: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, episode, attempt, 0]).generate_state(1)[0])


def _noise_rng(seed: int, episode: int, attempt: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, episode, attempt, 1]))


def _episode_lengths(transitions: int, episode_steps: int) -> list[int]:
    full, rest = divmod(int(transitions), int(episode_steps))
    return [episode_steps] * full + ([rest] if rest else [])


def rollout_policy(
    env_id: str,
    policy: GaussianMLPPolicy,
    *,
    transitions: int,
    episode_steps: int,
    seed: int,
    sample: bool = True,
    settings: RolloutSettings = RolloutSettings(),
    progress: bool = True,
    desc: str = "rollouts",
    max_discard_fraction: float = 0.05,
) -> tuple[list[Episode], dict[str, Any]]:
    """Roll ``policy`` out for exactly ``transitions`` transitions in episodes of ``episode_steps``.

    Episode ``i`` is reset with a seed derived from ``(seed, i)`` and draws its action noise from its own
    generator, so the episodes do not depend on ``settings``. Actions are clipped to [-1, 1] and rounded to
    float32 before the env gets them, so the stored actions are exactly the executed ones. Episodes end
    truncated at ``episode_steps`` (or terminated, as the env says); the last one is cut short when
    ``transitions`` is not a multiple (neither terminal nor truncated). An episode in which MuJoCo reports an
    unstable simulation is discarded and run again with a new seed (counted).

    Returns:
        the episodes in episode order, and statistics (returns, successes, discarded episodes, batching).

    Raises:
        RuntimeError: more than ``max_discard_fraction`` of the episodes were unstable.
    """
    from evaluation.gym_backend import make_vector_env
    from evaluation.tasks import get_task

    task = get_task(env_id)
    if policy.obs_dim != task.obs_dim or policy.act_dim != task.act_dim:
        raise ValueError(
            f"the policy maps {policy.obs_dim} -> {policy.act_dim}, {env_id} has observations of {task.obs_dim} "
            f"and actions of {task.act_dim}"
        )
    lengths = _episode_lengths(transitions, episode_steps)
    num_envs, mode = settings.resolved()
    num_envs = min(num_envs, len(lengths))
    queue = [(i, 0) for i in reversed(range(len(lengths)))]  # (episode, attempt); a stack, next one last
    finished: dict[int, Episode] = {}
    successes: dict[int, bool] = {}
    discarded = 0
    act_dim = policy.act_dim

    vec = make_vector_env(task, num_envs, mode=mode, max_episode_steps=episode_steps)
    bar = tqdm(total=transitions, unit="step", desc=desc, disable=not progress, dynamic_ncols=True)
    try:
        slots: list[tuple[int, int] | None] = [queue.pop() for _ in range(num_envs)]
        rngs = [_noise_rng(seed, *s) for s in slots]  # type: ignore[misc]
        obs, _ = vec.reset(seed=[_reset_seed(seed, *s) for s in slots])  # type: ignore[misc]
        buffers: list[dict[str, list]] = [_new_buffer(o) for o in obs]
        while len(finished) < len(lengths):
            noise = np.zeros((num_envs, act_dim))
            for j, slot in enumerate(slots):
                if slot is not None and sample:
                    noise[j] = rngs[j].standard_normal(act_dim)
            raw = policy.sample(obs, noise) if sample else policy.mean(obs)
            actions = np.clip(raw, -1.0, 1.0).astype(np.float32)  # the env gets exactly the stored actions
            obs, reward, terminated, truncated, info = vec.step(actions)
            ended = np.zeros(num_envs, dtype=bool)
            reset_seeds: list[int | None] = [None] * num_envs
            for j, slot in enumerate(slots):
                if slot is None:
                    ended[j] = True
                    continue
                buf = buffers[j]
                buf["obs"].append(np.array(obs[j]))
                buf["act"].append(actions[j])
                buf["rew"].append(float(reward[j]))
                buf["success"] |= bool(info["eval_success"][j])
                steps = len(buf["act"])
                bar.update(1)
                unstable = bool(info["eval_nonfinite"][j])
                if not (unstable or terminated[j] or truncated[j] or steps >= lengths[slot[0]]):
                    continue
                ended[j] = True
                if unstable:
                    discarded += 1
                    bar.update(-steps)
                    if discarded > max_discard_fraction * len(lengths) + 1:
                        raise RuntimeError(
                            f"{env_id}: {discarded} episodes went unstable (MuJoCo bad qpos/qvel/qacc warnings); "
                            "the policy or the simulator is broken"
                        )
                    queue.append((slot[0], slot[1] + 1))
                else:
                    finished[slot[0]] = _to_episode(buf, bool(terminated[j]), bool(truncated[j]))
                    successes[slot[0]] = buf["success"]
                slots[j] = queue.pop() if queue else None
                if slots[j] is not None:
                    reset_seeds[j] = _reset_seed(seed, *slots[j])  # type: ignore[misc]
                    rngs[j] = _noise_rng(seed, *slots[j])  # type: ignore[misc]
            if ended.any() and len(finished) < len(lengths):
                fresh, _ = vec.reset(seed=reset_seeds, options={"reset_mask": ended})
                for j in np.flatnonzero(ended):
                    obs[j] = fresh[j]
                    if slots[j] is not None:
                        buffers[j] = _new_buffer(fresh[j])
    finally:
        bar.close()
        vec.close()

    episodes = [finished[i] for i in range(len(lengths))]
    complete = [ep for ep in episodes if ep.terminal or bool(ep.truncations[-1])] or episodes
    returns = np.array([float(ep.rewards.sum()) for ep in complete])
    stats = {
        "episodes": len(episodes),
        "episode_steps": episode_steps,
        "actions": "sampled: clip(mean + exp(log_std) * N(0, 1), -1, 1)" if sample else "mean, clipped to [-1, 1]",
        "return_mean": float(returns.mean()),  # over the episodes not cut by the size
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "success_rate": float(np.mean([successes[i] for i in range(len(lengths))])),
        "discarded_unstable_episodes": discarded,
        "num_envs": num_envs,
        "vectorization": mode,
        "physics": "MuJoCo C through the Gymnasium env",
    }
    return episodes, stats


def _new_buffer(first_obs: np.ndarray) -> dict[str, Any]:
    return {"obs": [np.array(first_obs)], "act": [], "rew": [], "success": False}


def _to_episode(buf: dict[str, Any], terminated: bool, truncated: bool) -> Episode:
    steps = len(buf["act"])
    term = np.zeros(steps, dtype=bool)
    trunc = np.zeros(steps, dtype=bool)
    term[-1], trunc[-1] = terminated, truncated
    return Episode(
        observations=np.asarray(buf["obs"], dtype=np.float32),
        actions=np.asarray(buf["act"], dtype=np.float32),
        rewards=np.asarray(buf["rew"], dtype=np.float64),
        terminations=term,
        truncations=trunc,
    )


# --------------------------------------------------------------------------------------------------- demonstrations


@dataclass(frozen=True)
class Demonstration:
    """One recorded demonstration.

    Attributes:
        observations: ``(T, obs_dim)`` observations recorded before each action.
        actions: ``(T, act_dim)`` actions as recorded (not clipped).
        rewards: ``(T,)`` rewards as recorded (by the original mj_envs environment).
        init_state: the env's ``set_env_state`` dict (door: ``qpos``, ``qvel``, ``door_body_pos``).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    init_state: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def load_demonstrations(path: str | os.PathLike[str]) -> list[Demonstration]:
    """Read ``epNN_observations/actions/rewards`` and ``epNN_init_<key>`` arrays of a demonstrations archive.

    Raises:
        KeyError: an episode lacks one of its arrays, or the archive holds none.
        ValueError: an episode's arrays have inconsistent lengths.
    """
    with np.load(path, allow_pickle=False) as archive:
        data = {k: np.asarray(archive[k]) for k in archive.files}
    prefixes = sorted({k.split("_", 1)[0] for k in data if k.startswith("ep") and "_" in k})
    if not prefixes:
        raise KeyError(f"{path} holds no epNN_* arrays; it has {sorted(data)[:10]}")
    demos = []
    for prefix in prefixes:
        missing = [f"{prefix}_{k}" for k in ("observations", "actions", "rewards") if f"{prefix}_{k}" not in data]
        init = {k[len(prefix) + len("_init_"):]: v.astype(np.float64) for k, v in data.items()
                if k.startswith(f"{prefix}_init_")}
        if missing or not init:
            raise KeyError(f"{path}: episode {prefix} lacks {missing or [prefix + '_init_*']}")
        obs, act, rew = (data[f"{prefix}_{k}"] for k in ("observations", "actions", "rewards"))
        if not (obs.shape[0] == act.shape[0] == rew.shape[0]):
            raise ValueError(f"{path}: episode {prefix} has {obs.shape[0]} observations, {act.shape[0]} actions, "
                             f"{rew.shape[0]} rewards")
        demos.append(Demonstration(obs.astype(np.float64), act.astype(np.float64), rew.astype(np.float64), init))
    return demos


def replay_demonstrations(
    env_id: str,
    demos: Sequence[Demonstration],
    *,
    seed: int,
    transitions: int | None = None,
    progress: bool = True,
) -> tuple[list[Episode], dict[str, Any]]:
    """Replay demonstrations from their start states and record what the env produces.

    Each demonstration runs in ``gym.make(env_id, max_episode_steps=len(demo))``, reset with
    ``options={"initial_state_dict": demo.init_state}`` (the env's ``set_env_state``), stepping the recorded
    actions clipped to [-1, 1] (in float32, as stored); the last step is truncated (D4RL's timeout). With
    ``transitions`` the replay stops there and the last episode is cut (neither terminal nor truncated).

    Returns:
        the episodes, and statistics: how far the replayed observations and rewards are from the recorded
        ones (per episode, per observation dimension and overall), returns and successes.
    """
    from evaluation.tasks import get_task

    task = get_task(env_id)
    total = sum(len(d) for d in demos)
    budget = total if transitions is None else int(transitions)
    if not 1 <= budget <= total:
        raise ValueError(f"{env_id}: the {len(demos)} demonstrations hold {total} transitions; asked for {budget}")
    envs: dict[int, Any] = {}
    episodes: list[Episode] = []
    per_episode: list[dict[str, Any]] = []
    dim_max = np.zeros(task.obs_dim)
    recorded = np.concatenate([d.observations for d in demos])
    # Dimensions that are flags in the recordings (door_open is -1 or 1): a flag flipping one step earlier
    # counts 2 in the maximum, so the continuous dimensions get their own maximum too.
    flags = np.array([np.unique(recorded[:, k]).size <= 2 for k in range(recorded.shape[1])])
    bar = tqdm(total=budget, unit="step", desc=f"{env_id} replay", disable=not progress, dynamic_ncols=True)
    try:
        for i, demo in enumerate(demos):
            if budget <= 0:
                break
            steps = min(len(demo), budget)
            if len(demo) not in envs:
                envs[len(demo)] = task.make_env(max_episode_steps=len(demo))
            env = envs[len(demo)]
            obs, _ = env.reset(seed=_reset_seed(seed, i, 0), options={"initial_state_dict": dict(demo.init_state)})
            buf = _new_buffer(obs)
            terminated = truncated = False
            for t in range(steps):
                action = np.clip(demo.actions[t], -1.0, 1.0).astype(np.float32)
                obs, reward, terminated, truncated, info = env.step(action)
                buf["obs"].append(obs)
                buf["act"].append(action)
                buf["rew"].append(float(reward))
                buf["success"] |= bool(info.get("success", False))
                bar.update(1)
                if terminated:
                    break
            budget -= len(buf["act"])
            episode = _to_episode(buf, bool(terminated), bool(truncated) and len(buf["act"]) == len(demo))
            episodes.append(episode)
            replayed = np.asarray(buf["obs"][: len(buf["act"])], dtype=np.float64)
            deviation = np.abs(replayed - demo.observations[: len(replayed)])
            dim_max = np.maximum(dim_max, deviation.max(axis=0))
            step_max = deviation.max(axis=1)
            reward_dev = np.abs(np.asarray(buf["rew"]) - demo.rewards[: len(buf["rew"])])
            per_episode.append({
                "steps": len(buf["act"]),
                "max_obs_deviation": float(step_max.max()),
                "obs_deviation_at_start": float(step_max[0]),
                "median_step_obs_deviation": float(np.median(step_max)),
                "max_reward_deviation": float(reward_dev.max()),
                "replayed_return": float(np.sum(buf["rew"])),
                "recorded_return": float(demo.rewards[: len(buf["rew"])].sum()),
                "success": bool(buf["success"]),
            })
    finally:
        bar.close()
        for env in envs.values():
            env.close()
    stats = {
        "demonstrations_replayed": len(episodes),
        "demonstration_transitions": total,
        "max_obs_deviation": float(max(e["max_obs_deviation"] for e in per_episode)),
        "max_obs_deviation_at_start": float(max(e["obs_deviation_at_start"] for e in per_episode)),
        "max_obs_deviation_continuous_dims": float(dim_max[~flags].max()) if (~flags).any() else 0.0,
        "flag_dims": [int(k) for k in np.flatnonzero(flags)],
        "max_obs_deviation_per_dim": [float(v) for v in dim_max],
        "max_reward_deviation": float(max(e["max_reward_deviation"] for e in per_episode)),
        "success_rate": float(np.mean([e["success"] for e in per_episode])),
        "per_episode": per_episode,
        "note": "deviation = |replayed - recorded| observation (max over steps and dims); the recorded rewards come "
                "from the original mj_envs env, whose door distance term had the opposite sign",
    }
    return episodes, stats


# --------------------------------------------------------------------------------------------------- behaviour cloning


@dataclass
class BehaviourCloningConfig:
    """The behaviour-cloning policy of the ``cloned`` recipe (D4RL did not publish its BC settings).

    Following mjrl's ``BC`` (the trainer of the hand_dapg code): a Gaussian MLP, observations normalised by
    the data's mean and std, the mean fitted by MSE with Adam; the log-std is then the maximum-likelihood
    value for that mean (log of the per-dimension residual std on the training data).
    """

    hidden_sizes: tuple[int, ...] = (256, 256)  # widths of the mean network's hidden layers
    activation: Literal["tanh", "relu"] = "relu"  # hidden activation
    steps: int = 20_000  # Adam steps
    batch_size: int = 256  # transitions per step, drawn uniformly with replacement
    learning_rate: float = 1e-3  # Adam learning rate
    weight_decay: float = 0.0  # Adam L2 weight decay
    min_std: float = 1e-3  # floor of the fitted action std

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "BehaviourCloningConfig":
        """Build from manifest parameters; unknown keys raise ``ValueError``."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown behaviour-cloning setting(s) {unknown}; known: {sorted(known)}")
        values = dict(data)
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(int(v) for v in values["hidden_sizes"])
        return cls(**values)


def train_behaviour_cloning(
    observations: np.ndarray,
    actions: np.ndarray,
    config: BehaviourCloningConfig,
    *,
    seed: int,
    device: str = "cpu",
    progress: bool = True,
) -> tuple[GaussianMLPPolicy, dict[str, Any]]:
    """Fit a :class:`GaussianMLPPolicy` to ``(observations, actions)`` pairs.

    Returns:
        the policy (NumPy parameters) and training statistics (initial and final MSE, fitted std).
    """
    import torch

    obs = np.asarray(observations, dtype=np.float64)
    act = np.asarray(actions, dtype=np.float64)
    in_shift, in_scale = obs.mean(axis=0), obs.std(axis=0)
    dev = torch.device(device)
    x_all = torch.as_tensor((obs - in_shift) / (in_scale + 1e-8), dtype=torch.float32, device=dev)
    y_all = torch.as_tensor(act, dtype=torch.float32, device=dev)
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(seed)
        layers: list[torch.nn.Module] = []
        width = obs.shape[1]
        for hidden in config.hidden_sizes:
            activation = torch.nn.Tanh() if config.activation == "tanh" else torch.nn.ReLU()
            layers += [torch.nn.Linear(width, hidden), activation]
            width = hidden
        layers.append(torch.nn.Linear(width, act.shape[1]))
        net = torch.nn.Sequential(*layers).to(dev)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        initial_mse = float(torch.mean((net(x_all) - y_all) ** 2))
    for _ in tqdm(range(config.steps), desc="behaviour cloning", unit="step", disable=not progress, dynamic_ncols=True):
        idx = torch.as_tensor(rng.integers(0, len(obs), config.batch_size), device=dev)
        loss = torch.mean((net(x_all[idx]) - y_all[idx]) ** 2)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        residual = (net(x_all) - y_all).double().cpu().numpy()
    std = np.maximum(residual.std(axis=0), config.min_std)
    linear = [m for m in net if isinstance(m, torch.nn.Linear)]
    policy = GaussianMLPPolicy(
        weights=tuple(m.weight.detach().double().cpu().numpy() for m in linear),
        biases=tuple(m.bias.detach().double().cpu().numpy() for m in linear),
        log_std=np.log(std),
        in_shift=in_shift,
        in_scale=in_scale,
        out_shift=np.zeros(1),
        out_scale=np.ones(1),
        activation=config.activation,
    )
    stats = {
        "training_transitions": int(len(obs)),
        "initial_mse": initial_mse,
        "final_mse": float(np.mean(residual**2)),
        "fitted_std_mean": float(std.mean()),
        "config": {**asdict(config), "hidden_sizes": list(config.hidden_sizes)},
    }
    return policy, stats


def mix_cloned(
    cloned: Sequence[Episode], demonstrations: Sequence[Episode], size: int
) -> tuple[list[Episode], dict[str, Any]]:
    """``hand_dapg_combined.py``'s mixture of exactly ``size`` transitions.

    The cloned-policy episodes up to the first episode end at or after ``size // 2`` come first (when that
    would leave nothing for the demonstrations, exactly ``size // 2`` steps, the last episode cut); then the
    demonstrations, repeated in order as often as needed, the last copy cut to fill ``size``.
    """
    if size < 2:
        raise ValueError(f"a cloned mixture needs size >= 2, got {size}")
    half = size // 2
    head: list[Episode] = []
    count = 0
    for ep in cloned:
        if count >= half:
            break
        head.append(ep)
        count += len(ep)
    if count >= size:
        head[-1] = _cut(head[-1], len(head[-1]) - (count - half))
        count = half
    if count < half:
        raise ValueError(f"{sum(len(e) for e in cloned)} cloned-policy transitions cannot fill half of {size}")
    tail: list[Episode] = []
    remaining = size - count
    copies = 0
    while remaining > 0:
        for ep in demonstrations:
            if remaining <= 0:
                break
            piece = ep if len(ep) <= remaining else _cut(ep, remaining)
            tail.append(piece)
            remaining -= len(piece)
        copies += 1
    stats = {
        "cloned_episodes": len(head),
        "cloned_transitions": count,
        "demonstration_episodes": len(tail),
        "demonstration_transitions": size - count,
        "demonstration_passes": copies,
    }
    return head + tail, stats


def _cut(ep: Episode, steps: int) -> Episode:
    if steps >= len(ep):
        return ep
    return Episode(
        observations=ep.observations[: steps + 1],
        actions=ep.actions[:steps],
        rewards=ep.rewards[:steps],
        terminations=np.zeros(steps, dtype=bool),
        truncations=np.zeros(steps, dtype=bool),
    )


# --------------------------------------------------------------------------------------------------- recipes


def _env_id(manifest: DatasetManifest) -> str:
    expected = ADROIT_ENV_IDS.get(manifest.task)
    if expected is None:
        raise ValueError(f"{manifest.dataset_id}: {manifest.task!r} is not an Adroit task ({sorted(ADROIT_ENV_IDS)})")
    if manifest.env_id != expected:
        raise ValueError(f"{manifest.dataset_id}: env_id is {manifest.env_id}, the {manifest.task} task is {expected}")
    return expected


def _settings(params: dict[str, Any]) -> RolloutSettings:
    return RolloutSettings(num_envs=int(params.get("num_envs", 8)), vectorization=params.get("vectorization", "auto"))


def _dataset(manifest: DatasetManifest, episodes: list[Episode], metadata: dict[str, Any]) -> EpisodeDataset:
    return EpisodeDataset(
        episodes,
        env_id=manifest.env_id,
        dataset_id=manifest.dataset_id,
        adapter=IdentityAdapter(int(episodes[0].observations.shape[1])).to_json(),
        metadata=metadata,
    )


def _source(path: Path) -> dict[str, str]:
    return {"file": path.name, "sha256": sha256_file(path)}


def _human_episodes(manifest: DatasetManifest, *, seed: int, transitions: int | None, progress: bool
                    ) -> tuple[list[Episode], dict[str, Any], Path]:
    name = HUMAN_DEMONSTRATIONS.get(manifest.task)
    if name is None:
        raise RecipeNotAvailableError(f"{manifest.dataset_id}: {NO_HUMAN_DATA}")
    path = dapg_file(manifest.params.get("demos_file", name))
    episodes, stats = replay_demonstrations(_env_id(manifest), load_demonstrations(path), seed=seed,
                                            transitions=transitions, progress=progress)
    return episodes, stats, path


def generate_expert(
    manifest: DatasetManifest, *, size: int | None, seed: int, device: str, progress: bool, work_dir: Path
) -> EpisodeDataset:
    """``expert``: DAPG expert rollouts with sampled actions (``params``: ``policy_file``, ``episode_steps``,
    ``sample_actions``, ``num_envs``, ``vectorization``). The policy runs in NumPy; ``device`` is unused."""
    env_id = _env_id(manifest)
    params = manifest.params
    size = int(manifest.target_transitions if size is None else size)  # type: ignore[arg-type]
    path = dapg_file(params.get("policy_file", f"{manifest.task}-expert-policy.npz"))
    policy = GaussianMLPPolicy.from_npz(path)
    episodes, stats = rollout_policy(
        env_id, policy, transitions=size, episode_steps=int(params["episode_steps"]), seed=seed,
        sample=bool(params.get("sample_actions", True)), settings=_settings(params), progress=progress,
        desc=f"{manifest.task} expert",
    )
    return _dataset(manifest, episodes, {"recipe": "adroit.expert", "policy_source": _source(path), "rollouts": stats})


def generate_human(
    manifest: DatasetManifest, *, size: int | None, seed: int, device: str, progress: bool, work_dir: Path
) -> EpisodeDataset:
    """``human`` (door only): the demonstrations replayed from their start states (``params``: ``demos_file``).

    Raises:
        RecipeNotAvailableError: the task has no demonstrations in this project.
    """
    size = int(manifest.target_transitions if size is None else size)  # type: ignore[arg-type]
    episodes, stats, path = _human_episodes(manifest, seed=seed, transitions=size, progress=progress)
    return _dataset(manifest, episodes, {"recipe": "adroit.human", "demos_source": _source(path), "replay": stats})


def generate_cloned(
    manifest: DatasetManifest, *, size: int | None, seed: int, device: str, progress: bool, work_dir: Path
) -> EpisodeDataset:
    """``cloned`` (door only): BC on the replayed demonstrations, its rollouts, mixed half and half with them.

    ``params``: ``demos_file``, ``episode_steps``, ``bc`` (:class:`BehaviourCloningConfig` fields),
    ``num_envs``, ``vectorization``. The BC policy is saved to ``work_dir/bc_policy.npz`` with its settings
    in ``bc_policy.json``.

    Raises:
        RecipeNotAvailableError: the task has no demonstrations in this project.
    """
    env_id = _env_id(manifest)
    params = manifest.params
    size = int(manifest.target_transitions if size is None else size)  # type: ignore[arg-type]
    demos, replay_stats, path = _human_episodes(manifest, seed=seed, transitions=None, progress=progress)
    observations = np.concatenate([ep.observations[:-1] for ep in demos])
    actions = np.concatenate([ep.actions for ep in demos])
    config = BehaviourCloningConfig.from_dict(dict(params.get("bc", {})))
    policy, bc_stats = train_behaviour_cloning(observations, actions, config, seed=seed, device=device,
                                               progress=progress)
    bc_path = _save_policy(policy, bc_stats, work_dir)
    steps = int(params["episode_steps"])
    half = size // 2
    cloned_transitions = max(steps * math.ceil(half / steps), 1)
    if cloned_transitions >= size:
        cloned_transitions = half
    rollouts, rollout_stats = rollout_policy(
        env_id, policy, transitions=cloned_transitions, episode_steps=steps, seed=seed, sample=True,
        settings=_settings(params), progress=progress, desc=f"{manifest.task} cloned rollouts",
    )
    episodes, mix_stats = mix_cloned(rollouts, demos, size)
    bc_stats["saved_to"] = {"file": str(bc_path), "sha256": sha256_file(bc_path)}
    metadata = {
        "recipe": "adroit.cloned",
        "demos_source": _source(path),
        "replay": {k: v for k, v in replay_stats.items() if k != "per_episode"},
        "behaviour_cloning": bc_stats,
        "rollouts": rollout_stats,
        "mixture": mix_stats,
    }
    return _dataset(manifest, episodes, metadata)


def _save_policy(policy: GaussianMLPPolicy, stats: dict[str, Any], work_dir: Path) -> Path:
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **policy.arrays())
    path = Path(work_dir) / "bc_policy.npz"
    atomic_write_bytes(path, buffer.getvalue())
    atomic_write_json(Path(work_dir) / "bc_policy.json", {"activation": policy.activation, **stats})
    return path
