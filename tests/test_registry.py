"""Policy registry: ids, atomic publish, checksums, latest pointer, results and model card, load_policy, the Hub."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation.reference import D4RL_REFERENCES
from evaluation.results import EpisodeRecord, EvaluationResult
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.checkpoint import MODEL_FILE, CheckpointError, CheckpointMetadata, save_checkpoint
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data.episodes import EpisodeDataset, from_arrays
from yoeo_policies.policies import ActorPolicy, Critic, NonParametricPolicy, policies_from_learner
from yoeo_policies.registry import (
    HubUnavailableError,
    InvalidEvalResultsError,
    InvalidPolicyIdError,
    PolicyId,
    PolicyNotFoundError,
    ReadOnlyRegistryError,
    Registry,
    RegistryIntegrityError,
    RevisionExistsError,
    default_registry_dir,
    load_policy,
    parse_policy_id,
    push_to_hub,
    shipped_registry_dir,
)
from yoeo_policies.registry import loader as registry_loader
from yoeo_policies.registry.model_card import to_yaml

OBS_DIM, ACT_DIM = 11, 3  # Hopper-v5
OBS_SPACE = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)


def small_learner(seed: int = 0) -> YOEOLearner:
    config = YOEOConfig(seed=seed)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim, config.value.num_cosines = 8, 8
    config.value.ensemble_size, config.action_value.ensemble_size = 2, 2
    config.nonparametric.num_neighbours = 5
    torch.manual_seed(seed)
    return YOEOLearner(OBS_DIM, ACT_DIM, config)


def toy_dataset(seed: int = 0, episodes: int = 3, steps: int = 30) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    return from_arrays(
        [rng.standard_normal((steps + 1, OBS_DIM)) for _ in range(episodes)],
        [rng.uniform(-1, 1, (steps, ACT_DIM)).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal(steps) for _ in range(episodes)],
        [np.zeros(steps, bool) for _ in range(episodes)],
        [np.r_[np.zeros(steps - 1, bool), True] for _ in range(episodes)],
        dataset_id="toy-hopper-v0", env_id="Hopper-v5",
    )


def make_checkpoint(directory: Path, seed: int = 0) -> Path:
    metadata = CheckpointMetadata(env_id="Hopper-v5", observation_space=OBS_SPACE, action_space=ACTION_SPACE,
                                  training={"stage1_steps": 3, "stage2_steps": 3})
    return save_checkpoint(directory, small_learner(seed), metadata)


def evaluation_result(returns=(120.0, 480.0, 905.5), task: str = "Hopper-v5", seed: int = 7) -> EvaluationResult:
    records = [EpisodeRecord(episode=i, seed=seed + i, episode_return=r, length=40 + i, terminated=True,
                             truncated=False) for i, r in enumerate(returns)]
    return EvaluationResult(task=task, policy="yoeo-actor", backend="gymnasium", device="cpu", seed=seed,
                            max_episode_steps=1000, records=records, references=[D4RL_REFERENCES[task]],
                            timing={"init_s": 0.1, "run_s": 0.5, "total_s": 0.6})


def observations(n: int = 8) -> np.ndarray:
    return np.random.default_rng(1).standard_normal((n, OBS_DIM))


@pytest.fixture(autouse=True)
def isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private user registry, the Hub switched off, and huggingface_hub (if installed) offline on a tmp cache."""
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "user-registry"))
    monkeypatch.delenv("YOEO_ALLOW_HUB", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    try:
        import huggingface_hub.constants as hub_constants
    except ImportError:
        pass
    else:
        monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True)
        monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    return tmp_path / "user-registry"


@pytest.fixture()
def checkpoint(tmp_path: Path) -> Path:
    return make_checkpoint(tmp_path / "run" / "checkpoint")


# --------------------------------------------------------------------------------------------------- ids


@pytest.mark.parametrize("text, expected", [
    ("org/name", PolicyId("org", "name", None)),
    ("org/name@r3", PolicyId("org", "name", "r3")),
    ("Farama-Minari/yoeo_hopper.medium-v2@v1.0", PolicyId("Farama-Minari", "yoeo_hopper.medium-v2", "v1.0")),
])
def test_policy_ids_parse_and_print_back(text: str, expected: PolicyId) -> None:
    pid = parse_policy_id(text)
    assert pid == expected and str(pid) == text and pid.repo_id == text.split("@")[0]


