"""``train_suite``: runs taking turns in one process end exactly where each would alone (CPU), stop at a step or
time limit with resume points and continue to the same result, refuse bad plans before anything is written, and
run from the command line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies import train, train_bc
from yoeo_policies.cli import main
from yoeo_policies.data import contextual_bandit_dataset
from yoeo_policies.data.pack import write_pack
from yoeo_policies.suite import SuitePlan, SuitePlanError, SuiteRunSpec, expand_runs, train_suite

from test_train_resume import tiny_bc, tiny_yoeo

YOEO_STEPS = 9


def _overrides(config) -> dict:
    """A tiny config as suite overrides (the fields that differ from the defaults)."""
    return {k: v for k, v in config.to_dict().items() if k != "seed"}


@pytest.fixture(scope="module")
def bandit():
    return contextual_bandit_dataset(num_samples=300, seed=0)


def _plan(chunk_steps: int = 4) -> SuitePlan:
    yoeo, bc = _overrides(tiny_yoeo(YOEO_STEPS)), _overrides(tiny_bc(14))
    return SuitePlan([SuiteRunSpec("a-yoeo-s0", "bandit", "yoeo", 0, yoeo),
                      SuiteRunSpec("a-yoeo-s1", "bandit", "yoeo", 1, yoeo),
                      SuiteRunSpec("a-bc-s0", "bandit", "bc", 0, bc)], chunk_steps=chunk_steps)


def _suite(plan, out, bandit, **kwargs):
    loads = []

    def load(spec):
        loads.append(spec)
        return bandit

    result = train_suite(plan, out, "cpu", load_dataset=load, progress=False, **kwargs)
    return result, loads


def _tensors(run_dir: Path) -> dict:
    return load_file(str(run_dir / "checkpoint" / "model.safetensors"))


def _assert_same_checkpoint(a: Path, b: Path) -> None:
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    different = [k for k in ta if not (ta[k] == tb[k]).all()]
    assert not different, f"{a.name}: tensors differ from the solo run: {different[:5]}"


@pytest.fixture(scope="module")
def solo(bandit, tmp_path_factory):
    """Each run of the plan trained alone, as yoeo train would."""
    root = tmp_path_factory.mktemp("solo")
    train(bandit, tiny_yoeo(YOEO_STEPS, seed=0), out_dir=root / "a-yoeo-s0", device="cpu", progress=False)
    train(bandit, tiny_yoeo(YOEO_STEPS, seed=1), out_dir=root / "a-yoeo-s1", device="cpu", progress=False)
    train_bc(bandit, tiny_bc(14, seed=0), out_dir=root / "a-bc-s0", device="cpu", progress=False)
    return root


def test_runs_taking_turns_end_where_each_ends_alone(bandit, solo, tmp_path):
    result, loads = _suite(_plan(), tmp_path / "suite", bandit)
    assert result.finished and loads == ["bandit"], "one load per distinct dataset"
    for name in ("a-yoeo-s0", "a-yoeo-s1", "a-bc-s0"):
        _assert_same_checkpoint(tmp_path / "suite" / name, solo / name)
    status = json.loads((tmp_path / "suite" / "suite.json").read_text())
    assert [r["status"] for r in status["runs"]] == ["complete"] * 3
    assert status["runs"][0]["steps"] == {"stage1": YOEO_STEPS, "stage2": YOEO_STEPS}
    assert status["steps_this_call"] == 2 * 2 * YOEO_STEPS + 14
    plan = json.loads((tmp_path / "suite" / "suite_plan.json").read_text())
    assert plan["configs"]["a-yoeo-s1"]["seed"] == 1 and plan["configs"]["a-bc-s0"]["steps"] == 14


def test_runs_with_compiled_losses_take_turns_and_end_as_eager_ones_do(bandit, solo, tmp_path):
    """Two YOEO runs with compiled losses in one suite (each learner its own compilations) train to the weights
    each eager run reaches alone, to float rounding: the GPU plans can leave ``compile_losses`` at its default."""
    overrides = _overrides(tiny_yoeo(YOEO_STEPS, compile_losses=True))
    names = ("a-yoeo-s0", "a-yoeo-s1")
    plan = SuitePlan([SuiteRunSpec(name, "bandit", "yoeo", seed, overrides) for seed, name in enumerate(names)],
                     chunk_steps=4)
    result, _ = _suite(plan, tmp_path / "suite", bandit)
    assert result.finished
    for name in names:
        compiled, eager = _tensors(tmp_path / "suite" / name), _tensors(solo / name)
        assert compiled.keys() == eager.keys()
        for key in eager:
            torch.testing.assert_close(compiled[key], eager[key], rtol=1e-5, atol=1e-5, msg=f"{name}: {key}")


def test_a_stopped_suite_resumes_to_the_same_result(bandit, solo, tmp_path):
    out = tmp_path / "suite"
    first, _ = _suite(_plan(chunk_steps=3), out, bandit, stop_after_steps=11)
    assert not first.finished and first.stop_reason == "step_limit" and first.steps_this_call == 11
    assert all(r.resume_point for r in first.runs if r.status != "complete")
    with pytest.raises(FileExistsError):
        _suite(_plan(chunk_steps=3), out, bandit)  # unfinished runs are never overwritten silently
    second, _ = _suite(_plan(chunk_steps=3), out, bandit, stop_after_steps=17, resume=True)
    assert not second.finished
    third, _ = _suite(_plan(chunk_steps=3), out, bandit, resume=True)
    assert third.finished
    assert first.steps_this_call + second.steps_this_call + third.steps_this_call == 2 * 2 * YOEO_STEPS + 14
    for name in ("a-yoeo-s0", "a-yoeo-s1", "a-bc-s0"):
        _assert_same_checkpoint(out / name, solo / name)
    again, _ = _suite(_plan(chunk_steps=3), out, bandit, resume=True)
    assert again.finished and again.steps_this_call == 0, "finished runs are reported, not retrained"


def test_time_limit_zero_writes_resume_points_for_every_run(bandit, tmp_path):
    result, _ = _suite(_plan(), tmp_path / "suite", bandit, time_limit_s=0)
    assert result.stop_reason == "time_limit" and result.steps_this_call == 0
    for run in result.runs:
        assert run.status == "time_limit" and Path(run.resume_point, "tensors.safetensors").is_file()


@pytest.mark.parametrize("plan, message", [
    ({"runs": []}, "at least one run"),
    ({"runs": [{"name": "x", "dataset": "d"}, {"name": "x", "dataset": "d"}]}, "two suite runs are named 'x'"),
    ({"runs": [{"name": "../up", "dataset": "d"}]}, "names a directory"),
    ({"runs": [{"name": "x", "dataset": "d", "algorithm": "cql"}]}, "algorithm must be 'yoeo' or 'bc'"),
    ({"runs": [{"name": "x"}]}, "missing field"),
    ({"runs": [{"name": "x", "dataset": "d", "lr": 1}]}, "unknown field"),
    ({"runs": [{"name": "x", "dataset": "d"}], "chunk_steps": 0}, "chunk_steps"),
    ({"runs": [{"name": "x", "dataset": "d"}], "extra": 1}, "unknown suite plan field"),
    ({"runs": [{"name": "x", "dataset": "d"}], "device": "cpu"}, "unknown suite plan field"),
])
def test_bad_plans_are_refused_with_the_reason(plan, message):
    with pytest.raises(SuitePlanError, match=message):
        SuitePlan.from_dict(plan)


def test_bad_config_is_refused_before_anything_is_written(bandit, tmp_path):
    plan = SuitePlan([SuiteRunSpec("x", "bandit", "yoeo", 0, {"value": {"no_such_field": 1}})])
    with pytest.raises(SuitePlanError, match="suite run 'x': invalid config.*no_such_field"):
        _suite(plan, tmp_path / "suite", bandit)
    assert not (tmp_path / "suite").exists()


def test_expand_runs_names_runs_after_dataset_algorithm_and_seed():
    runs = expand_runs(["yoeo-gen/hopper/medium-v0", "pack:/data/packs/door-human-v0/"], ["yoeo", "bc"], [0, 2])
    assert [r.name for r in runs] == [
        "hopper-medium-yoeo-s0", "hopper-medium-yoeo-s2", "hopper-medium-bc-s0", "hopper-medium-bc-s2",
        "door-human-yoeo-s0", "door-human-yoeo-s2", "door-human-bc-s0", "door-human-bc-s2"]
    assert runs[5].seed == 2 and runs[5].algorithm == "yoeo"


def test_cli_trains_a_suite_from_packs_and_resumes(bandit, tmp_path, capsys):
    pack = tmp_path / "bandit-pack"
    write_pack(bandit, pack)
    yoeo = _overrides(tiny_yoeo(YOEO_STEPS))
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"chunk_steps": 5, "runs": [
        {"name": "y0", "dataset": f"pack:{pack}", "config": yoeo},
        {"name": "b0", "dataset": f"pack:{pack}", "algorithm": "bc", "config": _overrides(tiny_bc(14))}]}))
    out = tmp_path / "suite"
    assert main(["train-suite", str(plan), "--out", str(out), "--device", "cpu", "--time-limit", "0",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "time_limit" in printed and "--resume" in printed
    assert main(["train-suite", str(plan), "--out", str(out), "--device", "cpu", "--resume", "--no-progress",
                 "--q-steps", str(YOEO_STEPS + 2)]) == 0
    printed = capsys.readouterr().out
    assert re.search(rf"y0 .*complete +stage1 {YOEO_STEPS}/{YOEO_STEPS} \(\d+\.\d s\), stage2 {YOEO_STEPS + 2}/", printed), \
        "each stage that ran prints its wall time"
    status = json.loads((out / "suite.json").read_text())
    assert status["finished"] and status["runs"][0]["steps"]["stage2"] == YOEO_STEPS + 2
    assert (out / "y0" / "checkpoint" / "config.json").is_file() and (out / "b0" / "checkpoint").is_dir()


def test_cli_needs_a_plan_or_datasets(tmp_path, capsys):
    assert main(["train-suite", "--out", str(tmp_path / "s")]) == 2
    assert "give a plan file or --datasets (or --resume alone" in capsys.readouterr().err
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"runs": [{"name": "x", "dataset": "d"}]}))
    assert main(["train-suite", str(plan), "--datasets", "d", "--out", str(tmp_path / "s")]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["train-suite", "--out", str(tmp_path / "s"), "--resume"]) == 2
    assert "has no recorded suite plan (suite_plan.json)" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("plan_args", [[], ["suite_plan.json"]], ids=["recorded-plan", "recorded-plan-as-file"])
def test_cli_resumes_a_suite_from_the_plan_it_recorded(bandit, tmp_path, capsys, plan_args):
    pack = tmp_path / "bandit-pack"
    write_pack(bandit, pack)
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"chunk_steps": 5, "runs": [
        {"name": "y0", "dataset": f"pack:{pack}", "config": _overrides(tiny_yoeo(YOEO_STEPS))},
        {"name": "y1", "dataset": f"pack:{pack}", "seed": 1, "config": _overrides(tiny_yoeo(YOEO_STEPS))}]}))
    out = tmp_path / "suite"
    assert main(["train-suite", str(plan), "--out", str(out), "--device", "cpu", "--time-limit", "0",
                 "--no-progress"]) == 0
    capsys.readouterr()
    recorded = [str(out / name) for name in plan_args]
    assert main(["train-suite", *recorded, "--out", str(out), "--device", "cpu", "--resume", "--no-progress"]) == 0
    status = json.loads((out / "suite.json").read_text())
    assert status["finished"] and [r["name"] for r in status["runs"]] == ["y0", "y1"]
    assert [r["seed"] for r in status["runs"]] == [0, 1]
    assert all(r["steps"] == {"stage1": YOEO_STEPS, "stage2": YOEO_STEPS} for r in status["runs"])


def test_finish_by_ends_last_stages_where_they_stand_and_stops_the_rest(bandit, tmp_path):
    out = tmp_path / "suite"
    plan = SuitePlan([SuiteRunSpec("in-stage2", "bandit", "yoeo", 0, _overrides(tiny_yoeo(YOEO_STEPS))),
                      SuiteRunSpec("bc", "bandit", "bc", 0, _overrides(tiny_bc(14)))], chunk_steps=YOEO_STEPS + 3)
    first, _ = _suite(plan, out, bandit, stop_after_steps=YOEO_STEPS + 3 + 5)  # yoeo: stage 2 at 3; bc at 5
    assert [r.steps for r in first.runs] == [{"stage1": YOEO_STEPS, "stage2": 3}, {"bc": 5}]
    ended, _ = _suite(plan, out, bandit, resume=True, finish_by_s=0)
    assert ended.finished and ended.stop_reason == "complete" and ended.steps_this_call == 0
    assert [(r.ended_early, r.totals) for r in ended.runs] == [
        (True, {"stage1": YOEO_STEPS, "stage2": 3}), (True, {"bc": 5})]
    yoeo = json.loads((out / "in-stage2" / "checkpoint" / "config.json").read_text())["yoeo_config"]
    bc = json.loads((out / "bc" / "checkpoint" / "config.json").read_text())["bc_config"]
    assert (yoeo["value"]["steps"], yoeo["action_value"]["steps"], bc["steps"]) == (YOEO_STEPS, 3, 5), \
        "the checkpoints record the steps that ran"
    recorded = [json.loads((out / name / "train_config.json").read_text()) for name in ("in-stage2", "bc")]
    assert (recorded[0]["yoeo"]["action_value"]["steps"], recorded[1]["bc"]["steps"]) == (3, 5), \
        "and so do the runs' train_config.json"
    assert json.loads((out / "suite.json").read_text())["runs"][1]["ended_early"] is True
    assert (out / "in-stage2" / "diagnostics.json").is_file() and (out / "bc" / "checkpoint").is_dir()


def test_finish_by_stops_runs_in_an_earlier_stage_with_a_resume_point(bandit, solo, tmp_path):
    out = tmp_path / "suite"
    stopped, _ = _suite(_plan(), out, bandit, finish_by_s=0)
    assert not stopped.finished and stopped.stop_reason == "time_limit" and stopped.steps_this_call == 0
    assert all(r.status == "time_limit" and not r.ended_early and r.resume_point for r in stopped.runs)
    resumed, _ = _suite(_plan(), out, bandit, resume=True)
    assert resumed.finished
    for name in ("a-yoeo-s0", "a-yoeo-s1", "a-bc-s0"):
        _assert_same_checkpoint(out / name, solo / name)


@pytest.mark.parametrize("kwargs, message", [({"finish_by_s": -1}, "finish_by_s must be >= 0"),
                                             ({"finish_by_s": 60, "time_limit_s": 60}, "must come before")])
def test_bad_finish_by_is_refused_before_anything_is_written(bandit, tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        _suite(_plan(), tmp_path / "suite", bandit, **kwargs)
    assert not (tmp_path / "suite").exists()


def test_cli_finish_by_ends_the_suite_and_says_so(bandit, tmp_path, capsys):
    pack = tmp_path / "bandit-pack"
    write_pack(bandit, pack)
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"chunk_steps": 5, "runs": [
        {"name": "b0", "dataset": f"pack:{pack}", "algorithm": "bc", "config": _overrides(tiny_bc(14))}]}))
    out = tmp_path / "suite"
    assert main(["train-suite", str(plan), "--out", str(out), "--device", "cpu", "--finish-by", "60",
                 "--time-limit", "60", "--no-progress"]) == 2
    assert "must come before" in capsys.readouterr().err and not out.exists()
    first = train_suite(SuitePlan.from_dict(json.loads(plan.read_text())), out, "cpu",
                        load_dataset=lambda spec: bandit, stop_after_steps=5, progress=False)
    assert first.runs[0].steps == {"bc": 5}
    assert main(["train-suite", str(plan), "--out", str(out), "--device", "cpu", "--resume", "--finish-by", "0",
                 "--no-progress"]) == 0
    assert "bc 5/5 (ended early by --finish-by)" in capsys.readouterr().out
    assert json.loads((out / "suite.json").read_text())["finished"]


def test_each_stage_reports_its_wall_clock_span_beside_the_other_runs(bandit, tmp_path):
    """Runs taking turns: a stage's wall-clock span covers the other runs' turns in between, so it exceeds the
    time of the run's own turns (its timings), and no span is longer than the call."""
    result, _ = _suite(_plan(chunk_steps=2), tmp_path / "suite", bandit)
    status = json.loads((tmp_path / "suite" / "suite.json").read_text())
    for run, recorded in zip(result.runs, status["runs"]):
        assert recorded["wall_seconds"] == pytest.approx(run.wall_seconds)
        assert set(run.wall_seconds) == set(run.seconds), run.name
        for stage, own in run.seconds.items():
            assert own < run.wall_seconds[stage] <= result.wall_seconds, (run.name, stage)
    first = result.runs[0]
    assert first.wall_seconds["stage1_seconds"] + first.wall_seconds["stage2_seconds"] <= result.wall_seconds


def test_a_resumed_suite_reports_spans_of_this_call_only(bandit, tmp_path):
    out = tmp_path / "suite"
    first_call, _ = _suite(_plan(), out, bandit, stop_after_steps=28)  # three turns of 4 steps each, then 4 more
    assert [r.steps for r in first_call.runs[:2]] == [{"stage1": YOEO_STEPS, "stage2": 3}, {"stage1": 8, "stage2": 0}]
    resumed, _ = _suite(_plan(), out, bandit, resume=True)
    assert set(resumed.runs[0].wall_seconds) == {"stage2_seconds"}, "its stage 1 ran in the first call only"
    assert set(resumed.runs[0].seconds) == {"stage1_seconds", "stage2_seconds"}
    assert set(resumed.runs[1].wall_seconds) == {"stage1_seconds", "stage2_seconds"}
