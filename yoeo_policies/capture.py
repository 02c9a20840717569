"""Run a fixed training step either eagerly or replayed from a captured CUDA graph."""

from __future__ import annotations

from collections.abc import Sequence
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

    ``generators``: the CUDA generators other than the default that ``step_fn`` draws from, registered with the
    graph so that every replay advances them (a capture cannot use an unregistered generator; without capture they
    are not used). A step replayed on its own stream beside other graphs should draw only from generators of its
    own: torch 2.11 keeps the graph-safe state of a generator in one place that every graph drawing from it reads,
    so concurrent replays from one generator can repeat each other's numbers (``bench/graph_rng_race.py``).
    """

    def __init__(self, step_fn: StepFn, capture: bool, warmup: int = 3,
                 on_warmup: Callable[[dict[str, torch.Tensor]], None] | None = None,
                 generators: Sequence[torch.Generator] = ()) -> None:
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
            for generator in generators:
                register_with_graph(self.graph, generator)
            with torch.cuda.graph(self.graph):
                self.outputs = step_fn()
            self.steps_done = warmup

    def __call__(self) -> dict[str, torch.Tensor]:
        if self.graph is None:
            return self.step_fn()
        self.graph.replay()
        return self.outputs


def register_with_graph(graph: torch.cuda.CUDAGraph, generator: torch.Generator) -> None:
    """Register ``generator`` (a CUDA generator) with ``graph`` before its capture.

    Raises:
        ValueError: ``generator`` is not a CUDA generator.
        RuntimeError: this torch cannot capture draws from a generator other than the default
            (``CUDAGraph.register_generator_state`` is missing).
    """
    if generator.device.type != "cuda":
        raise ValueError(f"only a CUDA generator can be registered with a CUDA graph, got one on {generator.device}")
    if not hasattr(graph, "register_generator_state"):
        raise RuntimeError(f"torch {torch.__version__} cannot capture draws from a generator of a run's own "
                           "(CUDAGraph.register_generator_state is missing); use a newer torch or capture='none'")
    graph.register_generator_state(generator)


def should_capture(mode: str, device: torch.device) -> bool:
    """Resolve a config's ``capture`` setting for a device."""
    if mode == "none":
        return False
    if mode == "cuda-graph":
        if device.type != "cuda":
            raise ValueError("capture='cuda-graph' needs a CUDA device; use 'auto' or 'none' on the CPU")
        return True
    return device.type == "cuda"
