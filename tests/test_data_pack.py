"""Dataset packs: exact round trips, part limits, every corruption named, atomic writes, carry directories, CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from yoeo_policies.cli import _load_dataset, main
from yoeo_policies.data import DictFlattenAdapter, Episode, EpisodeDataset, write_minari_dataset
from yoeo_policies.data import pack as pack_module
from yoeo_policies.data.pack import (
    PackCorruptError,
    PackError,
    PackFormatError,
    PackMissingFileError,
    describe_pack,
    is_pack,
    read_pack,
    spread_pack,
    write_pack,
)

REPO = Path(__file__).resolve().parents[1]


def _episode(rng, steps, obs_dim, act_dim, *, terminal=False, truncated=False, obs_dtype=np.float32,
             act_dtype=np.float32, rew_dtype=np.float64) -> Episode:
    term, trunc = np.zeros(steps, bool), np.zeros(steps, bool)
    term[-1], trunc[-1] = terminal, truncated
    return Episode(rng.normal(size=(steps + 1, obs_dim)).astype(obs_dtype),
                   rng.uniform(-1, 1, (steps, act_dim)).astype(act_dtype),
                   rng.normal(size=steps).astype(rew_dtype), term, trunc)


def flat_dataset(seed: int = 0, obs_dtype=np.float32, act_dtype=np.float32, rew_dtype=np.float64) -> EpisodeDataset:
    """Hopper-sized episodes: terminated, truncated, one of a single step, and an unfinished last one."""
    rng = np.random.default_rng(seed)
    kinds = dict(obs_dtype=obs_dtype, act_dtype=act_dtype, rew_dtype=rew_dtype)
    episodes = [_episode(rng, 37, 11, 3, terminal=True, **kinds), _episode(rng, 50, 11, 3, truncated=True, **kinds),
                _episode(rng, 1, 11, 3, terminal=True, **kinds), _episode(rng, 120, 11, 3, truncated=True, **kinds),
                _episode(rng, 23, 11, 3, **kinds)]
    return EpisodeDataset(episodes, env_id="Hopper-v5", dataset_id="testing/hopper-pack-v0",
                          adapter={"type": "identity", "dim": 11}, ref_min_score=-20.272305, ref_max_score=3234.3,
                          metadata={"seed": seed, "nested": {"list": [1, 2.5, None], "text": "ünïcode"}})


def dict_dataset() -> EpisodeDataset:
    """Dict observations flattened by a dict_flatten adapter (kitchen-like), float64 rewards."""
    space = gym.spaces.Dict({
        "observation": gym.spaces.Box(-1, 1, (5,), np.float32),
        "achieved_goal": gym.spaces.Dict({"kettle": gym.spaces.Box(-1, 1, (3,), np.float32),
                                          "microwave": gym.spaces.Box(-1, 1, (1,), np.float32)}),
    })
    adapter = DictFlattenAdapter.from_space(space)
    space.seed(1)
    rng = np.random.default_rng(1)
    episodes = []
    for steps, (term, trunc) in zip((6, 9, 4), ((True, False), (False, True), (False, False))):
        raw = [space.sample() for _ in range(steps + 1)]
        obs = np.stack([adapter(o) for o in raw])
        t, u = np.zeros(steps, bool), np.zeros(steps, bool)
        t[-1], u[-1] = term, trunc
        episodes.append(Episode(obs, rng.uniform(-1, 1, (steps, 9)).astype(np.float32), rng.normal(size=steps), t, u))
    return EpisodeDataset(episodes, env_id="FrankaKitchen-v1", dataset_id="testing/kitchen-pack-v0",
                          adapter=adapter.to_json(), metadata={"tasks": ["kettle", "microwave"]})


def assert_same(a: EpisodeDataset, b: EpisodeDataset) -> None:
    assert a.sha256() == b.sha256()
    assert (a.dataset_id, a.env_id, a.adapter, a.ref_min_score, a.ref_max_score, a.metadata) == (
        b.dataset_id, b.env_id, b.adapter, b.ref_min_score, b.ref_max_score, b.metadata)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for name in ("observations", "actions", "rewards", "terminations", "truncations"):
            u, v = getattr(x, name), getattr(y, name)
            assert u.dtype == v.dtype and u.shape == v.shape and u.tobytes() == v.tobytes(), name


# --------------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("make", [flat_dataset, dict_dataset], ids=["flat", "dict"])
def test_round_trip_is_exact(tmp_path, make):
    dataset = make()
    summary = write_pack(dataset, tmp_path / "pack")
    assert summary.sha256 == dataset.sha256() and summary.episodes == len(dataset)
    assert summary.transitions == dataset.num_transitions and len(summary.parts) == 1
    assert is_pack(tmp_path / "pack") and not is_pack(tmp_path)
    back = read_pack(tmp_path / "pack")
    assert_same(dataset, back)
    assert [ep.terminal for ep in back] == [ep.terminal for ep in dataset]
    assert sorted(os.listdir(tmp_path)) == ["pack"]  # no temporary directory left


def test_dtypes_are_kept_not_converted(tmp_path):
    dataset = flat_dataset(obs_dtype=np.float64, act_dtype=np.float16, rew_dtype=np.float32)
    write_pack(dataset, tmp_path / "pack")
    back = read_pack(tmp_path / "pack")
    assert back[0].observations.dtype == np.float64 and back[0].actions.dtype == np.float16
    assert back[0].rewards.dtype == np.float32
    assert_same(dataset, back)
    manifest = json.loads((tmp_path / "pack" / "pack.json").read_text())
    assert manifest["arrays"]["observations"]["dtype"] == "float64"
    assert manifest["arrays"]["observations"]["shape"] == [dataset.num_transitions + len(dataset), 11]
    assert manifest["dataset"]["adapter"] == dataset.adapter and manifest["sha256"] == dataset.sha256()


def test_mixed_dtypes_are_refused(tmp_path):
    a, b = flat_dataset(), flat_dataset(obs_dtype=np.float64)
    mixed = EpisodeDataset([a[0], b[1]], dataset_id="mixed")
    with pytest.raises(PackError, match="observations in different dtypes"):
        write_pack(mixed, tmp_path / "pack")
    assert not (tmp_path / "pack").exists()


def test_tiny_parts_respect_the_limit_and_split_arrays(tmp_path):
    dataset = flat_dataset()
    limit = 4096
    summary = write_pack(dataset, tmp_path / "pack", part_bytes=limit)
    sizes = [(tmp_path / "pack" / p.name).stat().st_size for p in summary.parts]
    assert len(sizes) > 3 and max(sizes) <= limit and sizes == [p.size for p in summary.parts]
    chunks = json.loads((tmp_path / "pack" / "pack.json").read_text())["arrays"]["observations"]["chunks"]
    assert len(chunks) > 1 and chunks[0]["stop"] == chunks[1]["start"]
    assert_same(dataset, read_pack(tmp_path / "pack"))
    with pytest.raises(PackError, match="too small"):
        write_pack(dataset, tmp_path / "small", part_bytes=2048 + 40)  # header reserve + less than one obs row
    with pytest.raises(PackError, match="part_mib"):
        write_pack(dataset, tmp_path / "small", part_mib=0)


# --------------------------------------------------------------------------------------------------- errors


@pytest.fixture
def packed(tmp_path) -> tuple[EpisodeDataset, Path]:
    dataset = flat_dataset()
    write_pack(dataset, tmp_path / "pack", part_bytes=8192)
    return dataset, tmp_path / "pack"


def test_missing_part(packed):
    _, directory = packed
    (directory / "part-00001.safetensors").unlink()
    with pytest.raises(PackMissingFileError, match="part-00001.safetensors is missing"):
        read_pack(directory)


def test_wrong_size(packed):
    _, directory = packed
    with open(directory / "part-00002.safetensors", "ab") as handle:
        handle.write(b"\0")
    with pytest.raises(PackCorruptError, match=r"part-00002.safetensors has \d+ bytes"):
        read_pack(directory)
    data = (directory / "part-00002.safetensors").read_bytes()
    (directory / "part-00002.safetensors").write_bytes(data[:-100])
    with pytest.raises(PackCorruptError, match="truncated"):
        read_pack(directory)


def test_corrupted_part(packed):
    _, directory = packed
    path = directory / "part-00000.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(PackCorruptError, match="part-00000.safetensors is corrupted: sha256"):
        read_pack(directory)


def test_unknown_format_version_and_bad_manifest(packed):
    _, directory = packed
    path = directory / "pack.json"
    original = json.loads(path.read_text())
    path.write_text(json.dumps({**original, "format": "something-else"}))
    with pytest.raises(PackFormatError, match=r"pack.json: unknown format 'something-else'"):
        read_pack(directory)
    path.write_text(json.dumps({**original, "version": 99}))
    with pytest.raises(PackFormatError, match="version 99 is not supported"):
        read_pack(directory)
    path.write_text("{not json")
    with pytest.raises(PackFormatError, match="pack.json is not valid JSON"):
        read_pack(directory)
    path.write_text(json.dumps({k: v for k, v in original.items() if k != "parts"}))
    with pytest.raises(PackFormatError, match="missing field 'parts'"):
        read_pack(directory)
    escaping = {**original, "parts": [{**original["parts"][0], "name": "../elsewhere.safetensors"}]}
    path.write_text(json.dumps(escaping))
    with pytest.raises(PackFormatError, match="not a plain file name"):
        read_pack(directory)
    path.unlink()
    with pytest.raises(PackMissingFileError, match="pack.json not found"):
        read_pack(directory)
    with pytest.raises(PackMissingFileError, match="does not exist"):
        read_pack(directory.parent / "nowhere")


def test_recorded_dataset_sha256_is_checked(packed):
    _, directory = packed
    path = directory / "pack.json"
    manifest = json.loads(path.read_text())
    path.write_text(json.dumps({**manifest, "sha256": "0" * 64}))
    with pytest.raises(PackCorruptError, match="rebuilt dataset has sha256"):
        read_pack(directory)


# --------------------------------------------------------------------------------------------------- atomicity


def test_failed_write_leaves_nothing_and_keeps_the_old_pack(tmp_path, monkeypatch):
    dataset = flat_dataset()
    real_write = pack_module._write_file
    calls = []

    def failing(path, data):
        calls.append(path.name)
        if len(calls) == 2:
            raise OSError("disk full")
        real_write(path, data)

    monkeypatch.setattr(pack_module, "_write_file", failing)
    with pytest.raises(OSError, match="disk full"):
        write_pack(dataset, tmp_path / "pack", part_bytes=8192)
    assert os.listdir(tmp_path) == []

    monkeypatch.setattr(pack_module, "_write_file", real_write)
    write_pack(dataset, tmp_path / "pack")
    with pytest.raises(FileExistsError, match="already exists"):
        write_pack(flat_dataset(seed=1), tmp_path / "pack")
    calls.clear()
    monkeypatch.setattr(pack_module, "_write_file", failing)
    with pytest.raises(OSError, match="disk full"):
        write_pack(flat_dataset(seed=1), tmp_path / "pack", part_bytes=8192, overwrite=True)
    assert os.listdir(tmp_path) == ["pack"]
    assert read_pack(tmp_path / "pack").sha256() == dataset.sha256()

    monkeypatch.setattr(pack_module, "_write_file", real_write)
    write_pack(flat_dataset(seed=1), tmp_path / "pack", overwrite=True)
    assert read_pack(tmp_path / "pack").sha256() == flat_dataset(seed=1).sha256()


def test_a_directory_that_is_not_a_pack_is_never_replaced(tmp_path):
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a dataset pack"):
        write_pack(flat_dataset(), tmp_path / "work", overwrite=True)
    assert (tmp_path / "work" / "notes.txt").read_text() == "keep me"


# --------------------------------------------------------------------------------------------------- carrying


def test_spread_pack_over_carry_directories(tmp_path):
    dataset = flat_dataset()
    summary = write_pack(dataset, tmp_path / "pack", part_bytes=4096)
    budget = 10000
    carried = spread_pack(tmp_path / "pack", str(tmp_path / "carry" / "hop-"), carry_bytes=budget,
                          remote_dir="/tmp/packs/hop")
    assert [c.path.name for c in carried] == [f"hop-{k}" for k in range(1, len(carried) + 1)]
    assert len(carried) > 1
    names = [name for c in carried for name in c.files]
    assert sorted(names) == sorted([p.name for p in summary.parts] + ["pack.json"])
    for c in carried:
        on_disk = sum(f.stat().st_size for f in c.path.iterdir())
        assert on_disk == c.size <= budget and sorted(os.listdir(c.path)) == sorted(c.files)
        assert c.command == f"mkdir -p /tmp/packs/hop && cp {c.path}/* /tmp/packs/hop/"
    holder = next(k for k, c in enumerate(carried) if "pack.json" in c.files)  # the first one with room
    assert all(c.size + summary.manifest_size > budget for c in carried[:holder])

    remote = tmp_path / "remote"
    for c in carried:  # what the printed lines do
        subprocess.run(c.command.replace("/tmp/packs/hop", str(remote)), shell=True, check=True)
    assert_same(dataset, read_pack(remote))

    again = spread_pack(tmp_path / "pack", str(tmp_path / "carry" / "hop-"), carry_bytes=budget)
    assert [c.files for c in again] == [c.files for c in carried]  # earlier carry directories are replaced
    with pytest.raises(PackError, match="more than the carry budget"):
        spread_pack(tmp_path / "pack", str(tmp_path / "other-"), carry_bytes=3000)
    (tmp_path / "mine-1").mkdir()
    (tmp_path / "mine-1" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="holds other files"):
        spread_pack(tmp_path / "pack", str(tmp_path / "mine-"), carry_bytes=budget)
    assert (tmp_path / "mine-1" / "notes.txt").exists()


# --------------------------------------------------------------------------------------------------- light imports


def test_pack_reading_needs_no_minari(tmp_path):
    write_pack(flat_dataset(), tmp_path / "pack")
    code = f"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "minari" or name.startswith("minari.") or name == "h5py":
            raise ImportError("blocked " + name)
sys.meta_path.insert(0, Block())
from yoeo_policies.cli import _load_dataset
data = _load_dataset("pack:{tmp_path / 'pack'}", download=False)
assert "minari" not in sys.modules and "h5py" not in sys.modules
print(data.sha256())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True).stdout
    assert out.strip() == flat_dataset().sha256()


# --------------------------------------------------------------------------------------------------- CLI


def test_load_dataset_accepts_pack_prefix_and_a_pack_directory(tmp_path):
    dataset = dict_dataset()
    write_pack(dataset, tmp_path / "pack")
    assert_same(dataset, _load_dataset(f"pack:{tmp_path / 'pack'}", download=False))
    assert_same(dataset, _load_dataset(str(tmp_path / "pack"), download=False))
    with pytest.raises(PackMissingFileError):
        _load_dataset(f"pack:{tmp_path / 'missing'}", download=False)


def test_cli_pack_and_train_from_the_pack(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    dataset = flat_dataset()
    write_minari_dataset(dataset, "testing/hopper-pack-v0")
    out = tmp_path / "pack"
    assert main(["datasets", "pack", "testing/hopper-pack-v0", "--out", str(out), "--part-mib", "1"]) == 0
    printed = capsys.readouterr().out
    assert "part-00000.safetensors" in printed and "bytes" in printed and dataset.sha256() in printed
    assert describe_pack(out).sha256 == dataset.sha256()

    assert main(["datasets", "pack", "testing/hopper-pack-v0", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err

    run = tmp_path / "run"
    assert main(["train", "--dataset", f"pack:{out}", "--out", str(run), "--device", "cpu",
                 "--value-steps", "2", "--q-steps", "2"]) == 0
    assert json.loads((run / "checkpoint" / "config.json").read_text())["env_id"] == "Hopper-v5"
    capsys.readouterr()

    (out / "part-00000.safetensors").write_bytes(b"broken")
    assert main(["train", "--dataset", f"pack:{out}", "--out", str(tmp_path / "run2"), "--device", "cpu",
                 "--value-steps", "2", "--q-steps", "2"]) == 2
    assert "part-00000.safetensors has 6 bytes" in capsys.readouterr().err


def test_cli_pack_with_carry_dirs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    import h5py

    rng = np.random.default_rng(0)
    with h5py.File("hopper.hdf5", "w") as f:
        f["observations"] = rng.normal(size=(40000, 11)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(40000, 3)).astype(np.float32)
        f["rewards"] = rng.normal(size=40000).astype(np.float32)
        f["terminals"] = np.eye(1, 40000, 9999, dtype=bool)[0]
        f["timeouts"] = np.eye(1, 40000, 39999, dtype=bool)[0]
    assert main(["datasets", "pack", "hopper.hdf5", "--out", "pack", "--carry-dirs", ".carry/hop-",
                 "--carry-mib", "1"]) == 0
    printed = capsys.readouterr().out
    assert "call 1: carry [\".carry/hop-1\"]" in printed and "call 3: carry" in printed
    assert "mkdir -p /tmp/packs/pack && cp .carry/hop-2/* /tmp/packs/pack/" in printed
    assert "--dataset pack:/tmp/packs/pack" in printed
    for k in (1, 2, 3):
        assert sum(f.stat().st_size for f in Path(f".carry/hop-{k}").iterdir()) <= 1 << 20
    merged = Path("merged")
    merged.mkdir()
    for k in (1, 2, 3):
        for f in Path(f".carry/hop-{k}").iterdir():
            shutil.copy(f, merged / f.name)
    assert read_pack(merged).sha256() == read_pack("pack").sha256()

    assert main(["datasets", "pack", "hopper.hdf5", "--out", "pack2", "--carry-dirs", "c-", "--part-mib", "2",
                 "--carry-mib", "1"]) == 2
    assert "could not be carried" in capsys.readouterr().err
    assert main(["datasets", "pack", "hopper.hdf5", "--out", "pack2", "--carry-mib", "1"]) == 2
    assert "--carry-mib needs --carry-dirs" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------- generated ids


GENERATED = "yoeo-gen/hopper/packtest-v0"


def pack_recipe(manifest, *, size, seed, device, progress, work_dir) -> EpisodeDataset:
    """A recipe for ``test_cli_pack_of_a_generated_dataset``: the flat test dataset cut to ``size``."""
    data = flat_dataset(seed)
    return EpisodeDataset(data.episodes[:2], env_id="Hopper-v5", dataset_id=manifest.dataset_id)


def test_cli_pack_of_a_generated_dataset_checks_its_sha256(tmp_path, capsys, monkeypatch):
    from evaluation.reference import D4RL_REFERENCES
    from yoeo_policies.generation import (BehaviourPolicy, DatasetManifest, generate_dataset, load_manifest,
                                          register_recipe, save_manifest, unregister_recipe)

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    register_recipe("testing.pack", "test_data_pack:pack_recipe", replace=True)
    try:
        manifests = tmp_path / "manifests"
        manifest = DatasetManifest(
            dataset_id=GENERATED, family="testing", env_id="Hopper-v5", recipe="testing.pack",
            description="two episodes for the pack tests",
            behaviour_policy=BehaviourPolicy(description="random numbers", source="tests/test_data_pack.py"),
            seed=0, target_transitions=87, params={}, reference=D4RL_REFERENCES["Hopper-v5"].to_dict())
        save_manifest(manifest, manifests / "testing" / "hopper-packtest-v0.json")
        generate_dataset(GENERATED, manifests=manifests, work_dir=tmp_path / "work", progress=False, record=True)
        sha = load_manifest(manifests / "testing" / "hopper-packtest-v0.json").generated.sha256

        args = ["datasets", "pack", GENERATED, "--out", str(tmp_path / "pack"), "--manifests", str(manifests)]
        assert main(args) == 0
        assert f"sha256 {sha}" in capsys.readouterr().out
        assert read_pack(tmp_path / "pack").sha256() == sha

        import minari

        storage = minari.load_dataset(GENERATED).storage  # the record stored with the data, as if the data changed
        extra = dict(storage.metadata["yoeo_metadata"])
        extra["generation"] = {**extra["generation"], "sha256": "0" * 64}
        storage.update_metadata({"yoeo_metadata": extra})
        assert main([*args[:3], "--out", str(tmp_path / "pack2"), *args[5:]]) == 2
        assert "0" * 64 in capsys.readouterr().err and not (tmp_path / "pack2").exists()
    finally:
        unregister_recipe("testing.pack")


def test_cli_pack_assembles_a_generated_dataset_from_its_parts(tmp_path, capsys, monkeypatch):
    """``--from``: medium-expert from medium and expert on a machine that has only those; the concatenation must
    have the manifest's sha256 (right parts, right order), else nothing is written."""
    from evaluation.reference import D4RL_REFERENCES
    from yoeo_policies.generation import (BehaviourPolicy, DatasetManifest, assemble_generated, generate_dataset,
                                          load_generated, load_manifest, register_recipe, save_manifest,
                                          unregister_recipe)

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    register_recipe("testing.pack", "test_data_pack:pack_recipe", replace=True)
    try:
        manifests = tmp_path / "manifests"
        path = manifests / "testing" / "hopper-packtest-v0.json"
        save_manifest(DatasetManifest(
            dataset_id=GENERATED, family="testing", env_id="Hopper-v5", recipe="testing.pack",
            description="two episodes for the pack tests",
            behaviour_policy=BehaviourPolicy(description="random numbers", source="tests/test_data_pack.py"),
            seed=0, target_transitions=87, params={}, reference=D4RL_REFERENCES["Hopper-v5"].to_dict()), path)
        generate_dataset(GENERATED, manifests=manifests, work_dir=tmp_path / "work", progress=False, record=True)
        whole = load_generated(GENERATED, manifests=manifests)
        first, second = (EpisodeDataset([ep], env_id="Hopper-v5", dataset_id=f"part{k}")
                         for k, ep in enumerate(whole.episodes))
        write_pack(first, tmp_path / "first")
        write_pack(second, tmp_path / "second")

        out = tmp_path / "assembled"
        assert main(["datasets", "pack", GENERATED, "--from", f"pack:{tmp_path / 'first'}",
                     f"pack:{tmp_path / 'second'}", "--out", str(out), "--manifests", str(manifests)]) == 0
        sha = load_manifest(path).generated.sha256
        assert f"sha256 {sha}" in capsys.readouterr().out
        assembled = read_pack(out)
        assert assembled.sha256() == sha and assembled.dataset_id == GENERATED
        assert [p["dataset_id"] for p in assembled.metadata["assembled_from"]] == ["part0", "part1"]

        swapped = tmp_path / "swapped"
        assert main(["datasets", "pack", GENERATED, "--from", f"pack:{tmp_path / 'second'}",
                     f"pack:{tmp_path / 'first'}", "--out", str(swapped), "--manifests", str(manifests)]) == 2
        err = capsys.readouterr().err
        assert "these are not the parts it is made of" in err and sha in err and not swapped.exists()
        with pytest.raises(ValueError, match="is Hopper-v5 data"):
            assemble_generated(GENERATED, [EpisodeDataset(first.episodes, env_id="Walker2d-v5")],
                               manifests=manifests)
        with pytest.raises(ValueError, match="give the datasets"):
            assemble_generated(GENERATED, [], manifests=manifests)
    finally:
        unregister_recipe("testing.pack")


