"""``yoeo publish`` and ``yoeo registry list`` end to end (a real, tiny Hopper-v5 evaluation included)."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.checkpoint import CheckpointMetadata, save_checkpoint
from yoeo_policies.cli import main
from yoeo_policies.config import YOEOConfig
from yoeo_policies.registry import Registry, shipped_registry_dir


def hopper_checkpoint(directory: Path) -> Path:
    config = YOEOConfig(seed=0)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (8,)
    config.value.feature_dim, config.value.num_cosines = 4, 4
    config.value.ensemble_size, config.action_value.ensemble_size = 2, 2
    torch.manual_seed(0)
    metadata = CheckpointMetadata(env_id="Hopper-v5",
                                  observation_space=gym.spaces.Box(-np.inf, np.inf, (11,), np.float64),
                                  action_space=gym.spaces.Box(-1.0, 1.0, (3,), np.float32))
    return save_checkpoint(directory, YOEOLearner(11, 3, config), metadata)


@pytest.fixture(autouse=True)
def registry_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "registry"))
    monkeypatch.delenv("YOEO_ALLOW_HUB", raising=False)
    return tmp_path / "registry"


def test_publish_with_evaluation_then_list(tmp_path: Path, registry_dir: Path, capsys) -> None:
    run = hopper_checkpoint(tmp_path / "run" / "checkpoint").parent
    assert main(["publish", str(run), "--id", "yoeo/hopper-tiny", "--evaluate", "--episodes", "2",
                 "--backend", "gymnasium", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "published yoeo/hopper-tiny@r1" in out and "d4rl normalised score" in out
    entry = Registry(registry_dir).resolve("yoeo/hopper-tiny")
    results = entry.read_eval_results()
    assert entry.episodes == 2 and entry.policy_kind == "actor" and entry.task == "Hopper-v5"
    assert [e["seed"] for e in results["episodes"]] == [3, 4] and results["backend"] == "gymnasium"
    assert results["policy"] == "yoeo/hopper-tiny (actor)"
    assert entry.score_mean == pytest.approx(results["summary"]["scores"]["d4rl"]["mean"])

    assert main(["publish", str(run), "--id", "yoeo/hopper-tiny", "--revision", "bare"]) == 0
    capsys.readouterr()
    assert main(["registry", "list", "--no-shipped"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:6] == ["id", "task", "dataset", "d4rl", "score", "episodes"]
    rows = {line.split()[0]: line for line in table[2:]}
    assert set(rows) == {"yoeo/hopper-tiny@r1", "yoeo/hopper-tiny@bare"}
    assert f"{entry.score_mean:.1f}" in rows["yoeo/hopper-tiny@r1"] and " 2 " in rows["yoeo/hopper-tiny@r1"]
    assert "(latest)" in rows["yoeo/hopper-tiny@bare"] and "(latest)" not in rows["yoeo/hopper-tiny@r1"]

    assert main(["registry", "list", "--registry", str(registry_dir), "--latest", "--json", "--no-shipped"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [item["id"] for item in listed] == ["yoeo/hopper-tiny@bare"]
    assert main(["registry", "list", "--registry", str(registry_dir), "--latest", "--json"]) == 0
    with_shipped = [item["id"] for item in json.loads(capsys.readouterr().out)]
    shipped = Registry(shipped_registry_dir(), read_only=True).find("yoeo/hopper-medium-gen")
    assert "yoeo/hopper-tiny@bare" in with_shipped and str(shipped.id) in with_shipped


def test_publish_attaches_a_results_file_and_reports_errors(tmp_path: Path, registry_dir: Path, capsys) -> None:
    checkpoint = hopper_checkpoint(tmp_path / "ckpt")
    from evaluation.reference import D4RL_REFERENCES
    from evaluation.results import EpisodeRecord, EvaluationResult

    result = EvaluationResult(
        task="Hopper-v5", policy="yoeo-actor", backend="gymnasium", device="cpu", seed=0, max_episode_steps=1000,
        records=[EpisodeRecord(i, i, r, 10, True, False) for i, r in enumerate([10.0, 30.0])],
        references=[D4RL_REFERENCES["Hopper-v5"]], timing={"init_s": 0.0, "run_s": 0.1, "total_s": 0.1})
    result.save(tmp_path / "eval.json")
    assert main(["publish", str(checkpoint), "--id", "yoeo/h", "--results", str(tmp_path / "eval.json"),
                 "--revision", "v1"]) == 0
    assert Registry(registry_dir).resolve("yoeo/h@v1").mean_return == pytest.approx(20.0)
    capsys.readouterr()

    assert main(["publish", str(checkpoint), "--id", "yoeo/h", "--revision", "v1"]) == 2
    assert "yoeo/h@v1 is already published" in capsys.readouterr().err
    assert main(["publish", str(checkpoint), "--id", "../escape"]) == 2
    assert "relative path component" in capsys.readouterr().err
    assert main(["publish", str(tmp_path / "nope"), "--id", "yoeo/h"]) == 2
    assert "no checkpoint directory" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["publish", str(checkpoint), "--id", "yoeo/h", "--results", str(tmp_path / "bad.json")]) == 2
    assert "is not valid JSON" in capsys.readouterr().err
    assert main(["publish", str(checkpoint), "--id", "yoeo/h", "--evaluate", "--task", "Walker2d-v5",
                 "--episodes", "1"]) == 2
    assert "not the checkpoint's environment Hopper-v5" in capsys.readouterr().err
    assert Registry(registry_dir).revisions("yoeo/h") == ["v1"]


def test_registry_prune_command(tmp_path: Path, registry_dir: Path, capsys) -> None:
    run = hopper_checkpoint(tmp_path / "run")
    for _ in range(2):
        assert main(["publish", str(run), "--id", "yoeo/hopper-tiny"]) == 0
    capsys.readouterr()
    assert main(["registry", "prune", "--registry", str(registry_dir), "--dry-run"]) == 0
    assert "would remove yoeo/hopper-tiny@r1" in capsys.readouterr().out
    assert Registry(registry_dir).revisions("yoeo/hopper-tiny") == ["r1", "r2"]
    assert main(["registry", "prune", "--registry", str(registry_dir), "yoeo/hopper-tiny"]) == 0
    assert "1 revision(s) removed" in capsys.readouterr().out
    assert Registry(registry_dir).revisions("yoeo/hopper-tiny") == ["r2"]
    assert main(["registry", "prune", "--registry", str(registry_dir), "yoeo/nothing"]) == 2
    assert "no policy yoeo/nothing" in capsys.readouterr().err
