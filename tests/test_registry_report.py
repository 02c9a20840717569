"""The registry's results table: the latest suite-published revisions aggregated per dataset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from yoeo_policies.cli import main
from yoeo_policies.registry import shipped_registry_dir
from yoeo_policies.registry_report import build_registry_report
from yoeo_policies.suite_eval import SuiteEvalError

SHIPPED = shipped_registry_dir()


def copy_policies(root: Path, *names: str) -> Path:
    for name in names:
        shutil.copytree(SHIPPED / "yoeo" / name, root / "yoeo" / name)
    return root


def published_seeds(name: str) -> list[dict]:
    policy = SHIPPED / "yoeo" / name
    revision = (policy / "latest").read_text().strip()
    return json.loads((policy / revision / "eval_results.json").read_text())["suite"]["seeds"]


def test_rows_hold_the_published_seed_scores_steps_and_the_data_score(tmp_path: Path) -> None:
    root = copy_policies(tmp_path, "hopper-medium-gen", "hopper-medium-gen-bc", "walker2d-random-gen")
    report = build_registry_report(root)
    assert [row.d4rl for row in report.rows] == ["hopper-medium", "walker2d-random"]
    hopper, walker = report.rows
    yoeo, bc = published_seeds("hopper-medium-gen"), published_seeds("hopper-medium-gen-bc")
    assert hopper.actor.values == tuple(pytest.approx(seed["actor"]) for seed in yoeo)
    assert hopper.nonparametric.values == tuple(pytest.approx(seed["nonparametric"]) for seed in yoeo)
    assert hopper.bc.values == tuple(pytest.approx(seed["bc"]) for seed in bc)
    assert hopper.bc.n == 3  # seed 0 merged from the revision before (yoeo suite-publish --merge-seeds-from)
    assert hopper.actor.n == hopper.nonparametric.n == 3  # seeds 0, 1 and 2, from three suites published together
    assert [seed["suite"] for seed in yoeo] == ["suite_hopper1m", "suite_hopper1m_s1", "suite_hopper1m_s2"]
    assert walker.bc.n == 0 and walker.actor.n == 1  # no BC revision was copied for walker2d-random
    assert hopper.steps == {"yoeo": [[1000000, 1000000]], "bc": [117400]}  # the published seed's checkpoint
    assert hopper.data_score == pytest.approx(20.0, abs=0.1) and "manifest" in hopper.data_score_source
    assert hopper.paper is not None and hopper.paper.yoeo_actor == pytest.approx(71.9)
    assert "3 revisions" in report.notes[0] and str(root) in report.notes[0]
    assert "| `yoeo-gen/hopper/medium-v0` | hopper-medium | 1M+1M / 117.4k |" in report.markdown()


def test_halfcheetah_medium_ships_three_seeds_at_1m_from_two_suites(tmp_path: Path) -> None:
    """Seed 0 trained alone, seeds 1 and 2 in one suite (the ablation run beside them left out by --runs)."""
    root = copy_policies(tmp_path, "halfcheetah-medium-gen", "halfcheetah-medium-gen-bc")
    (row,) = build_registry_report(root).rows
    seeds = published_seeds("halfcheetah-medium-gen")
    assert [(seed["suite"], seed["run"]) for seed in seeds] == [
        ("suite_hc1m", "halfcheetah-medium-yoeo-s0"), ("suite_hc_pair", "halfcheetah-medium-yoeo-s1"),
        ("suite_hc_pair", "halfcheetah-medium-yoeo-s2")]
    assert row.actor.values == tuple(pytest.approx(seed["actor"]) for seed in seeds)
    assert row.steps["yoeo"] == [[1000000, 1000000]]
    assert min(row.actor.values) > max(row.bc.values)  # every seed's actor above every BC seed


def test_revisions_without_per_seed_scores_are_left_out_and_named(tmp_path: Path) -> None:
    root = copy_policies(tmp_path, "hopper-medium-gen", "hopper-random-gen")
    policy = root / "yoeo" / "hopper-random-gen"
    results = policy / (policy / "latest").read_text().strip() / "eval_results.json"
    payload = json.loads(results.read_text())
    del payload["suite"]
    results.write_text(json.dumps(payload))
    report = build_registry_report(root)
    assert [row.d4rl for row in report.rows] == ["hopper-medium"]
    assert any("left out" in note and "yoeo/hopper-random-gen@" in note for note in report.notes)


def test_an_empty_registry_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SuiteEvalError, match="no revision published by `yoeo suite-publish`"):
        build_registry_report(tmp_path)


def test_cli_writes_the_table_chart_and_json(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = copy_policies(tmp_path / "reg", "hopper-medium-gen", "hopper-medium-gen-bc")
    out = tmp_path / "out"
    assert main(["registry", "report", "--registry", str(root), "--out-md", str(out / "t.md"),
                 "--out-png", str(out / "t.png"), "--out-json", str(out / "t.json")]) == 0
    assert "hopper-medium" in capsys.readouterr().out
    assert (out / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "t.json").read_text())["rows"][0]["actor"]["n"] == len(published_seeds("hopper-medium-gen"))
    assert "hopper-medium" in (out / "t.md").read_text()
    assert main(["registry", "report", "--registry", str(tmp_path / "empty")]) == 2


def png_size(path: Path) -> tuple[int, int]:
    header = path.read_bytes()[16:24]
    return int.from_bytes(header[:4], "big"), int.from_bytes(header[4:], "big")


def test_many_datasets_are_drawn_in_panels_one_above_the_other(tmp_path: Path) -> None:
    root = copy_policies(tmp_path / "reg", "hopper-medium-gen", "walker2d-random-gen", "hopper-random-gen")
    report = build_registry_report(root)
    one = png_size(report.plot(tmp_path / "one.png"))
    two = png_size(report.plot(tmp_path / "two.png", per_panel=2))
    assert two[1] > 1.8 * one[1]  # two panels of 4.2 inches instead of one
    with pytest.raises(ValueError, match="per_panel"):
        report.plot(tmp_path / "none.png", per_panel=0)


def test_only_bars_with_a_spread_over_seeds_get_error_bars(tmp_path: Path, monkeypatch) -> None:
    from matplotlib.container import ErrorbarContainer

    import yoeo_policies.suite_report as suite_report

    figures = []
    monkeypatch.setattr(suite_report, "write_figure_png", lambda fig, path: figures.append(fig) or Path(path))
    root = copy_policies(tmp_path / "reg", "kitchen-partial-gen", "kitchen-partial-gen-bc", "walker2d-random-gen")
    build_registry_report(root).plot(tmp_path / "t.png")
    (ax,) = figures[0].axes
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 1  # kitchen-partial's BC (3 seeds); the one-seed bars have no zero-length caps
    (segments,) = bars[0].lines[2]
    (low, high), = [(seg[0][1], seg[1][1]) for seg in segments.get_segments()]
    bc = build_registry_report(root).rows[0].bc
    assert high - low == pytest.approx(2 * bc.std)
