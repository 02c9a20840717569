"""Policy snapshots during training (``snapshot_interval``), their evaluation (``suite-evaluate --snapshots``) and
the learning curves built from them (``yoeo suite-curve``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies import train, train_bc
from yoeo_policies.cli import _load_dataset, dataset_spaces, main
from yoeo_policies.data.pack import write_pack
from yoeo_policies.data.synthetic import collect_hopper_dataset, contextual_bandit_dataset
from yoeo_policies.policies import ActorPolicy
from yoeo_policies.suite import SuitePlan, SuiteRunSpec, train_suite
from yoeo_policies.suite_curve import Curve, CurvePoint, build_curves
from yoeo_policies.suite_eval import evaluate_suite, read_eval
from yoeo_policies.trainer import snapshot_path

from test_train_resume import tiny_bc, tiny_yoeo

DATASET_ID = "yoeo-gen/hopper/medium-tiny-v0"
EVAL = dict(episodes=2, backend="gymnasium", max_episode_steps=30, num_envs=1, progress=False)


@pytest.fixture(scope="module")
def bandit():
    return contextual_bandit_dataset(num_samples=300, seed=0)


def _model(directory):
    return load_file(str(directory / "model.safetensors"))


def test_yoeo_snapshots_hold_the_policies_as_they_were_at_that_step(bandit, tmp_path):
    """A snapshot at stage-2 step 3 of an 8-step stage is, rounded to float16, the final checkpoint of the same run
    stopped after 3 stage-2 steps; none is written in stage 1 or at the last step (the final checkpoint is it)."""
    long = train(bandit, tiny_yoeo(8, snapshot_interval=3), out_dir=tmp_path / "long", device="cpu", progress=False)
    assert long.finished
    short_config = tiny_yoeo(8)
    short_config.action_value.steps = 3
    train(bandit, short_config, out_dir=tmp_path / "short", device="cpu", progress=False)

    snapshots = sorted(p.name for p in (tmp_path / "long" / "snapshots").iterdir())
    assert snapshots == ["stage2-00000003", "stage2-00000006"]
    snap = snapshot_path(tmp_path / "long", "stage2", 3)
    config = json.loads((snap / "config.json").read_text())
    assert config["storage_dtype"] == "float16" and config["modules"] == ["q", "actor"]
    assert config["training"] == {"stage1_steps": 8, "stage2_steps": 3, "snapshot": True}
    got, final = _model(snap), _model(tmp_path / "short" / "checkpoint")
    assert set(got) == {k for k in final if k.split(".")[0] in ("q", "actor")}
    for key, value in got.items():
        assert value.dtype == torch.float16
        assert torch.equal(value, final[key].to(torch.float16)), key
    later = _model(snapshot_path(tmp_path / "long", "stage2", 6))
    assert any(not torch.equal(later[key], value) for key, value in got.items()), "step 6 is another snapshot"
    obs = np.stack([e.observations[0] for e in bandit.episodes[:4]]).astype("float32")
    policy = ActorPolicy.from_pretrained(snap)
    assert policy.act(obs).shape == (4, bandit.act_dim)


def test_bc_snapshots_and_a_resumed_run_that_asks_for_them(bandit, tmp_path):
    train_bc(bandit, tiny_bc(20, snapshot_interval=5), out_dir=tmp_path / "bc", device="cpu", progress=False)
    assert sorted(p.name for p in (tmp_path / "bc" / "snapshots").iterdir()) == [
        "bc-00000005", "bc-00000010", "bc-00000015"]
    train_bc(bandit, tiny_bc(5), out_dir=tmp_path / "bc5", device="cpu", progress=False)
    got, final = _model(snapshot_path(tmp_path / "bc", "bc", 5)), _model(tmp_path / "bc5" / "checkpoint")
    assert all(torch.equal(v, final[k].to(torch.float16)) for k, v in got.items() if v.is_floating_point())

    # a run stopped in stage 2 without snapshots may resume with them (an execution setting)
    out = tmp_path / "resumed"
    first = train(bandit, tiny_yoeo(8), out_dir=out, device="cpu", progress=False, stop_after_steps=10)
    assert not first.finished and not (out / "snapshots").exists()
    again = train(bandit, tiny_yoeo(8, snapshot_interval=3), out_dir=out, device="cpu", progress=False, resume=True)
    assert again.finished
    assert sorted(p.name for p in (out / "snapshots").iterdir()) == ["stage2-00000003", "stage2-00000006"]


def test_bad_snapshot_intervals_are_refused():
    with pytest.raises(ValueError, match="snapshot_interval must be an integer >= 0"):
        tiny_yoeo(8, snapshot_interval=-1)
    with pytest.raises(ValueError, match="snapshot_interval must be an integer >= 0"):
        tiny_bc(8, snapshot_interval=True)
    with pytest.raises(SystemExit):
        main(["train", "--dataset", "synthetic:hopper:50", "--out", "/nonexistent/x", "--snapshot-interval", "x"])


def test_the_plateau_step_is_the_first_within_two_standard_errors_of_the_best():
    def point(step, score, stderr):
        return CurvePoint(step, score, stderr, None, 100, "gymnasium", final=False)

    curve = Curve("s", "r", "yoeo", "actor", "d", 0, "stage2",
                  [point(10, 5.0, 1.0), point(20, 40.0, 2.0), point(30, 47.0, 2.0), point(40, 45.0, 3.0)])
    assert curve.best.step == 30
    assert curve.plateau_step == 30  # 47 - 2 * 2 = 43 > 40 at step 20
    curve.points[1] = point(20, 42.0, 2.5)  # 47 - 2 * 2.5 = 42 <= 42: reached at step 20
    assert curve.plateau_step == 20
    assert Curve("s", "r", "bc", "bc", "d", 0, "bc").plateau_step is None


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """A suite with one YOEO and one BC run writing snapshots, evaluated with its snapshots."""
    root = tmp_path_factory.mktemp("snapshot_suite")
    raw = collect_hopper_dataset(num_steps=400, seed=0)
    data = dataclasses.replace(raw, dataset_id=DATASET_ID,
                               metadata={**raw.metadata, "loaded_from": {"format": "minari", "id": DATASET_ID}})
    write_pack(data, root / "pack")
    spec = f"pack:{root / 'pack'}"
    yoeo = {k: v for k, v in tiny_yoeo(8, snapshot_interval=3).to_dict().items() if k != "seed"}
    bc = {k: v for k, v in tiny_bc(10, snapshot_interval=4).to_dict().items() if k != "seed"}
    plan = SuitePlan([SuiteRunSpec("hopper-yoeo-s0", spec, "yoeo", 0, yoeo),
                      SuiteRunSpec("hopper-bc-s0", spec, "bc", 0, bc)], chunk_steps=50)
    out = root / "out"
    train_suite(plan, out, "cpu", load_dataset=lambda s: _load_dataset(s, False), spaces_for=dataset_spaces,
                progress=False)
    result = evaluate_suite(out, snapshots=True, **EVAL)
    return out, result


def test_snapshots_are_evaluated_in_the_tasks_batch(suite):
    out, result = suite
    assert [(p.run, p.kind, p.status) for p in result.policies] == [
        ("hopper-yoeo-s0", "actor", "evaluated"), ("hopper-yoeo-s0", "nonparametric", "evaluated"),
        ("hopper-bc-s0", "bc", "evaluated"),
        ("hopper-yoeo-s0@stage2-00000003", "actor", "evaluated"),
        ("hopper-yoeo-s0@stage2-00000003", "nonparametric", "evaluated"),
        ("hopper-yoeo-s0@stage2-00000006", "actor", "evaluated"),
        ("hopper-yoeo-s0@stage2-00000006", "nonparametric", "evaluated"),
        ("hopper-bc-s0@bc-00000004", "bc", "evaluated"), ("hopper-bc-s0@bc-00000008", "bc", "evaluated")]
    payload = read_eval(out / "hopper-yoeo-s0" / "snapshot-eval" / "stage2-00000006" / "nonparametric.json")
    assert payload["packed_policies"] == 9, "all policies of the task in one call"
    assert payload["suite_eval"]["snapshot"] == "stage2-00000006"
    assert not (out / "hopper-yoeo-s0" / "snapshot-eval" / "stage2-00000006" / "dataset.json").exists()
    again = evaluate_suite(out, snapshots=True, **EVAL)
    assert {p.status for p in again.policies} == {"skipped"}
    plain = evaluate_suite(out, **EVAL)
    assert len(plain.policies) == 3, "snapshots only when asked for"


def test_learning_curves_from_snapshots_and_final_checkpoints(suite, tmp_path, capsys):
    out, _ = suite
    curves = build_curves(out)
    by_key = {(c.run, c.kind): c for c in curves.curves}
    assert sorted(by_key) == [("hopper-bc-s0", "bc"), ("hopper-yoeo-s0", "actor"), ("hopper-yoeo-s0", "nonparametric")]
    actor = by_key[("hopper-yoeo-s0", "actor")]
    assert [(p.step, p.final) for p in actor.points] == [(3, False), (6, False), (8, True)]
    assert actor.stage == "stage2" and actor.dataset == DATASET_ID
    info = read_eval(out / "hopper-yoeo-s0" / "eval" / "dataset.json")
    assert actor.data_score == pytest.approx(info["score"])
    assert [p.step for p in by_key[("hopper-bc-s0", "bc")].points] == [4, 8, 10]
    expected = read_eval(out / "hopper-yoeo-s0" / "snapshot-eval" / "stage2-00000003" / "actor.json")
    assert actor.points[0].score == pytest.approx(expected["summary"]["scores"]["d4rl"]["mean"])

    json_path, png_path = tmp_path / "curves.json", tmp_path / "curves.png"
    assert main(["suite-curve", str(out), "--out-json", str(json_path), "--out-png", str(png_path)]) == 0
    printed = capsys.readouterr().out
    assert "hopper-yoeo-s0 actor" in printed and "best" in printed
    written = json.loads(json_path.read_text())
    assert len(written["curves"]) == 3 and written["curves"][0]["points"]
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
