"""``yoeo suite-evaluate`` / ``suite-report`` / ``suite-publish`` on a tiny suite: two YOEO and two BC runs on a
tiny Hopper-v5 dataset (a pack, named like a generated dataset), evaluated with the gymnasium backend for two short
episodes: result files, skip-if-done, the per-dataset table against the paper, the chart, the registry round trip
and clear errors."""

from __future__ import annotations

import dataclasses
import json
import statistics

import numpy as np
import pytest

from yoeo_policies import load_policy
from yoeo_policies.cli import _load_dataset, dataset_spaces, main
from yoeo_policies.data.pack import write_pack
from yoeo_policies.data.synthetic import collect_hopper_dataset
from yoeo_policies.policies import ActorPolicy, BCPolicy, DatasetError, NonParametricPolicy
from yoeo_policies.suite import SuitePlan, SuiteRunSpec, train_suite
from yoeo_policies.suite_eval import (EvalOptions, SuiteEvalError, dataset_score, evaluate_suite, is_current,
                                      read_eval)
from yoeo_policies.suite_report import PAPER_TABLE1, build_report, d4rl_name, published_name

from test_train_resume import tiny_bc, tiny_yoeo

DATASET_ID = "yoeo-gen/hopper/medium-tiny-v0"
EVAL = dict(episodes=2, backend="gymnasium", max_episode_steps=40, num_envs=1, progress=False)
RUNS = ("hopper-yoeo-s0", "hopper-yoeo-s1", "hopper-bc-s0", "hopper-bc-s1")


def _overrides(config) -> dict:
    return {k: v for k, v in config.to_dict().items() if k != "seed"}


@pytest.fixture(scope="module")
def data():
    """400 Hopper-v5 transitions, named as the tiny variant of a generated dataset (as a pack of it would be)."""
    raw = collect_hopper_dataset(num_steps=400, seed=0)
    return dataclasses.replace(raw, dataset_id=DATASET_ID,
                               metadata={**raw.metadata, "loaded_from": {"format": "minari", "id": DATASET_ID}})


@pytest.fixture(scope="module")
def suite(data, tmp_path_factory):
    """A trained and evaluated suite: OUT with four finished runs and one recorded as unfinished."""
    root = tmp_path_factory.mktemp("suite_eval")
    write_pack(data, root / "pack")
    spec = f"pack:{root / 'pack'}"
    yoeo, bc = _overrides(tiny_yoeo(8)), _overrides(tiny_bc(8))
    plan = SuitePlan([SuiteRunSpec(RUNS[0], spec, "yoeo", 0, yoeo), SuiteRunSpec(RUNS[1], spec, "yoeo", 1, yoeo),
                      SuiteRunSpec(RUNS[2], spec, "bc", 0, bc), SuiteRunSpec(RUNS[3], spec, "bc", 1, bc)],
                     chunk_steps=50)
    out = root / "out"
    train_suite(plan, out, "cpu", load_dataset=lambda s: _load_dataset(s, False), spaces_for=dataset_spaces,
                progress=False)
    status = json.loads((out / "suite.json").read_text())  # a run a time limit stopped, with no checkpoint yet
    status["runs"].append({**status["runs"][0], "name": "hopper-yoeo-s2", "seed": 2, "status": "time_limit",
                           "out_dir": str(out / "hopper-yoeo-s2")})
    (out / "suite.json").write_text(json.dumps(status))
    result = evaluate_suite(out, **EVAL)
    return out, result


