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

Seeds of one dataset trained in different sessions (different suites) are published together with
``merge_seeds_from`` (``--merge-seeds-from ID[@REV]``): the seed records of an earlier revision of the same id are
added to the new revision's ``suite.seeds`` and its mean and spread. A merged record keeps its run name and says
where it came from (``"from": "yoeo/hopper-medium-gen@r3"``; records of this suite have no ``from``) and with what
it was evaluated (``options``, ``storage_dtype``); once seeds are merged every record names the sha256 of the data
it was trained on (``dataset_sha256``: data regenerated from the same recipe on another machine differ in it), and
the model card says which seeds come from which revision, which data and which evaluation. Seeds trained in
separate ``train-suite`` processes of one session publish together from their suite directories (``yoeo
suite-publish DIR DIR ...``): each record names its suite (``"suite": "suite_hopper1m_s1"``) and its data's sha256.
Within a dataset and algorithm a training seed may appear once and every seed must have been evaluated alike.

    yoeo suite-publish runs/ --registry ~/.cache/yoeo-policies/registry --org yoeo --slim
    yoeo suite-publish runs/s19 --registry R --slim --storage-dtype float16 \
        --merge-seeds-from yoeo/hopper-medium-gen@r3 yoeo/hopper-medium-gen-bc@r2
    yoeo suite-publish runs/s25/suite_hopper1m runs/s25/suite_hopper1m_s1 --registry R --slim --storage-dtype float16
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any, Mapping, Sequence

from .registry import PolicyId, PolicyNotFoundError, Registry, RegistryEntry, parse_policy_id
from .suite_eval import SUITE_POLICY_KINDS, SuiteEvalError, SuiteRun, read_eval, read_suite, runs_named, suite_dirs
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


def _dataset_sha(payloads: Mapping[str, Mapping[str, Any]]) -> str | None:
    """The sha256 of the data a run was trained on, as its evaluations record it."""
    for payload in payloads.values():
        sha = (((payload.get("suite_eval") or {}).get("dataset")) or {}).get("sha256")
        if sha:
            return str(sha)
    return None


def _suite_block(members: Sequence[tuple[SuiteRun, dict[str, dict[str, Any]]]], chosen: SuiteRun,
                 source_files: Mapping[str, Any], slim: bool,
                 merged: Sequence[Mapping[str, Any]] = (), several_suites: bool = False) -> dict[str, Any]:
    """What ``suite`` of the published ``eval_results.json`` records (the storage dtype only when not float32, so
    that float32 publications compare equal to those made before float16 storage existed). ``merged``: seed
    records of earlier revisions (:func:`_merged_records`); with them, or with members from ``several_suites``,
    every record names its data's sha256, and with ``several_suites`` its suite directory's name."""
    kinds = chosen.policy_kinds
    seeds = [{"run": run.name, "seed": run.seed, **{kind: _score(payloads.get(kind)) for kind in kinds},
              **({"suite": run.run_dir.parent.name} if several_suites else {}),
              **({"dataset_sha256": _dataset_sha(payloads)} if merged or several_suites else {})}
             for run, payloads in members]
    seeds = sorted([*seeds, *(dict(record) for record in merged)], key=lambda s: (s["seed"], s["run"]))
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