def split_recipe(manifest, *, size, seed, device, progress, work_dir) -> EpisodeDataset:
    """``testing.split``: episode 0 (``first``), episode 1 (``second``) or both (``whole``) of the flat dataset;
    ``params["shift"]`` moves the observations, as data generated with other package versions differ a little."""
    data = flat_dataset(seed)
    episodes = {"first": data.episodes[:1], "second": data.episodes[1:2], "whole": data.episodes[:2]}
    shift = float(manifest.params.get("shift", 0.0))
    chosen = [Episode(ep.observations + np.float32(shift), ep.actions, ep.rewards, ep.terminations, ep.truncations)
              for ep in episodes[manifest.params["which"]]]
    return EpisodeDataset(chosen, env_id="Hopper-v5", dataset_id=manifest.dataset_id)


def save_split_manifests(manifests: Path) -> dict[str, str]:
    """Manifests of ``first``, ``second`` and ``whole`` (which lists the other two as its parts); returns the ids."""
    from evaluation.reference import D4RL_REFERENCES
    from yoeo_policies.generation import BehaviourPolicy, DatasetManifest, save_manifest

    whole = flat_dataset(0)
    sizes = {"first": len(whole.episodes[0]), "second": len(whole.episodes[1])}
    sizes["whole"] = sizes["first"] + sizes["second"]
    ids = {which: f"yoeo-gen/hopper/split{which}-v0" for which in sizes}
    for which, size in sizes.items():
        save_manifest(DatasetManifest(
            dataset_id=ids[which], family="testing", env_id="Hopper-v5", recipe="testing.split",
            description=f"the {which} of the flat test dataset",
            behaviour_policy=BehaviourPolicy(description="random numbers", source="tests/test_data_pack.py"),
            target_transitions=size, params={"which": which},
            parts=[ids["first"], ids["second"]] if which == "whole" else [],
            reference=D4RL_REFERENCES["Hopper-v5"].to_dict()), manifests / "testing" / f"hopper-split{which}-v0.json")
    return ids


