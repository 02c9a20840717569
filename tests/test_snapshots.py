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
from yoeo_policies.suite_eval import SuiteEvalError, evaluate_suite, read_eval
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


def test_curves_of_named_runs_only(suite, capsys):
    """``--runs`` keeps the named runs' curves (an ablation run left out of a dataset's seeds) and refuses a name
    that no suite has, listing the runs there are."""
    out, _ = suite
    kept = build_curves(out, runs=["hopper-yoeo-s0"])
    assert sorted((c.run, c.kind) for c in kept.curves) == [("hopper-yoeo-s0", "actor"),
                                                             ("hopper-yoeo-s0", "nonparametric")]
    assert main(["suite-curve", str(out), "--runs", "hopper-bc-s0"]) == 0
    printed = capsys.readouterr().out
    assert "hopper-bc-s0 bc" in printed and "hopper-yoeo-s0" not in printed
    with pytest.raises(SuiteEvalError, match=r"unknown suite run\(s\) 'hopper-yoeo-s7'.*hopper-bc-s0, hopper-yoeo-s0"):
        build_curves(out, runs=["hopper-yoeo-s7"])


def _curve_dict(suite, run, kind, dataset, seed, points, algorithm="yoeo"):
    """A curve as ``suite-curve --out-json`` writes it; ``points``: ``(step, score)``, the last one final."""
    return {"suite": suite, "run": run, "algorithm": algorithm, "kind": kind, "dataset": dataset, "seed": seed,
            "stage": "stage2", "data_score": None, "best_step": None, "best_score": None, "plateau_step": None,
            "points": [{"step": step, "score": score, "stderr": 0.5, "mean_return": None, "episodes": 2,
                        "backend": "gymnasium", "final": i == len(points) - 1}
                       for i, (step, score) in enumerate(points)]}


def _curve_file(path, curves, **top):
    data = {"format": {"name": "yoeo-suite-curve", "version": 1}, "storage_dtype": "float32", "curves": curves,
            "notes": ["old/walker-yoeo-s9: not finished, left out"], **top}
    path.write_text(json.dumps(data))
    return path