@pytest.mark.parametrize("text, problem", [
    ("", "empty"),
    ("../etc", r"'\.\.' is a relative path component"),
    ("org/..", r"'\.\.' is a relative path component"),
    ("org/a..b", r"contains '\.\.'"),
    ("org/name@..", "revision"),
    ("/abs/path", "absolute path"),
    ("C:\\x/y", "absolute path"),
    ("~/x", "home-directory"),
    ("name", "no '/'"),
    ("org/", "name is empty"),
    ("/name", "absolute path"),
    ("org//name", "more than one '/'"),
    ("a/b/c", "more than one '/'"),
    ("org/na me", "' '"),
    ("org/na$me", r"'\$'"),
    ("org\\x/y", r"'\\\\'"),
    ("org/name\n", r"'\\n'"),
    ("org/-name", "start and end with a letter or a digit"),
    (".hidden/name", "start and end"),
    ("org/name@", "revision after '@' is empty"),
    ("org/name@a@b", "more than one '@'"),
    ("org/name@../x", r"contains '\.\.'"),
    ("org/" + "n" * 97, "at most 96"),
])
def test_unsafe_or_malformed_ids_are_refused_with_the_reason(text: str, problem: str) -> None:
    with pytest.raises(InvalidPolicyIdError, match=problem):
        parse_policy_id(text)


