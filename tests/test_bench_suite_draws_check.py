"""The suite-draws check: runs advanced in turn draw the batches they draw alone from their own generators, and the
check notices when they do not."""

from __future__ import annotations

import json

import pytest
import torch
from bench_support import load_bench_script

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def script():
    return load_bench_script("suite_draws_check")


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
def test_runs_with_their_own_generators_draw_as_they_would_alone(script, stage):
    row = script.check("own generator", 2, 6, stage, CPU, small=True)
    assert row["steps"] == 12 and row["mismatched_steps"] == 0 and row["repeated_batches"] == 0


def test_runs_sharing_the_default_generator_draw_other_batches_than_alone(script):
    row = script.check("shared default", 2, 6, "stage1", CPU, small=True)
    assert row["mismatched_steps"] > 0


def test_repeated_batches_counts_batches_equal_to_an_earlier_one(script):
    a, b = torch.tensor([[1, 2], [3, 4]]), torch.tensor([[1, 2], [3, 5]])
    assert script.repeated_batches(torch.stack([a, b, a, a])) == 2
    assert script.repeated_batches(torch.stack([a, b])) == 0
    with pytest.raises(ValueError, match="one batch per row"):
        script.repeated_batches(torch.zeros(3, dtype=torch.long))


def test_the_command_prints_the_table_and_exits_1_when_runs_share_a_generator(script, tmp_path, capsys,
                                                                             monkeypatch):
    out = tmp_path / "draws.json"
    args = ["--small", "--replays", "4", "--runs", "2", "--stages", "stage1", "--device", "cpu"]
    assert script.main(args + ["--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "own generator" in printed and "shared default" in printed
    rows = json.loads(out.read_text())["rows"]
    assert [r["variant"] for r in rows] == ["own generator", "shared default"]
    shared = torch.Generator().manual_seed(0)
    monkeypatch.setattr(script, "training_generator", lambda seed, device: shared)
    assert script.main(args) == 1
    assert "FAILED" in capsys.readouterr().err


def test_bad_counts_are_refused(script, capsys):
    with pytest.raises(SystemExit):
        script.main(["--runs", "0"])
    assert "--runs and --replays must be >= 1" in capsys.readouterr().err
