"""Publish a suite's evaluated policies to a registry: one YOEO and one BC policy per dataset.

What is published, per dataset of an evaluated suite (:mod:`yoeo_policies.suite_eval`):

- ``ORG/<name>`` (``yoeo/hopper-medium-gen`` for ``yoeo-gen/hopper/medium-v0``, ``-gen`` because the data were
  generated here, not D4RL's): the YOEO checkpoint of the run with the lowest training seed (seed 0 of a
  ``--seeds 0 1 2`` suite). Its default policy (``load_policy(id)``) is the **non-parametric policy** pi~, the
  argmax of the pessimistic Q over the dataset's own actions: the greedy behavioural policy the method is built
  around, and in the paper the better of the two where data are few or narrow (Adroit ``human``, kitchen
  ``partial``/``mixed``). It needs the training dataset (the model card says which and how to make it again);
  ``load_policy(id, kind="actor")`` gives the parametric actor pi_phi, which needs nothing else.
- ``ORG/<name>-bc``: the behaviour-cloning baseline of the lowest seed.

``eval_results.json`` is the published seed's evaluation of the default policy, with a ``suite`` block holding
every seed's scores (both YOEO policies) and their mean and spread; the model card shows them as a table, next to
the paper's numbers for the corresponding D4RL dataset. Publishing again publishes nothing new when the latest
revision already holds the same checkpoint and the same results (a revision is never overwritten; new results or
a retrained checkpoint become the next revision).

    yoeo suite-publish runs/ --registry ~/.cache/yoeo-policies/registry --org yoeo --slim
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any, Mapping, Sequence

from .registry import Registry, RegistryEntry
from .suite_eval import SuiteEvalError, SuiteRun, read_eval, read_suite
from .suite_report import PAPER_TABLE1, SeedStat, d4rl_name, published_name

#: The policy ``load_policy(id)`` gives for each algorithm's published id.
DEFAULT_KIND: dict[str, str] = {"yoeo": "nonparametric", "bc": "bc"}
_KIND_LABELS = {"actor": "YOEO π_φ (actor)", "nonparametric": "YOEO π~ (non-parametric)", "bc": "BC"}


@dataclass(frozen=True)
class PublishedPolicy:
    """One id :func:`publish_suite` handled.

    Attributes:
        policy_id: the id with its revision (``yoeo/hopper-medium-gen@r1``).
        run: the run whose checkpoint it holds.
        algorithm: ``"yoeo"`` or ``"bc"``.
        policy_kind: the default policy of the id.
        dataset: the training dataset's id.
        status: ``"published"`` (a new revision) or ``"unchanged"`` (the latest revision already has it).
        seeds: the training seeds whose scores the card lists.
    """

    policy_id: str
    run: str
    algorithm: str
    policy_kind: str
    dataset: str
    status: str
    seeds: tuple[int, ...]


def portable_dataset_spec(spec: Any) -> Any:
    """A dataset spec as published: a pack or file path (``pack:/tmp/packs/hopper-medium``, ``/data/x.hdf5``)
    reduced to its last component (``pack:hopper-medium``, ``x.hdf5``), so that no machine's directories ship;
    Minari ids and anything else unchanged."""
    if not isinstance(spec, str):
        return spec
    prefix, sep, rest = spec.partition(":")
    if sep and prefix == "pack":
        return f"pack:{PurePath(rest).name or rest}"
    if PurePath(spec).is_absolute() or spec.startswith("~"):
        return PurePath(spec).name
    return spec


def _score(payload: Mapping[str, Any] | None) -> float | None:
    if not payload:
        return None
    block = ((payload.get("summary") or {}).get("scores") or {}).get("d4rl") or {}
    return None if block.get("mean") is None else float(block["mean"])


def _group(runs: Sequence[SuiteRun]) -> dict[tuple[str, str], list[tuple[SuiteRun, dict[str, dict[str, Any]]]]]:
    """``(dataset id, algorithm) -> [(run, {kind: eval payload})]`` for the runs with evaluations."""
    groups: dict[tuple[str, str], list[tuple[SuiteRun, dict[str, dict[str, Any]]]]] = {}
    for run in runs:
        payloads = {kind: p for kind in run.policy_kinds if (p := read_eval(run.eval_path(kind))) is not None}
        if not payloads:
            continue
        first = next(iter(payloads.values()))
        dataset = str(((first.get("suite_eval") or {}).get("dataset") or {}).get("id") or run.dataset)
        groups.setdefault((dataset, run.algorithm), []).append((run, payloads))
    return groups


def _suite_block(members: Sequence[tuple[SuiteRun, dict[str, dict[str, Any]]]], chosen: SuiteRun,
                 source_files: Mapping[str, Any], slim: bool) -> dict[str, Any]:
    """What ``suite`` of the published ``eval_results.json`` records (the storage dtype only when not float32, so
    that float32 publications compare equal to those made before float16 storage existed)."""
    kinds = chosen.policy_kinds
    seeds = [{"run": run.name, "seed": run.seed, **{kind: _score(payloads.get(kind)) for kind in kinds}}
             for run, payloads in sorted(members, key=lambda m: (m[0].seed, m[0].name))]
    summary = {}
    for kind in kinds:
        values = [s[kind] for s in seeds if s[kind] is not None]
        stat = SeedStat(tuple(values))
        summary[kind] = {"mean": stat.mean, "std": stat.std, "n": stat.n}
    options = (next(iter(members[0][1].values())).get("suite_eval") or {}).get("options")
    return {"published_run": chosen.name, "published_seed": chosen.seed, "default_kind": DEFAULT_KIND[chosen.algorithm],
            "seeds": seeds, "summary": summary, "options": options, "source_checkpoint_files": dict(source_files),
            "slim": bool(slim),
            **({"storage_dtype": chosen.storage_dtype} if chosen.storage_dtype != "float32" else {})}


def _card_notes(block: Mapping[str, Any], dataset: str, algorithm: str) -> list[str]:
    kinds = list(block["summary"])
    lines = ["## Suite results (all training seeds)", "",
             f"Published: the checkpoint of run `{block['published_run']}` (training seed {block['published_seed']}, "
             "the lowest seed of the suite); `eval_results.json` holds its evaluation of the default policy. "
             "D4RL-normalised scores, each seed's mean over its evaluation episodes:", "",
             "| run | seed | " + " | ".join(_KIND_LABELS[k] for k in kinds) + " |",
             "|---|---|" + "---|" * len(kinds)]
    for seed in block["seeds"]:
        cells = ["-" if seed[k] is None else f"{seed[k]:.1f}" for k in kinds]
        lines.append(f"| `{seed['run']}` | {seed['seed']} | " + " | ".join(cells) + " |")
    cells = []
    for kind in kinds:
        stat = block["summary"][kind]
        spread = "" if stat["std"] is None else f" ± {stat['std']:.1f}"
        cells.append("-" if stat["mean"] is None else f"**{stat['mean']:.1f}{spread}** (n={stat['n']})")
    lines.append("| mean ± std over seeds | | " + " | ".join(cells) + " |")
    options = block.get("options") or {}
    if options:
        limit = f", episode limit {options['max_episode_steps']}" if options.get("max_episode_steps") else ""
        lines += ["", f"Evaluation: {options.get('episodes')} episodes per seed on the `{options.get('backend')}` "
                      f"backend, episode i reset with seed {options.get('seed')} + i{limit}."]
    name = d4rl_name(dataset)
    paper = PAPER_TABLE1.get(name) if name else None
    if paper is not None:
        numbers = (f"BC {paper.bc:.1f}" if algorithm == "bc" else
                   f"YOEO π_φ {paper.yoeo_actor:.1f}, YOEO π~ {paper.yoeo_nonparametric:.1f}")
        lines += ["", f"The paper (Goo & Niekum 2021, Table 1) reports {numbers} on D4RL's `{name}`; these data "
                      "were generated here by D4RL's recipe, not D4RL's, so compare trends, not digits."]
    if algorithm == "yoeo":
        lines += ["", "Default policy: the non-parametric policy π~ (`load_policy(id)`), the argmax of the "
                      "pessimistic Q over the dataset's own actions, which needs the training dataset (see Usage); "
                      "`load_policy(id, kind='actor')` gives the parametric actor π_φ, which needs nothing else."]
    return [*lines, ""]


def publish_suite(
    out_dir: str | os.PathLike[str],
    registry_dir: str | os.PathLike[str],
    *,
    org: str = "yoeo",
    slim: bool = False,
    runs: Sequence[str] | None = None,
    storage_dtype: str = "float32",
) -> list[PublishedPolicy]:
    """Publish one YOEO and one BC id per evaluated dataset of a suite (see the module docstring).

    Args:
        out_dir: the suite directory, evaluated by ``yoeo suite-evaluate``.
        registry_dir: the registry root to publish into.
        org: the ids' organisation part.
        slim: publish slim checkpoints (:meth:`Registry.publish`'s ``slim``: YOEO's ``q`` and ``actor`` without
            the value ensemble and optimiser state; BC without optimiser state); both policies still load.
        runs: only these runs (default: every evaluated run).
        storage_dtype: ``"float16"`` (with ``slim``) publishes each run's float16 copy with that copy's own
            evaluations (``yoeo suite-evaluate --storage-dtype float16`` makes both).

    Raises:
        SuiteEvalError: not a suite directory, unknown runs, or nothing evaluated to publish.
        RegistryError / CheckpointError / InvalidEvalResultsError: what :meth:`Registry.publish` raises.
    """
    from .checkpoint import read_config

    if storage_dtype != "float32" and not slim:
        raise SuiteEvalError(f"storage dtype {storage_dtype} is for slim revisions: pass slim=True (--slim) with it")
    all_runs = read_suite(out_dir, storage_dtype)
    if runs:
        known = {r.name for r in all_runs}
        unknown = [n for n in runs if n not in known]
        if unknown:
            raise SuiteEvalError(f"unknown suite run(s) {', '.join(map(repr, unknown))}; the suite has: "
                                 f"{', '.join(sorted(known)) or '(none)'}")
        all_runs = [r for r in all_runs if r.name in set(runs)]
    groups = _group(all_runs)
    if not groups:
        of_copy, flag = ("", "") if storage_dtype == "float32" else (f" of its {storage_dtype} copy",
                                                                      f" --storage-dtype {storage_dtype}")
        raise SuiteEvalError(f"nothing to publish in {out_dir}: no run has evaluation results{of_copy} (run `yoeo "
                             f"suite-evaluate {out_dir}{flag}` first)")
    registry = Registry(registry_dir)
    published: list[PublishedPolicy] = []
    for (dataset, algorithm), members in sorted(groups.items()):
        default = DEFAULT_KIND[algorithm]
        candidates = [m for m in members if default in m[1]]
        if not candidates:
            raise SuiteEvalError(f"dataset {dataset!r} ({algorithm}): no run has an evaluation of its default "
                                 f"policy ({default}); run `yoeo suite-evaluate {out_dir}`")
        chosen, payloads = min(candidates, key=lambda m: (m[0].seed, m[0].name))
        source_files = read_config(chosen.checkpoint_dir).get("files") or {}
        block = _suite_block(members, chosen, source_files, slim)
        name = published_name(dataset) + ("-bc" if algorithm == "bc" else "")
        policy_id = f"{org}/{name}"
        seeds = tuple(s["seed"] for s in block["seeds"])
        latest = registry.find(policy_id)
        if latest is not None and _same(latest, block):
            published.append(PublishedPolicy(str(latest.id), chosen.name, algorithm, default, dataset, "unchanged",
                                             seeds))
            continue
        payload = dict(payloads[default])
        if isinstance(payload.get("suite_eval"), Mapping):
            payload["suite_eval"] = {**payload["suite_eval"],
                                     "dataset_spec": portable_dataset_spec(payload["suite_eval"].get("dataset_spec"))}
        payload["suite"] = block
        entry = registry.publish(chosen.checkpoint_dir, policy_id, payload, policy_kind=default, slim=slim,
                                 storage_dtype=storage_dtype, card_notes=_card_notes(block, dataset, algorithm),
                                 source_label=chosen.checkpoint_label)
        published.append(PublishedPolicy(str(entry.id), chosen.name, algorithm, default, dataset, "published",
                                         seeds))
    return published


def _same(entry: RegistryEntry, block: Mapping[str, Any]) -> bool:
    """The entry was published from this checkpoint with these results (slim or full as asked now)."""
    try:
        results = entry.read_eval_results() or {}
    except (OSError, ValueError):
        return False
    return results.get("suite") == dict(block)


def published_table(policies: Sequence[PublishedPolicy]) -> str:
    """One line per id: id, status, default policy, run, dataset."""
    width = max([len(p.policy_id) for p in policies] + [2])
    lines = [f"{'id':<{width}}  {'status':<9}  {'default':<13}  {'run (seeds)':<34}  dataset"]
    for p in policies:
        seeds = ",".join(map(str, p.seeds))
        lines.append(f"{p.policy_id:<{width}}  {p.status:<9}  {p.policy_kind:<13}  "
                     f"{p.run + ' (' + seeds + ')':<34}  {p.dataset}")
    return "\n".join(lines)


__all__ = ["DEFAULT_KIND", "PublishedPolicy", "portable_dataset_spec", "publish_suite", "published_table"]
