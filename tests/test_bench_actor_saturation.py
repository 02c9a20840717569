"""The actor-saturation diagnostics (its onset in a short run, and a trained run's snapshots) run end to end and
report consistent fractions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bench_support import load_bench_script
from test_train_resume import tiny_yoeo

from yoeo_policies import train
from yoeo_policies.cli import _load_dataset


def test_rows_per_variant_and_step_with_fractions_in_range(tmp_path: Path, capsys) -> None:
    out = tmp_path / "rows.json"
    load_bench_script("actor_saturation_onset").main(["--dataset", "synthetic:hopper:1500", "--episodes", "20", "--value-steps", "3", "--at", "2", "1",
                        "--states", "200", "--standardise", "off", "on", "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [(r["observations"], r["step"]) for r in rows] == [("raw", 1), ("raw", 2), ("standardised", 1),
                                                              ("standardised", 2)]
    for row in rows:
        assert 0.0 <= row["saturated"] <= 1.0 and 0.0 <= row["violation_tau1"] <= 1.0
        assert row["mean_abs_pre_tanh"] > 0 and len(row["y_levels"]) == 3
    # the data's own saturation does not depend on the step or on the observations' scaling
    assert len({round(r["data_saturated"], 6) for r in rows}) == 1
    text = capsys.readouterr().out
    assert "Q > Y(tau_1) at actor samples" in text and "standardised: mean Y(s; 0.5 / tau_1 / tau_2)" in text


def test_compiled_losses_give_the_eager_rows(tmp_path: Path, monkeypatch) -> None:
    script = load_bench_script("actor_saturation_onset")
    compiled = []
    real_compile = script.YOEOLearner.compile_losses

    def recording_compile(learner, *args, **kwargs):
        compiled.append(learner)
        return real_compile(learner, *args, **kwargs)

    monkeypatch.setattr(script.YOEOLearner, "compile_losses", recording_compile)
    rows = {}
    for mode in ("off", "on"):
        out = tmp_path / f"{mode}.json"
        script.main(["--dataset", "synthetic:hopper:1500", "--episodes", "20", "--value-steps", "3", "--at", "1", "3",
                     "--states", "200", "--standardise", "off", "--compile-losses", mode, "--json", str(out)])
        rows[mode] = json.loads(out.read_text())["rows"]
    assert len(compiled) == 1  # only the "on" run compiled its learner's losses
    for eager, fused in zip(rows["off"], rows["on"], strict=True):
        assert fused["step"] == eager["step"]
        for key in ("saturated", "violation_tau1", "mean_abs_pre_tanh", "min_q_actor_minus_data", "data_q"):
            assert fused[key] == pytest.approx(eager[key], rel=1e-3, abs=1e-4), key


def test_snapshot_rows_measure_each_checkpoint_of_a_run(tmp_path: Path, capsys) -> None:
    """One row per snapshot then the final checkpoint; a snapshot's row is that of the same run stopped there."""
    spec = "synthetic:hopper:1500"
    dataset = _load_dataset(spec, download=False)
    train(dataset, tiny_yoeo(8, snapshot_interval=3), out_dir=tmp_path / "long", device="cpu", progress=False)
    stopped = tiny_yoeo(8)
    stopped.action_value.steps = 3
    train(dataset, stopped, out_dir=tmp_path / "short", device="cpu", progress=False)

    script = load_bench_script("actor_saturation_snapshots")
    args = ["--dataset", spec, "--episodes", "20", "--states", "300"]
    script.main([str(tmp_path / "long"), *args, "--json", str(tmp_path / "long.json")])
    script.main([str(tmp_path / "short"), *args, "--json", str(tmp_path / "short.json")])
    rows = json.loads((tmp_path / "long.json").read_text())["rows"]
    assert [(r["checkpoint"], r["stage2_step"]) for r in rows] == [("stage2-00000003", 3), ("stage2-00000006", 6),
                                                                  ("checkpoint", 8)]
    assert len({round(r["data_saturated_fraction"], 6) for r in rows}) == 1
    assert all(r["states"] == 300 and 0.0 <= r["saturated_fraction"] <= 1.0 for r in rows)
    at_three = json.loads((tmp_path / "short.json").read_text())["rows"][-1]
    for key in ("saturated_fraction", "mean_abs_action_minus_data", "mean_min_q_actor_minus_data"):
        assert rows[0][key] == pytest.approx(at_three[key], rel=1e-2, abs=1e-3), key  # float16 against float32
    assert rows[1]["mean_abs_action_minus_data"] != pytest.approx(rows[0]["mean_abs_action_minus_data"], abs=1e-6)
    assert "stage2-00000006" in capsys.readouterr().out


def test_snapshot_rows_refuse_a_run_without_a_final_checkpoint(tmp_path: Path) -> None:
    script = load_bench_script("actor_saturation_snapshots")
    with pytest.raises(SystemExit, match="no final checkpoint"):
        script.main([str(tmp_path), "--dataset", "synthetic:hopper:1500"])
