"""Every transition of the first ``K`` worlds, in order: what medium-replay is cut from after training.

The replay buffer proper is a ring that forgets; D4RL's medium-replay is "the replay buffer up to the medium
policy", which is only known once the expert's return is. So the trainer records the full streams of a fixed
subset of worlds (staged on the device, moved to the host in blocks, written as chunk files at each
checkpoint), and :func:`medium_replay_episodes` later cuts them at the medium snapshot's iteration.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from safetensors.numpy import load_file as load_numpy
from safetensors.numpy import save as save_numpy

from .._io import atomic_write_bytes, sha256_file
from ..data.episodes import Episode

ARCHIVE_DIR = "archive"


class ReplayArchive:
    """Append-only record of ``(s, a, r, s', terminated, truncated, valid)`` for worlds ``0..K-1``.

    Args:
        directory: where chunk files go (``archive/`` inside the run).
        worlds: ``K``, how many worlds are recorded.
        obs_dim / act_dim: flat sizes.
        device: where rows are staged before they move to the host.
        max_rows: stop recording once this many transitions (``K`` per iteration) are kept.
        block: iterations staged on the device between copies to the host.
    """

    def __init__(self, directory: Path, worlds: int, obs_dim: int, act_dim: int, device: torch.device,
                 max_rows: int, block: int = 256) -> None:
        self.directory, self.worlds, self.obs_dim, self.act_dim = Path(directory), int(worlds), obs_dim, act_dim
        self.max_iterations = max_rows // max(self.worlds, 1)
        self.width = 2 * obs_dim + act_dim + 4  # obs, action, reward, next_obs, terminated, truncated, valid
        self._stage = torch.zeros(block, self.worlds, self.width, dtype=torch.float32, device=device)
        self._staged = 0
        self._first_iteration = 0  # iteration of the first row not yet written to a chunk
        self._host: list[np.ndarray] = []
        self.chunks: list[dict[str, Any]] = []  # {"file", "first_iteration", "iterations", "sha256"}

    @property
    def iterations(self) -> int:
        """Iterations recorded so far."""
        return sum(c["iterations"] for c in self.chunks) + sum(len(h) for h in self._host) + self._staged

    def add(self, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
            terminated: torch.Tensor, truncated: torch.Tensor, valid: torch.Tensor) -> None:
        """Record one iteration (all worlds' rows are passed; the first ``K`` are kept)."""
        if self.worlds == 0 or self.iterations >= self.max_iterations:
            return
        k = self.worlds
        row = self._stage[self._staged]
        d_o, d_a = self.obs_dim, self.act_dim
        row[:, :d_o] = obs[:k]
        row[:, d_o:d_o + d_a] = actions[:k]
        row[:, d_o + d_a] = rewards[:k]
        row[:, d_o + d_a + 1:2 * d_o + d_a + 1] = next_obs[:k]
        row[:, -3] = terminated[:k].float()
        row[:, -2] = truncated[:k].float()
        row[:, -1] = valid[:k].float()
        self._staged += 1
        if self._staged == self._stage.shape[0]:
            self._to_host()

    def _to_host(self) -> None:
        if self._staged:
            self._host.append(self._stage[:self._staged].cpu().numpy().copy())
            self._staged = 0

    def flush(self) -> None:
        """Write everything recorded since the last flush as one chunk file."""
        self._to_host()
        if not self._host:
            return
        rows = np.concatenate(self._host)
        name = f"chunk-{self._first_iteration:010d}.safetensors"
        path = self.directory / name
        atomic_write_bytes(path, save_numpy({"rows": rows}))
        self.chunks.append({"file": name, "first_iteration": self._first_iteration,
                            "iterations": int(rows.shape[0]), "sha256": sha256_file(path)})
        self._first_iteration += int(rows.shape[0])
        self._host = []

    def state(self) -> dict[str, Any]:
        """JSON for the checkpoint (call :meth:`flush` first)."""
        return {"worlds": self.worlds, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "max_iterations": self.max_iterations, "chunks": list(self.chunks)}

    def load_state(self, state: dict[str, Any]) -> None:
        """Adopt the chunks a checkpoint lists (checked by sha256); chunk files it does not list are removed."""
        if int(state["worlds"]) != self.worlds:
            raise ValueError(f"archive checkpoint records {state['worlds']} worlds, this run {self.worlds}")
        listed = set()
        for chunk in state["chunks"]:
            path = self.directory / chunk["file"]
            if not path.is_file():
                raise FileNotFoundError(f"archive chunk {path} listed in the checkpoint is missing")
            if sha256_file(path) != chunk["sha256"]:
                raise ValueError(f"archive chunk {path} does not match its sha256 in the checkpoint")
            listed.add(chunk["file"])
        if self.directory.is_dir():
            for stray in self.directory.glob("chunk-*.safetensors"):
                if stray.name not in listed:
                    stray.unlink()
        self.chunks = [dict(c) for c in state["chunks"]]
        self._first_iteration = sum(c["iterations"] for c in self.chunks)
        self._host, self._staged = [], 0


@dataclass
class ArchivedEpisode:
    """One episode cut out of the archive, with where it came from."""

    episode: Episode
    world: int
    start_iteration: int
    cut: bool  # the cut-off iteration ended it, not the environment (neither flag is set)


def read_rows(directory: Path, state: dict[str, Any], iterations: int) -> np.ndarray:
    """``(iterations, K, width)`` rows of the first ``iterations`` archived iterations."""
    parts, have = [], 0
    for chunk in state["chunks"]:
        if have >= iterations:
            break
        path = Path(directory) / chunk["file"]
        if sha256_file(path) != chunk["sha256"]:
            raise ValueError(f"archive chunk {path} does not match its recorded sha256")
        rows = load_numpy(os.fspath(path))["rows"]
        parts.append(rows[:iterations - have])
        have += len(parts[-1])
    if not parts:
        return np.zeros((0, int(state["worlds"]), 2 * int(state["obs_dim"]) + int(state["act_dim"]) + 4),
                        dtype=np.float32)
    return np.concatenate(parts)


def episodes_from_rows(rows: np.ndarray, obs_dim: int, act_dim: int,
                       worlds: Sequence[int]) -> tuple[list[ArchivedEpisode], int]:
    """Split each world's stream into episodes, ordered by start iteration, then world.

    Invalid rows (``NEXT_STEP`` reset steps) are dropped; an episode the simulator ended with a non-finite
    state is dropped whole; the episode still open at the end of ``rows`` is cut: neither terminated nor
    truncated (unfinished, as the dataset format marks episodes cut by a size).
    Returns (episodes, number of dropped episodes).
    """
    d_o, d_a = obs_dim, act_dim
    found: list[ArchivedEpisode] = []
    dropped = 0
    for w in worlds:
        stream = rows[:, w]
        terminated, truncated, valid = stream[:, -3] > 0.5, stream[:, -2] > 0.5, stream[:, -1] > 0.5
        ended = terminated | truncated
        start = 0
        for stop in [*(np.flatnonzero(ended) + 1).tolist(), len(stream)]:
            span = np.arange(start, stop)
            start = stop
            if span.size == 0:
                continue
            last = span[-1]
            closed = bool(ended[last])
            if closed and not valid[last]:
                dropped += 1
                continue
            keep = span[valid[span]]
            if keep.size == 0:
                continue
            seg = stream[keep]
            term = np.zeros(len(seg), dtype=bool)
            trunc = np.zeros(len(seg), dtype=bool)
            term[-1] = closed and bool(terminated[last])
            trunc[-1] = closed and not term[-1]
            observations = np.concatenate([seg[:, :d_o], seg[-1:, d_o + d_a + 1:2 * d_o + d_a + 1]])
            episode = Episode(observations, seg[:, d_o:d_o + d_a].copy(), seg[:, d_o + d_a].copy(), term, trunc)
            found.append(ArchivedEpisode(episode, int(w), int(keep[0]), cut=not closed))
    found.sort(key=lambda e: (e.start_iteration, e.world))
    return found, dropped
