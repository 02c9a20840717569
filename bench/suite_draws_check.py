"""Do YOEO runs trained side by side draw the batches they would draw alone?

    python bench/suite_draws_check.py --json suite_draws.json

Builds ``--runs`` YOEO runs on a small synthetic dataset, each with its own learner, sampler and the training step
that ``yoeo train`` runs (``yoeo_policies.steps.training_step``), and advances them as a ``train-suite`` does: on
CUDA each step captured in a CUDA graph and the runs replayed in turn on their own streams, on the CPU eagerly in
turn. Every step's draws are recorded: the batch's start-state indices, and the sums of its quantile fractions
and regulariser draws. Two variants:

- ``own generator``: each run draws from ``training_generator(seed)``, as training does now. Its batches must be,
  replay for replay, those of the same run stepped alone and eagerly (``mismatched steps`` 0), and no batch may
  repeat an earlier one (``repeated batches`` 0; batches compared by their indices). Any other count is a failure: the script then exits with 1.
- ``shared default``: every run draws from torch's default generator, as training did before 2026-12-25 (for
  comparison), and "alone" is the run stepped alone from the default generator seeded with its seed. With two or
  more runs its batches differ from those alone by design (the runs share one stream of numbers); repeated batches
  there are the graph-safe RNG race of ``bench/graph_rng_race.py``.

A CUDA check of the real training step's draws, not a timing; on the CPU it checks the same bookkeeping eagerly.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from graph_rng_race import repeated_draws  # noqa: E402

from yoeo_policies.algorithm import YOEOLearner  # noqa: E402
from yoeo_policies.capture import CapturedStep, should_capture  # noqa: E402
from yoeo_policies.config import YOEOConfig  # noqa: E402
from yoeo_policies.data import EpisodeDataset, contextual_bandit_dataset  # noqa: E402
from yoeo_policies.data.nstep import NStepSampler  # noqa: E402
from yoeo_policies.steps import training_step  # noqa: E402
from yoeo_policies.text_table import text_table  # noqa: E402
from yoeo_policies.trainer import training_generator  # noqa: E402

VARIANTS = ("own generator", "shared default")


def repeated_batches(indices: torch.Tensor) -> int:
    """How many batches of ``indices (steps, ...)`` equal an earlier batch: steps minus distinct batches."""
    if indices.ndim < 2:
        raise ValueError(f"indices must hold one batch per row, got shape {tuple(indices.shape)}")
    return repeated_draws(indices.reshape(indices.shape[0], -1))


def check_config(small: bool) -> YOEOConfig:
    """The paper's networks, or (``small``) 16-unit ones for a quick check; eager losses."""
    config = YOEOConfig(n_step=1, compile_losses=False)
    if small:
        config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
        config.value.feature_dim = config.value.num_cosines = 8
        config.value.num_quantiles = config.value.num_target_quantiles = 4
        config.action_value.num_action_samples = 3
    return config


class _RecordedRun:
    """One run: a learner and sampler whose draws are also copied into :attr:`last` (the batch's start-state
    indices) and :attr:`sums` (the sums of the quantile fractions and regulariser draws), and its step."""

    def __init__(self, dataset: EpisodeDataset, config: YOEOConfig, stage: str, seed: int, device: torch.device,
                 generator: torch.Generator | None, capture: bool, compile_losses: bool = False) -> None:
        torch.manual_seed(seed)
        self.learner = YOEOLearner(dataset.obs_dim, dataset.act_dim, config).to(device)
        self.learner.make_optimizers(capturable=capture)
        if compile_losses:
            self.learner.compile_losses()
        self.sampler = NStepSampler(dataset, n=1, device=device)
        members = config.value.ensemble_size if stage == "stage1" else config.action_value.ensemble_size
        self.last = torch.zeros(members, config.batch_size, dtype=torch.long, device=device)
        self.sums = torch.zeros(4, device=device)
        draw_indices, draw_fractions = self.sampler.draw_indices, self.learner.draw_value_fractions
        draw_actions = self.learner.draw_action_samples

        def indices(*args: object, **kwargs: object) -> torch.Tensor:
            drawn = draw_indices(*args, **kwargs)
            self.last.copy_(drawn)
            return drawn

        def fractions(*args: object, **kwargs: object) -> tuple[torch.Tensor, torch.Tensor]:
            drawn = draw_fractions(*args, **kwargs)
            self._keep(0, drawn)
            return drawn

        def actions(*args: object, **kwargs: object) -> object:
            drawn = draw_actions(*args, **kwargs)
            self._keep(2, drawn)
            return drawn

        self.sampler.draw_indices = indices  # type: ignore[method-assign]
        self.learner.draw_value_fractions = fractions  # type: ignore[method-assign]
        self.learner.draw_action_samples = actions  # type: ignore[method-assign]
        self.step = training_step(self.learner, self.sampler, config.batch_size, stage, generator=generator)

    def _keep(self, offset: int, drawn: tuple[torch.Tensor | None, ...]) -> None:
        for index, tensor in enumerate(drawn):
            if tensor is not None:
                self.sums[offset + index].copy_(tensor.sum())


