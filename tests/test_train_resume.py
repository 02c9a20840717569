"""Time- and step-limited YOEO and BC training: a stopped and resumed run ends bit for bit where an uninterrupted
one does (CPU); the resume point's checks (dataset, configuration, existing or finished runs, checksums) and the
command line."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies import BCConfig, YOEOConfig, train, train_bc
from yoeo_policies.bc import BCRun
from yoeo_policies.cli import main
from yoeo_policies.data import contextual_bandit_dataset
from yoeo_policies.resume import (NoResumePointError, ResumeError, ResumeMismatchError, ResumePointExistsError,
                                  RunFinishedError)
from yoeo_policies.trainer import YOEORun

STEPS = 12


def tiny_yoeo(steps: int = STEPS, **overrides) -> YOEOConfig:
    config = YOEOConfig(n_step=1, batch_size=16, log_interval=4, diagnostics_states=64, **overrides)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim = config.value.num_cosines = 8
    config.value.num_quantiles = config.value.num_target_quantiles = 4
    config.value.ensemble_size = config.action_value.ensemble_size = 2
    config.action_value.num_action_samples = 3
    config.value.steps = config.action_value.steps = steps
    return config


def tiny_bc(steps: int = 20, **overrides) -> BCConfig:
    return BCConfig(hidden=(16, 16), batch_size=32, steps=steps, log_interval=5, **overrides)


@pytest.fixture(scope="module")
def bandit():
    return contextual_bandit_dataset(num_samples=300, seed=0)


def _yoeo(dataset, out: Path, config: YOEOConfig | None = None, **kwargs):
    return train(dataset, config, out_dir=out, device="cpu", progress=False, **kwargs)


def _bc(dataset, out: Path, config: BCConfig | None = None, **kwargs):
    return train_bc(dataset, config, out_dir=out, device="cpu", progress=False, **kwargs)


def _assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    different = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not different, f"parameters differ after resume: {different[:6]}"


def _csv_without_rates(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k != "steps_per_second"} for row in csv.DictReader(open(path))]


@pytest.fixture(scope="module")
def straight_yoeo(bandit, tmp_path_factory):
    out = tmp_path_factory.mktemp("straight-yoeo")
    result = _yoeo(bandit, out, tiny_yoeo())
    assert result.finished and result.steps == {"stage1": STEPS, "stage2": STEPS}
    return out, result


# ---------------------------------------------------------------------------------------- bit for bit


@pytest.mark.parametrize("chunks", [(5, 10), (STEPS,), (3, 3, 3, 3, 3, 3, 3)],
                         ids=["inside-both-stages", "at-the-stage-boundary", "many-calls"])
def test_a_stopped_and_resumed_yoeo_run_ends_bit_for_bit_as_an_uninterrupted_one(bandit, straight_yoeo, tmp_path,
                                                                                  chunks):
    straight_out, straight = straight_yoeo
    out = tmp_path / "split"
    first = _yoeo(bandit, out, tiny_yoeo(), stop_after_steps=chunks[0])
    assert first.stop_reason == "step_limit" and not first.finished
    assert first.resume_point == out / "resume" and (out / "resume" / "tensors.safetensors").is_file()
    assert not (out / "checkpoint").exists() and not (out / "diagnostics.json").exists()
    done = chunks[0]
    for chunk in chunks[1:]:
        result = _yoeo(bandit, out, resume=True, stop_after_steps=chunk)  # config None: the run's own
        done += chunk
        assert sum(result.steps.values()) == min(done, 2 * STEPS)
    final = _yoeo(bandit, out, resume=True)
    assert final.finished and final.steps == {"stage1": STEPS, "stage2": STEPS}
    _assert_same_state(final.learner, straight.learner)
    ours, theirs = load_file(out / "checkpoint" / "model.safetensors"), load_file(
        straight_out / "checkpoint" / "model.safetensors")
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    for stage in ("stage1", "stage2"):
        assert _csv_without_rates(out / f"{stage}_metrics.csv") == _csv_without_rates(
            straight_out / f"{stage}_metrics.csv")
        assert [{k: v for k, v in r.items() if k != "steps_per_second"} for r in final.history[stage]] == [
            {k: v for k, v in r.items() if k != "steps_per_second"} for r in straight.history[stage]]
    assert json.loads((out / "diagnostics.json").read_text()) == json.loads(
        (straight_out / "diagnostics.json").read_text())
    marker = json.loads((out / "resume" / "state.json").read_text())
    assert marker["status"] == "finished" and not (out / "resume" / "tensors.safetensors").exists()


def test_stage_2_resumed_with_compiled_losses_continues_the_eager_run(bandit, straight_yoeo, tmp_path):
    """How the steps run may change on resume (eager stage 1, compiled stage 2 from the same resume point): the run
    ends where the uninterrupted eager run does, to float rounding, and its train_config.json says how it ran."""
    _, straight = straight_yoeo
    out = tmp_path / "run"
    _yoeo(bandit, out, tiny_yoeo(compile_losses=False), stop_after_steps=STEPS)  # stage 1 done, stage 2 not begun
    assert json.loads((out / "train_config.json").read_text())["compiled_losses"] is False
    final = _yoeo(bandit, out, tiny_yoeo(compile_losses=True, capture="none"), resume=True)
    assert final.finished and final.steps == {"stage1": STEPS, "stage2": STEPS}
    recorded = json.loads((out / "train_config.json").read_text())
    assert recorded["compiled_losses"] is True and recorded["yoeo"]["compile_losses"] is True
    ours, theirs = final.learner.state_dict(), straight.learner.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-4, atol=1e-5, msg=key)


def test_a_time_limit_of_zero_stops_before_the_first_step_and_periodic_resume_points_change_nothing(
        bandit, straight_yoeo, tmp_path):
    _, straight = straight_yoeo
    out = tmp_path / "run"
    stopped = _yoeo(bandit, out, tiny_yoeo(), time_limit_s=0)
    assert stopped.stop_reason == "time_limit" and stopped.steps == {"stage1": 0, "stage2": 0}
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["status"] == "running" and state["progress"]["stage"] == "stage1"
    assert len(state["files"]["tensors.safetensors"]["sha256"]) == 64
    # a resume point before every step (interval ~0) must not perturb the run
    final = _yoeo(bandit, out, resume=True, checkpoint_interval_s=1e-9)
    assert final.finished
    _assert_same_state(final.learner, straight.learner)


def test_the_run_object_advances_in_chunks(bandit, straight_yoeo, tmp_path):
    _, straight = straight_yoeo
    run = YOEORun(bandit, tiny_yoeo(), tmp_path / "chunks", device="cpu", progress=False)
    assert not run.advance(7) and run.stage == "stage1" and run.steps_done == 7
    assert not run.advance(7) and run.stage == "stage2" and run.steps_done == 14
    assert "stage1" in run.report  # stage-1 diagnostics as soon as stage 1 ended
    run.save_resume_point()
    assert run.advance() and run.done and run.steps_done == 2 * STEPS
    result = run.finish()
    assert result.finished
    _assert_same_state(result.learner, straight.learner)


def test_a_stopped_and_resumed_bc_run_ends_bit_for_bit(bandit, tmp_path):
    straight = _bc(bandit, tmp_path / "straight", tiny_bc())
    out = tmp_path / "split"
    first = _bc(bandit, out, tiny_bc(), stop_after_steps=7)
    assert first.stop_reason == "step_limit" and first.steps_done == 7 and math.isnan(first.dataset_mse)
    assert not (out / "checkpoint").exists()
    second = _bc(bandit, out, resume=True, time_limit_s=0)
    assert second.stop_reason == "time_limit" and second.steps_done == 7
    final = _bc(bandit, out, resume=True, checkpoint_interval_s=1e-9)
    assert final.finished and final.steps_done == 20
    _assert_same_state(final.learner, straight.learner)
    assert final.dataset_mse == straight.dataset_mse
    assert [r["bc/loss"] for r in final.history] == [r["bc/loss"] for r in straight.history]
    assert _csv_without_rates(out / "bc_metrics.csv") == _csv_without_rates(tmp_path / "straight" / "bc_metrics.csv")
    ours = load_file(out / "checkpoint" / "model.safetensors")
    theirs = load_file(tmp_path / "straight" / "checkpoint" / "model.safetensors")
    assert all(torch.equal(ours[k], theirs[k]) for k in theirs)


def test_a_run_resumed_with_no_stage2_steps_left_finishes_without_evaluating_y_again(bandit, tmp_path,
                                                                                      monkeypatch):
    out = tmp_path / "split"
    _yoeo(bandit, out, tiny_yoeo(), stop_after_steps=STEPS + 5)

    def refuse(*args, **kwargs):
        raise AssertionError("stage 2's Y table was built for a stage with no steps left")

    monkeypatch.setattr(YOEORun, "_step_fn", lambda self, stage: refuse())
    config = tiny_yoeo()
    config.action_value.steps = 5  # what the stopped run has done (yoeo train --resume --q-steps 5)
    final = _yoeo(bandit, out, config, resume=True)
    assert final.finished and final.steps == {"stage1": STEPS, "stage2": 5}
    assert (out / "checkpoint" / "model.safetensors").is_file()


def test_steps_may_be_raised_on_resume(bandit, tmp_path):
    straight = _bc(bandit, tmp_path / "straight", tiny_bc(30))
    out = tmp_path / "split"
    _bc(bandit, out, tiny_bc(20), stop_after_steps=10)
    final = _bc(bandit, out, tiny_bc(30), resume=True)
    assert final.steps_done == 30
    _assert_same_state(final.learner, straight.learner)
    assert json.loads((out / "train_config.json").read_text())["bc"]["steps"] == 30


# ---------------------------------------------------------------------------------------- refusals


def test_resuming_with_another_dataset_or_configuration_is_refused_naming_the_field(bandit, tmp_path):
    out = tmp_path / "run"
    _yoeo(bandit, out, tiny_yoeo(), stop_after_steps=14)  # stage 1 finished, stage 2 at step 2
    other = contextual_bandit_dataset(num_samples=300, seed=1)
    with pytest.raises(ResumeMismatchError, match="dataset differs") as error:
        _yoeo(other, out, resume=True)
    assert error.value.field == "dataset_sha256"
    changed = tiny_yoeo()
    changed.action_value.regularizer_weight = 0.5
    with pytest.raises(ResumeMismatchError, match=r"'action_value.regularizer_weight' is 0.5, the run started with "
                                                  r"0.1.*only value.steps, action_value.steps, snapshot_interval, compile_autotune, "
                                                  r"compile_losses, capture may change"):
        _yoeo(bandit, out, changed, resume=True)
    with pytest.raises(ResumeMismatchError, match=r"stage1 finished after 12 steps, so value.steps stays 12"):
        _yoeo(bandit, out, tiny_yoeo(steps=20), resume=True)
    fewer = tiny_yoeo()
    fewer.action_value.steps = 1
    with pytest.raises(ValueError, match=r"stage2 has done 2 steps, action_value.steps=1 is fewer"):
        _yoeo(bandit, out, fewer, resume=True)
    with pytest.raises(ResumeMismatchError, match="holds a 'yoeo' run, not 'bc'") as error:
        _bc(bandit, out, resume=True)
    assert error.value.field == "algorithm"
    assert _yoeo(bandit, out, resume=True).finished  # the refusals changed nothing


def test_an_unfinished_run_is_not_overwritten_without_resume_or_overwrite(bandit, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(NoResumePointError, match="no resume point"):
        _bc(bandit, out, tiny_bc(), resume=True)
    _bc(bandit, out, tiny_bc(), stop_after_steps=5)
    with pytest.raises(ResumePointExistsError, match=r"unfinished run \(bc at step 5 of 20\).*resume=True .*--resume"
                                                     r".*overwrite=True"):
        _bc(bandit, out, tiny_bc())
    assert isinstance(ResumePointExistsError("x"), FileExistsError)
    with pytest.raises(ValueError, match="exclude each other"):
        _bc(bandit, out, resume=True, overwrite=True)
    again = _bc(bandit, out, tiny_bc(), overwrite=True, stop_after_steps=3)  # starts over
    assert again.steps_done == 3
    assert _bc(bandit, out, resume=True).finished
    with pytest.raises(RunFinishedError, match="has finished .*nothing to resume"):
        _bc(bandit, out, resume=True)
    assert _bc(bandit, out, tiny_bc(), stop_after_steps=2).steps_done == 2  # a finished run may be trained anew
    with pytest.raises(ValueError, match="need an out_dir"):
        train_bc(bandit, tiny_bc(), device="cpu", progress=False, time_limit_s=10)


@pytest.mark.parametrize("damage", ["flipped byte", "truncated", "bad json"])
def test_a_damaged_resume_point_gives_a_clear_error(bandit, tmp_path, damage):
    out = tmp_path / "run"
    _bc(bandit, out, tiny_bc(), stop_after_steps=5)
    tensors, state = out / "resume" / "tensors.safetensors", out / "resume" / "state.json"
    if damage == "flipped byte":
        data = bytearray(tensors.read_bytes())
        data[len(data) // 2] ^= 0x01
        tensors.write_bytes(bytes(data))
        expected = r"resume point of .* is damaged: .*sha256 .* corrupted or altered"
    elif damage == "truncated":
        tensors.write_bytes(tensors.read_bytes()[:-16])
        expected = r"damaged: .*truncated or altered"
    else:
        state.write_text(state.read_text()[:-20])
        expected = r"not valid JSON.*damaged"
    with pytest.raises(ResumeError, match=expected):
        BCRun(bandit, None, out, device="cpu", progress=False, resume=True)


# ---------------------------------------------------------------------------------------- command line


def test_cli_stops_at_the_time_limit_prints_the_resume_command_and_resumes_bit_for_bit(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_yoeo(6).to_dict()))
    common = ["train", "--dataset", "synthetic:hopper:300", "--device", "cpu"]
    straight, split = str(tmp_path / "straight"), str(tmp_path / "split")
    assert main([*common, "--out", straight, "--config", str(config)]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "finished"

    assert main([*common, "--out", split, "--config", str(config), "--time-limit", "0"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["status"] == "stopped" and summary["stop_reason"] == "time_limit"
    assert summary["resume_command"].endswith(f"--out {split} --device cpu --time-limit 0.0 --resume")
    assert "stopped by the time limit" in captured.err and summary["resume_command"] in captured.err
    assert main([*common, "--out", split, "--config", str(config)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main([*common, "--out", split, "--resume", "--stop-after-steps", "8"]) == 0
    assert json.loads(capsys.readouterr().out)["steps_done"] == {"stage1": 6, "stage2": 2}
    assert main([*common, "--out", split, "--resume", "--regularizer-weight", "0.5"]) == 2
    assert "'action_value.regularizer_weight' is 0.5" in capsys.readouterr().err
    assert main([*common, "--algorithm", "bc", "--out", split, "--resume"]) == 2
    assert "holds a 'yoeo' run; pass --algorithm yoeo" in capsys.readouterr().err
    assert main([*common, "--out", split, "--resume"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "finished"
    ours = load_file(Path(split) / "checkpoint" / "model.safetensors")
    theirs = load_file(Path(straight) / "checkpoint" / "model.safetensors")
    assert all(torch.equal(ours[k], theirs[k]) for k in theirs)
    assert main([*common, "--out", split, "--resume"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["status"] == "finished" and "nothing to resume" in captured.err


def test_cli_bc_round_trip_with_the_steps_hook(tmp_path, capsys):
    common = ["train", "--algorithm", "bc", "--dataset", "synthetic:hopper:300", "--device", "cpu", "--seed", "3"]
    run = str(tmp_path / "bc")
    assert main([*common, "--out", run, "--steps", "12", "--stop-after-steps", "5"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps_done"] == {"bc": 5} and "--algorithm bc" in summary["resume_command"]
    assert main(["train", "--algorithm", "bc", "--dataset", "synthetic:hopper:300", "--device", "cpu",
                 "--out", run, "--resume"]) == 0  # the seed and steps come from the resume point
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "finished"
    saved = json.loads((Path(run) / "checkpoint" / "config.json").read_text())
    assert saved["bc_config"]["seed"] == 3 and saved["training"]["steps"] == 12
    assert main([*common, "--out", run, "--resume", "--seed", "4"]) == 0  # finished: says so, changes nothing
    assert "has finished" in capsys.readouterr().err


def test_restoring_rng_state_restores_the_runs_training_generator_unless_the_resume_point_predates_it():
    from yoeo_policies.resume import restore_rng, rng_state

    cpu = torch.device("cpu")
    generator = torch.Generator().manual_seed(1)
    torch.rand(5, generator=generator)
    tensors: dict[str, torch.Tensor] = {}
    saved = rng_state(cpu, tensors, generator)
    expected = torch.rand(5, generator=generator)
    fresh = torch.Generator().manual_seed(1)
    assert restore_rng(saved, tensors, cpu, fresh) is True
    assert torch.equal(torch.rand(5, generator=fresh), expected)
    older = {k: v for k, v in tensors.items() if k != "rng.training"}
    seeded = torch.Generator().manual_seed(1)
    assert restore_rng(saved, older, cpu, seeded) is False
    assert torch.equal(torch.rand(5, generator=seeded), torch.rand(5, generator=torch.Generator().manual_seed(1)))