def test_generate_assembles_a_dataset_from_its_local_parts(tmp_path, monkeypatch, capsys):
    """With its listed parts stored locally (same seed), a dataset is their concatenation rather than a second
    run of the recipe: the same sha256 as the recipe gives, in a fraction of the time; otherwise the recipe runs."""
    import shutil

    from yoeo_policies.generation import generate_dataset, register_recipe, unregister_recipe

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    register_recipe("testing.split", "test_data_pack:split_recipe", replace=True)
    try:
        manifests = tmp_path / "manifests"
        ids = save_split_manifests(manifests)
        kwargs = dict(manifests=manifests, work_dir=tmp_path / "work", progress=False)
        with pytest.raises(ValueError, match="splitfirst-v0 is not stored locally"):
            generate_dataset(ids["whole"], from_parts=True, **kwargs)
        for which in ("first", "second"):
            generate_dataset(ids[which], **kwargs)

        assembled = generate_dataset(ids["whole"], **kwargs).record
        assert [p["dataset_id"] for p in assembled.recipe_stats["assembled_from"]] == [ids["first"], ids["second"]]
        recipe = generate_dataset(ids["whole"], from_parts=False, overwrite=True, **kwargs).record
        assert "assembled_from" not in recipe.recipe_stats and recipe.sha256 == assembled.sha256

        other_seed = generate_dataset(ids["whole"], seed=1, overwrite=True, **kwargs).record
        assert "assembled_from" not in other_seed.recipe_stats and other_seed.sha256 != assembled.sha256
        with pytest.raises(ValueError, match="made with seed 0, this run uses seed 1"):
            generate_dataset(ids["whole"], seed=1, overwrite=True, from_parts=True, **kwargs)

        assert main(["datasets", "generate", ids["whole"], "--overwrite", "--manifests", str(manifests),
                     "--work-dir", str(tmp_path / "work"), "--no-progress"]) == 0
        out = capsys.readouterr().out
        assert f"assembled from the local {ids['first']} + {ids['second']}" in out and assembled.sha256 in out
        assert main(["datasets", "generate", ids["whole"], "--overwrite", "--run-recipe", "--manifests",
                     str(manifests), "--work-dir", str(tmp_path / "work"), "--no-progress"]) == 0
        assert "assembled from" not in capsys.readouterr().out

        shutil.rmtree(tmp_path / "minari" / ids["second"])
        assert "assembled_from" not in generate_dataset(ids["whole"], overwrite=True, **kwargs).record.recipe_stats
    finally:
        unregister_recipe("testing.split")


