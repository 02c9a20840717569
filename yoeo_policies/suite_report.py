"""Aggregate a suite's evaluations per dataset next to the paper's Table 1: a Markdown table and a bar chart.

For every dataset of a ``yoeo train-suite`` directory that :func:`yoeo_policies.suite_eval.evaluate_suite` has
evaluated: the dataset's own D4RL-normalised score, then BC, YOEO's actor (pi_phi) and YOEO's non-parametric
policy (pi~), each as the mean and the sample standard deviation over training seeds of the per-seed mean
D4RL-normalised score, with the number of seeds; beside them the numbers Goo & Niekum (2021) report in Table 1 for
the corresponding D4RL dataset (:data:`PAPER_TABLE1`).

    yoeo suite-report runs/ --out-md runs/report.md --out-png runs/report.png
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from ._io import atomic_write_text, write_figure_png
from .suite_eval import DATASET_FILE, SUITE_POLICY_KINDS, SuiteEvalError, read_eval, read_suite, suite_dirs


@dataclass(frozen=True)
class PaperScores:
    """One row of the paper's Table 1: D4RL-normalised scores (random 0, expert 100).

    Attributes:
        bc: the BC column (the paper borrows it from D4RL and CQL).
        yoeo_actor: YOEO (pi_phi), the parametric actor; 3 seeds, 1M steps per stage, 100 episodes.
        yoeo_nonparametric: YOEO (pi~), the non-parametric policy, same protocol.
    """

    bc: float
    yoeo_actor: float
    yoeo_nonparametric: float


#: Goo & Niekum, "You Only Evaluate Once: a Simple Baseline Algorithm for Offline RL", CoRL 2021, Table 1
#: ("Performance of YOEO and prior methods on a subset of D4RL benchmarks"): the BC, YOEO (pi_phi) and
#: YOEO (pi~) columns, keyed by D4RL dataset name (the paper evaluated D4RL's original datasets).
PAPER_TABLE1: dict[str, PaperScores] = {
    "halfcheetah-random": PaperScores(2.1, 4.5, 5.7),
    "hopper-random": PaperScores(9.8, 12.2, 12.3),
    "walker2d-random": PaperScores(1.6, 4.9, 4.1),
    "halfcheetah-medium-replay": PaperScores(38.4, 36.2, 30.9),
    "hopper-medium-replay": PaperScores(11.8, 42.5, 37.2),
    "walker2d-medium-replay": PaperScores(11.3, 41.9, 30.1),
    "halfcheetah-medium": PaperScores(36.1, 45.1, 43.6),
    "hopper-medium": PaperScores(29.0, 71.9, 62.5),
    "walker2d-medium": PaperScores(6.6, 74.1, 76.2),
    "halfcheetah-medium-expert": PaperScores(35.8, 41.9, 35.9),
    "hopper-medium-expert": PaperScores(111.9, 112.1, 112.0),
    "walker2d-medium-expert": PaperScores(6.4, 89.5, 84.3),
    "pen-human": PaperScores(34.4, 17.3, 43.6),
    "door-human": PaperScores(0.5, -0.1, 5.7),
    "relocate-human": PaperScores(0.0, -0.1, 0.2),
    "hammer-human": PaperScores(1.5, 2.6, 5.4),
    "pen-cloned": PaperScores(56.9, 32.6, 30.5),
    "door-cloned": PaperScores(-0.1, 0.1, 0.7),
    "relocate-cloned": PaperScores(-0.1, -0.1, -0.2),
    "hammer-cloned": PaperScores(0.8, 2.7, 1.2),
    "kitchen-complete": PaperScores(33.8, 63.2, 31.3),
    "kitchen-partial": PaperScores(33.8, 17.2, 46.8),
    "kitchen-mixed": PaperScores(47.5, 5.9, 40.4),
}

_GENERATED = re.compile(r"^yoeo-gen/(?P<task>[a-z0-9]+)/(?P<kind>[a-z0-9-]+?)(?:-tiny|-n\d+)?-v\d+$")
_MINARI_D4RL = re.compile(r"^D4RL/(?P<task>[a-z0-9]+)/(?P<kind>[a-z0-9-]+?)-v\d+$")
_D4RL_FILE = re.compile(r"^(?P<task>[a-z0-9]+)-(?P<kind>[a-z-]+?)(?:-v\d+)?$")
_D4RL_TASKS = ("halfcheetah", "hopper", "walker2d", "pen", "door", "relocate", "hammer", "kitchen")


def d4rl_name(dataset_id: str) -> str | None:
    """The D4RL dataset a dataset id stands for: ``yoeo-gen/hopper/medium-v0`` -> ``hopper-medium``,
    ``yoeo-gen/door/human-v0`` -> ``door-human``, ``yoeo-gen/kitchen/complete-v0`` -> ``kitchen-complete`` (size
    variants ``-tiny``/``-nN`` map to the same name), Minari's ``D4RL/door/human-v2`` -> ``door-human`` and a D4RL
    file stem ``hopper-medium-v2`` -> ``hopper-medium``; ``None`` for anything else."""
    text = dataset_id.strip()
    for pattern in (_GENERATED, _MINARI_D4RL, _D4RL_FILE):
        match = pattern.match(text)
        if match and match["task"] in _D4RL_TASKS:
            return f"{match['task']}-{match['kind']}"
    return None


def published_name(dataset_id: str) -> str:
    """A registry name for a dataset: ``yoeo-gen/hopper/medium-v0`` -> ``hopper-medium-gen`` (our generated data,
    not D4RL's; size variants keep their tag: ``hopper-medium-tiny-gen``), anything else its id made safe."""
    match = re.match(r"^yoeo-gen/(?P<task>[a-z0-9]+)/(?P<kind>[a-z0-9-]+?)-v(?P<version>\d+)$", dataset_id)
    if match:
        version = "" if match["version"] == "0" else f"-v{match['version']}"
        return f"{match['task']}-{match['kind']}-gen{version}"
    text = re.sub(r"[^A-Za-z0-9._-]+", "-", dataset_id).strip("-._")
    return text[:96] or "dataset"


# --------------------------------------------------------------------------------------------------- aggregation


@dataclass(frozen=True)
class SeedStat:
    """Per-seed mean scores of one policy kind on one dataset, and their mean and spread.

    Attributes:
        values: the per-seed mean D4RL-normalised scores, in run order.
        runs: the runs they come from.
    """

    values: tuple[float, ...] = ()
    runs: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        """Number of seeds."""
        return len(self.values)

    @property
    def mean(self) -> float | None:
        return statistics.fmean(self.values) if self.values else None

    @property
    def std(self) -> float | None:
        """Sample standard deviation over seeds (``None`` for fewer than two)."""
        return statistics.stdev(self.values) if len(self.values) >= 2 else None

    def cell(self) -> str:
        """``12.3 ± 1.2 (n=3)``, ``12.3 (n=1)`` or ``-``."""
        if not self.values:
            return "-"
        spread = "" if self.std is None else f" ± {self.std:.1f}"
        return f"{self.mean:.1f}{spread} (n={self.n})"

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "std": self.std, "n": self.n, "values": list(self.values), "runs": list(self.runs)}


