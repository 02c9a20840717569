"""The zero-argument update of each YOEO stage, as the trainer runs it and the benchmarks time it.

Each call samples one batch per ensemble member and makes one update; it is a fixed sequence of device ops with no
host synchronisation, so :class:`~yoeo_policies.capture.CapturedStep` can replay it from a CUDA graph. Every random
number of a step (batch indices, quantile fractions, regulariser actions) comes from the step's ``generator``: a
run's own, so that runs replayed side by side on their own CUDA streams never share a generator (with one shared
generator, torch 2.11's graph-safe RNG state lets concurrent replays repeat each other's draws).
"""

from __future__ import annotations

import torch

from .algorithm import YOEOLearner, lookup_value_levels
from .capture import StepFn
from .data.nstep import NStepBatch, NStepSampler

STAGES = ("stage1", "stage2")


class ValueStep:
    """Stage 1: one update of the Y ensemble (and its EMA target) on ``batch_size`` tuples per Y member."""

    def __init__(self, learner: YOEOLearner, sampler: NStepSampler, batch_size: int,
                 generator: torch.Generator | None = None) -> None:
        self.learner, self.sampler, self.batch_size, self.generator = learner, sampler, batch_size, generator
        self.members = learner.config.value.ensemble_size

    def __call__(self) -> dict[str, torch.Tensor]:
        batch = self.sampler.sample(self.batch_size, self.members, self.generator)
        return self.learner.value_step(batch, self.generator)


def gather_stage2_batch(
    sampler: NStepSampler, value_levels: torch.Tensor, indices: torch.Tensor
) -> tuple[NStepBatch, torch.Tensor]:
    """The tuples at ``indices`` and their rows of a :meth:`~yoeo_policies.algorithm.YOEOLearner.stage2_value_levels`
    table: the two gathers of a stage-2 step, which :class:`ActionValueStep` compiles into one region."""
    return sampler.gather(indices), lookup_value_levels(value_levels, indices)


class ActionValueStep:
    """Stage 2: one update of Q and the actor on ``batch_size`` tuples per Q member.

    Y is frozen in stage 2, so its levels at every start state are computed once, at construction
    (:meth:`~yoeo_policies.algorithm.YOEOLearner.stage2_value_levels`), and each step gathers its batch's rows
    from that table (``value_levels``) instead of running Y. Build the step after Y's last update; the table lives
    as long as the step does.

    ``compile_gathers`` compiles the batch's row gather and the levels lookup (:func:`gather_stage2_batch`) with
    ``torch.compile``, so that Inductor fuses them, with ``next_action_valid``'s comparison, instead of three eager
    kernels; the gathered values are the same. The trainer compiles them with the losses on CUDA (an H100 step
    0.310-0.313 ms against 0.318-0.321 eager, ``bench/profile_training_step.py --stage2-gathers eager compiled``).
    """

    def __init__(
        self, learner: YOEOLearner, sampler: NStepSampler, batch_size: int, compile_gathers: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        self.learner, self.sampler, self.batch_size, self.generator = learner, sampler, batch_size, generator
        self.members = learner.config.action_value.ensemble_size
        self.value_levels = learner.stage2_value_levels(sampler)
        self.compile_gathers = compile_gathers
        self._gather = (torch.compile(gather_stage2_batch, dynamic=False) if self.compile_gathers
                        else gather_stage2_batch)

    def __call__(self) -> dict[str, torch.Tensor]:
        draws = self.sampler.draw_indices(self.batch_size, self.members, self.generator)
        batch, value_levels = self._gather(self.sampler, self.value_levels, draws)
        return self.learner.action_value_step(batch, value_levels, self.generator)


def training_step(
    learner: YOEOLearner, sampler: NStepSampler, batch_size: int, stage: str, compile_gathers: bool = False,
    generator: torch.Generator | None = None,
) -> StepFn:
    """The update of ``stage`` (``"stage1"`` or ``"stage2"``) on batches of ``batch_size`` per member.

    ``compile_gathers``: stage 2's, see :class:`ActionValueStep`. ``generator``: where every random number of the
    step comes from (``None``: torch's default generator of the sampler's device); a captured step needs it
    registered with its graph (:class:`~yoeo_policies.capture.CapturedStep` ``generators``).

    Building the stage-2 step evaluates Y over the whole dataset (see :class:`ActionValueStep`); do it under the
    matmul precision the steps run with.
    """
    if stage == "stage1":
        return ValueStep(learner, sampler, batch_size, generator)
    if stage == "stage2":
        return ActionValueStep(learner, sampler, batch_size, compile_gathers, generator)
    raise ValueError(f"unknown YOEO stage {stage!r}; known: {STAGES}")