def test_every_policy_is_evaluated_once_in_one_batch_then_skipped(suite, data):
    out, result = suite
    assert [(p.run, p.kind, p.status) for p in result.policies] == [
        (RUNS[0], "actor", "evaluated"), (RUNS[0], "nonparametric", "evaluated"),
        (RUNS[1], "actor", "evaluated"), (RUNS[1], "nonparametric", "evaluated"),
        (RUNS[2], "bc", "evaluated"), (RUNS[3], "bc", "evaluated")]
    assert any("hopper-yoeo-s2" in note and "no checkpoint" in note for note in result.notes)
    for run, kinds in ((RUNS[0], ("actor", "nonparametric")), (RUNS[2], ("bc",))):
        assert sorted(p.name for p in (out / run / "eval").glob("*.json")) == sorted(
            [f"{k}.json" for k in kinds] + ["dataset.json"])
        for kind in kinds:
            payload = read_eval(out / run / "eval" / f"{kind}.json")
            block = payload["suite_eval"]
            assert (block["run"], block["kind"], block["dataset"]["id"]) == (run, kind, DATASET_ID)
            assert block["options"] == {"episodes": 2, "seed": 0, "backend": "gymnasium", "max_episode_steps": 40}
            assert payload["summary"]["episodes"] == 2 and payload["packed_policies"] == 6, "one call per task"
            config = json.loads((out / run / "checkpoint" / "config.json").read_text())
            assert is_current(payload, EvalOptions(2, 0, "gymnasium", 40), config["files"])
            assert not is_current(payload, EvalOptions(3, 0, "gymnasium", 40), config["files"])
    info = read_eval(out / RUNS[0] / "eval" / "dataset.json")
    assert (info["id"], info["sha256"]) == (DATASET_ID, data.sha256())
    assert info["score"] == pytest.approx(dataset_score(DATASET_ID, data.sha256(), "Hopper-v5", data)["score"])

    before = {p: p.read_bytes() for p in out.glob("*/eval/*.json")}
    again = evaluate_suite(out, **EVAL)
    assert {p.status for p in again.policies} == {"skipped"} and len(again.policies) == 6
    assert {p: p.read_bytes() for p in out.glob("*/eval/*.json")} == before

    assert main(["suite-evaluate", str(out), "--runs", RUNS[2], "--force", "--episodes", "2", "--backend",
                 "gymnasium", "--max-episode-steps", "40", "--num-envs", "1", "--no-progress"]) == 0
    redone = read_eval(out / RUNS[2] / "eval" / "bc.json")
    assert redone["summary"] == json.loads(before[out / RUNS[2] / "eval" / "bc.json"])["summary"]


def test_a_slim_copy_of_an_evaluated_checkpoint_keeps_its_evaluations(suite, tmp_path):
    """Shipping slim checkpoints: evaluations made on the full checkpoint hold for the slim copy (the same networks
    bit for bit), and for no other checkpoint."""
    from yoeo_policies.checkpoint import slim_checkpoint
    from yoeo_policies.suite_eval import _evaluated_files

    out, _ = suite
    payload = read_eval(out / RUNS[0] / "eval" / "actor.json")
    slim = slim_checkpoint(out / RUNS[0] / "checkpoint", tmp_path / "slim")
    slim_config = json.loads((slim / "config.json").read_text())
    options = EvalOptions(2, 0, "gymnasium", 40)
    assert slim_config["files"] != payload["suite_eval"]["checkpoint_files"]
    assert not is_current(payload, options, slim_config["files"])
    assert is_current(payload, options, _evaluated_files(slim_config))
    other = json.loads((out / RUNS[1] / "checkpoint" / "config.json").read_text())
    assert not is_current(payload, options, _evaluated_files(other))
    # a float16 copy rounds the weights: the full checkpoint's scores do not hold for it
    half = slim_checkpoint(out / RUNS[0] / "checkpoint", tmp_path / "half", storage_dtype="float16")
    assert not is_current(payload, options, _evaluated_files(json.loads((half / "config.json").read_text())))


def test_report_aggregates_seeds_next_to_the_paper(suite, tmp_path, capsys):
    out, _ = suite
    report = build_report(out)
    assert [row.dataset for row in report.rows] == [DATASET_ID]
    row = report.rows[0]
    assert row.d4rl == "hopper-medium" and row.paper == PAPER_TABLE1["hopper-medium"]
    for stat, runs, kind in ((row.actor, RUNS[:2], "actor"), (row.nonparametric, RUNS[:2], "nonparametric"),
                             (row.bc, RUNS[2:], "bc")):
        scores = [read_eval(out / run / "eval" / f"{kind}.json")["summary"]["scores"]["d4rl"]["mean"]
                  for run in runs]
        assert stat.n == 2 and stat.runs == runs
        assert stat.mean == pytest.approx(statistics.fmean(scores))
        assert stat.std == pytest.approx(statistics.stdev(scores))
    assert row.data_score == pytest.approx(read_eval(out / RUNS[0] / "eval" / "dataset.json")["score"])

    md, png = tmp_path / "report.md", tmp_path / "report.png"
    assert main(["suite-report", str(out), "--out-md", str(md), "--out-png", str(png)]) == 0
    printed = capsys.readouterr().out
    assert printed == md.read_text()
    line = next(line for line in printed.splitlines() if DATASET_ID in line)
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1:4] == ["hopper-medium", "8+8 / 8", f"{row.data_score:.1f}"]
    assert cells[4] == f"{row.bc.mean:.1f} ± {row.bc.std:.1f} (n=2)"
    assert cells[7:] == ["29.0", "71.9", "62.5"]
    assert "not D4RL's data" in printed and "hopper-yoeo-s2" in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _set_stage2_steps(path, key, steps):
    recorded = json.loads(path.read_text())
    recorded[key]["action_value"]["steps"] = steps
    path.write_text(json.dumps(recorded))


