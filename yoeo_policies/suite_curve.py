"""Learning curves of a suite: each policy's D4RL-normalised score against the steps of its last training stage.

A run trained with ``snapshot_interval`` writes float16 policy snapshots on the way (``OUT/<run>/snapshots/``);
``yoeo suite-evaluate --snapshots`` scores them beside the final checkpoint. This module gathers those scores into
one curve per policy (YOEO's actor and non-parametric policy over stage-2 steps, BC's policy over its steps), finds
where each curve stops improving, and draws them.

Seeds of one dataset trained in different sessions live in different suites, and a suite directory may be gone
once its curves are written: ``include_json`` (``--include-json FILE``) adds the curves of earlier ``--out-json``
files to those of the suites (a curve of the same suite, run and policy appears once, the suite's own first). With
two or more seeds of a dataset, algorithm and policy, the *seed summary* gives the mean and standard deviation over
seeds at every step all of them were evaluated at, and of their final checkpoints (whose steps may differ).

"Stops improving" is measured, not guessed: the *plateau step* of a curve is the first step whose score is within
two standard errors (over episodes) of the curve's best score, i.e. no later point is clearly better.

    yoeo suite-curve runs/suite_hopper runs/suite_walker2d --storage-dtype float16 \
        --out-json runs/curves.json --out-png runs/curves.png
    yoeo suite-curve runs/suite_s19 --storage-dtype float16 --include-json docs/learning-curves-medium.json
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ._io import atomic_write_text, write_figure_png
from .checkpoint import CheckpointError, read_config
from .suite_eval import (DATASET_FILE, SuiteEvalError, SuiteRun, read_eval, read_suite, runs_named, snapshots_of,
                         suite_dirs)
from .suite_report import SeedStat

CURVE_FORMAT = "yoeo-suite-curve"
CURVE_VERSION = 1
#: A point within this many standard errors of the best one counts as reaching it (see :attr:`Curve.plateau_step`).
PLATEAU_STDERRS = 2.0
_STAGE = {"yoeo": "stage2", "bc": "bc"}
_KIND_STYLE = {"actor": ("YOEO π_φ", "tab:blue"), "nonparametric": ("YOEO π~", "tab:green"),
               "bc": ("BC", "tab:orange")}
_SEED_STYLES = [("-", "o"), ("--", "s"), (":", "^"), ("-.", "D")]


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation on a curve.

    Attributes:
        step: steps of the run's last stage (YOEO's stage 2, BC's only stage) the evaluated networks had.
        score: mean D4RL-normalised score over the episodes.
        stderr: its standard error over episodes (``None`` with one episode).
        mean_return: mean episode return.
        episodes: episodes evaluated.
        backend: the evaluation backend.
        final: the run's final checkpoint (else a snapshot).
    """

    step: int
    score: float
    stderr: float | None
    mean_return: float | None
    episodes: int
    backend: str | None
    final: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Curve:
    """One policy of one run, its points in step order."""

    suite: str
    run: str
    algorithm: str
    kind: str
    dataset: str
    seed: int
    stage: str
    points: list[CurvePoint] = field(default_factory=list)
    data_score: float | None = None  # the training data's own D4RL-normalised score (suite-evaluate's dataset.json)

    @property
    def best(self) -> CurvePoint | None:
        """The point with the highest score."""
        return max(self.points, key=lambda p: p.score, default=None)

    @property
    def plateau_step(self) -> int | None:
        """The first step whose score is within :data:`PLATEAU_STDERRS` standard errors of the best score (the
        larger of the two points' standard errors); ``None`` without points."""
        best = self.best
        if best is None:
            return None
        for point in self.points:
            spread = max(point.stderr or 0.0, best.stderr or 0.0)
            if point.score >= best.score - PLATEAU_STDERRS * spread:
                return point.step
        return best.step

    def to_dict(self) -> dict[str, Any]:
        best = self.best
        return {"suite": self.suite, "run": self.run, "algorithm": self.algorithm, "kind": self.kind,
                "dataset": self.dataset, "seed": self.seed, "stage": self.stage, "data_score": self.data_score,
                "best_step": None if best is None else best.step, "best_score": None if best is None else best.score,
                "plateau_step": self.plateau_step, "points": [p.to_dict() for p in self.points]}