def _merged_records(registry: Registry, pid: PolicyId, members: Sequence[tuple[SuiteRun, dict[str, dict[str, Any]]]],
                    dataset: str, algorithm: str, env_id: str | None) -> tuple[str, list[dict[str, Any]]]:
    """The seed records of the earlier revision ``pid`` to merge into this suite's: ``(its id with revision,
    records)``, each record with ``from``, ``options``, ``storage_dtype`` and ``dataset_sha256`` (those it carries
    already, from an earlier merge, are kept).

    Raises:
        SuiteEvalError: no such revision, a revision without per-seed scores, one of another dataset, environment
            or algorithm, or a seed this suite trained too.
    """
    try:
        entry = registry.resolve(pid)
    except PolicyNotFoundError as exc:
        raise SuiteEvalError(f"--merge-seeds-from {pid}: no such revision ({exc})") from exc
    label = str(entry.id)
    results = entry.read_eval_results() or {}
    block = results.get("suite")
    records = block.get("seeds") if isinstance(block, Mapping) else None
    if not isinstance(records, list) or not records:
        raise SuiteEvalError(f"--merge-seeds-from {label}: the revision has no per-seed scores (no `suite` block with "
                             "`seeds` in its eval_results.json: it was not published by `yoeo suite-publish`)")
    evaluated = results.get("suite_eval") or {}
    theirs = {"dataset": ((evaluated.get("dataset") or {}).get("id")) or entry.dataset,
              "env id": results.get("task") or entry.task,
              "algorithm": evaluated.get("algorithm") or ("bc" if block.get("default_kind") == "bc" else "yoeo")}
    ours = {"dataset": dataset, "env id": env_id, "algorithm": algorithm}
    for what in ours:
        if theirs[what] != ours[what]:
            raise SuiteEvalError(f"--merge-seeds-from {label}: its {what} is {theirs[what]!r}, this suite's is "
                                 f"{ours[what]!r}; only seeds of the same {what} can be merged")
    own = {run.seed: run.name for run, _ in members}
    sha = ((evaluated.get("dataset") or {}).get("sha256"))
    out = []
    for record in records:
        if not isinstance(record, Mapping) or not isinstance(record.get("seed"), int) or "run" not in record:
            raise SuiteEvalError(f"--merge-seeds-from {label}: malformed seed record {record!r}")
        if record["seed"] in own:
            hint = (f" (without a revision the latest, {label}, is merged: name the earlier one, {pid.repo_id}@rN)"
                    if pid.wants_latest else "")
            raise SuiteEvalError(f"--merge-seeds-from {label}: training seed {record['seed']} is in this suite (run "
                                 f"{own[record['seed']]!r}) and in {label} (run {record['run']!r}); a seed can be "
                                 f"listed once{hint}")
        out.append({"run": record["run"], "seed": record["seed"],
                    **{kind: record.get(kind) for kind in SUITE_POLICY_KINDS[algorithm]},
                    "from": record.get("from") or label,
                    "options": record.get("options", block.get("options")),
                    "storage_dtype": record.get("storage_dtype", block.get("storage_dtype", "float32")),
                    "dataset_sha256": record.get("dataset_sha256", sha)})
    return label, out


def _merge_plan(merge_seeds_from: Sequence[str], policy_ids: Sequence[str]) -> dict[str, list[PolicyId]]:
    """``policy id -> [earlier revisions to merge]``.

    Raises:
        SuiteEvalError: a malformed id, or one this suite does not publish.
    """
    plan: dict[str, list[PolicyId]] = {}
    for text in merge_seeds_from:
        try:
            pid = parse_policy_id(text)
        except ValueError as exc:
            raise SuiteEvalError(f"--merge-seeds-from {text!r}: {exc}") from exc
        if pid.repo_id not in policy_ids:
            raise SuiteEvalError(f"--merge-seeds-from {text}: this suite does not publish {pid.repo_id} (it publishes "
                                 f"{', '.join(policy_ids) or 'nothing'}); seeds are merged into the same id only")
        plan.setdefault(pid.repo_id, []).append(pid)
    return plan


def _seeds_text(records: Sequence[Mapping[str, Any]]) -> str:
    """``seeds 0, 2 (this suite) and 1 (`yoeo/x@r3`)``: training seeds by where their records come from."""
    sources: dict[str, list[str]] = {}
    for record in records:
        source = (f"`{record['from']}`" if record.get("from") else
                  f"suite `{record['suite']}`" if record.get("suite") else "this suite")
        sources.setdefault(source, []).append(str(record["seed"]))
    parts = [f"{', '.join(seeds)} ({source})" for source, seeds in sources.items()]
    return ("seed " if len(records) == 1 else "seeds ") + " and ".join(parts)