def test_report_gives_the_steps_each_run_trained(suite, tmp_path):
    """A run finished early (``yoeo train --resume`` with fewer steps, ``--finish-by``) records the steps that ran
    in its checkpoint's config and its train_config.json; the report shows those, not the plan's, and the
    checkpoint's where the two disagree."""
    import shutil

    out, _ = suite
    copy = tmp_path / "suite"
    shutil.copytree(out, copy)
    for run in RUNS[:2]:
        _set_stage2_steps(copy / run / "train_config.json", "yoeo", 5)
    assert build_report(copy).rows[0].steps == {"yoeo": [[8, 8]], "bc": [8]}, "the checkpoint's config counts"
    for run in RUNS[:2]:
        _set_stage2_steps(copy / run / "checkpoint" / "config.json", "yoeo_config", 6)
    assert build_report(copy).rows[0].steps == {"yoeo": [[8, 6]], "bc": [8]}
    assert build_report(out).rows[0].steps == {"yoeo": [[8, 8]], "bc": [8]}


def test_report_aggregates_several_suites(suite, tmp_path, capsys):
    import shutil

    out, _ = suite
    other = tmp_path / "other-suite"
    shutil.copytree(out, other)
    one, both = build_report(out).rows[0], build_report([out, other]).rows[0]
    assert both.actor.n == 2 * one.actor.n and both.bc.n == 2 * one.bc.n
    assert both.actor.mean == pytest.approx(one.actor.mean)
    assert main(["suite-report", str(out), str(other)]) == 0
    assert "(n=4)" in capsys.readouterr().out


def test_names_map_to_d4rl_and_registry_ids():
    assert d4rl_name("yoeo-gen/door/human-v0") == "door-human"
    assert d4rl_name("yoeo-gen/kitchen/complete-v0") == "kitchen-complete"
    assert d4rl_name("yoeo-gen/hopper/medium-replay-v0") == "hopper-medium-replay"
    assert d4rl_name("yoeo-gen/door/expert-v0") == "door-expert" and "door-expert" not in PAPER_TABLE1
    assert d4rl_name("synthetic/hopper-noisy-scripted-seed0-steps400") is None
    assert published_name("yoeo-gen/hopper/medium-v0") == "hopper-medium-gen"


def test_publish_round_trip(suite, data, tmp_path, monkeypatch):
    out, _ = suite
    registry = tmp_path / "registry"
    assert main(["suite-publish", str(out), "--registry", str(registry), "--slim"]) == 0
    obs = np.stack([ep.observations[0] for ep in data.episodes] + [data.episodes[0].observations[5]])

    yoeo_id, bc_id = "yoeo/hopper-medium-tiny-gen", "yoeo/hopper-medium-tiny-gen-bc"
    nonparametric = load_policy(yoeo_id, registry_dir=registry, dataset=data)
    assert isinstance(nonparametric, NonParametricPolicy), "the non-parametric policy is YOEO's default"
    source = out / RUNS[0] / "checkpoint"
    np.testing.assert_array_equal(nonparametric.act(obs), NonParametricPolicy.from_pretrained(source, data).act(obs))
    np.testing.assert_array_equal(load_policy(yoeo_id, kind="actor", registry_dir=registry).act(obs),
                                  ActorPolicy.from_pretrained(source).act(obs))
    np.testing.assert_array_equal(load_policy(bc_id, registry_dir=registry).act(obs),
                                  BCPolicy.from_pretrained(out / RUNS[2] / "checkpoint").act(obs))

    revision = registry / "yoeo" / "hopper-medium-tiny-gen" / "r1"
    results = json.loads((revision / "eval_results.json").read_text())
    assert results["policy"] == f"{RUNS[0]}/nonparametric"
    assert [s["run"] for s in results["suite"]["seeds"]] == list(RUNS[:2])
    card = (revision / "README.md").read_text()
    # published files name the suite, not this machine's directories
    full = json.loads((revision / "config.json").read_text())["full_checkpoint"]
    assert full["path"] == f"out/{RUNS[0]}/checkpoint" and f"`out/{RUNS[0]}/checkpoint`" in card
    assert results["suite_eval"]["dataset_spec"] == "pack:pack"
    assert str(out.parent) not in card and str(out.parent) not in (revision / "eval_results.json").read_text()
    assert "yoeo datasets generate yoeo-gen/hopper/medium-v0 --tiny" in card
    assert "verify_dataset=False" in card  # how to load a generation made on another machine
    assert "Default policy: the non-parametric policy" in card and f"`{RUNS[1]}`" in card

    assert main(["suite-publish", str(out), "--registry", str(registry), "--slim"]) == 0
    assert sorted(p.name for p in revision.parent.glob("r*")) == ["r1"], "unchanged: no new revision"

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "no-minari"))
    with pytest.raises(DatasetError, match="yoeo datasets generate yoeo-gen/hopper/medium-v0 --tiny"):
        load_policy(yoeo_id, registry_dir=registry)


