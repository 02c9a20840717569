"""Small generated datasets: Hopper-v5 rollouts (MuJoCo, no network) and a 1-step contextual bandit with a known answer."""

from __future__ import annotations

from typing import Literal

import gymnasium as gym
import numpy as np

from .adapters import IdentityAdapter
from .episodes import Episode, EpisodeDataset

HOPPER_ENV_ID = "Hopper-v5"
HOPPER_POLICIES = ("noisy-scripted", "random")

# PD gains of the scripted stand controller (see ``hopper_stand_action``).
_STAND_KP = 1.0
_STAND_KD = 0.1


def hopper_stand_action(observation: np.ndarray) -> np.ndarray:
    """The scripted Hopper controller: a PD law driving the thigh, leg and foot joints to zero angle.

    ``a = clip(-1.0 * q_joints - 0.1 * qdot_joints, -1, 1)`` with ``q_joints = obs[2:5]`` and
    ``qdot_joints = obs[8:11]`` (Hopper-v5 observations are ``qpos[1:]`` then ``qvel``). Noise-free it stands
    upright for the whole 1000-step episode (return ~1000, the healthy reward, against ~20-40 for uniform random
    actions, which fall within ~20-40 steps); it does not hop forward.
    """
    q = observation[2:5]
    qdot = observation[8:11]
    return np.clip(-_STAND_KP * q - _STAND_KD * qdot, -1.0, 1.0).astype(np.float32)


def collect_hopper_dataset(
    num_steps: int = 5000,
    seed: int = 0,
    policy: Literal["noisy-scripted", "random"] = "noisy-scripted",
    noise_range: tuple[float, float] = (0.0, 1.0),
) -> EpisodeDataset:
    """Roll out Gymnasium ``Hopper-v5`` for exactly ``num_steps`` transitions.

    Args:
        num_steps: number of transitions in total.
        seed: seeds the first ``env.reset``, the action space and the noise generator; later resets continue the
            env's own generator, so the whole dataset is a function of ``seed``.
        policy: ``"noisy-scripted"``: ``hopper_stand_action`` plus Gaussian noise ``sigma * N(0, I)`` (clipped to
            [-1, 1]) with ``sigma ~ U(noise_range)`` drawn per episode. Small sigma stands for 1000 steps
            (truncated), sigma >= ~0.3 falls after tens to a few hundred steps (terminated), so episode quality
            varies. ``"random"``: uniform random actions.
        noise_range: range of the per-episode noise scale of ``"noisy-scripted"``.

    Returns:
        episodes with terminations / truncations exactly as gymnasium reports them; the last episode, cut by the
        step budget, is neither (unfinished). Observations and actions are float32. ``metadata`` records the policy,
        seed and per-episode noise scales.
    """
    if policy not in HOPPER_POLICIES:
        raise ValueError(f"policy must be one of {HOPPER_POLICIES}, got {policy!r}")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    low, high = float(noise_range[0]), float(noise_range[1])
    if not 0.0 <= low <= high:
        raise ValueError(f"noise_range must satisfy 0 <= low <= high, got {noise_range}")

    env = gym.make(HOPPER_ENV_ID)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    episodes: list[Episode] = []
    noise_levels: list[float] = []
    try:
        obs, _ = env.reset(seed=seed)
        remaining = num_steps
        while remaining > 0:
            sigma = float(rng.uniform(low, high)) if policy == "noisy-scripted" else 0.0
            noise_levels.append(sigma)
            observations, actions, rewards = [np.asarray(obs, np.float32)], [], []
            terminated = truncated = False
            while remaining > 0 and not (terminated or truncated):
                if policy == "random":
                    action = np.asarray(env.action_space.sample(), dtype=np.float32)
                else:
                    action = hopper_stand_action(obs) + sigma * rng.standard_normal(3).astype(np.float32)
                    action = np.clip(action, -1.0, 1.0)
                obs, reward, terminated, truncated, _ = env.step(action)
                observations.append(np.asarray(obs, np.float32))
                actions.append(action)
                rewards.append(float(reward))
                remaining -= 1
            steps = len(actions)
            term = np.zeros(steps, dtype=bool)
            trunc = np.zeros(steps, dtype=bool)
            term[-1], trunc[-1] = bool(terminated), bool(truncated)
            episodes.append(Episode(np.stack(observations), np.stack(actions), np.array(rewards), term, trunc))
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()

    return EpisodeDataset(
        episodes,
        env_id=HOPPER_ENV_ID,
        dataset_id=f"synthetic/hopper-{policy}-seed{seed}-steps{num_steps}",
        adapter=IdentityAdapter(int(episodes[0].observations.shape[1])).to_json(),
        metadata={
            "loaded_from": {"format": "synthetic", "generator": "collect_hopper_dataset", "policy": policy,
                            "seed": seed, "num_steps": num_steps, "noise_range": [low, high]},
            "generator": "collect_hopper_dataset",
            "policy": policy,
            "seed": seed,
            "num_steps": num_steps,
            "noise_range": [low, high],
            "noise_levels": noise_levels,
            "gymnasium_version": gym.__version__,
        },
    )


