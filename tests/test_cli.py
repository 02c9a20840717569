"""The `yoeo` entry point end to end with tiny budgets."""

from __future__ import annotations

import json

from yoeo_policies.cli import main
from yoeo_policies.registry import Registry, shipped_registry_dir


def test_train_demo_runs_end_to_end(tmp_path, capsys):
    code = main(["train-demo", "--out", str(tmp_path), "--transitions", "300", "--steps", "6",
                 "--episodes", "2", "--device", "cpu"])
    assert code == 0
    out = capsys.readouterr().out
    assert "yoeo-actor" in out and "yoeo-nonparametric" in out and "d4rl score" in out
    results = json.loads((tmp_path / "eval_results.json").read_text())
    assert "yoeo-actor" in json.dumps(results)
    assert (tmp_path / "checkpoint" / "model.safetensors").exists()


def test_quickstart_evaluates_the_shipped_pretrained_policy_and_its_baseline(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "empty-user-registry"))
    code = main(["quickstart", "--out", str(tmp_path), "--episodes", "2"])
    assert code == 0
    out = capsys.readouterr().out
    assert "yoeo-actor" in out and "bc" in out and "Hopper-v5" in out
    shipped = Registry(shipped_registry_dir(), read_only=True)
    yoeo, bc = shipped.find("yoeo/hopper-medium-gen"), shipped.find("yoeo/hopper-medium-gen-bc")
    assert f"published: {yoeo.id} (nonparametric)" in out and f"published: {bc.id} (bc)" in out
    summary = yoeo.read_eval_results()["suite"]["summary"]
    assert (f"by policy: actor {summary['actor']['mean']:.1f}, nonparametric {summary['nonparametric']['mean']:.1f}"
            in out)
    results = json.loads((tmp_path / "eval_results.json").read_text())
    assert [r["summary"]["episodes"] for r in results["results"]] == [2, 2]


def test_quickstart_names_a_missing_policy(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "empty-user-registry"))
    assert main(["quickstart", "--policy", "yoeo/no-such-policy", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "yoeo/no-such-policy" in capsys.readouterr().err


def test_train_then_evaluate_from_the_command_line(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--dataset", "synthetic:hopper:300", "--out", str(run), "--device", "cpu",
                 "--value-steps", "4", "--q-steps", "4"]) == 0
    written = json.loads((run / "train_config.json").read_text())
    assert written["yoeo"]["value"]["steps"] == 4
    assert written["compiled_losses"] is False  # 4 steps on the CPU: compiling would cost more than it saves
    assert written["compiled_gathers"] is False and written["weight_grad_splits"] == 1  # GPU-only step options
    assert written["yoeo"]["weight_grad_splits"] == "auto"
    capsys.readouterr()
    results = tmp_path / "eval.json"
    assert main(["evaluate", str(run), "--episodes", "2", "--backend", "gymnasium", "--out", str(results)]) == 0
    assert "Hopper-v5" in capsys.readouterr().out
    assert results.exists()


def test_bad_dataset_is_a_clear_error(tmp_path, capsys):
    code = main(["train", "--dataset", str(tmp_path / "missing.hdf5"), "--out", str(tmp_path / "x")])
    assert code == 2
    err = capsys.readouterr().err
    assert "missing.hdf5" in err


def test_env_id_given_on_the_command_line_is_recorded_in_the_checkpoint(tmp_path, capsys):
    """A D4RL HDF5 file names no env; ``--env-id`` must reach the checkpoint so that evaluation finds the task."""
    import h5py
    import numpy as np

    rng = np.random.default_rng(0)
    path = tmp_path / "hopper.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(200, 11)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(200, 3)).astype(np.float32)
        f["rewards"] = rng.normal(size=200).astype(np.float32)
        f["terminals"] = np.eye(1, 200, 99, dtype=bool)[0]
        f["timeouts"] = np.eye(1, 200, 199, dtype=bool)[0]
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(path), "--env-id", "Hopper-v5", "--out", str(run), "--device", "cpu",
                 "--value-steps", "2", "--q-steps", "2"]) == 0
    assert json.loads((run / "checkpoint" / "config.json").read_text())["env_id"] == "Hopper-v5"
    assert json.loads((run / "train_config.json").read_text())["env_id"] == "Hopper-v5"
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "1", "--backend", "gymnasium"]) == 0
    assert "Hopper-v5" in capsys.readouterr().out