def test_published_dataset_specs_name_no_directories():
    from yoeo_policies.suite_publish import portable_dataset_spec

    assert portable_dataset_spec("pack:/tmp/packs/hopper-expert") == "pack:hopper-expert"
    assert portable_dataset_spec("pack:packs/hopper-expert/") == "pack:hopper-expert"
    assert portable_dataset_spec("/data/d4rl/hopper-medium-v2.hdf5") == "hopper-medium-v2.hdf5"
    assert portable_dataset_spec("~/d4rl/hopper-medium-v2.hdf5") == "hopper-medium-v2.hdf5"
    assert portable_dataset_spec("yoeo-gen/hopper/medium-v0") == "yoeo-gen/hopper/medium-v0"
    assert portable_dataset_spec(None) is None


def test_bad_input_is_refused_clearly(suite, tmp_path, capsys):
    out, _ = suite
    with pytest.raises(SuiteEvalError, match=r"unknown suite run\(s\) 'nope'.*hopper-yoeo-s0"):
        evaluate_suite(out, runs=["nope"], **EVAL)
    with pytest.raises(SuiteEvalError, match="hopper-yoeo-s2.*no checkpoint"):
        evaluate_suite(out, runs=["hopper-yoeo-s2"], **EVAL)
    empty = tmp_path / "empty"
    empty.mkdir()
    for command in (["suite-evaluate", str(empty)], ["suite-report", str(empty)],
                    ["suite-publish", str(empty), "--registry", str(tmp_path / "r")]):
        assert main(command) == 2
        assert "suite.json is missing" in capsys.readouterr().err
    assert main(["suite-evaluate", str(out), "--runs", "nope"]) == 2
    assert "unknown suite run" in capsys.readouterr().err