# ----------------------------------------------------------------------------------------- contextual bandit

BANDIT_CLUSTERS = (-0.8, 0.0, 0.8)
BANDIT_REWARD_WIDTH = 0.3


def contextual_bandit_best_action(states: np.ndarray) -> np.ndarray:
    """Best in-support action per state, shape ``(..., 1)``: +0.8 where ``s[0] >= 0``, -0.8 elsewhere."""
    states = np.asarray(states)
    return np.where(states[..., :1] >= 0.0, 0.8, -0.8).astype(np.float32)


def contextual_bandit_reward(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Noise-free reward ``exp(-((a - a*(s)) / 0.3)^2)``, shape ``(...)``: 1 at the best cluster, ~1e-3 at a = 0."""
    best = contextual_bandit_best_action(states)[..., 0]
    return np.exp(-(((np.asarray(actions)[..., 0] - best) / BANDIT_REWARD_WIDTH) ** 2))


def contextual_bandit_dataset(
    num_samples: int = 1000,
    seed: int = 0,
    cluster_std: float = 0.05,
    reward_noise: float = 0.0,
) -> EpisodeDataset:
    """A 1-step dataset with a known best in-support action, for trainer tests.

    Every episode is one terminal step. States ``s ~ U[-1, 1]^2`` (``s[1]`` is a distractor); behaviour actions
    come from the clusters -0.8, 0, +0.8 with equal probability plus ``N(0, cluster_std^2)`` noise, clipped to
    [-1, 1]. The reward is ``contextual_bandit_reward`` (+ optional ``N(0, reward_noise^2)``): the best in-support
    action is ``contextual_bandit_best_action(s)`` (+0.8 if ``s[0] >= 0`` else -0.8, reward ~1), while behaviour
    cloning's mean action is ~0 (reward ~0.001) and the opposite cluster gets ~0. The final observation repeats the
    state (it is never bootstrapped from).
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    rng = np.random.default_rng(seed)
    states = rng.uniform(-1.0, 1.0, size=(num_samples, 2)).astype(np.float32)
    cluster = rng.integers(0, len(BANDIT_CLUSTERS), size=num_samples)
    actions = np.asarray(BANDIT_CLUSTERS, dtype=np.float32)[cluster] + cluster_std * rng.standard_normal(num_samples)
    actions = np.clip(actions, -1.0, 1.0).astype(np.float32)[:, None]
    rewards = contextual_bandit_reward(states, actions) + reward_noise * rng.standard_normal(num_samples)
    episodes = [
        Episode(
            observations=np.stack([states[i], states[i]]),
            actions=actions[i : i + 1],
            rewards=rewards[i : i + 1],
            terminations=np.array([True]),
            truncations=np.array([False]),
        )
        for i in range(num_samples)
    ]
    return EpisodeDataset(
        episodes,
        env_id=None,
        dataset_id=f"synthetic/contextual-bandit-seed{seed}-n{num_samples}",
        adapter=IdentityAdapter(2).to_json(),
        metadata={
            "loaded_from": {"format": "synthetic", "generator": "contextual_bandit_dataset", "seed": seed,
                            "num_samples": num_samples, "cluster_std": cluster_std, "reward_noise": reward_noise},
            "generator": "contextual_bandit_dataset",
            "seed": seed,
            "num_samples": num_samples,
            "clusters": list(BANDIT_CLUSTERS),
            "cluster_std": cluster_std,
            "reward_noise": reward_noise,
            "best_action": "+0.8 if s[0] >= 0 else -0.8",
        },
    )
