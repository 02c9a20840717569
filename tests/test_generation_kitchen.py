"""The FrankaKitchen recipes on tiny sizes (CPU): the scripted controller completes each target subtask, the complete
recipe's rewards are the env's new completions, partial and mixed hold the task mixtures they claim, and bad input
is refused with a clear error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from yoeo_policies.data import DictFlattenAdapter, load_minari
from yoeo_policies.generation import RECIPES, find_manifest, generate_dataset, get_recipe
from yoeo_policies.generation import kitchen as K

TARGETS = K.TARGET_TASKS


@pytest.fixture(scope="module")
def env():
    env = K.make_kitchen_env()
    yield env
    env.close()


@pytest.fixture(scope="module")
def adapter(env):
    return DictFlattenAdapter.from_space(env.observation_space)


def tiny(kind: str):
    return find_manifest(f"yoeo-gen/kitchen/{kind}-v0").tiny_manifest()


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory):
    """The tiny complete dataset, made through ``generate_dataset`` into a scratch Minari root."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        result = generate_dataset(tiny("complete"), progress=False, work_dir=root / "work")
        reloaded = load_minari(result.record.minari_id)
    return result, reloaded


@pytest.fixture(scope="module")
def undirected(tmp_path_factory):
    work = tmp_path_factory.mktemp("work")
    return {kind: get_recipe(f"kitchen.{kind}")(tiny(kind), size=None, seed=0, device="cpu", progress=False,
                                                work_dir=work)
            for kind in ("partial", "mixed")}


def completion_order(adapter: DictFlattenAdapter, episode) -> list[str]:
    """The tasks (of the seven) an episode's observations bring into the env's completion region, in order. The
    object joints come from the ``observation`` entry (noise below 1e-4), the full qpos rebuilt from it."""
    leaves = adapter.unflatten(episode.observations)
    obs = np.asarray(leaves["observation"], dtype=np.float64)
    qpos = np.concatenate([obs[:, :9], obs[:, 18:39]], axis=1)
    order: list[str] = []
    for row in qpos:
        for task in ("bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave",
                     "kettle"):
            if task not in order and K.task_completed(task, row):
                order.append(task)
    return order


def recomputed_rewards(adapter: DictFlattenAdapter, episode) -> np.ndarray:
    """The env's reward from the stored observations alone: target tasks newly inside the completion region,
    judged on the noise-free ``achieved_goal`` (what FrankaKitchen-v1 rewards)."""
    leaves = adapter.unflatten(episode.observations)
    remaining = set(leaves["achieved_goal"])
    rewards = []
    for t in range(1, len(episode.observations)):
        done = {task for task in remaining
                if np.linalg.norm(leaves["achieved_goal"][task][t].astype(np.float64)
                                  - leaves["desired_goal"][task][t]) < 0.3}
        remaining -= done
        rewards.append(float(len(done)))
    return np.array(rewards)


# --------------------------------------------------------------------------------------------------- controller


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("task", TARGETS)
def test_controller_completes_each_target_subtask(adapter, task, seed):
    env = K.make_kitchen_env([task])
    try:
        controller = K.ScriptedKitchenController(env, K.HumanNoise(), max_attempts=1)
        result = K.record_demonstration(env, controller, DictFlattenAdapter.from_space(env.observation_space),
                                        [task], reset_seed=seed, rng=np.random.default_rng(seed), max_steps=200)
    finally:
        env.close()
    assert result.completed == (task,), f"{task} (seed {seed}) completed {result.completed}"
    assert result.env_completions == (task,)
    assert result.episode.terminal and float(result.episode.rewards.sum()) == 1.0
    assert result.given_up == () and result.planning_failures == ()


def test_complete_plan_rewards_are_the_env_completions(env, adapter):
    controller = K.ScriptedKitchenController(env, K.HumanNoise())
    result = K.record_demonstration(env, controller, adapter, TARGETS, reset_seed=3, rng=np.random.default_rng(3))
    episode = result.episode
    assert result.performed_plan and result.env_completions == TARGETS
    np.testing.assert_array_equal(episode.rewards, [len(done) for done in result.step_completions])
    assert [task for done in result.step_completions for task in done] == list(TARGETS)
    assert episode.terminal and not episode.truncations[-1] and len(episode) <= 280
    assert result.step_completions[-1], "the episode ends on the step that completes the last target"
    np.testing.assert_array_equal(recomputed_rewards(adapter, episode), episode.rewards)


