"""``yoeo registry evaluate``: the shipped registry's policies scored again, beside what they record."""

from __future__ import annotations

import json

import pytest

from yoeo_policies.registry import shipped_registry_dir
from yoeo_policies.registry_eval import rescore_registry

BC_ID = "yoeo/hopper-medium-gen-bc"


def test_rescoring_a_shipped_policy_on_its_recorded_backend_gives_its_recorded_episodes(tmp_path) -> None:
    report = rescore_registry(ids=[BC_ID], kinds=["bc"], episodes=2, backend="gymnasium", progress=False)
    (row,) = report.rows
    revision = row.policy_id.split("@")[1]
    recorded = json.loads((shipped_registry_dir() / BC_ID / revision / "eval_results.json").read_text())
    assert recorded["backend"] == "gymnasium" and recorded["seed"] == 0
    first_two = [episode["return"] for episode in recorded["episodes"][:2]]  # same seeds 0 and 1, same simulator
    assert row.mean_return == pytest.approx(sum(first_two) / 2, rel=1e-9)
    assert row.kind == "bc" and row.task == "Hopper-v5" and row.episodes == 2 and row.backend == "gymnasium"
    suite = recorded["suite"]
    (published,) = [seed for seed in suite["seeds"] if seed["seed"] == suite["published_seed"]]
    assert row.recorded == pytest.approx(published["bc"])
    assert row.difference == pytest.approx(row.score - row.recorded)
    assert BC_ID in report.table()
    report.save(tmp_path / "rescored.json")
    saved = json.loads((tmp_path / "rescored.json").read_text())
    assert saved["format"]["name"] == "yoeo-registry-rescore" and saved["rows"][0]["policy_id"] == row.policy_id


def test_rescoring_skips_a_policy_it_cannot_load_and_names_why(monkeypatch) -> None:
    import yoeo_policies.registry as registry

    def refuse(*args, **kwargs):
        raise FileNotFoundError("the dataset yoeo-gen/hopper/medium-v0 is not here\nmore lines")

    monkeypatch.setattr(registry, "load_policy", refuse)
    report = rescore_registry(ids=["yoeo/hopper-medium-gen"], kinds=["nonparametric"], episodes=1,
                              backend="gymnasium", progress=False)
    assert report.rows == []
    ((key, reason),) = report.skipped.items()
    assert key.startswith("yoeo/hopper-medium-gen@") and key.endswith(" nonparametric")
    assert reason == "FileNotFoundError: the dataset yoeo-gen/hopper/medium-v0 is not here"


@pytest.mark.parametrize("options, message", [
    ({"kinds": ["critic"]}, "unknown policy kinds"),
    ({"ids": ["yoeo/no-such-gen"]}, "no suite-published yoeo/no-such-gen"),
    ({"episodes": 0}, "episodes must be >= 1"),
    ({"tasks": ["nope-v0"]}, "nope-v0"),
])
def test_rescoring_refuses_bad_requests_before_evaluating(options, message) -> None:
    with pytest.raises((ValueError, KeyError), match=message):
        rescore_registry(backend="gymnasium", progress=False, **options)


def test_the_command_prints_the_table_and_writes_the_rows(tmp_path, capsys) -> None:
    from yoeo_policies.cli import main

    out = tmp_path / "rescored.json"
    assert main(["registry", "evaluate", "--ids", BC_ID, "--kinds", "bc", "--episodes", "1", "--backend",
                 "gymnasium", "--no-progress", "--out-json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert BC_ID in printed and "recorded (backend, episodes)" in printed
    rows = json.loads(out.read_text())["rows"]
    assert [row["kind"] for row in rows] == ["bc"] and rows[0]["episodes"] == 1
    assert main(["registry", "evaluate", "--ids", "yoeo/no-such-gen", "--backend", "gymnasium"]) == 2
    assert "no suite-published yoeo/no-such-gen" in capsys.readouterr().err
