"""FrankaKitchen-v1 evaluation for a D4RL score: the four-task env, its choice from the policy, the score's
normalisation and its refusal for other task sets, and Dict observations end to end on the gymnasium backend."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

import evaluation
from evaluation.api import choose_task, policy_task_kwargs
from evaluation.policy import PolicyAdapter, PolicyMismatchError
from evaluation.reference import D4RL_REFERENCES
from evaluation.results import EpisodeRecord, EvaluationResult
from evaluation.tasks import get_task
from evaluation.tasks.kitchen import D4RL_KITCHEN_TASKS, KITCHEN_TASKS, FrankaKitchen
from kitchen_support import Recording, tiny_policy

FOUR = list(D4RL_KITCHEN_TASKS)


def test_policy_adapter_is_81_numbers_of_the_four_task_dict() -> None:
    policy = tiny_policy()
    assert policy.adapter.flat_dim == 81
    assert PolicyAdapter(policy, "p").reads_dict
    assert not PolicyAdapter(lambda obs: obs, "flat").reads_dict


def test_choose_task_defaults_and_policy_inference() -> None:
    task, notes = choose_task("kitchen", None, [])
    assert task.make_kwargs == {"tasks_to_complete": FOUR} and notes == []

    task, notes = choose_task("FrankaKitchen-v1", None, [("bc", tiny_policy())])
    assert task.make_kwargs == {"tasks_to_complete": FOUR}
    assert "bc" in notes[0] and "layout" in notes[0]

    two, _ = choose_task("kitchen", None, [("two", tiny_policy(["kettle", "microwave"]))])
    assert two.make_kwargs == {"tasks_to_complete": ["microwave", "kettle"]}

    declared = {"tasks_to_complete": list(KITCHEN_TASKS), "max_episode_steps": 280}
    by_metadata = SimpleNamespace(metadata={"env_kwargs": declared})
    by_dataset = SimpleNamespace(dataset=SimpleNamespace(metadata={"env_kwargs": declared}))
    for policy, where in ((by_metadata, "metadata"), (by_dataset, "dataset")):
        kwargs, found = policy_task_kwargs(policy, "kitchen")
        assert kwargs == {"tasks_to_complete": list(KITCHEN_TASKS)} and where in found  # only the task's kwargs
        task, _ = choose_task("kitchen", None, [("p", policy), ("flat", lambda obs: obs)])
        assert set(task.tasks) == set(KITCHEN_TASKS)
    assert policy_task_kwargs(by_metadata, "hopper") is None

    with pytest.raises(ValueError, match="different"):
        choose_task("kitchen", None, [("a", tiny_policy()), ("b", by_metadata)])
    # explicit kwargs win; a flat policy trained on other tasks is noted
    task, notes = choose_task("kitchen", {"tasks_to_complete": FOUR}, [("p", by_metadata)])
    assert task.make_kwargs == {"tasks_to_complete": FOUR} and "'p' was trained with" in notes[0]

    with pytest.raises(ValueError, match="need a task name"):
        choose_task(FrankaKitchen(), {"tasks_to_complete": FOUR}, [])
    with pytest.raises(ValueError, match="takes none"):
        get_task("hopper", tasks_to_complete=FOUR)
    with pytest.raises(ValueError, match="does not take"):
        get_task("kitchen", remove_task_when_completed=False)


def test_dict_policy_refused_where_the_env_gives_other_leaves() -> None:
    adapter = PolicyAdapter(tiny_policy(), "bc")
    adapter.check_spaces(FrankaKitchen())
    with pytest.raises(PolicyMismatchError, match="task_kwargs=.*microwave") as excinfo:
        adapter.check_spaces(FrankaKitchen(KITCHEN_TASKS))
    assert "achieved_goal/hinge cabinet" in str(excinfo.value)
    with pytest.raises(PolicyMismatchError, match="flat observations"):
        adapter.check_spaces(get_task("hopper"))


def test_d4rl_score_of_a_four_task_result() -> None:
    """D4RL's kitchen score: 100 * tasks completed / 4."""
    reference = D4RL_REFERENCES["FrankaKitchen-v1"]
    records = [EpisodeRecord(episode=i, seed=i, episode_return=r, length=280, terminated=r == 4.0,
                             truncated=r < 4.0, success=r == 4.0) for i, r in enumerate([4.0, 3.0, 1.0, 0.0])]
    result = EvaluationResult(task="FrankaKitchen-v1", policy="p", backend="gymnasium", device="cpu", seed=0,
                              max_episode_steps=280, records=records, references=[reference], timing={},
                              env_kwargs={"tasks_to_complete": FOUR})
    assert result.score() == 50.0
    data = result.to_dict()
    assert [e["scores"]["d4rl"] for e in data["episodes"]] == [100.0, 75.0, 25.0, 0.0]
    assert data["env_kwargs"] == {"tasks_to_complete": FOUR} and data["scores_not_applicable"] == {}
    assert data["summary"]["success_rate"] == 0.25


