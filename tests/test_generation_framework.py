"""The dataset-generation framework: manifests, the recipe registry, generate / load / list and the CLI.

A recipe defined here (``tiny_recipe``, registered by its ``module:function`` name) stands in for the real ones,
so nothing needs ``../shared``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from evaluation.reference import D4RL_REFERENCES
from yoeo_policies import _io
from yoeo_policies.cli import main
from yoeo_policies.data import Episode, EpisodeDataset, load_minari, write_minari_dataset
from yoeo_policies.generation import (
    DATASETS_DIR_ENV,
    BehaviourPolicy,
    ChecksumMismatchError,
    DatasetManifest,
    GenerationRecord,
    ManifestError,
    RecipeNotAvailableError,
    TinyVariant,
    UnknownDatasetError,
    UnknownRecipeError,
    dataset_rows,
    find_manifest,
    generate_dataset,
    get_recipe,
    iter_manifests,
    known_recipes,
    load_generated,
    load_manifest,
    manifests_dir,
    register_recipe,
    save_manifest,
    unregister_recipe,
)
from yoeo_policies.generation import manifest as manifest_module

ENV_ID = "Hopper-v5"
RECIPE = "testing.tiny"
DATASET = "yoeo-gen/hopper/testing-v0"
CALLS: list[int] = []


def tiny_recipe(manifest, *, size, seed, device, progress, work_dir) -> EpisodeDataset:
    """Episodes of 3 steps (terminated), 4 steps (truncated) and the rest (cut by the size)."""
    CALLS.append(size)
    (Path(work_dir) / "ran.txt").write_text(str(seed))
    rng = np.random.default_rng(seed)
    size = size - 1 if manifest.params.get("break_contract") else size
    lengths = [3, 4, size - 7]
    episodes = []
    for k, steps in enumerate(lengths):
        term, trunc = np.zeros(steps, bool), np.zeros(steps, bool)
        term[-1], trunc[-1] = k == 0, k == 1
        episodes.append(Episode(rng.normal(size=(steps + 1, 11)).astype(np.float32),
                                rng.uniform(-1, 1, (steps, 3)).astype(np.float32),
                                rng.normal(size=steps), term, trunc))
    return EpisodeDataset(episodes, env_id=ENV_ID, dataset_id=manifest.dataset_id, metadata={"lengths": lengths})


def make_manifest(dataset_id: str = DATASET, **changes) -> DatasetManifest:
    base = DatasetManifest(
        dataset_id=dataset_id,
        family="testing",
        env_id=ENV_ID,
        recipe=RECIPE,
        description="three short episodes for the framework tests",
        behaviour_policy=BehaviourPolicy(description="random numbers", source="tests/test_generation_framework.py"),
        seed=3,
        target_transitions=20,
        params={"nested": {"a": 1, "b": 2}},
        tiny=TinyVariant(transitions=10, params={"nested": {"b": 5}}),
        reference=D4RL_REFERENCES[ENV_ID].to_dict(),
    )
    return dataclasses.replace(base, **changes)


@pytest.fixture
def recipe():
    register_recipe(RECIPE, "test_generation_framework:tiny_recipe", replace=True)
    CALLS.clear()
    yield
    unregister_recipe(RECIPE)


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture
def manifests(tmp_path, recipe, minari_root):
    """A manifest directory with one generatable and one unavailable dataset."""
    directory = tmp_path / "manifests"
    save_manifest(make_manifest(), directory / "testing" / "hopper-testing-v0.json")
    missing = make_manifest("yoeo-gen/hopper/nodata-v0", available=False, target_transitions=None, tiny=None,
                            unavailable_reason="not available: no source data for this test")
    save_manifest(missing, directory / "testing" / "hopper-nodata-v0.json")
    return directory


def record(**changes) -> GenerationRecord:
    fields = dict(minari_id=DATASET, transitions_requested=20, seed=3, episodes=3, transitions=20,
                  terminated_episodes=1, truncated_episodes=1, unfinished_episodes=1, mean_return=1.5,
                  return_std=0.5, normalised_score=0.7, sha256="ab" * 32, generation_time_s=0.1, write_time_s=0.2,
                  generated_at="2026-01-01T00:00:00+00:00", device="cpu", machine={"cpu": "x"},
                  versions={"numpy": "2"}, recipe_stats={"k": [1, 2]})
    return GenerationRecord(**(fields | changes))


# --------------------------------------------------------------------------------------------------- manifests


def test_manifest_round_trips_through_json(tmp_path):
    manifest = make_manifest(generated=record())
    path = save_manifest(manifest, tmp_path / "testing" / "hopper-testing-v0.json")
    loaded = load_manifest(path)
    assert loaded == manifest
    assert loaded.path == path
    assert json.loads(path.read_text())["generated"]["sha256"] == "ab" * 32
    assert loaded.reference_score().normalise(D4RL_REFERENCES[ENV_ID].max_return) == pytest.approx(100.0)


def test_manifest_errors_name_the_problem(tmp_path):
    data = make_manifest().to_dict()
    with pytest.raises(ManifestError, match="colour"):
        DatasetManifest.from_dict({**data, "colour": "red"})
    with pytest.raises(ManifestError, match="env_id"):
        DatasetManifest.from_dict({k: v for k, v in data.items() if k != "env_id"})
    with pytest.raises(ManifestError, match="yoeo-gen/<task>/<kind>-v<N>"):
        make_manifest("mujoco/hopper/medium-v0")
    with pytest.raises(ManifestError, match="unavailable_reason"):
        make_manifest(available=False)
    path = save_manifest(make_manifest(), tmp_path / "testing" / "wrong-name-v0.json")
    with pytest.raises(ManifestError, match="hopper-testing-v0.json"):
        load_manifest(path)


def test_tiny_variant_and_size_variants_have_their_own_ids():
    manifest = make_manifest()
    tiny = manifest.tiny_manifest()
    assert tiny.dataset_id == "yoeo-gen/hopper/testing-tiny-v0"
    assert tiny.target_transitions == 10 and tiny.path is None and tiny.generated is None
    assert tiny.params == {"nested": {"a": 1, "b": 5}}
    assert manifest.variant_id(20) == DATASET
    assert manifest.variant_id(12) == "yoeo-gen/hopper/testing-n12-v0"


def test_save_manifest_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "testing" / "hopper-testing-v0.json"
    save_manifest(make_manifest(), path)
    before = path.read_bytes()

    def failing_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(_io.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        save_manifest(make_manifest(generated=record()), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_manifest_directory_resolution(tmp_path, monkeypatch):
    monkeypatch.delenv(DATASETS_DIR_ENV, raising=False)
    repo = Path(__file__).resolve().parents[1]
    assert manifests_dir() == repo / "datasets"
    packaged = Path(manifest_module.__file__).resolve().parent / "manifests"
    assert packaged.resolve() == (repo / "datasets").resolve(), "the packaged path must point at datasets/"
    monkeypatch.setenv(DATASETS_DIR_ENV, str(tmp_path))
    assert manifests_dir() == tmp_path
    monkeypatch.setenv(DATASETS_DIR_ENV, str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match=DATASETS_DIR_ENV):
        manifests_dir()


# --------------------------------------------------------------------------------------------------- registry


def test_recipe_registry(recipe):
    assert get_recipe(RECIPE) is tiny_recipe  # resolved lazily from its "module:function" string
    for name in ("adroit.expert", "adroit.human", "adroit.cloned", "locomotion.random", "locomotion.medium",
                 "locomotion.medium-replay", "locomotion.expert", "locomotion.medium-expert"):
        assert name in known_recipes()
    with pytest.raises(UnknownRecipeError, match="adroit.expert"):
        get_recipe("no.such.recipe")
    with pytest.raises(ValueError, match="already registered"):
        register_recipe(RECIPE, tiny_recipe)
    with pytest.raises(ValueError, match="module:function"):
        register_recipe("testing.bad", "no_colon_here")
    register_recipe("testing.missing", "yoeo_policies.generation.not_written_yet:generate")
    try:
        with pytest.raises(RecipeNotAvailableError, match="not_written_yet"):
            get_recipe("testing.missing")
    finally:
        unregister_recipe("testing.missing")


# --------------------------------------------------------------------------------------------------- generate / load


def test_generate_writes_minari_data_and_the_manifest_record(manifests, tmp_path):
    result = generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path / "work", progress=False, record=True)
    path = manifests / "testing" / "hopper-testing-v0.json"
    assert result.manifest_written == path and result.matches_manifest is None
    rec = load_manifest(path).generated
    assert rec is not None and rec == result.record
    assert (tmp_path / "work" / "ran.txt").read_text() == "3"

    data = load_minari(DATASET)
    assert data.sha256() == rec.sha256
    assert data.env_id == ENV_ID and data.num_transitions == rec.transitions == 20
    assert [len(ep) for ep in data] == [3, 4, 13]
    assert [bool(ep.terminations[-1]) for ep in data] == [True, False, False]
    assert [bool(ep.truncations[-1]) for ep in data] == [False, True, False]
    assert (rec.terminated_episodes, rec.truncated_episodes, rec.unfinished_episodes) == (1, 1, 1)
    finished = [float(ep.rewards.sum()) for ep in list(data)[:2]]
    assert rec.mean_return == pytest.approx(np.mean(finished))
    assert rec.normalised_score == pytest.approx(D4RL_REFERENCES[ENV_ID].normalise(np.mean(finished)))
    assert data.ref_min_score == D4RL_REFERENCES[ENV_ID].min_return
    assert rec.recipe_stats == {"lengths": [3, 4, 13]}
    assert rec.versions["numpy"] == np.__version__ and rec.machine["cpu_count"] == os.cpu_count()
    assert data.metadata["generation"]["sha256"] == rec.sha256
    assert data.metadata["manifest"]["recipe"] == RECIPE


def test_load_generated_checks_the_recorded_checksum(manifests, tmp_path):
    generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path / "work", progress=False, record=True)
    assert load_generated(DATASET, manifests=manifests).num_transitions == 20
    other = tiny_recipe(make_manifest(), size=20, seed=4, device="cpu", progress=False, work_dir=tmp_path)
    write_minari_dataset(other, DATASET, overwrite=True)  # no record stored with it: the manifest's is checked
    with pytest.raises(ChecksumMismatchError, match="the manifest .* records .*--overwrite"):
        load_generated(DATASET, manifests=manifests)
    assert load_generated(DATASET, manifests=manifests, verify=False).sha256() == other.sha256()


def test_another_generation_leaves_the_manifest_alone_and_loads(manifests, tmp_path, minari_root):
    """Data generated again elsewhere (here: another seed) differ from the manifest's reference record: the
    manifest keeps its record, the data load against the record stored with them and say they are another
    generation; data changed after generation fail against that stored record."""
    path = manifests / "testing" / "hopper-testing-v0.json"
    reference = generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False, record=True).record
    assert load_generated(DATASET, manifests=manifests).metadata["matches_manifest"] is True
    before = path.read_bytes()

    again = generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False, overwrite=True)
    assert again.manifest_written is None and again.matches_manifest is True and path.read_bytes() == before
    other = generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False, overwrite=True, seed=5)
    assert other.matches_manifest is False and other.record.sha256 != reference.sha256
    assert path.read_bytes() == before and load_manifest(path).generated == reference
    loaded = load_generated(DATASET, manifests=manifests)
    assert loaded.sha256() == other.record.sha256 and loaded.metadata["matches_manifest"] is False
    rows = {row["id"]: row for row in dataset_rows(manifests)}
    assert rows[DATASET]["generated"] == "local, other"

    import minari

    changed = tiny_recipe(make_manifest(), size=20, seed=6, device="cpu", progress=False, work_dir=tmp_path)
    stored = minari.load_dataset(DATASET).storage.metadata["yoeo_metadata"]
    write_minari_dataset(changed, DATASET, overwrite=True)
    minari.load_dataset(DATASET).storage.update_metadata({"yoeo_metadata": stored})
    with pytest.raises(ChecksumMismatchError, match="the record stored with the data records"):
        load_generated(DATASET, manifests=manifests)


def test_record_is_refused_for_runs_that_cannot_be_recorded(manifests, tmp_path, minari_root):
    with pytest.raises(ValueError, match="only a full-size run of a manifest file"):
        generate_dataset(DATASET, size=12, manifests=manifests, work_dir=tmp_path, progress=False, record=True)
    tiny = find_manifest("yoeo-gen/hopper/testing-tiny-v0", manifests)
    with pytest.raises(ValueError, match="only a full-size run"):
        generate_dataset(tiny, work_dir=tmp_path, progress=False, record=True)
    assert CALLS == [] and not (minari_root / "yoeo-gen").exists()


def test_existing_data_is_kept_unless_overwrite(manifests, tmp_path):
    generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False)
    with pytest.raises(FileExistsError, match="overwrite"):
        generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False)
    assert CALLS == [20], "the recipe must not run when the data exist"
    result = generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False, overwrite=True, seed=9)
    assert result.record.seed == 9 and load_generated(DATASET, manifests=manifests).sha256() == result.record.sha256


def test_other_sizes_and_tiny_runs_leave_the_manifest_alone(manifests, tmp_path):
    result = generate_dataset(DATASET, size=12, manifests=manifests, work_dir=tmp_path, progress=False)
    assert result.record.minari_id == "yoeo-gen/hopper/testing-n12-v0" and result.manifest_written is None
    assert load_manifest(manifests / "testing" / "hopper-testing-v0.json").generated is None
    assert load_generated("yoeo-gen/hopper/testing-n12-v0", manifests=manifests).num_transitions == 12

    tiny = find_manifest("yoeo-gen/hopper/testing-tiny-v0", manifests)
    assert tiny.target_transitions == 10
    result = generate_dataset(tiny, work_dir=tmp_path, progress=False)
    assert result.manifest_written is None and load_minari(tiny.dataset_id).num_transitions == 10


def test_recipe_contract_is_checked_and_nothing_is_written(manifests, tmp_path, minari_root):
    broken = make_manifest(params={"break_contract": True})
    with pytest.raises(ValueError, match="19 transitions"):
        generate_dataset(broken, work_dir=tmp_path, progress=False)
    assert not (minari_root / DATASET).exists()


def test_unavailable_and_unknown_datasets(manifests, tmp_path):
    with pytest.raises(RecipeNotAvailableError, match="no source data"):
        generate_dataset("yoeo-gen/hopper/nodata-v0", manifests=manifests, work_dir=tmp_path)
    with pytest.raises(UnknownDatasetError, match="yoeo-gen/hopper/nodata-v0, yoeo-gen/hopper/testing-v0"):
        find_manifest("yoeo-gen/hopper/other-v0", manifests)
    assert CALLS == []


def test_dataset_rows_report_status(manifests, tmp_path, minari_root):
    rows = {row["id"]: row for row in dataset_rows(manifests)}
    assert rows[DATASET]["generated"] == "no" and rows[DATASET]["transitions"] is None
    assert rows["yoeo-gen/hopper/nodata-v0"]["generated"] == "not available"
    generate_dataset(DATASET, manifests=manifests, work_dir=tmp_path, progress=False, record=True)
    rows = {row["id"]: row for row in dataset_rows(manifests)}
    assert rows[DATASET]["generated"] == "local" and rows[DATASET]["transitions"] == 20
    import shutil

    shutil.rmtree(minari_root / DATASET)
    assert {row["id"]: row for row in dataset_rows(manifests)}[DATASET]["generated"] == "recorded"


# --------------------------------------------------------------------------------------------------- CLI


def test_cli_datasets_list_and_generate(manifests, tmp_path, capsys):
    assert main(["datasets", "list", "--manifests", str(manifests)]) == 0
    out = capsys.readouterr().out
    assert DATASET in out and "not available" in out and "no source data for this test" in out

    args = ["datasets", "generate", DATASET, "--manifests", str(manifests), "--work-dir", str(tmp_path),
            "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "manifest left unchanged" in out and "--record writes it" in out
    assert load_manifest(manifests / "testing" / "hopper-testing-v0.json").generated is None
    assert main([*args, "--overwrite", "--record"]) == 0
    out = capsys.readouterr().out
    sha = load_manifest(manifests / "testing" / "hopper-testing-v0.json").generated.sha256
    assert f"sha256 {sha}" in out and "manifest updated" in out
    assert main([*args, "--overwrite", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert "another generation than the manifest's record" in out and sha in out
    assert load_manifest(manifests / "testing" / "hopper-testing-v0.json").generated.sha256 == sha
    assert main([*args, "--overwrite"]) == 0

    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--tiny"]) == 0
    assert "testing-tiny-v0: 3 episodes, 10 transitions" in capsys.readouterr().out

    assert main(["datasets", "list", "--manifests", str(manifests), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["id"]: r["generated"] for r in rows}[DATASET] == "local"

    assert main(["datasets", "generate", "yoeo-gen/hopper/typo-v0", "--manifests", str(manifests)]) == 2
    err = capsys.readouterr().err
    assert "unknown dataset" in err and DATASET in err and "yoeo-gen/hopper/nodata-v0" in err


# ------------------------------------------------------------------------------------------ repository manifests


def test_repository_manifests_are_consistent(monkeypatch):
    monkeypatch.delenv(DATASETS_DIR_ENV, raising=False)
    manifests = list(iter_manifests())
    ids = [m.dataset_id for m in manifests]
    assert len(ids) == len(set(ids))
    expected = {f"yoeo-gen/{t}/{k}-v0" for t in ("pen", "door", "hammer", "relocate")
                for k in ("expert", "human", "cloned")}
    expected |= {f"yoeo-gen/{t}/{k}-v0" for t in ("hopper", "halfcheetah", "walker2d")
                 for k in ("random", "medium", "medium-replay", "expert", "medium-expert")}
    assert expected <= set(ids)
    for m in manifests:
        assert m.recipe in known_recipes(), m.dataset_id
        assert m.reference == D4RL_REFERENCES[m.env_id].to_dict(), m.dataset_id
        if m.family == "adroit" and m.task != "door" and m.kind in ("human", "cloned"):
            assert not m.available and "no human demonstrations in this project" in m.unavailable_reason
        if m.available:
            assert m.tiny is not None, m.dataset_id
        if m.generated is not None:
            assert m.generated.minari_id == m.dataset_id and m.generated.seed == m.seed
            assert m.generated.transitions == m.target_transitions or not m.exact_size
    assert find_manifest("yoeo-gen/pen/expert-v0").params["episode_steps"] == 100
    assert find_manifest("yoeo-gen/door/expert-v0").target_transitions == 1_000_000
    by_id = {m.dataset_id: m for m in manifests}
    for task in ("hopper", "halfcheetah", "walker2d"):  # the recipe concatenates medium and expert, seed for seed
        whole = by_id[f"yoeo-gen/{task}/medium-expert-v0"]
        parts = [by_id[part] for part in whole.parts]
        assert [p.kind for p in parts] == ["medium", "expert"], whole.parts
        assert all(p.env_id == whole.env_id and p.seed == whole.seed for p in parts)
        assert sum(p.target_transitions for p in parts) == whole.target_transitions
        if whole.generated is not None and all(p.generated is not None for p in parts):
            assert sum(p.generated.episodes for p in parts) == whole.generated.episodes, task
    assert [m.dataset_id for m in manifests if m.parts] == [m.dataset_id for m in manifests
                                                             if m.kind == "medium-expert"]


def test_manifest_records_write_the_home_directory_as_tilde(monkeypatch, tmp_path):
    """Generation records are committed: a path under this machine's home must not leak into them."""
    from yoeo_policies.generation import runner

    monkeypatch.setattr(runner.Path, "home", classmethod(lambda cls: tmp_path))
    record = {"run": {"directory": str(tmp_path / "sac" / "Hopper-v5-seed0"), "files": [str(tmp_path)]},
              "other": str(tmp_path) + "-not-below", "n": 3}
    assert runner._without_home(record) == {"run": {"directory": "~/sac/Hopper-v5-seed0", "files": ["~"]},
                                            "other": str(tmp_path) + "-not-below", "n": 3}


def test_repository_manifests_hold_no_machine_paths():
    for path in sorted(Path(__file__).resolve().parents[1].joinpath("datasets").glob("*/*.json")):
        text = path.read_text()
        assert '"/root/' not in text and '"/home/' not in text and '"/tmp/' not in text, path
