"""Resuming a SAC run continues it bit for bit (Gymnasium MuJoCo and MuJoCo Warp on the CPU); the run directory,
the checkpoint checks and the command line."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies.cli import main
from yoeo_policies.online import OnlineTrainConfig, RunStateError, SACConfig, load_behaviour, train_online


def tiny_config(steps: int, backend: str = "gymnasium", **overrides) -> OnlineTrainConfig:
    sac = SACConfig(hidden=(32, 32), batch_size=32, buffer_size=150, learning_starts=60, updates_per_iteration=2)
    return OnlineTrainConfig(env_id="Hopper-v5", num_envs=2, total_env_steps=steps, backend=backend, sac=sac,
                             log_interval=10, snapshot_interval=100, eval_episodes=1, final_eval_episodes=1,
                             final_eval_candidates=1, archive_envs=2, **overrides)


def _checkpoint(run) -> tuple[dict, dict, dict]:
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    return (load_file(run / "checkpoint" / "tensors.safetensors"), load_file(run / "checkpoint" / "replay.safetensors"),
            state)


def _assert_identical(a, b) -> None:
    tensors_a, replay_a, state_a = _checkpoint(a)
    tensors_b, replay_b, state_b = _checkpoint(b)
    assert tensors_a.keys() == tensors_b.keys()
    different = [k for k in tensors_a if not torch.equal(tensors_a[k], tensors_b[k])]
    assert not different, f"tensors differ after resume: {different[:8]}"
    assert all(torch.equal(replay_a[k], replay_b[k]) for k in replay_a)
    assert state_a["counters"]["grad_steps"] == state_b["counters"]["grad_steps"] > 0
    columns = ("env_steps", "grad_steps", "episodes", "train_return", "q_loss", "alpha")
    assert [[r[c] for c in columns] for r in state_a["curve"]] == [[r[c] for c in columns] for r in state_b["curve"]]
    interval = [s["sha256"] for s in state_a["snapshots"] if s["kind"] == "interval"]
    assert interval == [s["sha256"] for s in state_b["snapshots"] if s["kind"] == "interval"]


@pytest.mark.parametrize("backend,steps", [("gymnasium", 400), ("warp", 160)])
def test_resume_continues_bit_for_bit(tmp_path, backend, steps):
    straight, split = tmp_path / "straight", tmp_path / "split"
    train_online(tiny_config(steps, backend), straight, device="cpu", progress=False, finalize=False)
    first = train_online(tiny_config(steps // 2, backend), split, device="cpu", progress=False)
    assert first.env_steps == steps // 2 and first.stop_reason == "complete"
    resumed = train_online(tiny_config(steps, backend), split, device="cpu", progress=False, resume=True,
                           finalize=False)
    assert resumed.env_steps == steps
    _assert_identical(straight, split)


def test_run_directory_checks_and_export(tmp_path):
    run = tmp_path / "run"
    result = train_online(tiny_config(300), run, device="cpu", progress=False)
    for name in ("config.json", "curve.csv", "evaluations.csv", "snapshots/evaluations.json",
                 "behaviour/behaviour.json", "behaviour/policies.safetensors", "behaviour/curve.csv"):
        assert (run / name).is_file(), name
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["sac"]["batch_size"] == 32 and saved["backend"] == "gymnasium"
    behaviour = load_behaviour(run)
    selection = behaviour.meta["selection"]
    assert selection["expert"]["final_evaluation"]["return_mean"] == max(
        c["return_mean"] for c in selection["expert_candidates"])
    assert selection["medium"]["env_steps"] <= selection["expert"]["env_steps"]
    assert result.selection == selection
    with pytest.raises(FileExistsError, match="resume"):
        train_online(tiny_config(300), run, device="cpu", progress=False)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_online(tiny_config(300), tmp_path / "empty", device="cpu", progress=False, resume=True)
    replay = run / "checkpoint" / "replay.safetensors"
    replay.write_bytes(replay.read_bytes()[:-8])
    with pytest.raises(RunStateError, match="truncated or altered"):
        train_online(tiny_config(400), run, device="cpu", progress=False, resume=True)


def test_cli_trains_resumes_and_refuses_a_changed_configuration(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config(100).to_dict()))
    run = tmp_path / "cli-run"
    common = ["online-train", "--env", "Hopper-v5", "--out", str(run), "--device", "cpu", "--no-progress"]
    assert main([*common, "--config", str(config), "--steps", "100"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["env_steps"] == 100 and summary["stop_reason"] == "complete"
    assert (run / "behaviour" / "behaviour.json").is_file()
    assert main([*common, "--resume", "--steps", "160"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["env_steps"] == 160 and summary["expert"]["env_steps"] <= 160
    assert main([*common, "--resume", "--num-envs", "4"]) == 2
    assert "num_envs=2" in capsys.readouterr().err