@dataclass
class ReportRow:
    """One dataset of the report.

    Attributes:
        dataset: the dataset id (as the checkpoints record it).
        env_id: the task.
        d4rl: the corresponding D4RL dataset name, or ``None``.
        data_score: the dataset's own D4RL-normalised score, or ``None`` when unknown.
        data_score_source: where it comes from.
        bc / actor / nonparametric: the seeds' scores of each policy kind.
        paper: the paper's numbers for ``d4rl``, or ``None`` when it does not report the dataset.
        steps: training steps (``{"yoeo": [stage1, stage2], "bc": steps}``) as each run's ``train_config.json``
            records them (the plan's when it has none).
    """

    dataset: str
    env_id: str | None
    d4rl: str | None
    data_score: float | None
    data_score_source: str | None
    bc: SeedStat
    actor: SeedStat
    nonparametric: SeedStat
    paper: PaperScores | None
    steps: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"dataset": self.dataset, "env_id": self.env_id, "d4rl": self.d4rl, "data_score": self.data_score,
                "data_score_source": self.data_score_source, "bc": self.bc.to_dict(), "actor": self.actor.to_dict(),
                "nonparametric": self.nonparametric.to_dict(),
                "paper": None if self.paper is None else {"bc": self.paper.bc, "yoeo_actor": self.paper.yoeo_actor,
                                                          "yoeo_nonparametric": self.paper.yoeo_nonparametric},
                "steps": self.steps}