def test_assembly_of_other_generations_of_the_listed_parts(tmp_path, monkeypatch, capsys):
    """Parts regenerated elsewhere (other floats) concatenate to another generation of the whole: accepted when
    they are, in order, checked generations of the parts its manifest lists, refused in another order or when
    a part's data differ from the record stored with them."""
    from yoeo_policies.generation import (ChecksumMismatchError, assemble_generated, generate_dataset,
                                          load_generated, register_recipe, unregister_recipe)

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    register_recipe("testing.split", "test_data_pack:split_recipe", replace=True)
    try:
        manifests = tmp_path / "manifests"
        whole = flat_dataset(0)
        ids = save_split_manifests(manifests)
        for which in ("whole", "first", "second"):  # the recipe, not an assembly: the parts are not there yet
            generate_dataset(ids[which], manifests=manifests, work_dir=tmp_path / "work", progress=False,
                             record=True)
        for which in ("first", "second"):  # regenerated "elsewhere": the manifests keep the reference records
            path = manifests / "testing" / f"hopper-split{which}-v0.json"
            shifted = json.loads(path.read_text())
            shifted["params"]["shift"] = 1e-3
            path.write_text(json.dumps(shifted))
            generate_dataset(ids[which], manifests=manifests, work_dir=tmp_path / "work", progress=False,
                             overwrite=True)
        first, second = (load_generated(ids[which], manifests=manifests) for which in ("first", "second"))
        assert first.metadata["matches_manifest"] is False

        assembled = assemble_generated(ids["whole"], [first, second], manifests=manifests)
        assert assembled.metadata["matches_manifest"] is False
        assert assembled.sha256() != load_generated(ids["whole"], manifests=manifests).sha256()
        assert [p["sha256"] for p in assembled.metadata["assembled_from"]] == [first.sha256(), second.sha256()]
        np.testing.assert_allclose(assembled.episodes[1].observations, whole.episodes[1].observations + 1e-3,
                                   rtol=1e-6)

        with pytest.raises(ChecksumMismatchError, match="lists its parts as .* in this order"):
            assemble_generated(ids["whole"], [second, first], manifests=manifests)
        changed = EpisodeDataset([Episode(ep.observations * 2, ep.actions, ep.rewards, ep.terminations,
                                          ep.truncations) for ep in second.episodes],
                                 env_id="Hopper-v5", dataset_id=ids["second"], metadata=dict(second.metadata))
        with pytest.raises(ChecksumMismatchError, match="is not a checked generation"):
            assemble_generated(ids["whole"], [first, changed], manifests=manifests)

        out = tmp_path / "whole-pack"
        assert main(["datasets", "pack", ids["whole"], "--from", ids["first"], ids["second"], "--out", str(out),
                     "--manifests", str(manifests)]) == 0
        assert "another generation than the manifest's record" in capsys.readouterr().out
        assert read_pack(out).sha256() == assembled.sha256()
    finally:
        unregister_recipe("testing.split")