@dataclass(frozen=True)
class SeedSummary:
    """The curves of two or more seeds of one dataset, algorithm and policy, summarised over seeds.

    Attributes:
        dataset / algorithm / kind: what the curves share.
        curves: the curves, in seed order.
        steps: ``(step, stat)`` for every step all curves have a point at (snapshot steps; also a final step the
            seeds share), ``stat`` over the seeds' scores there.
        finals: each curve's final checkpoint point (``None`` for a curve without one), in ``curves`` order.
    """

    dataset: str
    algorithm: str
    kind: str
    curves: tuple[Curve, ...]
    steps: tuple[tuple[int, SeedStat], ...]
    finals: tuple[CurvePoint | None, ...]

    @property
    def final(self) -> SeedStat:
        """The final checkpoints' scores over seeds (their steps may differ)."""
        return SeedStat(tuple(p.score for p in self.finals if p is not None),
                        tuple(c.run for c, p in zip(self.curves, self.finals) if p is not None))

    def to_dict(self) -> dict[str, Any]:
        final = self.final
        return {"dataset": self.dataset, "algorithm": self.algorithm, "kind": self.kind,
                "seeds": [c.seed for c in self.curves], "runs": [f"{c.suite}/{c.run}" for c in self.curves],
                "steps": [{"step": step, "mean": stat.mean, "std": stat.std, "n": stat.n} for step, stat in self.steps],
                "final": {"mean": final.mean, "std": final.std, "n": final.n,
                          "points": [{"seed": c.seed, "run": f"{c.suite}/{c.run}", "step": p.step, "score": p.score}
                                     for c, p in zip(self.curves, self.finals) if p is not None]}}


def seed_summaries(curves: Sequence[Curve]) -> list[SeedSummary]:
    """A :class:`SeedSummary` per dataset, algorithm and policy with two or more curves (seeds), in first-seen
    order."""
    groups: dict[tuple[str, str, str], list[Curve]] = {}
    for curve in curves:
        groups.setdefault((curve.dataset, curve.algorithm, curve.kind), []).append(curve)
    out = []
    for (dataset, algorithm, kind), members in groups.items():
        if len(members) < 2:
            continue
        members = sorted(members, key=lambda c: (c.seed, c.suite, c.run))
        by_step = [{p.step: p for p in c.points} for c in members]  # (points sorted by step, final last)
        shared = sorted(set.intersection(*(set(points) for points in by_step)))
        steps = tuple((step, SeedStat(tuple(points[step].score for points in by_step),
                                      tuple(c.run for c in members))) for step in shared)
        finals = tuple(next((p for p in reversed(c.points) if p.final), None) for c in members)
        out.append(SeedSummary(dataset, algorithm, kind, tuple(members), steps, finals))
    return out


