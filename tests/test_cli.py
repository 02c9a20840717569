"""The `yoeo` entry point end to end with tiny budgets."""

from __future__ import annotations

import json

from yoeo_policies.cli import main


def test_quickstart_runs_end_to_end(tmp_path, capsys):
    code = main(["quickstart", "--out", str(tmp_path), "--transitions", "300", "--steps", "6",
                 "--episodes", "2", "--device", "cpu"])
    assert code == 0
    out = capsys.readouterr().out
    assert "yoeo-actor" in out and "yoeo-nonparametric" in out and "d4rl score" in out
    results = json.loads((tmp_path / "eval_results.json").read_text())
    assert "yoeo-actor" in json.dumps(results)
    assert (tmp_path / "checkpoint" / "model.safetensors").exists()


def test_train_then_evaluate_from_the_command_line(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--dataset", "synthetic:hopper:300", "--out", str(run), "--device", "cpu",
                 "--value-steps", "4", "--q-steps", "4"]) == 0
    assert json.loads((run / "train_config.json").read_text())["yoeo"]["value"]["steps"] == 4
    capsys.readouterr()
    results = tmp_path / "eval.json"
    assert main(["evaluate", str(run), "--episodes", "2", "--backend", "gymnasium", "--out", str(results)]) == 0
    assert "Hopper-v5" in capsys.readouterr().out
    assert results.exists()


def test_bad_dataset_is_a_clear_error(tmp_path, capsys):
    code = main(["train", "--dataset", str(tmp_path / "missing.hdf5"), "--out", str(tmp_path / "x")])
    assert code == 2
    err = capsys.readouterr().err
    assert "missing.hdf5" in err
