"""Dataset sources that convert to ``EpisodeDataset``: Minari datasets and D4RL HDF5 files.

Also ``write_minari_dataset`` to store an ``EpisodeDataset`` as a local Minari dataset (``MINARI_DATASETS_PATH``).
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import warnings
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from .._io import sha256_file
from .adapters import IdentityAdapter, ObservationAdapter, adapter_for_space
from .episodes import Episode, EpisodeDataset, from_arrays

__all__ = [
    "DatasetUnavailableError",
    "delete_minari_dataset",
    "from_arrays",
    "load_d4rl_hdf5",
    "load_minari",
    "write_minari_dataset",
]

# Keys that write_minari_dataset adds to a Minari dataset's metadata.json so that load_minari rebuilds the
# EpisodeDataset exactly (Minari itself has no place for them).
_META_ADAPTER = "yoeo_adapter"
_META_ENV_ID = "yoeo_env_id"
_META_EXTRA = "yoeo_metadata"


class DatasetUnavailableError(FileNotFoundError):
    """A dataset is not stored locally and could not be fetched."""


# --------------------------------------------------------------------------------------------------- Minari


def _minari_local_path(dataset_id: str) -> Path:
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path(dataset_id))


def _open_minari(dataset_id: str, download: bool) -> Any:
    import minari

    root = _minari_local_path(dataset_id)
    if not (root / "data").exists():
        if not download:
            raise DatasetUnavailableError(
                f"Minari dataset {dataset_id!r} is not stored locally (looked in {root}). Pass download=True to "
                f"fetch it, or run `minari download {dataset_id}` on a machine with network access and copy it "
                "into MINARI_DATASETS_PATH (default ~/.minari/datasets)."
            )
        try:
            minari.download_dataset(dataset_id)
        except Exception as exc:  # network, auth and remote-lookup failures all come through here
            raise DatasetUnavailableError(
                f"could not download Minari dataset {dataset_id!r} ({type(exc).__name__}: {exc}). This machine may "
                f"have no network access, or the id may not exist remotely. Download it elsewhere with "
                f"`minari download {dataset_id}` and copy it into MINARI_DATASETS_PATH (now {root.parent})."
            ) from exc
    return minari.load_dataset(dataset_id)


def load_minari(
    dataset_or_id: Any, download: bool = False, adapter: ObservationAdapter | None = None
) -> EpisodeDataset:
    """Convert a Minari dataset to an ``EpisodeDataset``.

    Args:
        dataset_or_id: a ``minari.MinariDataset`` or a Minari id such as ``"mujoco/hopper/medium-v0"``.
        download: fetch the dataset when it is not stored locally (needs network access).
        adapter: observation adapter; default ``adapter_for_space(observation_space)`` (Dict observations are
            flattened, see ``adapters``).

    Returns:
        episodes with flat float32 observations; ``env_id`` from the dataset's env spec, ``ref_min_score`` /
        ``ref_max_score`` from its metadata when present, ``dataset_id`` the Minari id. Episodes of zero steps are
        skipped (counted in ``metadata["skipped_empty_episodes"]``).

    Raises:
        DatasetUnavailableError: the id is not local and ``download`` is False, or the download failed.
    """
    import minari

    if isinstance(dataset_or_id, str):
        mds = _open_minari(dataset_or_id, download)
    elif isinstance(dataset_or_id, minari.MinariDataset):
        mds = dataset_or_id
    else:
        raise TypeError(f"load_minari needs a MinariDataset or an id string, got {type(dataset_or_id).__name__}")

    meta = mds.storage.metadata
    action_space = mds.action_space
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"Minari dataset {mds.id!r} has a {type(action_space).__name__} action space; need a Box")
    stored_adapter = meta.get(_META_ADAPTER)
    if adapter is None:
        adapter = adapter_for_space(mds.observation_space)
    # Data written by write_minari_dataset is already flat; its stored description is what the env needs.
    adapter_json = stored_adapter if stored_adapter and isinstance(adapter, IdentityAdapter) else adapter.to_json()

    episodes: list[Episode] = []
    skipped = 0
    for ep in mds.iterate_episodes():
        if len(ep.rewards) == 0:
            skipped += 1
            continue
        steps = len(ep.rewards)
        observations = np.asarray(adapter(ep.observations), dtype=np.float32)
        episodes.append(
            Episode(
                observations=observations.reshape(steps + 1, -1),
                actions=np.asarray(ep.actions, dtype=np.float32).reshape(steps, -1),
                rewards=np.asarray(ep.rewards, dtype=np.float64),
                terminations=np.asarray(ep.terminations, dtype=bool),
                truncations=np.asarray(ep.truncations, dtype=bool),
            )
        )
    env_spec = mds.env_spec
    env_id = env_spec.id if env_spec is not None else meta.get(_META_ENV_ID)
    metadata = dict(meta.get(_META_EXTRA) or {})
    metadata.update(
        loaded_from={"format": "minari", "id": mds.id, "minari_version": meta.get("minari_version")},
        skipped_empty_episodes=skipped,
    )

    def score(key: str) -> float | None:
        value = meta.get(key)
        return None if value is None else float(value)

    return EpisodeDataset(
        episodes,
        env_id=env_id,
        dataset_id=mds.id,
        adapter=adapter_json,
        ref_min_score=score("ref_min_score"),
        ref_max_score=score("ref_max_score"),
        metadata=metadata,
    )


def write_minari_dataset(
    dataset: EpisodeDataset,
    dataset_id: str,
    *,
    env_id: str | None = None,
    overwrite: bool = False,
    author: str = "yoeo-policies",
    algorithm_name: str | None = None,
    description: str | None = None,
) -> Any:
    """Store a dataset as a local Minari dataset (under ``MINARI_DATASETS_PATH``) and return the ``MinariDataset``.

    Observations are written flat (``Box(-inf, inf, (obs_dim,), float32)``); the adapter description, env id,
    reference scores and ``dataset.metadata`` go into the Minari metadata, so ``load_minari(dataset_id)`` gives the
    same episodes (``sha256()``), env id, adapter, scores and metadata. The env spec is recorded when ``env_id``
    (default ``dataset.env_id``) is a registered Gymnasium id that can be made; otherwise only the id is kept.
    A failed write removes the partial dataset.

    Raises:
        ValueError: ``dataset_id`` is not of the Minari form ``(namespace/)name-vN``.
        FileExistsError: the id already exists locally and ``overwrite`` is False.
    """
    import minari
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError) as exc:
        raise ValueError(
            f"Minari dataset id {dataset_id!r} is malformed: it must look like (namespace/)name-vN, "
            "e.g. 'yoeo/hopper-synthetic-v0'"
        ) from exc
    root = _minari_local_path(dataset_id)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"Minari dataset {dataset_id!r} already exists at {root}; pass overwrite=True")
        shutil.rmtree(root)

    env_id = env_id if env_id is not None else dataset.env_id
    env: gym.Env | None = None
    action_space: gym.spaces.Box = gym.spaces.Box(-np.inf, np.inf, (dataset.act_dim,), np.float32)
    if env_id is not None:
        try:
            env = gym.make(env_id)
        except Exception:  # unregistered or broken env: keep the id in our metadata only
            env = None
        if env is not None:
            space = env.action_space
            if isinstance(space, gym.spaces.Box) and space.shape == (dataset.act_dim,):
                action_space = space
    observation_space = gym.spaces.Box(-np.inf, np.inf, (dataset.obs_dim,), np.float32)
    buffers = [
        EpisodeBuffer(
            observations=ep.observations.astype(np.float32),
            actions=ep.actions.astype(np.float32),
            rewards=ep.rewards.astype(np.float64),
            terminations=ep.terminations,
            truncations=ep.truncations,
        )
        for ep in dataset
    ]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # Minari warns about every optional field left empty
            mds = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env,
                action_space=action_space,
                observation_space=observation_space,
                algorithm_name=algorithm_name or dataset.metadata.get("policy", "unknown"),
                author=author,
                description=description or f"yoeo-policies export of {dataset.dataset_id!r}",
            )
        extra: dict[str, Any] = {
            _META_ADAPTER: dataset.adapter,
            _META_ENV_ID: env_id,
            _META_EXTRA: dataset.metadata,
        }
        if dataset.ref_min_score is not None:
            extra["ref_min_score"] = float(dataset.ref_min_score)
        if dataset.ref_max_score is not None:
            extra["ref_max_score"] = float(dataset.ref_max_score)
        mds.storage.update_metadata(extra)
    except BaseException:
        shutil.rmtree(root, ignore_errors=True)
        raise
    finally:
        if env is not None:
            env.close()
    return mds


def delete_minari_dataset(dataset_id: str) -> None:
    """Remove a local Minari dataset (quietly; Minari's own ``delete_dataset`` prints)."""
    import minari

    with contextlib.redirect_stdout(io.StringIO()):
        minari.delete_dataset(dataset_id)


# --------------------------------------------------------------------------------------------------- D4RL HDF5

_D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals")


def _read_d4rl_arrays(path: Path) -> dict[str, np.ndarray]:
    import h5py

    if not path.is_file():
        raise FileNotFoundError(f"D4RL HDF5 file not found: {path}")
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path} is not a readable HDF5 file ({exc})") from exc
    with handle:
        missing = [key for key in _D4RL_REQUIRED if key not in handle]
        if missing:
            raise KeyError(
                f"{path} lacks required key(s) {missing}; a D4RL file needs {list(_D4RL_REQUIRED)} "
                f"(timeouts, next_observations optional); it has {sorted(handle.keys())}"
            )
        keys = [*_D4RL_REQUIRED, *(k for k in ("timeouts", "next_observations") if k in handle)]
        arrays = {key: np.asarray(handle[key][()]) for key in keys}

    rows = len(arrays["observations"])
    lengths = {key: len(arr) if arr.ndim else 0 for key, arr in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"inconsistent lengths in {path}: {lengths}")
    if rows == 0:
        raise ValueError(f"{path} holds no transitions")
    for key in ("observations", "next_observations"):
        if key in arrays and arrays[key].ndim != 2:
            raise ValueError(f"{key} in {path} must be 2-D (N, obs_dim), got shape {arrays[key].shape}")
    if arrays["actions"].ndim == 1:
        arrays["actions"] = arrays["actions"][:, None]
    if arrays["actions"].ndim != 2:
        raise ValueError(f"actions in {path} must be 2-D (N, act_dim), got shape {arrays['actions'].shape}")
    for key in ("rewards", "terminals", "timeouts"):
        if key in arrays:
            if arrays[key].size != rows:
                raise ValueError(f"{key} in {path} must have shape (N,) or (N, 1), got {arrays[key].shape}")
            arrays[key] = arrays[key].reshape(rows)
    return arrays


