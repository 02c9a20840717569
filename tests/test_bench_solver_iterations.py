"""The solver-work benchmark records every substep without changing the physics."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from bench_support import BENCH_DIR, load_bench_script

gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
gym.register_envs(gymnasium_robotics)


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH_DIR))
    return load_bench_script("solver_iterations")


def test_recorded_substeps_leave_the_physics_as_the_plain_env_steps_it(bench) -> None:
    action = np.linspace(-0.8, 0.8, 26).astype(np.float32)  # Hammer's 26 actuators
    recorded, plain = gym.make("AdroitHandHammer-v1"), gym.make("AdroitHandHammer-v1")
    records = bench.substep_records(recorded, lambda obs: action, seed=3, steps=6)
    plain.reset(seed=3)
    for _ in range(6):
        plain.step(action)
    np.testing.assert_array_equal(recorded.unwrapped.data.qpos, plain.unwrapped.data.qpos)
    np.testing.assert_array_equal(recorded.unwrapped.data.qvel, plain.unwrapped.data.qvel)
    assert records.shape == (6 * 5, 3)  # frame_skip 5: one row per substep
    assert np.all(records[:, 0] >= 1) and np.all(records[:, 2] > 0)  # iterations and constraint rows
    # the last substep's count is what the env's own data show after the step
    assert records[-1, 0] == max(recorded.unwrapped.data.solver_niter[:max(recorded.unwrapped.data.nisland, 1)])
    assert records[-1, 2] == recorded.unwrapped.data.nefc


def test_summary_compares_the_mean_over_episodes_with_the_maximum_and_skips_ended_episodes(bench) -> None:
    records = np.array([[[2.0, 4.0, 10.0], [4.0, 6.0, 20.0]],
                        [[6.0, 8.0, 30.0], [np.nan, np.nan, np.nan]]])  # the second episode ended after a substep
    summary = bench.summarise(records)
    assert summary["iterations_mean"] == pytest.approx((4.0 + 4.0) / 2)  # substep means 4 and 4
    assert summary["iterations_max"] == pytest.approx((6.0 + 4.0) / 2)
    assert summary["ls_evals_max"] == pytest.approx((8.0 + 6.0) / 2)
    assert summary["nefc_mean"] == pytest.approx((20.0 + 20.0) / 2)


def test_physics_profile_times_without_noslip_from_the_same_state_and_puts_everything_back(monkeypatch) -> None:
    pytest.importorskip("mujoco_warp")
    import torch

    from evaluation.tasks import get_task
    from evaluation.warp_env import WarpBatchEnv

    monkeypatch.syspath_prepend(str(BENCH_DIR))
    physics = load_bench_script("profile_physics")
    assert physics.stage_of("_noslip_solve__locals__kernel_4e3a_cuda_kernel_forward") == "no-slip"
    assert physics.stage_of("_primitive_narrowphase__locals__kernel") == "collision"
    assert physics.stage_of("Memset (Device)") == "other"
    assert physics.stage_of("_solve_megakernel_onchip__locals__kernel_23da0600_cuda_kernel_forward") == "solver"
    assert physics.stage_of("_tile_cholesky_factorize_solve_block__locals__kernel_30f7_cuda_kernel_forward") == "solver"
    assert physics.stage_of("_efc_contact_jac_dense__locals__kernel_88d4_cuda_kernel_forward") == "constraint"
    assert physics.stage_of("_comvel_branch__locals__kernel_2e16_cuda_kernel_forward") == "smooth"
    assert physics.stage_of("_cacc_branch__locals__kernel_b10f_cuda_kernel_forward") == "smooth"
    assert physics.stage_of("_unnamed__locals__kernel_0000_cuda_kernel_forward") == "other"  # not "rne" in kernel

    env = WarpBatchEnv(get_task("AdroitHandRelocate-v1"), 2, device="cpu", step_graph=False)
    env.reset(seeds=0)
    for _ in range(3):
        env.step(torch.full((2, 30), 0.3))
    before = physics.saved_state(env)
    launches = []
    monkeypatch.setattr(physics, "kernel_profile",
                        lambda env, calls: (launches.append(env.m.opt.noslip_iterations), (0.0, []))[1])
    result = physics.measure(env, 2)
    after = physics.saved_state(env)
    assert launches == [20]  # profiled with the model's own no-slip iterations
    assert env.m.opt.noslip_iterations == result["noslip_iterations"] == 20
    assert result["wall_ms"] > 0 and result["wall_ms_without_noslip"] > 0
    for name, value in before.items():
        torch.testing.assert_close(after[name], value, rtol=0, atol=0)


def test_physics_profile_recaptures_the_physics_with_the_option_set_and_again_after_putting_it_back(monkeypatch) -> None:
    pytest.importorskip("mujoco_warp")
    import torch

    from evaluation.tasks import get_task
    from evaluation.warp_env import WarpBatchEnv

    monkeypatch.syspath_prepend(str(BENCH_DIR))
    physics = load_bench_script("profile_physics")
    env = WarpBatchEnv(get_task("AdroitHandRelocate-v1"), 2, device="cpu", step_graph=False)
    env.reset(seeds=0)
    first = env._graph
    env.recapture_physics()
    assert env._graph is not None and env._graph is not first and env.physics_capture_error is None
    captured = []
    monkeypatch.setattr(env, "recapture_physics", lambda: captured.append(env.m.block_dim.noslip_solve))
    state = physics.saved_state(env)
    original = env.m.block_dim.noslip_solve
    with physics.recaptured(env, env.m.block_dim, "noslip_solve", original + 7, state):
        assert env.m.block_dim.noslip_solve == original + 7
    assert captured == [original + 7, original]  # captured inside with the new size, then with the old one
    assert env.m.block_dim.noslip_solve == original
    after = physics.saved_state(env)
    for name, value in state.items():
        torch.testing.assert_close(after[name], value, rtol=0, atol=0)