def test_curves_of_earlier_files_are_included_once_and_summarised_over_seeds(suite, tmp_path, capsys):
    import math

    out, _ = suite
    own = {(c.run, c.kind): c for c in build_curves(out).curves}
    walker = "yoeo-gen/walker2d/medium-v0"
    first = _curve_file(tmp_path / "first.json", [
        _curve_dict("old", "walker-yoeo-s1", "nonparametric", walker, 1, [(3, 10.0), (6, 20.0), (7, 30.0)]),
        _curve_dict("old", "walker-yoeo-s2", "nonparametric", walker, 2, [(3, 14.0), (6, 26.0), (8, 40.0),
                                                                         (9, 36.0)]),
        _curve_dict("old", "hopper-yoeo-s1", "actor", DATASET_ID, 1, [(3, 1.0), (6, 2.0), (8, 3.0)]),
        _curve_dict("out", "hopper-yoeo-s0", "actor", DATASET_ID, 0, [(3, 99.0), (8, 99.0)])])  # the suite's
    second = _curve_file(tmp_path / "second.json", [
        _curve_dict("old", "walker-yoeo-s1", "nonparametric", walker, 1, [(3, -50.0), (7, -50.0)])])  # first's
    curves = build_curves(out, include_json=[first, second])
    keys = [(c.suite, c.run, c.kind) for c in curves.curves]
    assert len(keys) == len(set(keys)) == len(own) + 3
    actor = next(c for c in curves.curves if (c.suite, c.run, c.kind) == ("out", "hopper-yoeo-s0", "actor"))
    assert actor.points == own[("hopper-yoeo-s0", "actor")].points, "the suite's own curve wins"
    assert [p.score for p in next(c for c in curves.curves if c.run == "walker-yoeo-s1").points] == [10.0, 20.0, 30.0]
    assert "first.json: 3 curve(s) included, 1 already here left out" in curves.notes
    assert "second.json: 0 curve(s) included, 1 already here left out" in curves.notes
    assert "first.json: old/walker-yoeo-s9: not finished, left out" in curves.notes

    summaries = {(s.dataset, s.kind): s for s in curves.seed_summaries}
    assert sorted(summaries) == [(DATASET_ID, "actor"), (walker, "nonparametric")], "only where 2+ seeds"
    np_walker = summaries[(walker, "nonparametric")]
    assert [c.seed for c in np_walker.curves] == [1, 2]
    assert [step for step, _ in np_walker.steps] == [3, 6], "the steps both seeds have (not 7, 8 or 9)"
    (_, at3), (_, at6) = np_walker.steps
    assert (at3.mean, at3.std, at3.n) == (12.0, pytest.approx(math.sqrt(8.0)), 2)  # 10 and 14
    assert (at6.mean, at6.std) == (23.0, pytest.approx(math.sqrt(18.0)))  # 20 and 26
    assert [(p.step, p.score) for p in np_walker.finals] == [(7, 30.0), (9, 36.0)]
    assert (np_walker.final.mean, np_walker.final.std) == (33.0, pytest.approx(math.sqrt(18.0)))
    hopper = summaries[(DATASET_ID, "actor")]
    assert [step for step, _ in hopper.steps] == [3, 6, 8]
    scores = [p.score for p in own[("hopper-yoeo-s0", "actor")].points]
    for (step, stat), theirs, ours in zip(hopper.steps, (1.0, 2.0, 3.0), scores):
        assert stat.mean == pytest.approx((ours + theirs) / 2)
        assert stat.std == pytest.approx(abs(ours - theirs) / math.sqrt(2))

    json_path, png_path = tmp_path / "curves.json", tmp_path / "curves.png"
    assert main(["suite-curve", str(out), "--include-json", str(first), str(second), "--out-json", str(json_path),
                 "--out-png", str(png_path)]) == 0
    printed = capsys.readouterr().out
    assert (f"seeds 1,2 nonparametric ({walker}): 3: 12.0 ± 2.8 (n=2), 6: 23.0 ± 4.2 (n=2) | final 33.0 ± 4.2 (n=2) "
            "(seed 1 30.0 at 7, seed 2 36.0 at 9)") in printed
    written = json.loads(json_path.read_text())
    assert written["format"] == {"name": "yoeo-suite-curve", "version": 1}
    assert len(written["curves"]) == len(own) + 3
    entry = next(s for s in written["seed_summary"] if s["dataset"] == walker)
    assert entry["seeds"] == [1, 2] and entry["runs"] == ["old/walker-yoeo-s1", "old/walker-yoeo-s2"]
    assert entry["steps"] == [{"step": 3, "mean": 12.0, "std": pytest.approx(math.sqrt(8.0)), "n": 2},
                              {"step": 6, "mean": 23.0, "std": pytest.approx(math.sqrt(18.0)), "n": 2}]
    assert entry["final"]["points"] == [{"seed": 1, "run": "old/walker-yoeo-s1", "step": 7, "score": 30.0},
                                        {"seed": 2, "run": "old/walker-yoeo-s2", "step": 9, "score": 36.0}]
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a written file is included again as it was: every curve is the suite's or already there
    again = build_curves(out, include_json=[json_path])
    assert [(c.suite, c.run, c.kind) for c in again.curves] == [(c.suite, c.run, c.kind) for c in curves.curves]


def test_curve_files_that_are_not_curve_files_are_refused(suite, tmp_path, capsys):
    from yoeo_policies.suite_eval import SuiteEvalError

    out, _ = suite
    report = _curve_file(tmp_path / "report.json", [], format={"name": "yoeo-suite-report", "version": 1})
    newer = _curve_file(tmp_path / "newer.json", [], format={"name": "yoeo-suite-curve", "version": 2})
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    pointless = _curve_file(tmp_path / "pointless.json", [{"suite": "s", "run": "r", "kind": "actor"}])
    for path, message in ((report, r"report.json is not a yoeo-suite-curve file \(format: .*yoeo-suite-report"),
                          (newer, "newer.json is yoeo-suite-curve version 2; this yoeo_policies reads version 1"),
                          (broken, "broken.json is not valid JSON"),
                          (pointless, r"pointless.json: curves\[0\] is not a curve \(KeyError: 'points'\)"),
                          (tmp_path / "missing.json", "cannot read curve file .*missing.json")):
        with pytest.raises(SuiteEvalError, match=message):
            build_curves(out, include_json=[path])
    assert main(["suite-curve", str(out), "--include-json", str(newer)]) == 2
    assert "version 2" in capsys.readouterr().err