def test_demonstrations_are_functions_of_their_seeds(env, adapter):
    def run(reset_seed: int, style_seed: int):
        controller = K.ScriptedKitchenController(env, K.HumanNoise())
        return K.record_demonstration(env, controller, adapter, ["light switch"], reset_seed=reset_seed,
                                      rng=np.random.default_rng(style_seed), max_steps=30).episode

    first, again, other = run(5, 7), run(5, 7), run(5, 8)
    np.testing.assert_array_equal(first.actions, again.actions)
    np.testing.assert_array_equal(first.observations, again.observations)
    assert not np.array_equal(first.actions, other.actions)


# --------------------------------------------------------------------------------------------------- recipes


def test_registered_recipes():
    for kind in ("complete", "partial", "mixed"):
        assert RECIPES[f"kitchen.{kind}"] == f"yoeo_policies.generation.kitchen:generate_{kind}"
        manifest = find_manifest(f"yoeo-gen/kitchen/{kind}-v0")
        assert manifest.env_id == "FrankaKitchen-v1" and manifest.params["tasks_to_complete"] == list(TARGETS)
        assert manifest.reference["min_return"] == 0.0 and manifest.reference["max_return"] == 4.0


def test_tiny_complete_recipe(complete_run, adapter):
    result, reloaded = complete_run
    data = result.dataset
    assert data.num_transitions == 300 and data.env_id == "FrankaKitchen-v1" and data.obs_dim == adapter.flat_dim
    assert reloaded.sha256() == result.record.sha256
    finished = [ep for ep in data if ep.terminal or ep.truncations[-1]]
    assert finished, "the tiny run holds at least one whole demonstration"
    for episode in data:
        np.testing.assert_array_equal(recomputed_rewards(adapter, episode), episode.rewards)
        order = completion_order(adapter, episode)
        assert order == list(TARGETS[: len(order)])
    for episode in finished:
        assert episode.terminal and not episode.truncations[-1]
        assert float(episode.rewards.sum()) == 4.0 and completion_order(adapter, episode) == list(TARGETS)
    last = data[len(data) - 1]
    if not any(last is episode for episode in finished):
        assert not last.terminal and not last.truncations[-1], "an episode cut by the size is neither"
    stats = result.record.recipe_stats
    assert stats["observation_adapter"] == adapter.to_json()
    assert result.record.normalised_score == pytest.approx(100 * result.record.mean_return / 4)


def test_tiny_mixed_never_completes_all_targets(undirected, adapter):
    data = undirected["mixed"]
    assert data.num_transitions == 560
    sequences: dict[str, int] = {}
    for i, episode in enumerate(data):
        order = completion_order(adapter, episode)
        sequences[" > ".join(order) or "(none)"] = sequences.get(" > ".join(order) or "(none)", 0) + 1
        assert not set(TARGETS) <= set(order), f"mixed episode {i} completed all four targets: {order}"
        assert not episode.terminal
        assert set(order) <= set(K.SCRIPTED_TASKS)
        np.testing.assert_array_equal(recomputed_rewards(adapter, episode), episode.rewards)
        if episode.truncations[-1]:
            assert len(episode) == 280 and order, "a finished undirected episode runs to the time limit"
    assert sequences == data.metadata["completed_sequences"]
    assert data.metadata["episodes_completing_all_targets"] == 0


def test_tiny_partial_holds_solutions_and_other_tasks(undirected, adapter):
    data = undirected["partial"]
    orders = [completion_order(adapter, episode) for episode in data]
    full = [i for i, order in enumerate(orders) if order == list(TARGETS)]
    assert full, f"no partial episode solves the task: {orders}"
    for i in full:
        assert data[i].terminal and float(data[i].rewards.sum()) == 4.0
    others = [order for order in orders if order and order != list(TARGETS)]
    assert others and all(not set(TARGETS) <= set(order) for order in others)
    assert any(set(order) - set(TARGETS) for order in others), "undirected episodes do other tasks too"
    assert data.metadata["episodes_completing_all_targets"] == len(full)