def test_float16_copies_are_evaluated_and_published_as_they_ship(suite, data, tmp_path, capsys):
    from yoeo_policies.checkpoint import read_config
    from yoeo_policies.registry import Registry
    from yoeo_policies.suite_eval import read_suite
    from yoeo_policies.suite_publish import publish_suite

    out, _ = suite
    with pytest.raises(SuiteEvalError, match="pass slim=True"):
        publish_suite(out, tmp_path / "r", storage_dtype="float16")
    with pytest.raises(SuiteEvalError, match="no run has evaluation results of its float16 copy.*--storage-dtype"):
        publish_suite(out, tmp_path / "r", slim=True, storage_dtype="float16")
    result = evaluate_suite(out, storage_dtype="float16", **EVAL)
    assert [p.status for p in result.policies] == ["evaluated"] * 6
    for run in RUNS:
        copy = read_config(out / run / "checkpoint-float16")
        assert copy["storage_dtype"] == "float16"
        assert copy["full_checkpoint"]["files"] == read_config(out / run / "checkpoint")["files"]
    half = read_eval(out / RUNS[0] / "eval-float16" / "actor.json")
    single = read_eval(out / RUNS[0] / "eval" / "actor.json")
    assert half["suite_eval"]["checkpoint_files"] == read_config(out / RUNS[0] / "checkpoint-float16")["files"]
    assert half["suite_eval"]["checkpoint_files"] != single["suite_eval"]["checkpoint_files"]
    assert {p.status for p in evaluate_suite(out, storage_dtype="float16", **EVAL).policies} == {"skipped"}

    # the report of the float16 copies reads their evaluations, and only theirs
    import shutil

    halves = tmp_path / "halves"
    shutil.copytree(out, halves)
    for run in RUNS:
        shutil.rmtree(halves / run / "eval")
    assert build_report(halves).rows == []
    report = build_report(halves, storage_dtype="float16")
    assert report.storage_dtype == "float16" and "float16 slim copies" in report.notes[0]
    expected = [read_eval(out / run / "eval-float16" / "actor.json")["summary"]["scores"]["d4rl"]["mean"]
                for run in RUNS[:2]]
    assert report.rows[0].actor.mean == pytest.approx(statistics.fmean(expected))
    md = tmp_path / "half.md"
    assert main(["suite-report", str(halves), "--storage-dtype", "float16", "--out-md", str(md)]) == 0
    assert "float16 slim copies (eval-float16/)" in md.read_text()
    capsys.readouterr()

    # a copy that no longer matches its run's checkpoint is cut again
    run = next(r for r in read_suite(out, "float16") if r.name == RUNS[2])
    config_path = run.checkpoint_dir / "config.json"
    stale = json.loads(config_path.read_text())
    stale["full_checkpoint"]["files"] = {}
    config_path.write_text(json.dumps(stale))
    run.cut_copy()
    trained = read_config(out / RUNS[2] / "checkpoint")["files"]
    assert read_config(run.checkpoint_dir)["full_checkpoint"]["files"] == trained

    registry = tmp_path / "registry"
    assert main(["suite-publish", str(out), "--registry", str(registry), "--slim", "--storage-dtype", "float16"]) == 0
    capsys.readouterr()
    entry = Registry(registry).resolve("yoeo/hopper-medium-tiny-gen")
    assert entry.contents["storage_dtype"] == "float16"
    assert read_config(entry.path)["full_checkpoint"]["path"] == f"out/{RUNS[0]}/checkpoint", "as the copy was cut"
    assert str(out.parent) not in entry.model_card.read_text()
    published = entry.read_eval_results()
    assert published["suite"]["storage_dtype"] == "float16"
    assert published["summary"] == read_eval(out / RUNS[0] / "eval-float16" / "nonparametric.json")["summary"]
    obs = np.stack([ep.observations[0] for ep in data.episodes])
    np.testing.assert_array_equal(load_policy("yoeo/hopper-medium-tiny-gen", kind="actor", registry_dir=registry)
                                  .act(obs), ActorPolicy.from_pretrained(out / RUNS[0] / "checkpoint-float16").act(obs))
    with pytest.raises(SuiteEvalError, match="storage dtype must be one of float32, float16"):
        read_suite(out, "bfloat16")


YOEO_ID, BC_ID = "yoeo/hopper-medium-tiny-gen", "yoeo/hopper-medium-tiny-gen-bc"


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()} if root.exists() \
        else {}


def _mean_score(out, run, kind):
    return read_eval(out / run / "eval" / f"{kind}.json")["summary"]["scores"]["d4rl"]["mean"]


def _yoeo_scores(out):
    """Seed 0's and seed 1's actor, then non-parametric scores."""
    return tuple(_mean_score(out, run, kind) for kind in ("actor", "nonparametric") for run in RUNS[:2])


def _published_revision(capsys, registry, revision):
    """Check that ``yoeo suite-publish`` printed both ids as published at ``revision`` with seeds 0 and 1; the YOEO
    revision's directory and its ``eval_results.json``."""
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    assert [(row[0], row[1], row[4]) for row in rows] == [(f"{BC_ID}@{revision}", "published", "(0,1)"),
                                                          (f"{YOEO_ID}@{revision}", "published", "(0,1)")]
    root = registry / "yoeo" / "hopper-medium-tiny-gen" / revision
    return root, json.loads((root / "eval_results.json").read_text())