def load_d4rl_hdf5(
    path: str | os.PathLike[str],
    *,
    env_id: str | None = None,
    dataset_id: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    terminal_next_observation: Literal["copy", "zeros"] = "copy",
) -> EpisodeDataset:
    """Parse a D4RL HDF5 file (flat ``observations, actions, rewards, terminals[, timeouts, next_observations]``).

    Episodes end at rows where ``terminals`` or ``timeouts`` is set; the rows after the last such row form a
    trailing, unfinished piece (neither terminal nor truncated). Without ``timeouts`` episodes are split only at
    terminals and the end of the data (``metadata["has_timeouts"] = False``), as in D4RL -v0 files; the
    authors' hand-tuned -v0 episode boundaries are not reproduced.

    Final observations: with ``next_observations`` each piece keeps all its rows and ends with
    ``next_observations[end]``. Without them (the authors' parser, ``d4rl_utils.py``):

    - a timeout or trailing piece drops its last action, whose next state is unknown, and ``observations[end]``
      becomes the final observation; a piece of one row then has no transition and is dropped;
    - a terminal piece keeps its last action; the state after it is unknown, and it is never bootstrapped from
      (discount 0), so any filler is correct. ``"copy"`` (default) repeats the last observation, which keeps the
      observation table in distribution (statistics, nearest-neighbour indexes); ``"zeros"`` is the authors' filler.

    Raises:
        FileNotFoundError: no file at ``path``.
        KeyError: a required key is missing.
        ValueError: unreadable file, inconsistent lengths or bad shapes.
    """
    if terminal_next_observation not in ("copy", "zeros"):
        raise ValueError(f"terminal_next_observation must be 'copy' or 'zeros', got {terminal_next_observation!r}")
    path = Path(path)
    arrays = _read_d4rl_arrays(path)
    observations = arrays["observations"].astype(np.float32)
    actions = arrays["actions"].astype(np.float32)
    rewards = arrays["rewards"].astype(np.float64)
    terminals = arrays["terminals"].astype(bool)
    has_timeouts = "timeouts" in arrays
    timeouts = arrays["timeouts"].astype(bool) if has_timeouts else np.zeros_like(terminals)
    next_observations = arrays.get("next_observations")
    if next_observations is not None:
        next_observations = next_observations.astype(np.float32)
        if next_observations.shape != observations.shape:
            raise ValueError(
                f"next_observations in {path} has shape {next_observations.shape}, observations {observations.shape}"
            )

    rows = len(observations)
    ends = np.flatnonzero(terminals | timeouts)
    if ends.size == 0 or ends[-1] != rows - 1:
        ends = np.append(ends, rows - 1)
    episodes: list[Episode] = []
    dropped = 0
    start = 0
    for end in ends.tolist():
        terminal, timeout = bool(terminals[end]), bool(timeouts[end])
        if next_observations is not None:
            obs = np.concatenate([observations[start : end + 1], next_observations[end : end + 1]])
            act_end = end + 1
        elif terminal:
            filler = observations[end : end + 1] if terminal_next_observation == "copy" else np.zeros_like(
                observations[:1]
            )
            obs = np.concatenate([observations[start : end + 1], filler])
            act_end = end + 1
        else:
            obs = observations[start : end + 1]
            act_end = end
        if act_end == start:
            dropped += 1
            start = end + 1
            continue
        steps = act_end - start
        flags_term = np.zeros(steps, dtype=bool)
        flags_trunc = np.zeros(steps, dtype=bool)
        flags_term[-1] = terminal
        flags_trunc[-1] = timeout
        episodes.append(Episode(obs, actions[start:act_end], rewards[start:act_end], flags_term, flags_trunc))
        start = end + 1
    if not episodes:
        raise ValueError(f"{path} gives no episode with at least one transition")

    metadata: dict[str, Any] = {
        "loaded_from": {"format": "d4rl_hdf5", "path": str(path), "sha256": sha256_file(path)},
        "has_timeouts": has_timeouts,
        "split_rule": "terminals | timeouts" if has_timeouts else "terminals only (file has no timeouts)",
        "used_next_observations": next_observations is not None,
        "terminal_next_observation": "next_observations" if next_observations is not None else terminal_next_observation,
        "dropped_one_state_pieces": dropped,
        "source_rows": rows,
    }
    return EpisodeDataset(
        episodes,
        env_id=env_id,
        dataset_id=dataset_id or path.stem,
        adapter=IdentityAdapter(observations.shape[1]).to_json(),
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        metadata=metadata,
    )
