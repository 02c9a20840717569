"""Task constants reach the simulation device once, not at every step."""

from __future__ import annotations

import copy

import numpy as np
import torch

from evaluation.tasks import get_task


def test_device_constant_is_copied_once_per_device_and_dtype() -> None:
    task = get_task("Hopper-v5")
    values = np.array([1.0, 2.0, 3.0])
    first = task.device_constant(values, torch.device("cpu"), torch.float32)
    again = task.device_constant(values, torch.device("cpu"), torch.float32)
    assert first is again and first.dtype == torch.float32
    torch.testing.assert_close(first, torch.tensor([1.0, 2.0, 3.0]))
    as64 = task.device_constant(values, torch.device("cpu"), torch.float64)
    assert as64 is not first and as64.dtype == torch.float64
    indices = [4, 1, 2]
    assert task.device_constant(indices, torch.device("cpu")).tolist() == indices
    other = np.array([1.0, 2.0, 3.0])  # equal values, another constant: its own entry
    assert task.device_constant(other, torch.device("cpu"), torch.float32) is not first


def test_a_copied_task_leaves_the_device_cache_behind() -> None:
    """Worker processes of the gymnasium backend receive the task (through ``__getstate__``, as a copy does)
    without its device tensors."""
    task = get_task("Hopper-v5")
    task.device_constant(np.ones(2), torch.device("cpu"))
    clone = copy.deepcopy(task)
    assert "_device_constants" not in clone.__dict__ and "_device_constants" in task.__dict__