def test_publish_merges_the_seeds_of_earlier_revisions(suite, data, tmp_path, capsys):
    """Seed 1 published earlier from another suite, trained on another generation of the data and evaluated with
    other episode seeds; seed 0 published now with it: both in eval_results and the card, mean and std over both,
    and publishing again adds nothing."""
    import math
    import shutil

    from yoeo_policies.registry_report import build_registry_report
    from yoeo_policies.suite_publish import publish_suite

    out, _ = suite
    earlier, other_sha = tmp_path / "earlier", "ab" * 32
    shutil.copytree(out, earlier)
    for run in (RUNS[1], RUNS[3]):
        for path in (earlier / run / "eval").glob("*.json"):
            payload = json.loads(path.read_text())
            if "suite_eval" in payload:
                payload["suite_eval"]["dataset"]["sha256"] = other_sha
                payload["suite_eval"]["options"]["seed"] = 100
                path.write_text(json.dumps(payload))
    registry = tmp_path / "registry"
    assert [p.policy_id for p in publish_suite(earlier, registry, runs=[RUNS[1], RUNS[3]])] == [f"{BC_ID}@r1",
                                                                                              f"{YOEO_ID}@r1"]
    assert main(["suite-publish", str(out), "--registry", str(registry), "--runs", RUNS[0], RUNS[2],
                 "--merge-seeds-from", f"{YOEO_ID}@r1", f"{BC_ID}@r1"]) == 0
    revision, results = _published_revision(capsys, registry, "r2")
    assert results["policy"] == f"{RUNS[0]}/nonparametric", "this suite's lowest seed is published"
    a0, a1, n0, n1 = _yoeo_scores(out)
    assert results["suite"]["seeds"] == [
        {"run": RUNS[0], "seed": 0, "actor": a0, "nonparametric": n0, "dataset_sha256": data.sha256()},
        {"run": RUNS[1], "seed": 1, "actor": a1, "nonparametric": n1, "from": f"{YOEO_ID}@r1",
         "options": {"episodes": 2, "seed": 100, "backend": "gymnasium", "max_episode_steps": 40},
         "storage_dtype": "float32", "dataset_sha256": other_sha}]
    summary = results["suite"]["summary"]
    for kind, (x, y) in (("actor", (a0, a1)), ("nonparametric", (n0, n1))):
        assert summary[kind]["n"] == 2
        assert summary[kind]["mean"] == pytest.approx((x + y) / 2)
        assert summary[kind]["std"] == pytest.approx(abs(x - y) / math.sqrt(2))  # sample std of two values

    card = (revision / "README.md").read_text()
    assert "| run | seed | from | YOEO π_φ (actor) | YOEO π~ (non-parametric) |" in card
    assert f"| `{RUNS[0]}` | 0 | this suite | {a0:.1f} | {n0:.1f} |" in card
    assert f"| `{RUNS[1]}` | 1 | `{YOEO_ID}@r1` | {a1:.1f} | {n1:.1f} |" in card
    mean, std = (n0 + n1) / 2, abs(n0 - n1) / math.sqrt(2)
    assert f"**{mean:.1f} ± {std:.1f}** (n=2) |" in card
    assert "not all trained on the same data" in card
    assert f"seed 0 (this suite) on sha256 `{data.sha256()}`" in card
    assert f"seed 1 (`{YOEO_ID}@r1`) on sha256 `{other_sha}`" in card
    assert "not all evaluated alike" in card and "episode i reset with seed 100 + i" in card
    assert "Evaluation: 2 episodes per seed" not in card, "no line that holds for one of the seeds only"

    bc = json.loads((registry / "yoeo" / "hopper-medium-tiny-gen-bc" / "r2" / "eval_results.json").read_text())
    b0, b1 = _mean_score(out, RUNS[2], "bc"), _mean_score(out, RUNS[3], "bc")
    assert [(s["run"], s["bc"], s.get("from")) for s in bc["suite"]["seeds"]] == [
        (RUNS[2], b0, None), (RUNS[3], b1, f"{BC_ID}@r1")]
    assert bc["suite"]["summary"]["bc"] == pytest.approx({"mean": (b0 + b1) / 2, "std": abs(b0 - b1) / math.sqrt(2),
                                                          "n": 2})
    row = build_registry_report(registry).rows[0]
    assert row.nonparametric.n == 2 and row.nonparametric.mean == pytest.approx(mean)

    before = _files(registry)
    again = publish_suite(out, registry, runs=[RUNS[0], RUNS[2]], merge_seeds_from=[f"{YOEO_ID}@r1", f"{BC_ID}@r1"])
    assert [(p.policy_id, p.status, p.seeds) for p in again] == [(f"{BC_ID}@r2", "unchanged", (0, 1)),
                                                                 (f"{YOEO_ID}@r2", "unchanged", (0, 1))]
    assert _files(registry) == before


def _revision(registry, policy_id, run_dir, kind, seeds=None, **suite_eval):
    """Publish a run's checkpoint as a revision of ``policy_id`` with its evaluation of ``kind``, ``suite_eval``
    changed as given and, with ``seeds``, a suite block listing those seed records."""
    from yoeo_policies.registry import Registry

    payload = read_eval(run_dir / "eval" / f"{kind}.json")
    payload["suite_eval"].update(suite_eval)
    if seeds is not None:
        payload["suite"] = {"seeds": seeds, "options": payload["suite_eval"]["options"], "default_kind": kind}
    return str(Registry(registry).publish(run_dir / "checkpoint", policy_id, payload, policy_kind=kind).id)