def test_dataset_spaces_use_the_env_kwargs_the_dataset_records():
    """Kitchen data of the four D4RL tasks: the checkpoint's spaces are those of that env, not of the bare one."""
    import numpy as np

    from yoeo_policies.cli import dataset_spaces
    from yoeo_policies.data.episodes import Episode, EpisodeDataset

    tasks = ["microwave", "kettle", "light switch", "slide cabinet"]
    episode = Episode(np.zeros((2, 3)), np.zeros((1, 9)), np.zeros(1), np.zeros(1, bool), np.ones(1, bool))
    four = EpisodeDataset([episode], env_id="FrankaKitchen-v1", metadata={
        "env_kwargs": {"tasks_to_complete": tasks, "max_episode_steps": 280}})
    observation_space, action_space = dataset_spaces(four)
    assert sorted(observation_space["achieved_goal"].spaces) == sorted(tasks)
    assert action_space.shape == (9,)
    bare, _ = dataset_spaces(EpisodeDataset([episode], env_id="FrankaKitchen-v1"))
    assert len(bare["achieved_goal"].spaces) == 7


def test_dataset_spaces_follow_the_adapter_layout_when_no_env_kwargs_are_recorded():
    """Our generated kitchen datasets record the four tasks only in their dict_flatten adapter: the spaces are
    those of the env with exactly those tasks, so the checkpoint's observation_space matches its adapter."""
    import gymnasium as gym
    import numpy as np

    from yoeo_policies.cli import dataset_spaces
    from yoeo_policies.compat import patch_gymnasium_robotics_kitchen
    from yoeo_policies.data.adapters import DictFlattenAdapter
    from yoeo_policies.data.episodes import Episode, EpisodeDataset

    patch_gymnasium_robotics_kitchen()
    tasks = ["microwave", "kettle", "light switch", "slide cabinet"]
    env = gym.make("FrankaKitchen-v1", tasks_to_complete=tasks)
    adapter = DictFlattenAdapter.from_space(env.observation_space)
    env.close()
    episode = Episode(np.zeros((2, 3)), np.zeros((1, 9)), np.zeros(1), np.zeros(1, bool), np.ones(1, bool))
    data = EpisodeDataset([episode], env_id="FrankaKitchen-v1", adapter=adapter.to_json())
    observation_space, _ = dataset_spaces(data)
    assert sorted(observation_space["achieved_goal"].spaces) == sorted(tasks)
    assert DictFlattenAdapter.from_space(observation_space).to_json() == adapter.to_json()
    flat = EpisodeDataset([Episode(np.zeros((2, 11)), np.zeros((1, 3)), np.zeros(1), np.zeros(1, bool),
                                   np.ones(1, bool))], env_id="Hopper-v5")
    assert dataset_spaces(flat)[0].shape == (11,)


def test_evaluate_loads_the_policy_where_the_backend_simulates(monkeypatch) -> None:
    """On warp the policy goes to the simulator's device (a CPU policy would copy every step through the host); on
    gymnasium, whose workers hand NumPy observations, it stays on the CPU."""
    import torch

    import evaluation.api
    from yoeo_policies.cli import _policy_device

    monkeypatch.setattr(evaluation.api, "warp_devices", lambda device=None: ("cuda:0", torch.device("cuda", 0)))
    assert _policy_device("warp") == "cuda:0"
    assert _policy_device("gymnasium") == "cpu"


def test_the_command_line_and_import_evaluation_load_no_simulator() -> None:
    """Building the parser (every sub-command) and ``import evaluation`` leave MuJoCo and Warp unloaded, so that
    ``yoeo --help``, training and job submission start without them; the exports still resolve on first use."""
    import subprocess
    import sys

    code = ("import sys, evaluation; from yoeo_policies.cli import build_parser; build_parser(); "
            "from evaluation.service.jobs import POLICY_KINDS; "
            "print(sorted(m for m in ('mujoco', 'warp', 'mujoco_warp') if m in sys.modules)); "
            "print(evaluation.known_tasks()[0], 'mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]"
    assert out[1] == "Hopper-v5 True"  # the first task, and MuJoCo with it