def test_gymnasium_dict_policy_end_to_end(tmp_path) -> None:
    """The policy gets the four-task env's Dict (81 numbers after its adapter), reset states included; the
    results carry the tasks and a D4RL score out of 4."""
    recording = Recording(tiny_policy())
    out = tmp_path / "results.json"
    result = evaluation.evaluate(recording, "FrankaKitchen-v1", episodes=3, backend="gymnasium", seed=5,
                                 vectorization="sync", num_envs=2, max_episode_steps=4, progress=False, output=out)
    assert [r.length for r in result.records] == [4, 4, 4]
    first = recording.inputs[1]
    assert set(first) == {"observation", "achieved_goal", "desired_goal"}
    assert set(first["achieved_goal"]) == set(first["desired_goal"]) == set(FOUR)
    flat = recording.flat_inputs()
    assert len(flat) == 8 and all(x.shape == (2, 81) for x in flat)  # 2 sub-envs, 4 + 4 steps

    env = FrankaKitchen().make_env()
    for row, seed in ((0, 5), (1, 6)):
        np.testing.assert_array_equal(flat[0][row], recording.adapter(env.reset(seed=seed)[0]))
    np.testing.assert_array_equal(flat[4][0], recording.adapter(env.reset(seed=7)[0]))  # episode 2 on sub-env 0

    data = json.loads(out.read_text())
    assert data["env_kwargs"] == {"tasks_to_complete": FOUR}
    assert data["summary"]["scores"]["d4rl"]["reference"]["max_return"] == 4.0
    assert result.score() == 0.0 and data["scores_not_applicable"] == {}


def test_gymnasium_flat_policy_gets_the_observation_entry() -> None:
    seen: list[np.ndarray] = []

    def flat_policy(obs):
        seen.append(obs)
        return np.zeros((len(obs), 9))

    result = evaluation.evaluate(flat_policy, "kitchen", episodes=2, backend="gymnasium", vectorization="sync",
                                 max_episode_steps=3, progress=False)
    assert all(isinstance(obs, np.ndarray) and obs.shape == (2, 59) for obs in seen)
    assert result.env_kwargs == {"tasks_to_complete": FOUR} and result.score() == 0.0


def test_other_task_sets_report_no_d4rl_score(tmp_path) -> None:
    out = tmp_path / "seven.json"
    result = evaluation.evaluate(lambda obs: np.zeros((len(obs), 9)), "FrankaKitchen-v1", episodes=2,
                                 backend="gymnasium", vectorization="sync", max_episode_steps=3, progress=False,
                                 task_kwargs={"tasks_to_complete": list(KITCHEN_TASKS)}, output=out)
    data = json.loads(out.read_text())
    assert data["env_kwargs"] == {"tasks_to_complete": list(KITCHEN_TASKS)}
    assert "d4rl" not in data["summary"]["scores"] and "d4rl" in data["scores_not_applicable"]
    assert "microwave, kettle, light switch, slide cabinet" in data["scores_not_applicable"]["d4rl"]
    assert any(note.startswith("d4rl score not applicable") for note in data["notes"])
    assert "d4rl score not applicable" in result.table()
    with pytest.raises(ValueError, match="no d4rl score"):
        result.score()