def test_unsafe_ids_and_revisions_are_refused_by_publish(checkpoint: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    with pytest.raises(InvalidPolicyIdError):
        registry.publish(checkpoint, "../../escape")
    with pytest.raises(InvalidPolicyIdError, match="revision"):
        registry.publish(checkpoint, "org/name", revision="../r1")
    with pytest.raises(ValueError, match="'latest' names the newest revision"):
        registry.publish(checkpoint, "org/name", revision="latest")
    assert not isolated.exists() or not any(isolated.rglob("*.safetensors"))


# --------------------------------------------------------------------------------------------------- publish / resolve


def test_publish_resolve_round_trip_gives_identical_actions(checkpoint: Path, isolated: Path) -> None:
    original = ActorPolicy.from_pretrained(checkpoint)
    registry = Registry(isolated)
    entry = registry.publish(checkpoint.parent, "yoeo/hopper-toy")  # a training output directory works too
    assert str(entry.id) == "yoeo/hopper-toy@r1" and entry.latest and entry.task == "Hopper-v5"
    assert entry.score_mean is None and entry.eval_results is None and entry.model_card.is_file()
    assert (entry.path / MODEL_FILE).read_bytes() == (checkpoint / MODEL_FILE).read_bytes()
    manifest = json.loads((entry.path / "manifest.json").read_text())
    assert set(manifest["files"]) == {"config.json", MODEL_FILE, "README.md"}
    for name, record in manifest["files"].items():
        assert record["sha256"] == hashlib.sha256((entry.path / name).read_bytes()).hexdigest()
    assert not [p.name for p in entry.path.parent.iterdir() if p.name.endswith(".tmp")]  # no staging left

    resolved = registry.resolve("yoeo/hopper-toy")
    assert resolved == entry
    obs = observations()
    loaded = load_policy("yoeo/hopper-toy")  # the user registry comes from YOEO_REGISTRY_DIR
    assert isinstance(loaded, ActorPolicy)
    np.testing.assert_array_equal(loaded.act(obs), original.act(obs))
    critic = load_policy("yoeo/hopper-toy@r1", kind="critic")
    assert isinstance(critic, Critic)
    np.testing.assert_array_equal(critic.q_values(obs, original.act(obs)),
                                  Critic.from_pretrained(checkpoint).q_values(obs, original.act(obs)))


def test_nonparametric_kind_is_recorded_and_used_by_auto(tmp_path: Path, isolated: Path) -> None:
    dataset = toy_dataset()
    _, nonparametric, _ = policies_from_learner(small_learner(), dataset, "Hopper-v5", OBS_SPACE, ACTION_SPACE)
    directory = nonparametric.save_pretrained(tmp_path / "np-ckpt")
    entry = Registry(isolated).publish(directory, "yoeo/np", policy_kind="nonparametric")
    assert entry.policy_kind == "nonparametric" and entry.dataset == "toy-hopper-v0"
    loaded = load_policy("yoeo/np", dataset=dataset)
    assert isinstance(loaded, NonParametricPolicy)
    np.testing.assert_array_equal(loaded.act(observations()), nonparametric.act(observations()))
    assert isinstance(load_policy("yoeo/np", kind="actor"), ActorPolicy)
    with pytest.raises(ValueError, match="only apply to kind='nonparametric'"):
        load_policy("yoeo/np", kind="actor", dataset=dataset)
    with pytest.raises(ValueError, match="unknown policy kind 'best'"):
        load_policy("yoeo/np", kind="best")
    with pytest.raises(ValueError, match="unknown policy kind"):
        Registry(isolated).publish(directory, "yoeo/np", policy_kind="sac")


@pytest.mark.parametrize("damage", ["flip-model-byte", "edit-results", "truncate-config", "delete-card",
                                    "add-file", "swap-manifest-id"])
def test_tampered_entries_are_refused(checkpoint: Path, isolated: Path, damage: str) -> None:
    registry = Registry(isolated)
    entry = registry.publish(checkpoint, "yoeo/hopper-toy", evaluation_result())
    if damage == "flip-model-byte":
        data = bytearray((entry.path / MODEL_FILE).read_bytes())
        data[len(data) // 2] ^= 0x01
        (entry.path / MODEL_FILE).write_bytes(bytes(data))
        expected = "model.safetensors has sha256 .* records"
    elif damage == "edit-results":
        results = json.loads(entry.eval_results.read_text())
        results["summary"]["scores"]["d4rl"]["mean"] = 99.0
        entry.eval_results.write_text(json.dumps(results))
        expected = "eval_results.json has .*(bytes|sha256)"
    elif damage == "truncate-config":
        path = entry.path / "config.json"
        path.write_bytes(path.read_bytes()[:-10])
        expected = "config.json has .* bytes"
    elif damage == "delete-card":
        entry.model_card.unlink()
        expected = "README.md is missing"
    elif damage == "add-file":
        (entry.path / "extra.bin").write_bytes(b"x")
        expected = r"does not list: \['extra.bin'\]"
    else:
        manifest_path = entry.path / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        manifest["id"] = "other/policy"
        manifest_path.write_text(json.dumps(manifest))
        expected = "describes other/policy@r1"
    with pytest.raises(RegistryIntegrityError, match=expected) as error:
        registry.resolve("yoeo/hopper-toy@r1")
    assert isinstance(error.value, CheckpointError)
    with pytest.raises(RegistryIntegrityError):
        load_policy("yoeo/hopper-toy")


def test_a_damaged_source_checkpoint_is_not_published(checkpoint: Path, isolated: Path) -> None:
    data = bytearray((checkpoint / MODEL_FILE).read_bytes())
    data[-1] ^= 0xFF
    (checkpoint / MODEL_FILE).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="refusing to publish"):
        Registry(isolated).publish(checkpoint, "yoeo/broken")
    assert Registry(isolated).entries() == []
    with pytest.raises(CheckpointError, match="config.json is missing"):
        Registry(isolated).publish(checkpoint.parent.parent, "yoeo/broken")


def test_published_revisions_are_never_overwritten(checkpoint: Path, tmp_path: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    first = registry.publish(checkpoint, "yoeo/hopper-toy", revision="v1")
    before = {p.name: p.read_bytes() for p in first.path.iterdir()}
    other = make_checkpoint(tmp_path / "other", seed=5)
    with pytest.raises(RevisionExistsError, match="yoeo/hopper-toy@v1 is already published"):
        registry.publish(other, "yoeo/hopper-toy", revision="v1")
    with pytest.raises(RevisionExistsError):
        registry.publish(other, "yoeo/hopper-toy@v1")
    assert {p.name: p.read_bytes() for p in first.path.iterdir()} == before
    assert registry.revisions("yoeo/hopper-toy") == ["v1"]
    assert not [p for p in first.path.parent.iterdir() if p.name.endswith(".tmp")]
    with pytest.raises(ValueError, match="names revision 'v1' but revision='v2'"):
        registry.publish(other, "yoeo/hopper-toy@v1", revision="v2")


def test_auto_revisions_and_the_latest_pointer(checkpoint: Path, tmp_path: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    other = make_checkpoint(tmp_path / "other", seed=5)
    assert registry.publish(checkpoint, "yoeo/p").revision == "r1"
    assert registry.publish(other, "yoeo/p").revision == "r2"
    assert registry.publish(checkpoint, "yoeo/p", revision="r7").revision == "r7"
    assert registry.publish(other, "yoeo/p").revision == "r8"
    pointer = isolated / "yoeo" / "p" / "latest"
    assert pointer.read_text().strip() == "r8"
    assert registry.resolve("yoeo/p").revision == "r8" and registry.resolve("yoeo/p@latest").revision == "r8"
    assert registry.resolve("yoeo/p@r1").revision == "r1"
    assert [e.revision for e in registry.entries()] == ["r1", "r2", "r7", "r8"]
    assert [e.revision for e in registry.entries() if e.latest] == ["r8"]
    assert [str(e.id) for e in registry.entries(latest_only=True)] == ["yoeo/p@r8"]
    obs = observations()
    np.testing.assert_array_equal(load_policy("yoeo/p").act(obs), ActorPolicy.from_pretrained(other).act(obs))
    np.testing.assert_array_equal(load_policy("yoeo/p@r7").act(obs),
                                  ActorPolicy.from_pretrained(checkpoint).act(obs))
    registry.publish(checkpoint, "yoeo/p", revision="v2")  # an explicit name becomes the latest too
    assert registry.resolve("yoeo/p").revision == "v2"
    # a publisher that died between its rename and the pointer update: the newest revision is the latest
    pointer.unlink()
    assert registry.resolve("yoeo/p").revision == "v2"
    # a staging directory left by a publisher that died is cleaned up by the next publish
    stale = isolated / "yoeo" / "p" / ".r9.dead.tmp"
    stale.mkdir()
    (stale / MODEL_FILE).write_bytes(b"partial")
    assert registry.publish(checkpoint, "yoeo/p").revision == "r9" and not stale.exists()
    with pytest.raises(PolicyNotFoundError, match="has revisions r1, r2, r7, r8, v2, r9 but not 'r3'"):
        registry.resolve("yoeo/p@r3")


def test_concurrent_publishers_get_distinct_revisions(checkpoint: Path, isolated: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    registry = Registry(isolated)
    with ThreadPoolExecutor(4) as pool:
        revisions = list(pool.map(lambda _: registry.publish(checkpoint, "yoeo/p").revision, range(4)))
    assert sorted(revisions) == ["r1", "r2", "r3", "r4"]
    # numbering, publication sequence and the latest pointer all come from inside one lock
    assert registry.revisions("yoeo/p") == ["r1", "r2", "r3", "r4"]
    assert [json.loads((isolated / "yoeo" / "p" / r / "manifest.json").read_text())["sequence"]
            for r in ("r1", "r2", "r3", "r4")] == [1, 2, 3, 4]
    assert registry.resolve("yoeo/p").revision == "r4"


# --------------------------------------------------------------------------------------------------- results, card


def test_eval_results_and_attach_results_make_a_new_revision(checkpoint: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    bare = registry.publish(checkpoint, "yoeo/hopper-toy")
    result = evaluation_result()
    scored = registry.attach_results("yoeo/hopper-toy@r1", result)
    assert scored.revision == "r2" and scored.derived_from == "yoeo/hopper-toy@r1" and scored.latest
    assert (scored.path / MODEL_FILE).read_bytes() == (bare.path / MODEL_FILE).read_bytes()
    assert registry.resolve("yoeo/hopper-toy@r1").eval_results is None  # r1 untouched
    assert not (bare.path / "eval_results.json").exists()

    summary = result.summary
    d4rl = summary["scores"]["d4rl"]
    assert scored.score_mean == pytest.approx(d4rl["mean"]) and scored.score_std == pytest.approx(d4rl["std"])
    assert scored.score_sem == pytest.approx(d4rl["stderr"]) and scored.episodes == 3
    assert scored.mean_return == pytest.approx(np.mean([120.0, 480.0, 905.5]))
    stored = scored.read_eval_results()
    assert [(e["seed"], e["return"]) for e in stored["episodes"]] == [(7, 120.0), (8, 480.0), (9, 905.5)]
    assert stored["summary"]["scores"]["d4rl"]["reference"]["source"] == D4RL_REFERENCES["Hopper-v5"].source
    assert stored["backend"] == "gymnasium" and "mujoco" in stored["versions"]
    assert stored["policy_id"] == "yoeo/hopper-toy@r2" and scored.date == stored["date"]
    assert stored["checkpoint_files"][MODEL_FILE]["sha256"] == \
        hashlib.sha256((scored.path / MODEL_FILE).read_bytes()).hexdigest()
    # the mapping form (a file from evaluate(..., output=...)) is accepted as well
    from_file = registry.publish(checkpoint, "yoeo/hopper-toy", json.loads(json.dumps(result.to_dict())))
    assert from_file.score_mean == pytest.approx(scored.score_mean)


@pytest.mark.parametrize("case, message", [
    ("other-task", "for task 'Walker2d-v5' but the checkpoint's environment is 'Hopper-v5'"),
    ("bad-mean", "summary.return.mean is 1.0 but the episodes' returns average"),
    ("bad-score", r"summary.scores.d4rl.mean is 1.0 but the episodes' scores average"),
    ("missing-summary", "lack 'summary'"),
    ("count", "summary.episodes is 3 but 2 episode records"),
    ("several", "hold 2 evaluations"),
    ("nan", "not finite JSON"),
    ("not-results", "must be an EvaluationResult"),
])
def test_malformed_results_are_refused_before_anything_is_written(checkpoint: Path, isolated: Path, case: str,
                                                                    message: str) -> None:
    data = evaluation_result().to_dict()
    if case == "other-task":
        data = evaluation_result(task="Walker2d-v5").to_dict()
    elif case == "bad-mean":
        data["summary"]["return"]["mean"] = 1.0
    elif case == "bad-score":
        data["summary"]["scores"]["d4rl"]["mean"] = 1.0
    elif case == "missing-summary":
        del data["summary"]
    elif case == "count":
        data["episodes"] = data["episodes"][:2]
    elif case == "several":
        data = {"results": [data, data]}
    elif case == "nan":
        data["episodes"][0]["return"] = float("nan")
    else:
        data = [1, 2, 3]
    with pytest.raises(InvalidEvalResultsError, match=message):
        Registry(isolated).publish(checkpoint, "yoeo/hopper-toy", data)
    assert Registry(isolated).entries() == []


def _front_matter(card: str) -> str:
    assert card.startswith("---\n")
    return card.split("---\n", 2)[1]


def test_model_card_front_matter_carries_a_model_index(checkpoint: Path, isolated: Path) -> None:
    yaml = pytest.importorskip("yaml", reason="parsing the model card's YAML needs PyYAML (a huggingface_hub "
                                              "dependency; install yoeo-policies[hub])")
    entry = Registry(isolated).publish(checkpoint, "yoeo/hopper-toy", evaluation_result())
    card = entry.model_card.read_text()
    meta = yaml.safe_load(_front_matter(card))
    assert meta["library_name"] == "yoeo-policies" and "Hopper-v5" in meta["tags"]
    (index,) = meta["model-index"]
    assert index["name"] == "yoeo/hopper-toy@r1"
    (result,) = index["results"]
    assert result["task"]["type"] == "reinforcement-learning"
    assert result["dataset"]["config"] == "Hopper-v5"
    metrics = {m["type"]: m for m in result["metrics"]}
    assert metrics["d4rl_normalized_score"]["value"] == pytest.approx(entry.score_mean, abs=1e-3)
    assert metrics["d4rl_normalized_score"]["args"]["episodes"] == 3
    assert metrics["mean_reward"]["value"] == pytest.approx(entry.mean_return, abs=1e-3)
    assert "| d4rl normalised score |" in card and "D4RL d4rl/infos.py" in card

    try:
        from huggingface_hub import metadata_load
        from huggingface_hub.repocard_data import model_index_to_eval_results
    except ImportError:
        return
    name, results = model_index_to_eval_results(metadata_load(entry.model_card)["model-index"])
    assert name == "yoeo/hopper-toy@r1"
    by_type = {r.metric_type: r for r in results}
    assert by_type["d4rl_normalized_score"].metric_value == pytest.approx(entry.score_mean, abs=1e-3)
    assert by_type["mean_reward"].dataset_name == "Hopper-v5" or by_type["mean_reward"].dataset_type


def test_model_card_without_results_has_no_model_index(checkpoint: Path, isolated: Path) -> None:
    yaml = pytest.importorskip("yaml", reason="parsing the model card's YAML needs PyYAML")
    card = Registry(isolated).publish(checkpoint, "yoeo/bare").model_card.read_text()
    assert "model-index" not in yaml.safe_load(_front_matter(card)) and "Not evaluated yet" in card


def test_hand_written_yaml_round_trips_awkward_values() -> None:
    yaml = pytest.importorskip("yaml", reason="checking the YAML emitter needs PyYAML")
    data = {"plain": "text", "quote": 'say "hi": yes', "colon": "a: b", "unicode": "Düsseldorf — π",
            "newline": "one\ntwo", "yes": "no", "empty": "", "none": None, "int": -3, "small": 1e-05,
            "big": 1.5e20, "bool": True, "list": ["a", 1, 2.5, {"k": [1, {"deep": "x"}]}], "empty_list": [],
            "empty_map": {}, "weird key!": 1}
    assert yaml.safe_load(to_yaml(data)) == data
    with pytest.raises(ValueError, match="non-finite"):
        to_yaml({"x": float("inf")})


# --------------------------------------------------------------------------------------------------- load_policy


def test_load_policy_resolution_order(tmp_path: Path, isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    obs = observations()
    shipped_dir = tmp_path / "shipped"
    monkeypatch.setattr(registry_loader, "shipped_registry_dir", lambda: shipped_dir)
    user_ckpt = make_checkpoint(tmp_path / "user-ckpt", seed=1)
    shipped_ckpt = make_checkpoint(tmp_path / "shipped-ckpt", seed=2)
    local_run = make_checkpoint(tmp_path / "cwd" / "yoeo" / "shared" / "checkpoint", seed=3).parent
    actions = {name: ActorPolicy.from_pretrained(path).act(obs)
               for name, path in (("user", user_ckpt), ("shipped", shipped_ckpt), ("local", local_run / "checkpoint"))}

    Registry(shipped_dir).publish(shipped_ckpt, "yoeo/shared")
    Registry(shipped_dir).publish(shipped_ckpt, "yoeo/only-shipped")
    Registry(shipped_dir).publish(shipped_ckpt, "yoeo/shared", revision="old")
    Registry(isolated).publish(user_ckpt, "yoeo/shared")

    np.testing.assert_array_equal(load_policy("yoeo/shared").act(obs), actions["user"])  # user before shipped
    np.testing.assert_array_equal(load_policy("yoeo/only-shipped").act(obs), actions["shipped"])
    np.testing.assert_array_equal(load_policy("yoeo/shared@old").act(obs), actions["shipped"])
    location = registry_loader.locate_policy("yoeo/shared@old")
    assert location.source == "shipped" and str(location.policy_id) == "yoeo/shared@old"
    np.testing.assert_array_equal(load_policy(local_run).act(obs), actions["local"])  # a training output dir
    monkeypatch.chdir(tmp_path / "cwd")  # an existing directory wins over a registry id of the same spelling
    np.testing.assert_array_equal(load_policy("yoeo/shared").act(obs), actions["local"])
    assert registry_loader.locate_policy("yoeo/shared").source == "directory"
    other_registry = tmp_path / "explicit-registry"
    Registry(other_registry).publish(shipped_ckpt, "yoeo/elsewhere")
    np.testing.assert_array_equal(load_policy("yoeo/elsewhere", registry_dir=other_registry).act(obs),
                                  actions["shipped"])

    with pytest.raises(PolicyNotFoundError) as error:
        load_policy("yoeo/missing@r2")
    message = str(error.value)
    for place in ("directory yoeo/missing@r2: does not exist", f"registry {isolated}: no policy yoeo/missing",
                  f"read-only registry {shipped_dir}: no policy yoeo/missing", "Hugging Face Hub: not searched"):
        assert place in message
    with pytest.raises(PolicyNotFoundError, match=r"no policy '\./nowhere/at/all'.*not a policy id"):
        load_policy("./nowhere/at/all")


def test_default_registry_dir_follows_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "mine"))
    assert default_registry_dir() == tmp_path / "mine"
    monkeypatch.delenv("YOEO_REGISTRY_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_registry_dir() == tmp_path / "xdg" / "yoeo-policies" / "registry"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_registry_dir() == tmp_path / "home" / ".cache" / "yoeo-policies" / "registry"


def test_the_shipped_registry_is_read_only_and_a_readme_alone_lists_nothing(checkpoint: Path,
                                                                           tmp_path: Path) -> None:
    shipped = Registry(shipped_registry_dir(), read_only=True)
    assert shipped_registry_dir() == Path(__file__).parent.parent / "yoeo_policies" / "pretrained"
    readme = shipped_registry_dir() / "README.md"
    assert readme.is_file() and "manifest.json" in readme.read_text()
    for entry in shipped.entries():  # whatever is shipped must verify
        assert shipped.resolve(entry.id) == entry
    with pytest.raises(ReadOnlyRegistryError, match="read-only"):
        shipped.publish(checkpoint, "yoeo/x")
    with pytest.raises(ReadOnlyRegistryError, match="read-only"):
        shipped.attach_results("yoeo/x", evaluation_result())
    only_readme = tmp_path / "empty-shipped"
    only_readme.mkdir()
    shutil.copy(readme, only_readme / "README.md")
    assert Registry(only_readme, read_only=True).entries() == []
    with pytest.raises(PolicyNotFoundError, match="no policy yoeo/x"):
        Registry(only_readme, read_only=True).resolve("yoeo/x")


def test_load_policy_is_exported_lazily() -> None:
    import subprocess

    code = ("import sys, yoeo_policies; assert 'yoeo_policies.registry' not in sys.modules; "
            "from yoeo_policies import load_policy; assert 'yoeo_policies.registry' in sys.modules; "
            "print(load_policy.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parent.parent)
    assert out.stdout.strip() == "yoeo_policies.registry.loader"


# --------------------------------------------------------------------------------------------------- the Hub


def test_the_hub_is_not_contacted_unless_enabled(checkpoint: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    monkeypatch.setattr(registry_loader, "download_snapshot", lambda pid: calls.append(str(pid)))
    with pytest.raises(PolicyNotFoundError, match=r"Hub: not searched \(disabled; pass allow_hub=True or set "
                                                  r"YOEO_ALLOW_HUB=1\)"):
        load_policy("someone/on-the-hub")
    monkeypatch.setenv("YOEO_ALLOW_HUB", "0")
    with pytest.raises(PolicyNotFoundError, match="not searched"):
        load_policy("someone/on-the-hub")
    with pytest.raises(PolicyNotFoundError, match="not searched"):
        load_policy("someone/on-the-hub", allow_hub=False)
    monkeypatch.setenv("YOEO_ALLOW_HUB", "perhaps")
    with pytest.raises(ValueError, match="YOEO_ALLOW_HUB='perhaps' is neither true"):
        load_policy("someone/on-the-hub")
    assert calls == []


def test_an_enabled_hub_without_huggingface_hub_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # import huggingface_hub raises ImportError
    with pytest.raises(HubUnavailableError, match=r"pip install 'yoeo-policies\[hub\]'"):
        load_policy("someone/on-the-hub", allow_hub=True)
    monkeypatch.setenv("YOEO_ALLOW_HUB", "1")
    with pytest.raises(HubUnavailableError):
        load_policy("someone/on-the-hub")


class OfflineHub:
    """Stands in for ``huggingface_hub.HfApi``: "uploads" into the local Hugging Face cache, laid out as a real
    download leaves it (blobs + snapshot symlinks + refs), so that the real ``snapshot_download`` reads it back
    with ``HF_HUB_OFFLINE=1``. No network."""

    calls: list[tuple[str, dict]] = []

    def __init__(self, token: str | None = None) -> None:
        self.token = token

    @staticmethod
    def _repo(repo_id: str) -> Path:
        import huggingface_hub.constants as constants

        return Path(constants.HF_HUB_CACHE) / f"models--{repo_id.replace('/', '--')}"

    def create_repo(self, repo_id: str, **kwargs) -> None:
        OfflineHub.calls.append(("create_repo", {"repo_id": repo_id, **kwargs}))

    def upload_folder(self, *, repo_id: str, folder_path: str, ignore_patterns=None, **kwargs) -> SimpleNamespace:
        OfflineHub.calls.append(("upload_folder", {"repo_id": repo_id, "folder_path": folder_path,
                                                   "ignore_patterns": ignore_patterns, "token": self.token}))
        folder, repo = Path(folder_path), self._repo(repo_id)
        files = sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))
        commit = hashlib.sha1(b"".join(p.name.encode() + p.read_bytes() for p in files)).hexdigest()
        snapshot = repo / "snapshots" / commit
        snapshot.mkdir(parents=True)
        (repo / "blobs").mkdir(exist_ok=True)
        for path in [*files, None]:
            data = path.read_bytes() if path is not None else b"*.safetensors filter=lfs\n"
            blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
            blob.write_bytes(data)
            link = snapshot / (path.relative_to(folder).as_posix() if path is not None else ".gitattributes")
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(os.path.relpath(blob, link.parent))
        (repo / "refs").mkdir(exist_ok=True)
        (repo / "refs" / "main").write_text(commit)
        return SimpleNamespace(oid=commit, commit_url=f"https://huggingface.co/{repo_id}/commit/{commit}")

    def create_tag(self, repo_id: str, *, tag: str, revision: str | None = None, **kwargs) -> None:
        OfflineHub.calls.append(("create_tag", {"repo_id": repo_id, "tag": tag, "revision": revision}))
        (self._repo(repo_id) / "refs" / tag).write_text(revision)


def test_push_and_pull_through_an_offline_hub(checkpoint: Path, tmp_path: Path, isolated: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    huggingface_hub = pytest.importorskip("huggingface_hub", reason="Hub tests need huggingface_hub "
                                                                    "(pip install 'yoeo-policies[hub]')")
    monkeypatch.setattr(huggingface_hub, "HfApi", OfflineHub)
    OfflineHub.calls = []
    registry = Registry(isolated)
    registry.publish(checkpoint, "yoeo/hopper-toy", evaluation_result(), policy_kind="actor")
    pushed = push_to_hub("yoeo/hopper-toy", token="hf_test")
    assert pushed["repo_id"] == "yoeo/hopper-toy" and pushed["revision"] == "r1"
    assert [c[0] for c in OfflineHub.calls] == ["create_repo", "upload_folder", "create_tag"]
    assert OfflineHub.calls[1][1]["token"] == "hf_test" and OfflineHub.calls[2][1]["tag"] == "r1"
    with pytest.raises(PolicyNotFoundError, match="not published locally"):
        push_to_hub("yoeo/never-published")

    obs = observations()
    expected = ActorPolicy.from_pretrained(checkpoint).act(obs)
    shutil.rmtree(isolated)  # only the Hub has it now
    with pytest.raises(PolicyNotFoundError, match="not searched"):
        load_policy("yoeo/hopper-toy@r1")
    np.testing.assert_array_equal(load_policy("yoeo/hopper-toy@r1", allow_hub=True).act(obs), expected)
    monkeypatch.setenv("YOEO_ALLOW_HUB", "1")
    location = registry_loader.locate_policy("yoeo/hopper-toy")  # no revision: the Hub's main
    assert location.source == "hub" and str(location.policy_id) == "yoeo/hopper-toy@r1"
    assert location.policy_kind == "actor" and (location.path / ".gitattributes").exists()
    np.testing.assert_array_equal(load_policy("yoeo/hopper-toy").act(obs), expected)

    with pytest.raises(PolicyNotFoundError, match=r"Hugging Face Hub: yoeo/hopper-toy at revision r5: "
                                                  r"LocalEntryNotFoundError"):
        load_policy("yoeo/hopper-toy@r5")
    # a corrupted blob in the Hub cache is caught by the manifest
    model = location.path / MODEL_FILE
    blob = model.resolve()
    data = bytearray(blob.read_bytes())
    data[100] ^= 0x01
    blob.write_bytes(bytes(data))
    with pytest.raises(RegistryIntegrityError, match="model.safetensors has sha256"):
        load_policy("yoeo/hopper-toy@r1")


def test_prune_keeps_the_newest_revisions_and_never_reuses_names(checkpoint: Path, tmp_path: Path,
                                                                 isolated: Path) -> None:
    registry = Registry(isolated)
    other = make_checkpoint(tmp_path / "other", seed=5)
    for source in (checkpoint, other, checkpoint):
        registry.publish(source, "yoeo/p")
    registry.publish(other, "yoeo/q")
    assert registry.prune(dry_run=True) == ["yoeo/p@r1", "yoeo/p@r2"]
    assert registry.revisions("yoeo/p") == ["r1", "r2", "r3"]
    assert registry.prune(["yoeo/p"], keep=2) == ["yoeo/p@r1"]
    assert registry.prune() == ["yoeo/p@r2"]
    assert registry.revisions("yoeo/p") == ["r3"] and registry.revisions("yoeo/q") == ["r1"]
    obs = observations()
    np.testing.assert_array_equal(load_policy("yoeo/p").act(obs), ActorPolicy.from_pretrained(checkpoint).act(obs))
    with pytest.raises(PolicyNotFoundError, match="has revisions r3 but not 'r1'"):
        registry.resolve("yoeo/p@r1")
    assert registry.publish(other, "yoeo/p").revision == "r4"
    # the revision the latest pointer names stays even when it is not the newest published
    (isolated / "yoeo" / "p" / "latest").write_text("r3\n")
    assert registry.prune(["yoeo/p"]) == [] and registry.revisions("yoeo/p") == ["r3", "r4"]
    assert not [p for p in (isolated / "yoeo" / "p").iterdir() if p.name.endswith(".tmp")]
    # an explicitly named newest revision: the highest rN stays, so the next automatic name is still new
    registry.publish(checkpoint, "yoeo/q", revision="v2")
    assert registry.prune(["yoeo/q"]) == [] and registry.publish(checkpoint, "yoeo/q").revision == "r2"


def test_prune_refuses_bad_input_and_read_only_registries(checkpoint: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    registry.publish(checkpoint, "yoeo/p")
    registry.publish(checkpoint, "yoeo/p")
    with pytest.raises(ValueError, match="keep must be an integer >= 1"):
        registry.prune(keep=0)
    with pytest.raises(PolicyNotFoundError, match="no policy yoeo/absent"):
        registry.prune(["yoeo/absent"])
    read_only = Registry(isolated, read_only=True)
    assert read_only.prune(dry_run=True) == ["yoeo/p@r1"]
    with pytest.raises(ReadOnlyRegistryError):
        read_only.prune()
    assert registry.revisions("yoeo/p") == ["r1", "r2"]


def test_differences_from_defaults_name_what_a_run_changed_from_the_defaults() -> None:
    import dataclasses

    from yoeo_policies.bc import BCConfig
    from yoeo_policies.config import YOEOConfig
    from yoeo_policies.registry.model_card import configuration_line, differences_from_defaults

    def yoeo(dataset_id: str, config: YOEOConfig) -> dict:
        return {"algorithm": "yoeo", "dataset": {"id": dataset_id}, "yoeo_config": dataclasses.asdict(config)}

    medium_expert = "yoeo-gen/hopper/medium-expert-v0"
    assert differences_from_defaults(yoeo(medium_expert, YOEOConfig.for_dataset(medium_expert))) == []
    line = configuration_line(yoeo(medium_expert, YOEOConfig.for_dataset(medium_expert)))
    assert line == "- configuration: the paper's defaults for its dataset"
    # lambda = 0.1 is the paper's value for a medium dataset, not for medium-expert
    assert differences_from_defaults(yoeo(medium_expert, YOEOConfig())) == [("action_value.regularizer_weight", 0.1)]
    changed = YOEOConfig(capture="none", seed=3, compile_losses=False)
    changed.action_value.regularizer_weight = 1.0
    changed.value.steps = 50_000
    assert differences_from_defaults(yoeo("yoeo-gen/hopper/expert-v0", changed)) == [
        ("value.steps", 50_000), ("action_value.regularizer_weight", 1.0)]
    line = configuration_line({"algorithm": "bc", "bc_config": dataclasses.asdict(BCConfig(steps=5, seed=2))})
    assert line == "- configuration, where it differs from BC's defaults: `steps` 5"
    assert differences_from_defaults({"algorithm": "yoeo"}) is None


def test_published_card_lists_the_configuration(checkpoint: Path, isolated: Path) -> None:
    config = json.loads((checkpoint / "config.json").read_text())
    card = Registry(isolated).publish(checkpoint, "yoeo/hopper-toy").model_card.read_text()
    (line,) = [ln for ln in card.splitlines() if ln.startswith("- configuration")]
    hidden = config["yoeo_config"]["value"]["hidden"]
    assert hidden != [256, 256] and f"`value.hidden` {json.dumps(hidden)}" in line
    assert "capture" not in line and "`value.steps`" not in line  # the toy keeps the default steps
