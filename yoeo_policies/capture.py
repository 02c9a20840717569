"""Run a fixed training step either eagerly or replayed from a captured CUDA graph."""

from __future__ import annotations

from typing import Callable

import torch

StepFn = Callable[[], dict[str, torch.Tensor]]


class CapturedStep:
    """Wraps ``step_fn`` (no arguments, returns a dict of tensors).

    With ``capture=True`` (CUDA only) the step runs ``warmup`` times eagerly on a side stream, is then recorded
    into a CUDA graph, and every call replays the graph; the returned tensors are static buffers overwritten by
    each replay. The optimisers inside must have been built with ``capturable=True``. The warm-up runs are real
    updates and count as steps; recording the graph runs nothing, so ``warmup`` steps have run when
    construction returns (``steps_done``). ``on_warmup``, if given, is called with each warm-up step's outputs
    (on the side stream, where they are valid), so that a caller can log them like any other step.
    """

    def __init__(self, step_fn: StepFn, capture: bool, warmup: int = 3,
                 on_warmup: Callable[[dict[str, torch.Tensor]], None] | None = None) -> None:
        self.step_fn = step_fn
        self.graph: torch.cuda.CUDAGraph | None = None
        self.steps_done = 0
        self.outputs: dict[str, torch.Tensor] = {}
        if capture:
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(warmup):
                    outputs = step_fn()
                    if on_warmup is not None:
                        on_warmup(outputs)
            torch.cuda.current_stream().wait_stream(side)
            self.graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self.graph):
                self.outputs = step_fn()
            self.steps_done = warmup

    def __call__(self) -> dict[str, torch.Tensor]:
        if self.graph is None:
            return self.step_fn()
        self.graph.replay()
        return self.outputs


def should_capture(mode: str, device: torch.device) -> bool:
    """Resolve a config's ``capture`` setting for a device."""
    if mode == "none":
        return False
    if mode == "cuda-graph":
        if device.type != "cuda":
            raise ValueError("capture='cuda-graph' needs a CUDA device; use 'auto' or 'none' on the CPU")
        return True
    return device.type == "cuda"
