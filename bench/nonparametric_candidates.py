"""How the non-parametric policy's score depends on its number of candidates k, and how far its states drift.

For each shipped YOEO id: the policy pi~ with k = 1 (the nearest dataset state's action, Q unused), 10 and 100
(the paper's) nearest states, evaluated for a few episodes; then one episode at k = 1 with the distance of every
visited state to its nearest dataset state, next to the distance between neighbouring dataset states. Needs each
id's dataset in the local Minari store (``yoeo datasets generate ID``).

    python bench/nonparametric_candidates.py yoeo/hopper-expert-gen yoeo/hopper-medium-gen --episodes 10
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

from evaluation import evaluate
from yoeo_policies import load_policy
from yoeo_policies.data import load_minari
from yoeo_policies.policies import NonParametricPolicy


def drift(policy: NonParametricPolicy, states: torch.Tensor, steps: int, seed: int) -> list[float]:
    """Distance of each state of one episode to its nearest dataset state."""
    env = gym.make(policy.env_id)
    obs, _ = env.reset(seed=seed)
    distances = []
    for _ in range(steps):
        distances.append(torch.cdist(torch.from_numpy(obs.astype(np.float32))[None], states).min().item())
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        if terminated or truncated:
            break
    return distances


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("ids", nargs="+", help="shipped or registered YOEO ids")
    parser.add_argument("--k", type=int, nargs="+", default=[1, 10, 100])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--drift-steps", type=int, default=300)
    args = parser.parse_args()
    print(f"| id | {' | '.join(f'k = {k}' for k in args.k)} | drift at k = 1: reset / step 10 / median "
          "| dataset neighbour distance |")
    print("|---|" + "---|" * (len(args.k) + 2))
    for policy_id in args.ids:
        base = load_policy(policy_id, kind="nonparametric")
        data = load_minari(base.dataset_record.id)
        cells = []
        for k in args.k:
            policy = NonParametricPolicy(base.learner, data, metadata=base.metadata, num_neighbours=k)
            scores = evaluate(policy, base.env_id, episodes=args.episodes, backend="gymnasium", seed=0,
                              progress=False).summary["scores"]["d4rl"]
            cells.append(f"{scores['mean']:.1f} ± {scores['stderr']:.1f}")
        states, _ = data.state_action_pairs()
        states_t = torch.from_numpy(states.astype(np.float32))
        nearest = NonParametricPolicy(base.learner, data, metadata=base.metadata, num_neighbours=1)
        path = drift(nearest, states_t, args.drift_steps, seed=0)
        sample = states_t[np.random.default_rng(0).choice(len(states_t), 200, replace=False)]
        between = torch.cdist(sample, states_t).topk(2, largest=False).values[:, 1].median().item()
        print(f"| {policy_id} | {' | '.join(cells)} | {path[0]:.2f} / {path[min(10, len(path) - 1)]:.2f} / "
              f"{float(np.median(path)):.2f} | {between:.2f} |", flush=True)


if __name__ == "__main__":
    main()