@dataclass
class SuiteCurves:
    """Every curve of one or more suites (and of the curve files they include)."""

    curves: list[Curve]
    storage_dtype: str
    notes: list[str] = field(default_factory=list)

    @property
    def seed_summaries(self) -> list[SeedSummary]:
        """The curves summarised over seeds where a dataset has two or more (:func:`seed_summaries`)."""
        return seed_summaries(self.curves)

    def table(self) -> str:
        """One line per curve: its scores at each step (``*``: the best), the best and the plateau step."""
        lines = []
        for curve in self.curves:
            best = curve.best
            cells = [f"{_compact(p.step)}: {p.score:.1f}{'*' if p is best else ''}" for p in curve.points]
            lines.append(f"{curve.run} {curve.kind} ({curve.dataset}): " + ", ".join(cells)
                         + (f" | best {best.score:.1f} at {_compact(best.step)}, reached within "
                            f"{PLATEAU_STDERRS:g} s.e. at {_compact(curve.plateau_step)}" if best else ""))
        summaries = self.seed_summaries
        if summaries:
            lines.append("mean ± std over seeds (at the steps all seeds were evaluated at; final: each seed's last "
                         "checkpoint):")
        for summary in summaries:
            cells = [f"{_compact(step)}: {stat.cell()}" for step, stat in summary.steps]
            finals = ", ".join(f"seed {c.seed} {p.score:.1f} at {_compact(p.step)}"
                               for c, p in zip(summary.curves, summary.finals) if p is not None)
            lines.append(f"seeds {','.join(str(c.seed) for c in summary.curves)} {summary.kind} ({summary.dataset}): "
                         + (", ".join(cells) or "no step shared") + f" | final {summary.final.cell()} ({finals})")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"format": {"name": CURVE_FORMAT, "version": CURVE_VERSION}, "storage_dtype": self.storage_dtype,
                "plateau_rule": f"first step within {PLATEAU_STDERRS:g} standard errors of the best score",
                "curves": [c.to_dict() for c in self.curves], "notes": list(self.notes),
                "seed_summary": [summary.to_dict() for summary in self.seed_summaries]}

    def plot(self, path: str | os.PathLike[str]) -> Path:
        """One panel per dataset: score against steps per policy (colour: the policy; line style and marker: the
        seed; error bars: standard error over episodes; open markers: snapshots, filled: final checkpoints; thick
        line: the mean over seeds at the steps they share), written atomically as PNG."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        if not self.curves:
            raise SuiteEvalError("nothing to plot: no run has evaluated snapshots or checkpoints (run `yoeo "
                                 "suite-evaluate --snapshots` first)")
        datasets = list(dict.fromkeys(c.dataset for c in self.curves))
        columns = min(3, len(datasets))
        rows = math.ceil(len(datasets) / columns)
        fig, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, 4.4 * rows), squeeze=False)
        summaries = self.seed_summaries
        for ax, dataset in zip(axes.flat, datasets):
            seeds = sorted({c.seed for c in self.curves if c.dataset == dataset})
            for curve in (c for c in self.curves if c.dataset == dataset):
                label, color = _KIND_STYLE.get(curve.kind, (curve.kind, None))
                ls, marker = _SEED_STYLES[seeds.index(curve.seed) % len(_SEED_STYLES)]
                steps = [p.step for p in curve.points]
                ax.errorbar(steps, [p.score for p in curve.points], yerr=[p.stderr or 0.0 for p in curve.points],
                            color=color, ls=ls, marker=marker, ms=3, mfc="white", capsize=2, lw=1.0,
                            alpha=0.8, label=f"{label} (seed {curve.seed})")
                finals = [p for p in curve.points if p.final]
                ax.scatter([p.step for p in finals], [p.score for p in finals], color=color, marker=marker, s=18,
                           zorder=3)
            for summary in (s for s in summaries if s.dataset == dataset and s.steps):
                label, color = _KIND_STYLE.get(summary.kind, (summary.kind, None))
                ax.plot([step for step, _ in summary.steps], [stat.mean for _, stat in summary.steps], color=color,
                        lw=2.8, marker="_" if len(summary.steps) == 1 else None, ms=12, zorder=4,
                        label=f"{label}: mean of {len(summary.curves)} seeds")
            data = next((c.data_score for c in self.curves if c.dataset == dataset and c.data_score is not None),
                        None)
            if data is not None:
                ax.axhline(data, color="tab:gray", ls="--", lw=1.0, label="data")
            ax.axhline(0.0, color="black", lw=0.6)
            ax.set_title(dataset, fontsize=9)
            ax.set_xlabel("steps of the last stage (YOEO: stage 2)", fontsize=8)
            ax.set_ylabel("D4RL-normalised score", fontsize=8)
            ax.tick_params(labelsize=7)
            # below the panel: with three seeds a legend inside covers the curves
            ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
        for ax in list(axes.flat)[len(datasets):]:
            ax.axis("off")
        fig.tight_layout()
        return write_figure_png(fig, path)


def _compact(n: int | None) -> str:
    if n is None:
        return "-"
    return f"{n / 1e6:g}M" if n >= 1_000_000 and n % 10_000 == 0 else f"{n / 1e3:g}k" if n >= 1000 else str(n)


def _point(run: SuiteRun, kind: str, step: int | None, final: bool) -> tuple[CurvePoint | None, Any]:
    """The run's evaluation of ``kind`` at ``step`` as a curve point (``None`` without a D4RL score or a step)
    and its options."""
    payload = read_eval(run.eval_path(kind))
    if not payload:
        return None, None
    options = (payload.get("suite_eval") or {}).get("options")
    summary = payload.get("summary") or {}
    d4rl = (summary.get("scores") or {}).get("d4rl") or {}
    if d4rl.get("mean") is None or step is None:
        return None, options
    mean_return = (summary.get("return") or {}).get("mean")
    return CurvePoint(step=step, score=float(d4rl["mean"]),
                      stderr=None if d4rl.get("stderr") is None else float(d4rl["stderr"]),
                      mean_return=None if mean_return is None else float(mean_return),
                      episodes=int(summary.get("episodes") or 0), backend=payload.get("backend"),
                      final=final), options


def read_curves(path: str | os.PathLike[str]) -> SuiteCurves:
    """The curves of a file ``yoeo suite-curve --out-json`` wrote (format ``yoeo-suite-curve`` version 1; its seed
    summary is not read: it is recomputed from the curves).

    Raises:
        SuiteEvalError: an unreadable file, another format or version, or a curve without the fields one has.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SuiteEvalError(f"cannot read curve file {path}: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise SuiteEvalError(f"curve file {path} is not valid JSON: {exc}") from exc
    fmt = data.get("format") if isinstance(data, dict) else None
    if not isinstance(fmt, dict) or fmt.get("name") != CURVE_FORMAT:
        raise SuiteEvalError(f"{path} is not a {CURVE_FORMAT} file (format: {fmt!r}); include files written by "
                             "`yoeo suite-curve --out-json`")
    if fmt.get("version") != CURVE_VERSION:
        raise SuiteEvalError(f"{path} is {CURVE_FORMAT} version {fmt.get('version')!r}; this yoeo_policies reads "
                             f"version {CURVE_VERSION}")
    if not isinstance(data.get("curves"), list):
        raise SuiteEvalError(f"{path} has no 'curves' list")
    curves = []
    for i, item in enumerate(data["curves"]):
        try:
            points = [CurvePoint(step=int(p["step"]), score=float(p["score"]),
                                 stderr=None if p.get("stderr") is None else float(p["stderr"]),
                                 mean_return=None if p.get("mean_return") is None else float(p["mean_return"]),
                                 episodes=int(p["episodes"]), backend=p.get("backend"), final=bool(p["final"]))
                      for p in item["points"]]
            curves.append(Curve(str(item["suite"]), str(item["run"]), str(item["algorithm"]), str(item["kind"]),
                                str(item["dataset"]), int(item["seed"]), str(item["stage"]),
                                sorted(points, key=lambda p: (p.step, p.final)),
                                None if item.get("data_score") is None else float(item["data_score"])))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise SuiteEvalError(f"{path}: curves[{i}] is not a curve ({type(exc).__name__}: {exc})") from exc
    notes = data.get("notes") if isinstance(data.get("notes"), list) else []
    return SuiteCurves(curves, str(data.get("storage_dtype")), [str(n) for n in notes])


def build_curves(out_dirs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
                 storage_dtype: str = "float32",
                 include_json: Sequence[str | os.PathLike[str]] = (),
                 runs: Sequence[str] | None = None) -> SuiteCurves:
    """The learning curves of the finished runs of one or more suite directories.

    Each curve holds the run's evaluated snapshots and its final checkpoint (``storage_dtype`` picks the final
    checkpoint's evaluations: ``"float16"`` those of the float16 copy, scored as snapshots are). Points are
    compared only when evaluated alike: a point whose episodes, seed or backend differ from the final one's is
    left out and noted. ``include_json``: curve files of earlier ``--out-json`` (:func:`read_curves`) whose curves
    are added after the suites'; a curve of a suite, run and policy already here is left out (the suites' own
    first, then the files' in order), and the files' notes are kept, prefixed with the file's name. ``runs``: only
    the suites' runs of these names (e.g. to leave an ablation run out of a dataset's seeds); the files' curves
    are all kept.

    Raises:
        SuiteEvalError: a directory that is not a suite; a curve file that is not one (:func:`read_curves`); a run
            name that none of the suites has.
    """
    included = [(Path(path).name, read_curves(path)) for path in include_json]  # refused before any suite is read
    curves: list[Curve] = []
    notes: list[str] = []
    suites = [(out, read_suite(out, storage_dtype)) for out in suite_dirs(out_dirs)]
    kept = {run.name for run in runs_named([run for _, suite in suites for run in suite], runs)}
    for out, suite in suites:
        for run in (run for run in suite if run.name in kept):
            if not run.finished:
                notes.append(f"{out.name}/{run.name}: not finished, left out")
                continue
            snaps = [(snap, snap.last_stage_steps) for snap in snapshots_of(run)]
            final_step, dataset_id = run.last_stage_steps, _dataset_id(run)
            score = (read_eval(run.eval_dir / DATASET_FILE) or {}).get("score")
            for kind in run.policy_kinds:
                final, options = _point(run, kind, final_step, final=True)
                points = [final] if final else []
                for snap, step in snaps:
                    point, snap_options = _point(snap, kind, step, final=False)
                    if point is None:
                        continue
                    if options is not None and snap_options != options:
                        notes.append(f"{out.name}/{snap.label} {kind}: evaluated with other options than the "
                                     "final checkpoint, left out")
                        continue
                    points.append(point)
                if not points:
                    continue
                curves.append(Curve(out.name, run.name, run.algorithm, kind, dataset_id, run.seed,
                                    _STAGE[run.algorithm], sorted(points, key=lambda p: (p.step, p.final)),
                                    None if score is None else float(score)))
                if len(points) == 1 and snaps:
                    notes.append(f"{out.name}/{run.name} {kind}: {len(snaps)} snapshot(s) not evaluated yet "
                                 "(yoeo suite-evaluate --snapshots)")
    seen = {(c.suite, c.run, c.kind) for c in curves}
    for name, other in included:
        fresh = [c for c in other.curves if (c.suite, c.run, c.kind) not in seen]
        seen.update((c.suite, c.run, c.kind) for c in fresh)
        curves += fresh
        left = len(other.curves) - len(fresh)
        notes.append(f"{name}: {len(fresh)} curve(s) included" + (f", {left} already here left out" if left else ""))
        if other.storage_dtype != storage_dtype:
            notes.append(f"{name}: its final points are scores of {other.storage_dtype} checkpoints, this run's of "
                         f"{storage_dtype}")
        notes += [f"{name}: {note}" for note in other.notes]
    return SuiteCurves(curves, storage_dtype, notes)


def _dataset_id(run: SuiteRun) -> str:
    """The id of the dataset the run's checkpoint records (its spec in the plan where it records none)."""
    try:
        record = read_config(run.checkpoint_dir).get("dataset") or {}
    except CheckpointError:
        record = {}
    return str(record.get("id") or run.dataset)


def write_curves(curves: SuiteCurves, out_json: str | os.PathLike[str] | None = None,
                 out_png: str | os.PathLike[str] | None = None) -> list[Path]:
    """Write the JSON form and the plot (each atomically) where asked; the paths."""
    written = []
    if out_json is not None:
        atomic_write_text(out_json, json.dumps(curves.to_dict(), indent=2, sort_keys=True) + "\n")
        written.append(Path(out_json))
    if out_png is not None:
        written.append(curves.plot(out_png))
    return written


__all__ = ["Curve", "CurvePoint", "PLATEAU_STDERRS", "SeedSummary", "SuiteCurves", "build_curves", "read_curves",
           "seed_summaries", "write_curves"]
