"""The evaluation benchmark's physics timing along the evaluation's own trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench_support import load_bench_script
from evaluation import evaluate, evaluate_many
from evaluation.warp_backend import _SYNC_EVERY
from evaluation.warp_env import WarpBatchEnv

pytest.importorskip("mujoco_warp")


def load_bench():
    return load_bench_script("bench_evaluation")


class CountingPolicy:
    """Constant actions; counts its calls (one per env step of the batch)."""

    def __init__(self) -> None:
        self.calls = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        return np.full((obs.shape[0], 3), 0.2, np.float32)


def test_physics_is_timed_once_per_batch_step_and_the_env_is_left_as_it_was() -> None:
    bench = load_bench()
    launch_physics = WarpBatchEnv._physics
    policy = CountingPolicy()
    spans = bench.timed_physics_launches({"p": policy}, bench.get_task("hopper"), 2, "cpu", 12)
    result = evaluate(CountingPolicy(), "hopper", episodes=2, backend="warp", device="cpu", max_episode_steps=12,
                      progress=False)
    batch_steps = max(r.length for r in result.records)
    # one launch per step of the batch, which runs on to the host sync that notices every episode is done; the
    # policy is called at each of them and once before, when evaluate checks its answer
    assert len(spans) == policy.calls - 1 == -(-batch_steps // _SYNC_EVERY) * _SYNC_EVERY
    assert all(ms > 0 for ms in spans)
    assert WarpBatchEnv._physics is launch_physics


def test_shipped_policies_stack_into_one_call_per_step(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import json

    bench = load_bench()
    out = tmp_path / "rows.json"
    calls: list[tuple[int, object]] = []

    def recording(policies, task, **options):  # noqa: ANN001, ANN202
        calls.append((len(policies), options.get("max_episode_steps")))
        return evaluate_many(policies, task, **options)

    bench.evaluate_many = recording
    bench.main(["--policies", "shipped", "--tasks", "hopper", "--episodes", "2", "--max-steps", "10", "--packed", "3",
                "--backends", "warp", "--device", "cpu", "--stack", "on", "off", "--physics-steps", "2",
                "--warmup-steps", "4", "--json", str(out)])
    assert calls[0] == (1, 4)  # the untimed warm-up comes first, then the timed rows
    assert calls[1] == (3, 10)
    rows = json.loads(out.read_text())["rows"]
    assert [r["policies"] for r in rows] == [3, 3]
    assert "1 policy call" in rows[0]["backend"] and "policy call" not in rows[1]["backend"]
    assert rows[0]["policy_source"].startswith("shipped")
    assert rows[0]["mean_return_p0"] == pytest.approx(rows[1]["mean_return_p0"], rel=1e-4)
    assert "1 policy call" in capsys.readouterr().out