def test_publish_refuses_seeds_it_cannot_merge_and_publishes_nothing(suite, tmp_path, capsys):
    import shutil

    from yoeo_policies.suite_publish import publish_suite

    out, _ = suite
    registry = tmp_path / "registry"
    yoeo_seed = [{"run": "old-hopper-yoeo-s1", "seed": 1, "actor": 1.0, "nonparametric": 2.0}]
    good = _revision(registry, YOEO_ID, out / RUNS[1], "nonparametric", yoeo_seed)
    good_bc = _revision(registry, BC_ID, out / RUNS[3], "bc", [{"run": "old-hopper-bc-s1", "seed": 1, "bc": 3.0}])
    no_block = _revision(registry, YOEO_ID, out / RUNS[1], "nonparametric")
    other_data = _revision(registry, YOEO_ID, out / RUNS[1], "nonparametric", yoeo_seed,
                           dataset={"id": "yoeo-gen/hopper/expert-v0", "sha256": "0" * 64})
    other_algorithm = _revision(registry, YOEO_ID, out / RUNS[1], "nonparametric", yoeo_seed, algorithm="bc")
    assert (good, no_block, other_data, other_algorithm) == tuple(f"{YOEO_ID}@r{i}" for i in range(1, 5))
    walker = tmp_path / "walker"  # this suite's YOEO evaluations on another environment
    shutil.copytree(out, walker)
    for path in (walker / RUNS[0] / "eval").glob("*.json"):
        payload = json.loads(path.read_text())
        if "task" in payload:
            path.write_text(json.dumps({**payload, "task": "Walker2d-v5"}))
    before = _files(registry)
    seed0 = [RUNS[0], RUNS[2]]
    cases = [
        (out, seed0, ["yoeo/walker2d-medium-gen@r1"], r"yoeo/walker2d-medium-gen@r1: this suite does not publish "
                                                      r"yoeo/walker2d-medium-gen \(it publishes .*-gen-bc, .*-gen\)"),
        (out, seed0, [f"{YOEO_ID}@r9"], rf"{YOEO_ID}@r9: no such revision .*has revisions r1, r2, r3, r4"),
        (out, seed0, [no_block], rf"{no_block}: the revision has no per-seed scores"),
        (out, seed0, [other_data], rf"{other_data}: its dataset is 'yoeo-gen/hopper/expert-v0', this suite's is "
                                   rf"'{DATASET_ID}'"),
        (out, seed0, [other_algorithm], rf"{other_algorithm}: its algorithm is 'bc', this suite's is 'yoeo'"),
        (walker, seed0, [good], rf"{good}: its env id is 'Hopper-v5', this suite's is 'Walker2d-v5'"),
        (out, RUNS[:3], [good], rf"training seed 1 is in this suite \(run '{RUNS[1]}'\) and in {good} \(run "
                                r"'old-hopper-yoeo-s1'\)"),
        (out, seed0, [good, good], rf"{good} is given twice"),
    ]
    for suite_dir, runs, merge, message in cases:
        # the BC id's merge is fine and comes first: it is not published either
        with pytest.raises(SuiteEvalError, match=message):
            publish_suite(suite_dir, registry, runs=runs, merge_seeds_from=[good_bc, *merge])
        assert _files(registry) == before, message
    assert main(["suite-publish", str(out), "--registry", str(registry), "--runs", *seed0,
                 "--merge-seeds-from", f"{YOEO_ID}@r9"]) == 2
    assert "no such revision" in capsys.readouterr().err
    assert _files(registry) == before


def _suite_with(out, dest, names, **options):
    """A copy of the suite at ``dest`` holding only the runs ``names`` (the evaluations' options changed as
    given)."""
    import shutil

    shutil.copytree(out, dest)
    status = json.loads((dest / "suite.json").read_text())
    status["runs"] = [r for r in status["runs"] if r["name"] in names]
    (dest / "suite.json").write_text(json.dumps(status))
    for path in dest.glob("*/eval/*.json"):
        payload = json.loads(path.read_text())
        if options and "suite_eval" in payload:
            payload["suite_eval"]["options"].update(options)
            path.write_text(json.dumps(payload))
    return dest


