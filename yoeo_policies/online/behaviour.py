"""Reading a SAC run's ``behaviour/`` export: the medium and expert actors and the medium-replay episodes."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load as load_numpy_bytes

from ..data.episodes import Episode
from .sac import SquashedGaussianActor
from .state_io import RunStateError, read_json, read_tensors
from .trainer import BEHAVIOUR_DIR, BEHAVIOUR_FORMAT, FORMAT_VERSION

ROLES = ("medium", "expert")


def sac_run_dir(work_dir: str | os.PathLike[str], env_id: str, seed: int = 0) -> Path:
    """Where dataset generation expects the SAC run of ``env_id`` trained with ``seed``:
    ``work_dir/sac/<env_id>-seed<seed>``."""
    return Path(work_dir) / "sac" / f"{env_id}-seed{seed}"


@dataclass
class BehaviourPolicies:
    """A verified ``behaviour/`` directory.

    Attributes:
        directory: the ``behaviour/`` directory.
        meta: its ``behaviour.json``.
    """

    directory: Path
    meta: dict[str, Any]

    @property
    def env_id(self) -> str:
        return str(self.meta["env_id"])

    def actor(self, role: str, device: str | torch.device = "cpu") -> SquashedGaussianActor:
        """The ``"medium"`` or ``"expert"`` actor."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        spec = self.meta["actor_spec"]
        tensors = read_tensors(self.directory / "policies.safetensors", self.meta["files"]["policies.safetensors"])
        state = {k[len(role) + 1:]: v for k, v in tensors.items() if k.startswith(role + ".")}
        actor = SquashedGaussianActor(int(spec["obs_dim"]), int(spec["act_dim"]), tuple(spec["hidden"]))
        actor.load_state_dict(state)
        return actor.to(device).eval()

    def describe(self, role: str) -> dict[str, Any]:
        """Provenance of a role's snapshot: step counts, evaluated returns, the rule that chose it."""
        chosen = self.meta["selection"][role]
        run = self.meta["run"]
        return {
            "algorithm": self.meta["algorithm"],
            "role": role,
            "snapshot_file": chosen["file"],
            "snapshot_sha256": chosen["sha256"],
            "env_steps": chosen["env_steps"],
            "iteration": chosen["iteration"],
            "grad_steps": chosen["grad_steps"],
            "evaluated_return": chosen["final_evaluation"]["return_mean"],
            "evaluated_return_std": chosen["final_evaluation"]["return_std"],
            "evaluation": chosen["final_evaluation"],
            "expert_return": self.meta["selection"]["expert"]["final_evaluation"]["return_mean"],
            "target_medium_return": self.meta["selection"]["target_medium_return"],
            "selection_rule": self.meta["selection"]["rule"],
            "sac_seed": run["config"]["seed"],
            "sac_env_steps": run["env_steps"],
            "sac_num_envs": run["config"]["num_envs"],
            "sac_backend": run["backend"],
        }

    def medium_replay(self) -> list[tuple[Episode, dict[str, Any]]]:
        """The archived episodes up to the medium snapshot, in chronological order, each with
        ``{"world", "start_iteration", "cut"}``."""
        found: list[tuple[Episode, dict[str, Any]]] = []
        missing = [part["file"] for part in self.meta["medium_replay"]["parts"]
                   if not (self.directory / part["file"]).is_file()]
        if missing:
            raise MediumReplayMissingError(
                f"{self.directory} lacks the medium-replay archive {', '.join(missing)}: the policies shipped with "
                "the package carry no archive (tens of MB per task); medium-replay needs the SAC run's own "
                "behaviour/ export, copied whole from the machine that trained it")
        for part in self.meta["medium_replay"]["parts"]:
            path = self.directory / part["file"]
            read_tensors(path, part)  # size and sha256 check
            arrays = load_numpy_bytes(path.read_bytes())
            lengths = arrays["lengths"]
            obs_at = np.concatenate([[0], np.cumsum(lengths + 1)])
            step_at = np.concatenate([[0], np.cumsum(lengths)])
            for i, n in enumerate(lengths):
                o, s = slice(obs_at[i], obs_at[i + 1]), slice(step_at[i], step_at[i + 1])
                episode = Episode(arrays["observations"][o], arrays["actions"][s], arrays["rewards"][s],
                                  arrays["terminations"][s].astype(bool), arrays["truncations"][s].astype(bool))
                found.append((episode, {"world": int(arrays["worlds"][i]),
                                        "start_iteration": int(arrays["start_iterations"][i]),
                                        "cut": bool(arrays["cut"][i])}))
        return found


class MediumReplayMissingError(RunStateError):
    """A ``behaviour/`` export without its medium-replay archive (the shipped policies) was asked for it."""


def load_behaviour(run_dir: str | os.PathLike[str]) -> BehaviourPolicies:
    """Open a run's ``behaviour/`` export (``run_dir`` may be the run or the export itself) and verify the
    format and every file's checksum.

    The actors (``policies.safetensors``) must be there; the medium-replay parts may be absent (the copies shipped
    with the package leave them out), in which case only :meth:`BehaviourPolicies.medium_replay` fails.
    """
    run = Path(run_dir)
    directory = run if (run / "behaviour.json").is_file() else run / BEHAVIOUR_DIR
    meta = read_json(directory / "behaviour.json", "SAC behaviour export")
    fmt = meta.get("format", {})
    if fmt.get("name") != BEHAVIOUR_FORMAT or fmt.get("version") != FORMAT_VERSION:
        raise RunStateError(f"{directory} is not a {BEHAVIOUR_FORMAT} v{FORMAT_VERSION} export ({fmt!r})")
    archive = {part["file"] for part in meta.get("medium_replay", {}).get("parts", [])}
    for name, entry in meta["files"].items():
        if name.endswith(".safetensors") and not (name in archive and not (directory / name).is_file()):
            read_tensors(directory / name, entry)
    return BehaviourPolicies(directory, meta)