def _evaluation_text(options: Mapping[str, Any], storage_dtype: str | None) -> str:
    limit = f", episode limit {options['max_episode_steps']}" if options.get("max_episode_steps") else ""
    weights = f", {storage_dtype} weights" if storage_dtype and storage_dtype != "float32" else ""
    return (f"{options.get('episodes')} episodes on the `{options.get('backend')}` backend, episode i reset with "
            f"seed {options.get('seed')} + i{limit}{weights}")


def _evaluation_of(record: Mapping[str, Any], block: Mapping[str, Any]) -> tuple[Mapping[str, Any], str]:
    """A seed record's evaluation options and storage dtype: a merged record's own, else the suite block's."""
    if record.get("from"):
        return record.get("options") or {}, str(record.get("storage_dtype") or "float32")
    return block.get("options") or {}, str(block.get("storage_dtype", "float32"))


def _grouped(records: Sequence[Mapping[str, Any]], key: Any) -> list[list[Mapping[str, Any]]]:
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for record in records:
        groups.setdefault(json.dumps(key(record), sort_keys=True), []).append(record)
    return list(groups.values())


def _merge_notes(block: Mapping[str, Any], dataset: str) -> list[str]:
    """What the card says of seeds merged from earlier revisions: where their scores come from, how each seed was
    evaluated where that differs, and which data each seed was trained on."""
    records = block["seeds"]
    lines = ["", f"Seeds whose *from* names a revision were trained and evaluated in an earlier session and published "
                 "there; their scores are that revision's (`suite.seeds` of its `eval_results.json`). The mean ± std "
                 f"is over all {len(records)} seeds."]
    evaluations = _grouped(records, lambda r: _evaluation_of(r, block))
    if len(evaluations) > 1:
        parts = [f"{_seeds_text(group)}: {_evaluation_text(*_evaluation_of(group[0], block))}" for group in evaluations]
        lines += ["", "The seeds were not all evaluated alike, so their scores compare only roughly: "
                      + "; ".join(parts) + "."]
    return lines + _data_notes(records, dataset)


def _data_notes(records: Sequence[Mapping[str, Any]], dataset: str) -> list[str]:
    """Which data each seed was trained on (the records name their data's sha256)."""
    lines: list[str] = []
    data = _grouped(records, lambda r: r.get("dataset_sha256"))
    if len(data) == 1:
        sha = data[0][0].get("dataset_sha256")
        every = "Both" if len(records) == 2 else f"All {len(records)}"
        lines += ["", f"{every} seeds were trained on the same data: `{dataset}`, sha256 `{sha}`."]
    else:
        parts = [f"{_seeds_text(group)} on sha256 `{group[0].get('dataset_sha256') or 'unrecorded'}`"
                 for group in data]
        lines += ["", f"The seeds were not all trained on the same data: `{dataset}` was made more than once by the "
                      "same recipe (made on another machine, its floating-point values and so its sha256 differ): "
                      + "; ".join(parts) + "."]
    return lines


def _alike(block: Mapping[str, Any]) -> bool:
    """Every seed record was evaluated with the suite block's options and storage dtype."""
    return len(_grouped(block["seeds"], lambda r: _evaluation_of(r, block))) == 1


