"""The results table of a registry: per dataset, the data's own score, BC, YOEO pi_phi and YOEO pi~ as published.

``yoeo suite-report`` aggregates a suite directory's evaluations; a registry's revisions come from many suites (one
GPU session each) and carry what they need in their ``eval_results.json``: the ``suite`` block of
``yoeo suite-publish`` lists every training seed's score of each policy kind, and ``suite_eval`` names the dataset
(id and sha256) and the evaluation options. :func:`build_registry_report` reads the latest revision of every policy
published that way into a :class:`~yoeo_policies.suite_report.SuiteReport`, so that the table, the chart and the
JSON are the suite report's.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .suite_eval import SuiteEvalError, dataset_score
from .suite_report import (DATA_NOTE, PAPER_NOTE, PAPER_TABLE1, ReportRow, SuiteReport, d4rl_name, run_steps,
                           seed_stat)

#: The policy kinds of a suite-published YOEO revision and of its BC baseline, in the suite block's seed records.
_KINDS = ("bc", "actor", "nonparametric")


def build_registry_report(root: str | os.PathLike[str] | None = None) -> SuiteReport:
    """Aggregate the latest revision of every suite-published policy of the registry at ``root`` (default: the
    shipped registry) per dataset.

    Each row's scores are the published revisions' per-seed means (``eval_results.json`` ``suite.seeds``) and its
    steps the published checkpoints' (``config.json`` ``training``). Revisions published without a suite block
    (``yoeo publish`` of a single checkpoint) have no per-seed scores and are listed in a note.

    Raises:
        SuiteEvalError: the registry holds no suite-published revision.
    """
    from .registry import Registry, shipped_registry_dir

    registry_root = Path(root) if root is not None else shipped_registry_dir()
    registry = Registry(registry_root, read_only=True)
    # named as the package ships it, not by this machine's path, for reports that go into documentation
    label = str(registry_root) if root is not None else "the shipped registry (yoeo_policies/pretrained/)"
    grouped: dict[str, dict[str, list[tuple[str, float]]]] = {}
    info: dict[str, dict[str, Any]] = {}
    steps: dict[str, dict[str, list[Any]]] = {}
    settings: list[dict[str, Any]] = []
    skipped: list[str] = []
    for entry in registry.entries(latest_only=True):
        results = entry.read_eval_results() or {}
        suite, block = results.get("suite"), results.get("suite_eval") or {}
        dataset = (block.get("dataset") or {}).get("id")
        if not isinstance(suite, dict) or not dataset:
            skipped.append(str(entry.id))
            continue
        bucket = grouped.setdefault(dataset, {kind: [] for kind in _KINDS})
        for seed in suite.get("seeds") or []:
            for kind in _KINDS:
                if seed.get(kind) is not None:
                    bucket[kind].append((f"{entry.id} seed {seed.get('seed')}", float(seed[kind])))
        options = {**(suite.get("options") or {}), "storage_dtype": suite.get("storage_dtype", "float32")}
        if options not in settings:
            settings.append(options)
        row_info = info.setdefault(dataset, {"env_id": results.get("task"), "sha256": block["dataset"].get("sha256")})
        algorithm = str(block.get("algorithm") or ("bc" if entry.policy_kind == "bc" else "yoeo"))
        trained = _training_steps(entry.path, algorithm)
        if trained is not None and trained not in steps.setdefault(dataset, {}).setdefault(algorithm, []):
            steps[dataset][algorithm].append(trained)
        row_info.setdefault("ids", []).append(str(entry.id))
    if not grouped:
        raise SuiteEvalError(f"the registry at {registry_root} holds no revision published by `yoeo suite-publish` "
                             "(none has per-seed scores in its eval_results.json)")
    rows = []
    other_generation = []
    for dataset in sorted(grouped, key=lambda d: (str(info[d].get("env_id")), d)):
        name = d4rl_name(dataset)
        score = dataset_score(dataset, info[dataset].get("sha256"), info[dataset].get("env_id"), other_generation=True)
        if score is not None and score.get("other_generation"):
            other_generation.append(name or dataset)
        kinds = grouped[dataset]
        rows.append(ReportRow(
            dataset=dataset, env_id=info[dataset].get("env_id"), d4rl=name,
            data_score=None if score is None else score["score"],
            data_score_source=None if score is None else score["source"],
            bc=seed_stat(kinds["bc"]), actor=seed_stat(kinds["actor"]),
            nonparametric=seed_stat(kinds["nonparametric"]),
            paper=PAPER_TABLE1.get(name) if name else None, steps=steps.get(dataset, {})))
    notes = [f"the latest revision of every suite-published policy of {label}: "
             f"{sum(len(i['ids']) for i in info.values())} revisions"]
    described = sorted({f"{s.get('episodes')} episodes on {s.get('backend')} ({s.get('storage_dtype')} weights)"
                        for s in settings})
    notes.append("evaluation: " + "; ".join(described))
    if other_generation:
        notes.append("data score from the manifest's recorded generation of the data, not the one the policies were "
                     f"trained on (same recipe and size, generated on another machine): {', '.join(other_generation)}")
    if skipped:
        notes.append(f"left out (published without per-seed scores): {', '.join(sorted(skipped))}")
    notes += [PAPER_NOTE, DATA_NOTE]
    return SuiteReport(Path(label) if root is None else registry_root, rows, notes, settings,
                       storage_dtype="as published",
                       title="Registry: ours (generated data, mean ± std over seeds) vs paper Table 1")


def _training_steps(checkpoint_dir: Path, algorithm: str) -> Any:
    """The steps a published checkpoint ran (``[stage 1, stage 2]`` for YOEO, an int for BC; its config records
    the steps that ran), or ``None``."""
    try:
        block = json.loads((checkpoint_dir / "config.json").read_text(encoding="utf-8")).get(f"{algorithm}_config")
    except (OSError, ValueError, AttributeError):
        return None
    return run_steps(block, algorithm) if isinstance(block, dict) else None