def check(variant: str, runs: int, replays: int, stage: str, device: torch.device, small: bool,
          seed: int = 0, compile_losses: bool = False) -> dict:
    """Advance ``runs`` runs in turn for ``replays`` steps each and count mismatched and repeated batches.
    ``compile_losses``: the runs (not their references alone) with the compiled losses training uses on CUDA."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    config = check_config(small)
    dataset = contextual_bandit_dataset(num_samples=1000, seed=0)
    capture = should_capture("auto", device)
    own = variant == "own generator"
    members, steps, histories, sums = [], [], [], []
    for index in range(runs):
        generator = training_generator(seed + index, device) if own else None
        member = _RecordedRun(dataset, config, stage, seed + index, device, generator, capture, compile_losses)
        stream = torch.cuda.Stream(device) if device.type == "cuda" else None
        if stream is not None:
            stream.wait_stream(torch.cuda.current_stream(device))
        with _on(stream):
            captured = CapturedStep(member.step, capture=capture, generators=() if generator is None else (generator,))
        members.append((member, stream))
        steps.append(captured)
        histories.append(torch.empty(replays, *member.last.shape, dtype=torch.long, device=device))
        sums.append(torch.empty(replays, 4, device=device))
    for replay in range(replays):
        for (member, stream), captured, history, summed in zip(members, steps, histories, sums):
            with _on(stream):
                captured()
                history[replay].copy_(member.last)
                summed[replay].copy_(member.sums)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    mismatched = 0
    for index, captured in enumerate(steps):
        alone_generator = training_generator(seed + index, device) if own else None
        alone = _RecordedRun(dataset, config, stage, seed + index, device, alone_generator,
                             capture=False)
        expected, expected_sums = [], []
        for _ in range(captured.steps_done + replays):
            alone.step()
            expected.append(alone.last.clone())
            expected_sums.append(alone.sums.clone())
        reference = torch.stack(expected[captured.steps_done:])
        reference_sums = torch.stack(expected_sums[captured.steps_done:])
        differs = (histories[index] != reference).flatten(1).any(dim=1) | (sums[index] != reference_sums).any(dim=1)
        mismatched += int(differs.sum())
    return {"variant": variant, "stage": stage, "runs": runs, "replays": replays, "captured": capture,
            "compiled_losses": compile_losses,
            "steps": runs * replays, "mismatched_steps": mismatched,
            "repeated_batches": repeated_batches(torch.cat(histories))}


def _on(stream: torch.cuda.Stream | None) -> contextlib.AbstractContextManager:
    """``torch.cuda.stream(stream)``, or nothing for ``None`` (the CPU)."""
    return torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[2, 3], help="runs side by side")
    parser.add_argument("--replays", type=int, default=300, help="steps of each run")
    parser.add_argument("--stages", nargs="+", default=["stage1", "stage2"], choices=["stage1", "stage2"])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--small", action="store_true", help="16-unit networks (a quick check) instead of the paper's")
    parser.add_argument("--compile-losses", action="store_true",
                        help="the runs with compiled losses, as training on CUDA (compiles every run: minutes)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    if min(args.runs) < 1 or args.replays < 1:
        parser.error("--runs and --replays must be >= 1")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda, but this machine has no CUDA device")
    rows = [check(variant, runs, args.replays, stage, device, args.small, compile_losses=args.compile_losses)
            for stage in args.stages for variant in VARIANTS for runs in args.runs]
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "the CPU"
    print(f"torch {torch.__version__} on {where}; {args.replays} steps per run, "
          f"{'captured and replayed on their own streams' if rows[0]['captured'] else 'eager, in turn'}, "
          f"{'compiled' if args.compile_losses else 'eager'} losses")
    header = ["stage", "generator", "runs", "steps", "mismatched steps", "repeated batches"]
    for line in text_table(header, [[r["stage"], r["variant"], str(r["runs"]), str(r["steps"]),
                                     str(r["mismatched_steps"]),
                                     str(r["repeated_batches"])] for r in rows]):
        print(line)
    if args.json:
        meta = {"torch": torch.__version__, "device": where, "rows": rows}
        args.json.write_text(json.dumps(meta, indent=1) + "\n")
    failed = [r for r in rows if r["variant"] == "own generator"
              and (r["mismatched_steps"] or r["repeated_batches"])]
    if failed:
        print(f"FAILED: {len(failed)} own-generator row(s) drew other batches than alone, or repeated one",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