PAPER_NOTE = ("Paper: Goo & Niekum (2021), Table 1, for D4RL's own datasets (BC column borrowed from D4RL/CQL; "
              "YOEO averaged over 3 seeds, 1M gradient steps per stage, 100 episodes).")
DATA_NOTE = ("Our datasets are generated here by D4RL's recipes (`yoeo-gen/...`, see `yoeo datasets list`), not "
             "D4RL's data, and simulated with Gymnasium's v5/v1 environments: compare trends with the paper, not "
             "digits.")


@dataclass
class SuiteReport:
    """The per-dataset aggregate of a suite's evaluations."""

    out_dir: Path
    rows: list[ReportRow]
    notes: list[str]
    settings: list[dict[str, Any]]
    storage_dtype: str = "float32"  # the evaluated copies' tensor storage (float16: the slim copies)
    title: str = "YOEO suite: ours (generated data, mean ± std over seeds) vs paper Table 1"  # the chart's

    def markdown(self) -> str:
        """The table with a header line and the notes."""
        header = ["dataset", "D4RL name", "steps (YOEO / BC)", "data", "BC", "YOEO π_φ", "YOEO π~",
                  "paper BC", "paper YOEO π_φ", "paper YOEO π~"]
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for row in self.rows:
            paper = row.paper
            cells = [f"`{row.dataset}`", row.d4rl or "-", _steps_cell(row.steps),
                     "-" if row.data_score is None else f"{row.data_score:.1f}",
                     row.bc.cell(), row.actor.cell(), row.nonparametric.cell(),
                     *(["-"] * 3 if paper is None else
                       [f"{paper.bc:.1f}", f"{paper.yoeo_actor:.1f}", f"{paper.yoeo_nonparametric:.1f}"])]
            lines.append("| " + " | ".join(cells) + " |")
        text = ["D4RL-normalised scores (100 (R - random) / (expert - random), D4RL's reference returns): mean ± "
                "sample std over training seeds (n seeds) of each seed's mean over its evaluation episodes; "
                "`data` is the dataset's own score.", "", *lines, ""]
        text += [f"- {note}" for note in self.notes]
        return "\n".join(text) + "\n"

    def to_dict(self) -> dict[str, Any]:
        return {"out_dir": str(self.out_dir), "rows": [r.to_dict() for r in self.rows], "notes": list(self.notes),
                "settings": list(self.settings), "storage_dtype": self.storage_dtype}

    def plot(self, path: str | os.PathLike[str], per_panel: int = 12) -> Path:
        """A bar chart (data, BC, YOEO pi_phi, YOEO pi~ per dataset; error bars: std over seeds; the paper's
        numbers as markers), written atomically as PNG; more than ``per_panel`` datasets are drawn in panels of at
        most that many, one above the other."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        if not self.rows:
            raise SuiteEvalError("nothing to plot: the suite has no evaluated runs (run `yoeo suite-evaluate` first)")
        if per_panel < 1:
            raise ValueError(f"per_panel must be >= 1, got {per_panel}")
        series = [("data", "tab:gray", lambda r: (r.data_score, None), None),
                  ("BC", "tab:orange", lambda r: (r.bc.mean, r.bc.std), "bc"),
                  ("YOEO π_φ", "tab:blue", lambda r: (r.actor.mean, r.actor.std), "yoeo_actor"),
                  ("YOEO π~", "tab:green", lambda r: (r.nonparametric.mean, r.nonparametric.std),
                   "yoeo_nonparametric")]
        panels = -(-len(self.rows) // per_panel)
        per_panel = -(-len(self.rows) // panels)  # spread the rows evenly over the panels
        chunks = [self.rows[i:i + per_panel] for i in range(0, len(self.rows), per_panel)]
        width = 0.2
        fig, axes = plt.subplots(len(chunks), 1, squeeze=False,
                                 figsize=(max(7.0, 1.3 * per_panel + 3.5), 4.2 * len(chunks)))
        marked = False
        for ax, rows in zip(axes[:, 0], chunks):
            x = np.arange(len(rows))
            for k, (label, color, get, paper_field) in enumerate(series):
                offset = (k - 1.5) * width
                values = [get(r) for r in rows]
                means = [np.nan if m is None else m for m, _ in values]
                ax.bar(x + offset, means, width, color=color, label=label if ax is axes[0, 0] else None)
                spread = [(xi, m, s) for xi, m, (_, s) in zip(x + offset, means, values) if s]
                if spread:  # only bars with a spread over seeds get an error bar (n = 1 gets no cap)
                    xs, ms, ss = zip(*spread)
                    ax.errorbar(xs, ms, yerr=ss, fmt="none", ecolor="black", elinewidth=1, capsize=3)
                if paper_field is not None:
                    paper = [np.nan if r.paper is None else getattr(r.paper, paper_field) for r in rows]
                    if not all(math.isnan(v) for v in paper):
                        ax.scatter(x + offset, paper, marker="D", s=22, color="black", zorder=3,
                                   label=None if marked else "paper (D4RL data)")
                        marked = True
            ax.axhline(0.0, color="black", lw=0.8)
            ax.set_xticks(x, [r.d4rl or r.dataset for r in rows], rotation=30, ha="right")
            ax.set_ylabel("D4RL-normalised score")
        fig.suptitle(self.title)
        fig.legend(fontsize=8, loc="upper center", ncol=5, bbox_to_anchor=(0.5, 1.0 - 0.35 / fig.get_figheight()))
        fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.6 / fig.get_figheight()))
        return write_figure_png(fig, path)


def _compact(n: Any) -> str:
    if not isinstance(n, (int, float)):
        return "?"
    n = int(n)
    for unit, size in (("M", 1_000_000), ("k", 1_000)):
        if n >= size and n % (size // 10) == 0:
            value = n / size
            return f"{value:g}{unit}"
    return str(n)


def _steps_cell(steps: Mapping[str, Any]) -> str:
    yoeo = steps.get("yoeo")
    bc = steps.get("bc")
    left = "-" if not yoeo else " / ".join(sorted({"+".join(_compact(v) for v in pair) for pair in yoeo}))
    right = "-" if not bc else " / ".join(sorted({_compact(v) for v in bc}))
    return f"{left} / {right}" if yoeo or bc else "-"


def _trained_config(run: Any) -> Mapping[str, Any]:
    """The configuration the run finished with: its checkpoint's, else its ``train_config.json`` (both record the
    steps that ran for a run resumed with fewer steps or ended by ``--finish-by``), else the plan's."""
    for path, key in ((run.trained_checkpoint_dir / "config.json", f"{run.algorithm}_config"),
                      (Path(run.run_dir) / "train_config.json", run.algorithm)):
        try:
            recorded = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        block = recorded.get(key) if isinstance(recorded, dict) else None
        if isinstance(block, dict):
            return block
    return run.config