def _card_notes(block: Mapping[str, Any], dataset: str, algorithm: str) -> list[str]:
    kinds = list(block["summary"])
    merged = any(seed.get("from") for seed in block["seeds"])
    several = any(seed.get("suite") for seed in block["seeds"])
    of = "these suites" if several else "this suite" if merged else "the suite"
    lines = ["## Suite results (all training seeds)", "",
             f"Published: the checkpoint of run `{block['published_run']}` (training seed {block['published_seed']}, "
             f"the lowest seed of {of}); `eval_results.json` holds its evaluation of "
             "the default policy. "
             "D4RL-normalised scores, each seed's mean over its evaluation episodes:", "",
             "| run | seed | " + ("from | " if merged else "") + " | ".join(_KIND_LABELS[k] for k in kinds) + " |",
             "|---|---|" + "---|" * (len(kinds) + merged)]
    for seed in block["seeds"]:
        cells = ["-" if seed[k] is None else f"{seed[k]:.1f}" for k in kinds]
        source = (f"`{seed['from']}` | " if seed.get("from") else f"{of} | ") if merged else ""
        run = f"{seed['suite']}/{seed['run']}" if seed.get("suite") else seed["run"]
        lines.append(f"| `{run}` | {seed['seed']} | {source}" + " | ".join(cells) + " |")
    cells = []
    for kind in kinds:
        stat = block["summary"][kind]
        spread = "" if stat["std"] is None else f" ± {stat['std']:.1f}"
        cells.append("-" if stat["mean"] is None else f"**{stat['mean']:.1f}{spread}** (n={stat['n']})")
    lines.append("| mean ± std over seeds | | " + ("| " if merged else "") + " | ".join(cells) + " |")
    options = block.get("options") or {}
    if options and (not merged or _alike(block)):
        limit = f", episode limit {options['max_episode_steps']}" if options.get("max_episode_steps") else ""
        lines += ["", f"Evaluation: {options.get('episodes')} episodes per seed on the `{options.get('backend')}` "
                      f"backend, episode i reset with seed {options.get('seed')} + i{limit}."]
    if merged:
        lines += _merge_notes(block, dataset)
    elif several:
        lines += ["", f"The seeds were trained in {len({seed['suite'] for seed in block['seeds']})} suites "
                      "(separate `yoeo train-suite` processes) and published together."]
        lines += _data_notes(block["seeds"], dataset)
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
    out_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    registry_dir: str | os.PathLike[str],
    *,
    org: str = "yoeo",
    slim: bool = False,
    runs: Sequence[str] | None = None,
    storage_dtype: str = "float32",
    merge_seeds_from: Sequence[str] = (),
) -> list[PublishedPolicy]:
    """Publish one YOEO and one BC id per evaluated dataset of a suite (see the module docstring).

    Args:
        out_dir: the suite directory, evaluated by ``yoeo suite-evaluate``, or several: seeds of one dataset
            trained in separate ``train-suite`` processes publish as one revision, each seed record naming its
            suite (its directory's name, so the names must differ) and the sha256 of its data.
        registry_dir: the registry root to publish into.
        org: the ids' organisation part.
        slim: publish slim checkpoints (:meth:`Registry.publish`'s ``slim``: YOEO's ``q`` and ``actor`` without
            the value ensemble and optimiser state; BC without optimiser state); both policies still load.
        runs: only these runs (default: every evaluated run).
        storage_dtype: ``"float16"`` (with ``slim``) publishes each run's float16 copy with that copy's own
            evaluations (``yoeo suite-evaluate --storage-dtype float16`` makes both).
        merge_seeds_from: earlier revisions (``org/name@rN``; without a revision the latest) of ids this suite
            publishes, whose seed records join the new revision's (see the module docstring).

    Raises:
        SuiteEvalError: not a suite directory (or two named alike), unknown runs, or nothing evaluated to publish;
            two runs of a dataset and algorithm with the same training seed or evaluated with different options;
            a revision to merge that does not exist, has no per-seed scores, is of another dataset, environment
            or algorithm, or of an id this suite does not publish; a training seed listed both here and in a
            merged revision (or in two merged ones). Nothing is published then.
        RegistryError / CheckpointError / InvalidEvalResultsError: what :meth:`Registry.publish` raises.
    """
    from .checkpoint import read_config

    if storage_dtype != "float32" and not slim:
        raise SuiteEvalError(f"storage dtype {storage_dtype} is for slim revisions: pass slim=True (--slim) with it")
    dirs = suite_dirs(out_dir)
    if not dirs:
        raise SuiteEvalError("no suite directory given")
    names = [d.name for d in dirs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SuiteEvalError(f"two suite directories are named {twice[0]!r}: the published seed records name each "
                             "run's suite by its directory's name, so the suites' names must differ")
    several_suites = len(dirs) > 1
    all_runs = [run for d in dirs for run in read_suite(d, storage_dtype)]
    where = " ".join(map(str, dirs))
    groups = _group(runs_named(all_runs, runs))
    if not groups:
        of_copy, flag = ("", "") if storage_dtype == "float32" else (f" of its {storage_dtype} copy",
                                                                      f" --storage-dtype {storage_dtype}")
        raise SuiteEvalError(f"nothing to publish in {where}: no run has evaluation results{of_copy} (run `yoeo "
                             f"suite-evaluate DIR{flag}` on each suite first)")
    registry = Registry(registry_dir)
    # everything is read and checked before anything is published: a refused merge leaves the registry as it was
    planned = []
    for (dataset, algorithm), members in sorted(groups.items()):
        default = DEFAULT_KIND[algorithm]
        candidates = [m for m in members if default in m[1]]
        if not candidates:
            raise SuiteEvalError(f"dataset {dataset!r} ({algorithm}): no run has an evaluation of its default "
                                 f"policy ({default}); run `yoeo suite-evaluate DIR` on {where}")
        _check_comparable(members, dataset, algorithm, several_suites)
        chosen, payloads = min(candidates, key=lambda m: (m[0].seed, m[0].name))
        name = published_name(dataset) + ("-bc" if algorithm == "bc" else "")
        planned.append((dataset, algorithm, members, chosen, payloads, f"{org}/{name}"))
    merges = _merge_plan(merge_seeds_from, [item[-1] for item in planned])
    prepared = []
    for dataset, algorithm, members, chosen, payloads, policy_id in planned:
        merged: list[dict[str, Any]] = []
        sources: dict[int, str] = {}
        for pid in merges.get(policy_id, []):
            label, records = _merged_records(registry, pid, members, dataset, algorithm,
                                             payloads[DEFAULT_KIND[algorithm]].get("task"))
            if label in sources.values():
                raise SuiteEvalError(f"--merge-seeds-from: {label} is given twice")
            for record in records:
                if record["seed"] in sources:
                    raise SuiteEvalError(f"--merge-seeds-from: training seed {record['seed']} is in both "
                                         f"{sources[record['seed']]} and {label} (run {record['run']!r}); a seed can "
                                         "be listed once")
                sources[record["seed"]] = label
            merged += records
        source_files = read_config(chosen.checkpoint_dir).get("files") or {}
        block = _suite_block(members, chosen, source_files, slim, merged, several_suites)
        prepared.append((dataset, algorithm, chosen, payloads, policy_id, block))
    published: list[PublishedPolicy] = []
    for dataset, algorithm, chosen, payloads, policy_id, block in prepared:
        default = DEFAULT_KIND[algorithm]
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


def _check_comparable(members: Sequence[tuple[SuiteRun, dict[str, dict[str, Any]]]], dataset: str, algorithm: str,
                      several_suites: bool) -> None:
    """One record per training seed, all evaluated alike: the mean and spread over seeds are over distinct seeds
    whose scores compare.

    Raises:
        SuiteEvalError: two runs of the dataset and algorithm with the same training seed, or evaluated with
            different options (episodes, backend, episode seeds, episode limit).
    """
    def label(run: SuiteRun) -> str:
        return f"{run.run_dir.parent.name}/{run.name}" if several_suites else run.name

    by_seed: dict[int, SuiteRun] = {}
    first: tuple[SuiteRun, Any] | None = None
    for run, payloads in members:
        if run.seed in by_seed:
            raise SuiteEvalError(f"dataset {dataset!r} ({algorithm}): runs {label(by_seed[run.seed])!r} and "
                                 f"{label(run)!r} both have training seed {run.seed}; a seed can be listed once "
                                 f"(choose one with --runs{', or leave a suite out' if several_suites else ''})")
        by_seed[run.seed] = run
        options = (next(iter(payloads.values())).get("suite_eval") or {}).get("options")
        if first is None:
            first = (run, options)
        elif options != first[1]:
            raise SuiteEvalError(f"dataset {dataset!r} ({algorithm}): run {label(first[0])!r} was evaluated with "
                                 f"{first[1]} and run {label(run)!r} with {options}; seeds published together must "
                                 "be evaluated alike (`yoeo suite-evaluate --force` with the same options)")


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
