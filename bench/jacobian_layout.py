"""Physics time of the Adroit tasks on MuJoCo Warp with a sparse or a dense constraint Jacobian.

MuJoCo Warp's ``jacobian="auto"`` goes sparse above 32 dofs (Hammer has 33, Relocate 36), MuJoCo C's at 60, so on
Warp these two tasks run sparse where the reference simulator runs dense. This times graph-captured env steps
(``frame_skip`` physics steps) under uniform random controls for each layout, after 30 steps checked against MuJoCo C
(world 0, same controls), and prints a table.

    python bench/jacobian_layout.py --tasks AdroitHandHammer-v1 AdroitHandRelocate-v1 --worlds 100 400 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np

from evaluation.tasks import get_task

LAYOUTS = {"auto": mujoco.mjtJacobian.mjJAC_AUTO, "dense": mujoco.mjtJacobian.mjJAC_DENSE,
           "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}
CHECKED_STEPS = 30


def random_controls(task_id: str, nworld: int, steps: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Uniform controls for the checked and timed steps, and MuJoCo C's qpos along world 0's first 30 of them."""
    task = get_task(task_id)
    reference = task.warp_mj_model()
    rng = np.random.default_rng(0)
    low, high = reference.actuator_ctrlrange[:, 0], reference.actuator_ctrlrange[:, 1]
    ctrl = rng.uniform(low, high, size=(CHECKED_STEPS + steps, nworld, reference.nu)).astype(np.float32)
    data_c = mujoco.MjData(reference)
    mujoco.mj_forward(reference, data_c)
    qpos_c = []
    for t in range(CHECKED_STEPS):
        data_c.ctrl[:] = ctrl[t, 0]
        mujoco.mj_step(reference, data_c, task.frame_skip)
        qpos_c.append(data_c.qpos.copy())
    return ctrl, qpos_c


def time_layout(task_id: str, layout: str, ctrl: np.ndarray, qpos_c: list[np.ndarray], device: str) -> dict:
    """One row: compile + capture seconds, ms per env step, and the largest qpos gap to MuJoCo C over 30 steps."""
    import warp as wp
    import mujoco_warp as mjw

    task = get_task(task_id)
    mjm = task.warp_mj_model()
    mjm.opt.jacobian = LAYOUTS[layout]
    frame_skip = task.frame_skip
    nworld, steps = ctrl.shape[1], ctrl.shape[0] - CHECKED_STEPS

    with wp.ScopedDevice(device):
        t0 = time.perf_counter()
        sizes = task.warp_sizes
        m = mjw.put_model(mjm)
        d = mjw.make_data(mjm, nworld=nworld, nconmax=sizes.nconmax, njmax=sizes.njmax)
        mjw.reset_data(m, d)
        mjw.forward(m, d)
        for _ in range(frame_skip):
            mjw.step(m, d)
        mjw.reset_data(m, d)
        mjw.forward(m, d)
        graph = None
        if wp.get_device().is_cuda:
            with wp.ScopedCapture() as capture:
                for _ in range(frame_skip):
                    mjw.step(m, d)
            graph = capture.graph
        wp.synchronize()
        compile_s = time.perf_counter() - t0

        def env_step(t: int) -> None:
            d.ctrl.assign(ctrl[t])
            if graph is not None:
                wp.capture_launch(graph)
            else:
                for _ in range(frame_skip):
                    mjw.step(m, d)

        gap = 0.0
        for t in range(CHECKED_STEPS):
            env_step(t)
            gap = max(gap, float(np.abs(d.qpos.numpy()[0] - qpos_c[t]).max()))
        wp.synchronize()
        t1 = time.perf_counter()
        for t in range(CHECKED_STEPS, CHECKED_STEPS + steps):
            env_step(t)
        wp.synchronize()
        run_s = time.perf_counter() - t1
    return {"task": task_id, "layout": layout, "sparse": bool(m.is_sparse), "nworld": nworld, "steps": steps,
            "compile_s": round(compile_s, 2), "ms_per_env_step": round(1000 * run_s / steps, 3),
            "max_qpos_gap_to_c": gap, "device": str(device)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["AdroitHandHammer-v1", "AdroitHandRelocate-v1"])
    parser.add_argument("--layouts", nargs="+", default=["auto", "dense"], choices=sorted(LAYOUTS))
    parser.add_argument("--worlds", nargs="+", type=int, default=[100, 400])
    parser.add_argument("--steps", type=int, default=100, help="timed env steps per row")
    parser.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args()
    import warp as wp

    device = args.device or ("cuda:0" if wp.get_cuda_device_count() else "cpu")
    rows = []
    print("| task | layout | sparse | worlds | compile s | ms per env step | max qpos gap to C (30 steps) |")
    print("|---|---|---|---|---|---|---|")
    for task_id in args.tasks:
        for nworld in args.worlds:
            ctrl, qpos_c = random_controls(task_id, nworld, args.steps)
            for layout in args.layouts:
                row = time_layout(task_id, layout, ctrl, qpos_c, device)
                rows.append(row)
                print(f"| {task_id} | {layout} | {row['sparse']} | {nworld} | {row['compile_s']} | "
                      f"{row['ms_per_env_step']} | {row['max_qpos_gap_to_c']:.1e} |", flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
