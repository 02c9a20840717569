"""The actor-saturation onset diagnostic runs end to end and reports consistent fractions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bench_support import load_bench_script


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
