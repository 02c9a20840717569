"""Helpers of the evaluation-service tests: tiny checkpoints, a real ``yoeo serve`` subprocess on a free loopback
port, and polling."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.checkpoint import CheckpointMetadata, save_checkpoint
from yoeo_policies.config import YOEOConfig

REPO = Path(__file__).resolve().parent.parent
DIMS = {"Hopper-v5": (11, 3), "HalfCheetah-v5": (17, 6)}


def make_checkpoint(directory: Path, env_id: str = "Hopper-v5", seed: int = 0) -> Path:
    """A small actor checkpoint for ``env_id`` (weights from ``seed``)."""
    obs_dim, act_dim = DIMS[env_id]
    config = YOEOConfig(seed=seed)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim, config.value.num_cosines = 8, 8
    config.value.ensemble_size, config.action_value.ensemble_size = 2, 2
    torch.manual_seed(seed)
    learner = YOEOLearner(obs_dim, act_dim, config)
    metadata = CheckpointMetadata(
        env_id=env_id,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64),
        action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
    )
    return save_checkpoint(directory, learner, metadata)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(predicate: Callable[[], Any], timeout: float, interval: float = 0.05, what: str = "condition") -> Any:
    """Poll until ``predicate()`` is truthy; its value, or AssertionError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


class Server:
    """``python -m yoeo_policies.cli serve`` in a subprocess on 127.0.0.1 (gymnasium evaluations in-process)."""

    def __init__(self, db: Path, registry: Path, log: Path, *extra: str, port: int | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        command = [sys.executable, "-m", "yoeo_policies.cli", "serve", "--port", str(self.port), "--db", str(db),
                   "--registry-dir", str(registry), "--vectorization", "sync", "--num-envs", "1",
                   "--log-level", "warning", *extra]
        self._log_handle = open(log, "ab")
        self.process = subprocess.Popen(command, cwd=REPO, stdout=self._log_handle, stderr=subprocess.STDOUT,
                                        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})

    def wait_ready(self, timeout: float = 60.0) -> "Server":
        import httpx

        def up() -> bool:
            if self.process.poll() is not None:
                raise AssertionError(f"server exited with {self.process.returncode}:\n{self.log.read_text()}")
            try:
                return httpx.get(f"{self.url}/health", timeout=1.0).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(up, timeout, 0.1, "the server to answer /health")
        return self

    def kill(self) -> None:
        """SIGKILL: no clean-up of any kind."""
        self.process.kill()
        self.process.wait(10)
        self._log_handle.close()

    def stop(self) -> None:
        """SIGTERM, then wait for a clean exit."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)
        self._log_handle.close()