def test_publish_takes_the_seeds_of_several_suites_as_one_revision(suite, data, tmp_path, capsys):
    """Seed 0 trained in one suite and seed 1 in another (another generation of the data): one revision per id
    with both seeds, each record naming its suite and data, the lowest seed's checkpoint published; again, nothing
    new."""
    import math

    from yoeo_policies.suite_publish import publish_suite

    out, _ = suite
    first = _suite_with(out, tmp_path / "suite_a", {RUNS[0], RUNS[2]})
    second = _suite_with(out, tmp_path / "suite_b", {RUNS[1], RUNS[3]})
    other_sha = "cd" * 32
    for path in second.glob("*/eval/*.json"):
        payload = json.loads(path.read_text())
        if "suite_eval" in payload:
            payload["suite_eval"]["dataset"]["sha256"] = other_sha
            path.write_text(json.dumps(payload))
    registry = tmp_path / "registry"
    assert main(["suite-publish", str(second), str(first), "--registry", str(registry)]) == 0
    revision, results = _published_revision(capsys, registry, "r1")
    assert results["policy"] == f"{RUNS[0]}/nonparametric", "the lowest seed of both suites is published"
    a0, a1, n0, n1 = _yoeo_scores(out)
    assert results["suite"]["seeds"] == [
        {"run": RUNS[0], "seed": 0, "actor": a0, "nonparametric": n0, "suite": "suite_a",
         "dataset_sha256": data.sha256()},
        {"run": RUNS[1], "seed": 1, "actor": a1, "nonparametric": n1, "suite": "suite_b", "dataset_sha256": other_sha}]
    assert results["suite"]["summary"]["actor"] == pytest.approx(
        {"mean": (a0 + a1) / 2, "std": abs(a0 - a1) / math.sqrt(2), "n": 2})
    card = (revision / "README.md").read_text()
    assert "the lowest seed of these suites" in card
    assert f"| `suite_a/{RUNS[0]}` | 0 | {a0:.1f} | {n0:.1f} |" in card
    assert f"| `suite_b/{RUNS[1]}` | 1 | {a1:.1f} | {n1:.1f} |" in card
    assert "trained in 2 suites" in card and "Evaluation: 2 episodes per seed" in card
    assert f"seed 0 (suite `suite_a`) on sha256 `{data.sha256()}`" in card
    assert f"seed 1 (suite `suite_b`) on sha256 `{other_sha}`" in card
    bc = json.loads((registry / "yoeo" / "hopper-medium-tiny-gen-bc" / "r1" / "eval_results.json").read_text())
    assert [(s["run"], s["suite"]) for s in bc["suite"]["seeds"]] == [(RUNS[2], "suite_a"), (RUNS[3], "suite_b")]

    before = _files(registry)
    again = publish_suite([first, second], registry)
    assert [(p.policy_id, p.status) for p in again] == [(f"{BC_ID}@r1", "unchanged"), (f"{YOEO_ID}@r1", "unchanged")]
    assert _files(registry) == before


def test_publish_refuses_suites_whose_seeds_do_not_add_up(suite, tmp_path, capsys):
    """Two suites named alike, a training seed in two suites, seeds evaluated with other options: refused, naming
    the runs, and nothing is published."""
    from yoeo_policies.suite_publish import publish_suite

    out, _ = suite
    first = _suite_with(out, tmp_path / "suite_a", {RUNS[0], RUNS[2]})
    again = _suite_with(out, tmp_path / "suite_c", {RUNS[0], RUNS[1]})
    other_episodes = _suite_with(out, tmp_path / "suite_d", {RUNS[1], RUNS[3]}, episodes=3)
    (tmp_path / "elsewhere").mkdir()
    same_name = _suite_with(out, tmp_path / "elsewhere" / "suite_a", {RUNS[1], RUNS[3]})
    registry = tmp_path / "registry"
    cases = [
        ([first, same_name], r"two suite directories are named 'suite_a'"),
        ([first, again], rf"runs 'suite_a/{RUNS[0]}' and 'suite_c/{RUNS[0]}' both have training seed 0"),
        ([first, other_episodes], rf"run 'suite_a/{RUNS[2]}' was evaluated with .*'episodes': 2.* and run "
                                  rf"'suite_d/{RUNS[3]}' with .*'episodes': 3"),
    ]
    for dirs, message in cases:
        with pytest.raises(SuiteEvalError, match=message):
            publish_suite(dirs, registry)
        assert _files(registry) == {}, message
    assert main(["suite-publish", str(first), str(again), "--registry", str(registry)]) == 2
    assert "both have training seed 0" in capsys.readouterr().err
    assert _files(registry) == {}