def run_steps(run_config: Mapping[str, Any], algorithm: str) -> Any:
    """The steps a run's configuration sets: ``[stage 1, stage 2]`` for YOEO, an int for BC."""
    if algorithm == "bc":
        return run_config.get("steps")
    return [(run_config.get("value") or {}).get("steps"), (run_config.get("action_value") or {}).get("steps")]


def build_report(out_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
                 storage_dtype: str = "float32") -> SuiteReport:
    """Read every run's ``eval/*.json`` and ``eval/dataset.json`` and aggregate them per dataset.

    ``out_dir`` may name several suites (say, one per task, trained side by side): their runs are aggregated
    together, so the seeds of a dataset may come from different suites.

    ``storage_dtype="float16"`` reads the evaluations of the runs' float16 slim copies (``eval-float16/``, written
    by ``yoeo suite-evaluate --storage-dtype float16``): the scores of what ``suite-publish --slim
    --storage-dtype float16`` ships.

    Raises:
        SuiteEvalError: not a suite directory, or an unknown storage dtype.
    """
    dirs = suite_dirs(out_dir)
    if not dirs:
        raise SuiteEvalError("no suite directory given")
    out = dirs[0]
    runs = [run for suite in dirs for run in read_suite(suite, storage_dtype)]
    results_dir = runs[0].eval_dir.name if runs else "eval"
    grouped: dict[str, dict[str, list[tuple[str, float]]]] = {}
    info: dict[str, dict[str, Any]] = {}
    steps: dict[str, dict[str, list[Any]]] = {}
    notes: list[str] = []
    settings: list[dict[str, Any]] = []
    unevaluated = []
    for run in runs:
        found = False
        dataset = run.dataset
        for kind in SUITE_POLICY_KINDS[run.algorithm]:
            payload = read_eval(run.eval_path(kind))
            if payload is None:
                continue
            found = True
            block = payload.get("suite_eval") or {}
            dataset = str((block.get("dataset") or {}).get("id") or run.dataset)
            bucket = grouped.setdefault(dataset, {k: [] for k in ("bc", "actor", "nonparametric")})
            info.setdefault(dataset, {"env_id": payload.get("task")})
            options = block.get("options")
            if options is not None and options not in settings:
                settings.append(options)
            score = ((payload.get("summary") or {}).get("scores") or {}).get("d4rl")
            if score is None:
                why = (payload.get("scores_not_applicable") or {}).get("d4rl", "no D4RL reference for the task")
                notes.append(f"{run.name}/{kind}: no D4RL score ({why})")
                continue
            bucket[kind].append((run.name, float(score["mean"])))
        if not found:
            unevaluated.append(run.name)
            continue
        dataset_info = read_eval(run.eval_dir / DATASET_FILE) or {}
        if dataset_info.get("score") is not None and dataset_info.get("id") == dataset \
                and "data_score" not in info[dataset]:
            info[dataset]["data_score"] = float(dataset_info["score"])
            info[dataset]["data_score_source"] = dataset_info.get("source")
        trained = _trained_config(run)
        if trained:
            steps.setdefault(dataset, {}).setdefault(run.algorithm, [])
            value = run_steps(trained, run.algorithm)
            if value not in steps[dataset][run.algorithm]:
                steps[dataset][run.algorithm].append(value)
    rows = []
    for dataset in sorted(grouped, key=lambda d: (str(info[d].get("env_id")), d)):
        name = d4rl_name(dataset)
        kinds = grouped[dataset]
        rows.append(ReportRow(
            dataset=dataset, env_id=info[dataset].get("env_id"), d4rl=name,
            data_score=info[dataset].get("data_score"), data_score_source=info[dataset].get("data_score_source"),
            bc=seed_stat(kinds["bc"]), actor=seed_stat(kinds["actor"]),
            nonparametric=seed_stat(kinds["nonparametric"]),
            paper=PAPER_TABLE1.get(name) if name else None, steps=steps.get(dataset, {})))
    for row in rows:
        if row.data_score is not None and not str(row.data_score_source or "").startswith("manifest"):
            notes.append(f"data score of `{row.dataset}`: {row.data_score_source}")
    if unevaluated:
        notes.insert(0, f"not evaluated yet (no {results_dir}/*.json): {', '.join(unevaluated)}")
    if settings:
        described = "; ".join(f"{s.get('episodes')} episodes, backend {s.get('backend')}, eval seed {s.get('seed')}"
                              + (f", episode limit {s['max_episode_steps']}" if s.get("max_episode_steps") else "")
                              for s in settings)
        notes.insert(0, ("evaluation: " if len(settings) == 1 else "MIXED evaluation settings: ") + described)
        if any(s.get("max_episode_steps") for s in settings):
            notes.append("a shortened episode limit makes the scores incomparable with D4RL's and the paper's")
    if storage_dtype != "float32":
        notes.insert(0, f"scores of the runs' {storage_dtype} slim copies ({results_dir}/), as "
                        f"`yoeo suite-publish --slim --storage-dtype {storage_dtype}` publishes them")
    notes += [PAPER_NOTE, DATA_NOTE]
    return SuiteReport(out, rows, notes, settings, storage_dtype)


def seed_stat(pairs: Sequence[tuple[str, float]]) -> SeedStat:
    """The :class:`SeedStat` of ``(run, score)`` pairs."""
    return SeedStat(tuple(v for _, v in pairs), tuple(r for r, _ in pairs))


def write_report(report: SuiteReport, out_md: str | os.PathLike[str] | None = None,
                 out_png: str | os.PathLike[str] | None = None,
                 out_json: str | os.PathLike[str] | None = None) -> list[Path]:
    """Write the Markdown table, the bar chart and the JSON form (each atomically) where asked; the paths."""
    written = []
    if out_md is not None:
        atomic_write_text(out_md, report.markdown())
        written.append(Path(out_md))
    if out_png is not None:
        written.append(report.plot(out_png))
    if out_json is not None:
        atomic_write_text(out_json, json.dumps(report.to_dict(), indent=2, sort_keys=True) + "\n")
        written.append(Path(out_json))
    return written


__all__ = ["PAPER_TABLE1", "PaperScores", "ReportRow", "SeedStat", "SuiteReport", "build_report", "d4rl_name",
           "published_name", "write_report"]
