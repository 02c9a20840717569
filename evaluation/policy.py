"""Adapting a policy (``act(obs_batch)`` or a plain callable) and checking it against a task.

Observations: a policy gets the task's flat observation (``Task.observation_space``; kitchen: the 59-number
``"observation"`` entry) unless it reads ``Dict`` observations, i.e. its ``adapter`` is a ``dict_flatten``
adapter (:class:`yoeo_policies.data.adapters.DictFlattenAdapter`, or its JSON) or, without one, its
``observation_space`` is a ``gymnasium.spaces.Dict``. Such a policy gets the env's own ``Dict`` observation
(nested dicts of batched arrays with the env's keys: NumPy from the ``gymnasium`` backend, torch tensors on
the simulator's device from ``warp``), and its leaves must be exactly the env's (:func:`observation_layout`).
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch

from evaluation.tasks.base import Task

Leaf = tuple[tuple[str, ...], tuple[int, ...]]
"""``(key_path, shape)`` of one leaf of a (nested) ``Dict`` observation."""


@dataclass(frozen=True)
class ObservationLayout:
    """The ``Dict`` observation leaves a policy reads.

    Attributes:
        leaves: ``(key_path, shape)`` pairs, e.g. ``(("achieved_goal", "kettle"), (7,))``.
        strict: the policy refuses observations with leaves it does not read (``dict_flatten``'s
            ``strict``); the env must then have exactly these leaves.
        source: where the layout was read (``"adapter"`` or ``"observation_space"``).
    """

    leaves: tuple[Leaf, ...]
    strict: bool = True
    source: str = "adapter"

    @property
    def keys(self) -> list[str]:
        """Leaf key paths joined with ``/``."""
        return ["/".join(path) for path, _ in self.leaves]


def space_leaves(space: gym.spaces.Dict) -> tuple[Leaf, ...]:
    """``(key_path, shape)`` of every ``Box`` leaf of a nested ``Dict`` space, depth first, keys sorted."""
    leaves: list[Leaf] = []

    def visit(sub: gym.Space, path: tuple[str, ...]) -> None:
        if isinstance(sub, gym.spaces.Dict):
            for key in sorted(sub.spaces):
                visit(sub.spaces[key], path + (str(key),))
        else:
            leaves.append((path, tuple(int(n) for n in (sub.shape or ()))))

    visit(space, ())
    return tuple(leaves)


def observation_layout(policy: Any) -> ObservationLayout | None:
    """The ``Dict`` layout ``policy`` reads, or ``None`` for a policy of flat observations.

    Read from ``policy.adapter`` when it is a ``dict_flatten`` adapter (an object with ``to_json()`` or
    its JSON mapping), else from ``policy.observation_space`` when it is a ``Dict``. The adapter wins
    because it is what turns observations into the network's input.
    """
    adapter = getattr(policy, "adapter", None)
    description: Any = adapter
    if adapter is not None and not isinstance(adapter, Mapping) and callable(getattr(adapter, "to_json", None)):
        description = adapter.to_json()
    if isinstance(description, Mapping) and description.get("type") == "dict_flatten":
        try:
            leaves = tuple((tuple(str(k) for k in leaf["key"]), tuple(int(n) for n in leaf["shape"]))
                           for leaf in description["leaves"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PolicyMismatchError(f"the policy's dict_flatten adapter has malformed leaves: {exc}") from exc
        return ObservationLayout(leaves, strict=bool(description.get("strict", True)), source="adapter")
    space = getattr(policy, "observation_space", None)
    if isinstance(space, gym.spaces.Dict):
        return ObservationLayout(space_leaves(space), strict=True, source="observation_space")
    return None


def zero_observation(task: Task, batch: int, layout: ObservationLayout | None,
                     device: torch.device | None) -> Any:
    """Zero observations of ``batch`` worlds in the form the backends hand the policy: flat or the env's
    ``Dict``; NumPy float64 (``device=None``, gymnasium) or float32 torch on ``device`` (warp)."""

    def zeros(shape: Sequence[int]) -> Any:
        if device is None:
            return np.zeros((batch, *shape), dtype=np.float64)
        return torch.zeros(batch, *shape, device=device)

    if layout is None:
        return zeros((task.obs_dim,))
    out: dict[str, Any] = {}
    for path, shape in space_leaves(task.env_observation_space):
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = zeros(shape)
    return out


def map_observation(obs: Any, fn: Callable[[Any], Any]) -> Any:
    """``fn`` applied to every array of a flat or (nested) dict observation."""
    if isinstance(obs, Mapping):
        return {key: map_observation(value, fn) for key, value in obs.items()}
    return fn(obs)


def _first_leaf(obs: Any) -> Any:
    while isinstance(obs, Mapping):
        obs = next(iter(obs.values()))
    return obs


class PolicyMismatchError(ValueError):
    """The policy's declared spaces do not match the task's."""


class InvalidActionError(ValueError):
    """A policy returned actions of the wrong shape or non-finite values."""


class PolicyAdapter:
    """Calls a policy on a batch of observations and hands back actions of the same kind.

    The policy is any object with ``act(obs_batch)``, or a plain callable. It receives a torch tensor
    (on the simulator's device) from the ``warp`` backend and a NumPy array from the ``gymnasium``
    backend, or dicts of them when it reads ``Dict`` observations (:attr:`layout`); it may answer with
    either kind, which is converted to the caller's kind and device.
    """

    def __init__(self, policy: Any, name: str) -> None:
        act = getattr(policy, "act", None)
        if callable(act):
            self._act: Callable[[Any], Any] = act
        elif callable(policy):
            self._act = policy
        else:
            raise TypeError(f"policy {name!r} has no act(obs_batch) method and is not callable")
        self._act_device = self._act
        if _accepts_keyword(self._act, "check_finite"):
            # yoeo-policies' policies check observations for NaN/inf, which for a CUDA tensor makes the host wait
            # for the GPU at every step; the warp backend (the torch path) hands out finite observations only.
            self._act_device = functools.partial(self._act, check_finite=False)
        self.policy = policy
        self.name = name
        self.layout: ObservationLayout | None = observation_layout(policy)
        """The ``Dict`` observation leaves the policy reads; ``None``: it reads flat observations."""

    def graph_safe_on(self, device: torch.device) -> bool:
        """Whether the warp backend may record the policy's calls on ``device`` in a CUDA graph with the env step:
        the policy declares (``cuda_graph_safe = True``) that acting on a device batch is a fixed sequence of
        device ops with no host reads and no host-side state, and, when it says where it lives (a ``device``
        attribute), it lives on ``device`` (a policy elsewhere copies through the host)."""
        if getattr(self.policy, "cuda_graph_safe", False) is not True:
            return False
        return self.home is None or self.home == torch.device(device)

    @property
    def home(self) -> torch.device | None:
        """Where the policy says it lives (its ``device`` attribute, when that is a ``torch.device``)."""
        home = getattr(self.policy, "device", None)
        return home if isinstance(home, torch.device) else None

    @property
    def reads_dict(self) -> bool:
        """Whether the policy gets the env's ``Dict`` observations rather than the flat ones."""
        return self.layout is not None

    def check_spaces(self, task: Task) -> None:
        """Compare the policy's optional ``observation_space``/``action_space`` (or its ``Dict``
        layout) with the task's.

        Raises:
            PolicyMismatchError: different shapes, action bounds or ``Dict`` leaves.
        """
        checks: list[tuple[str, Any]] = [("action_space", task.action_space)]
        if self.layout is None:
            checks.insert(0, ("observation_space", task.observation_space))
        else:
            self._check_layout(task)
        for attr, expected in checks:
            declared = getattr(self.policy, attr, None)
            if declared is None:
                continue
            shape = tuple(getattr(declared, "shape", ()) or ())
            if shape != tuple(expected.shape):
                raise PolicyMismatchError(
                    f"policy {self.name!r} has {attr} of shape {shape}, but {task.env_id} has {tuple(expected.shape)}"
                )
            low, high = getattr(declared, "low", None), getattr(declared, "high", None)
            if attr == "action_space" and low is not None and high is not None and not (
                np.allclose(low, expected.low) and np.allclose(high, expected.high)
            ):
                raise PolicyMismatchError(
                    f"policy {self.name!r} has action bounds [{np.min(low)}, {np.max(high)}], "
                    f"but {task.env_id} has [{np.min(expected.low)}, {np.max(expected.high)}]"
                )

    def _check_layout(self, task: Task) -> None:
        assert self.layout is not None
        layout = self.layout
        if not task.has_dict_observation:
            raise PolicyMismatchError(
                f"policy {self.name!r} reads dict observations ({', '.join(layout.keys)}; from its "
                f"{layout.source}), but {task.label} has flat observations of shape "
                f"{tuple(task.observation_space.shape)}"
            )
        env = dict(space_leaves(task.env_observation_space))
        mine = dict(layout.leaves)
        missing = sorted("/".join(p) for p in mine if p not in env)
        reshaped = sorted(f"{'/'.join(p)} {mine[p]} vs {env[p]}" for p in mine if p in env and env[p] != mine[p])
        unread = sorted("/".join(p) for p in env if p not in mine) if layout.strict else []
        if not (missing or reshaped or unread):
            return
        problems = []
        if missing:
            problems.append(f"the env has no {missing}")
        if reshaped:
            problems.append(f"shapes differ: {reshaped}")
        if unread:
            problems.append(f"the policy does not read {unread}")
        fits = type(task).env_kwargs_for_observation(layout.leaves)
        hint = f"; the policy's layout is the env's with task_kwargs={fits}" if fits else ""
        raise PolicyMismatchError(
            f"policy {self.name!r} reads dict observations (from its {layout.source}) that {task.label} does not "
            f"give: {'; '.join(problems)}{hint}"
        )

    def act_torch(self, obs: torch.Tensor | Mapping[str, Any]) -> torch.Tensor:
        """Actions for a torch batch (or a dict of them), as a float tensor on the observations' device."""
        device = _first_leaf(obs).device
        with torch.no_grad():
            out = self._act_device(obs)
        if isinstance(out, torch.Tensor):
            out = out.detach()
        else:
            out = torch.as_tensor(np.asarray(out))
        out = out.to(device=device)
        return out if out.is_floating_point() else out.to(torch.float32)

    def act_numpy(self, obs: np.ndarray | Mapping[str, Any]) -> np.ndarray:
        """Actions for a NumPy batch (or a dict of them), as a NumPy float array."""
        with torch.no_grad():
            out = self._act(obs)
        if isinstance(out, torch.Tensor):
            out = out.detach().cpu().numpy()
        out = np.asarray(out)
        return out if np.issubdtype(out.dtype, np.floating) else out.astype(np.float32)


@dataclass(frozen=True)
class PolicyGroup:
    """Consecutive packed policies ``first .. first + count - 1`` that one call acts for: their worlds' rows one
    block after another (``count == 1``: the policy itself)."""

    first: int
    count: int
    adapter: PolicyAdapter


def stack_policies(adapters: Sequence[PolicyAdapter], stack: bool = True) -> list[PolicyGroup]:
    """The packed policies as groups that act in one call each.

    A policy may declare that it evaluates together with others as one batched pass: a ``stack_key`` attribute
    (hashable; ``None``: it does not) and ``stack(policies)``, which returns one policy acting on the policies'
    blocks of observations one after another (yoeo-policies' actor and BC policies of one network shape do).
    Each run of consecutive policies with equal, non-``None`` keys becomes one group; with ``stack=False`` every
    policy is its own group.
    """
    groups: list[PolicyGroup] = []
    k = 0
    while k < len(adapters):
        key = getattr(adapters[k].policy, "stack_key", None) if stack else None
        end = k + 1
        if key is not None:
            while end < len(adapters) and getattr(adapters[end].policy, "stack_key", None) == key:
                end += 1
        if end - k == 1:
            groups.append(PolicyGroup(k, 1, adapters[k]))
        else:
            members = adapters[k:end]
            stacked = members[0].policy.stack([a.policy for a in members])
            groups.append(PolicyGroup(k, end - k, PolicyAdapter(stacked, "+".join(a.name for a in members))))
        k = end
    return groups


def _accepts_keyword(fn: Callable[..., Any], name: str) -> bool:
    """Whether ``fn`` takes the keyword argument ``name``."""
    try:
        parameters = inspect.signature(fn).parameters
    except (TypeError, ValueError):  # builtins and some C callables have no signature
        return False
    parameter = parameters.get(name)
    return parameter is not None and parameter.kind in (inspect.Parameter.KEYWORD_ONLY,
                                                        inspect.Parameter.POSITIONAL_OR_KEYWORD)


def check_action_shape(actions: Any, batch: int, act_dim: int, policy: str, task: Task) -> None:
    """Refuse a batch of actions whose shape is not ``(batch, act_dim)``."""
    shape = tuple(actions.shape)
    if shape != (batch, act_dim):
        raise InvalidActionError(
            f"policy {policy!r} returned actions of shape {shape} for {batch} observations; "
            f"{task.env_id} needs ({batch}, {act_dim})"
        )


def nonfinite_action_error(policy: str, task: Task, step: int, episodes: list[int]) -> InvalidActionError:
    """The error for NaN/inf actions of the given episodes at ``step`` (raised before simulating)."""
    shown = ", ".join(map(str, episodes[:10])) + (" ..." if len(episodes) > 10 else "")
    return InvalidActionError(
        f"policy {policy!r} returned NaN or infinite actions on {task.env_id} at step {step} "
        f"for episode(s) {shown}; nothing was simulated with them"
    )


def probe(adapter: PolicyAdapter, task: Task, batch: int, device: torch.device | None) -> None:
    """Call the policy once on zero observations (flat or ``Dict``, as it will get them) to refuse bad
    output before any simulation."""
    zeros = zero_observation(task, batch, adapter.layout, device)
    if device is None:
        actions: Any = adapter.act_numpy(zeros)
        finite = bool(np.isfinite(actions).all()) if actions.shape == (batch, task.act_dim) else True
    else:
        actions = adapter.act_torch(zeros)
        finite = bool(torch.isfinite(actions).all()) if tuple(actions.shape) == (batch, task.act_dim) else True
    check_action_shape(actions, batch, task.act_dim, adapter.name, task)
    if not finite:
        raise InvalidActionError(
            f"policy {adapter.name!r} returned NaN or infinite actions for zero observations of {task.env_id}"
        )