# --------------------------------------------------------------------------------------------------- errors


def test_controller_refuses_bad_input(env):
    controller = K.ScriptedKitchenController(env)
    obs, _ = env.reset(seed=0)
    with pytest.raises(RuntimeError, match="call reset"):
        controller.act(obs["observation"])
    with pytest.raises(ValueError, match="unknown task"):
        controller.reset(obs["observation"], ["microwave", "dishwasher"], np.random.default_rng(0))
    with pytest.raises(ValueError, match="appears twice"):
        controller.reset(obs["observation"], ["kettle", "kettle"], np.random.default_rng(0))
    with pytest.raises(ValueError, match="59 numbers"):
        controller.reset(obs["observation"][:30], ["kettle"], np.random.default_rng(0))
    with pytest.raises(ValueError, match="max_attempts"):
        K.ScriptedKitchenController(env, max_attempts=0)
    with pytest.raises(ValueError, match="unknown kitchen task"):
        K.task_completed("dishwasher", np.zeros(30))


def test_noise_and_plan_settings_are_checked():
    with pytest.raises(ValueError, match="unknown noise setting"):
        K.HumanNoise.from_dict({"tremor": 1.0})
    with pytest.raises(ValueError, match="speed_range"):
        K.HumanNoise(speed_range=(1.2, 0.9))
    with pytest.raises(ValueError, match="action_correlation"):
        K.HumanNoise.from_dict({"action_correlation": 1.0})
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown plan kind"):
        K.sample_task_plans("random", 1, rng)
    with pytest.raises(ValueError, match="tasks_per_episode"):
        K.sample_task_plans("undirected", 1, rng, tasks_per_episode=0)
    with pytest.raises(ValueError, match="contains all the targets"):
        K.sample_task_plans("undirected", 1, rng, pool=TARGETS, tasks_per_episode=4)
    plans = K.sample_task_plans("undirected", 50, rng)
    assert all(len(p) == 4 and len(set(p)) == 4 and not set(TARGETS) <= set(p) for p in plans)


@pytest.mark.parametrize(
    ("kind", "change", "message"),
    [
        ("complete", {"env_id": "AdroitHandDoor-v1"}, "make FrankaKitchen-v1 data"),
        ("complete", {"params": {"speed": 2}}, "unknown kitchen recipe parameter"),
        ("mixed", {"params": {"full_sequence_fraction": 0.5}}, "partial recipe only"),
        ("partial", {"params": {"tasks_to_complete": ["microwave", "oven"]}}, "unknown task"),
        ("complete", {"params": {"max_episode_steps": 0}}, "max_episode_steps"),
        ("mixed", {"params": {"noise": {"jitter": 1}}}, "unknown noise setting"),
    ],
)
def test_recipes_refuse_bad_manifests(kind, change, message, tmp_path):
    manifest = dataclasses.replace(tiny(kind), **change)
    with pytest.raises(ValueError, match=message):
        get_recipe(f"kitchen.{kind}")(manifest, size=None, seed=0, device="cpu", progress=False, work_dir=tmp_path)


def test_recipe_refuses_empty_size(tmp_path):
    with pytest.raises(ValueError, match="size must be >= 1"):
        K.generate_complete(tiny("complete"), size=0, seed=0, device="cpu", progress=False, work_dir=tmp_path)


def test_generated_kitchen_dataset_keeps_its_dict_adapter(tmp_path, monkeypatch):
    """The written dataset records the Dict flattening, so policies trained on it take FrankaKitchen's Dict
    observations (an identity adapter would make them expect a flat vector)."""
    from yoeo_policies.generation import generate_dataset, load_generated

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    generate_dataset("yoeo-gen/kitchen/complete-tiny-v0", progress=False, work_dir=tmp_path / "work")
    data = load_generated("yoeo-gen/kitchen/complete-tiny-v0")
    assert data.adapter["type"] != "identity", data.adapter
    assert data.obs_dim == 81
