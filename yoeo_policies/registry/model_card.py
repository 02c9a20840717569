"""The documents of a registry entry: ``eval_results.json`` and the ``README.md`` model card.

``eval_results.json`` is :meth:`evaluation.results.EvaluationResult.to_dict` (per-episode seeds, returns and
normalised scores; mean/std/SEM per reference with the reference returns and their source; backend, device,
simulator and package versions) plus ``date``, ``policy_id`` and the checksums of the weights it was measured with.

The model card's YAML front matter carries a Hugging Face ``model-index`` with the D4RL normalised score and the
mean return. It is written by hand (a small emitter for dicts, lists, strings and numbers) so that the registry
needs no YAML package.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from ..checkpoint import MODULE_ROLES, CheckpointContents, checkpoint_contents
from ..config import YOEOConfig, flatten_config
from .errors import InvalidEvalResultsError

if TYPE_CHECKING:
    from evaluation.results import EvaluationResult

EVAL_RESULTS_FILE = "eval_results.json"
MODEL_CARD_FILE = "README.md"
PRIMARY_SCORE = "d4rl"


def utc_now() -> str:
    """The current UTC time as ISO 8601 with seconds (``2025-01-31T12:00:00Z``)."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# ------------------------------------------------------------------------------------------- eval_results.json


def _need(mapping: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in mapping:
        raise InvalidEvalResultsError(f"eval results lack {where}{key!r}")
    value = mapping[key]
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise InvalidEvalResultsError(f"eval results: {where}{key!r} must be {_kind_name(kind)}, got {value!r}")
    if not isinstance(value, kind):
        raise InvalidEvalResultsError(f"eval results: {where}{key!r} must be {_kind_name(kind)}, "
                                      f"got {type(value).__name__}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join({"dict": "an object", "list": "a list", "str": "a string", "int": "an integer",
                        "float": "a number"}.get(k.__name__, k.__name__) for k in kinds)


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


def eval_results_payload(
    results: "Mapping[str, Any] | EvaluationResult",
    checkpoint_env_id: str | None,
) -> dict[str, Any]:
    """The checked JSON form of one evaluation, ready for ``eval_results.json`` (``policy_id`` is added later).

    Args:
        results: an ``EvaluationResult`` or its ``to_dict()`` form (e.g. a file written by
            ``evaluation.evaluate(..., output=path)``).
        checkpoint_env_id: the checkpoint's environment; results for another task are refused.

    Raises:
        InvalidEvalResultsError: not one result, missing or mistyped fields, summary statistics that do not
            match the episodes, non-finite numbers, or a task other than the checkpoint's.
    """
    if not isinstance(results, Mapping):
        to_dict = getattr(results, "to_dict", None)
        if not callable(to_dict):
            raise InvalidEvalResultsError(
                f"eval results must be an EvaluationResult or its to_dict() mapping, got {type(results).__name__}"
            )
        results = to_dict()
    if "results" in results and isinstance(results["results"], list):
        names = [r.get("policy") for r in results["results"] if isinstance(r, Mapping)]
        raise InvalidEvalResultsError(
            f"eval results hold {len(results['results'])} evaluations (policies {names}); attach one of them"
        )
    try:
        payload = json.loads(json.dumps(dict(results), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InvalidEvalResultsError(f"eval results are not finite JSON: {exc}") from exc

    task = _need(payload, "task", str, "")
    _need(payload, "backend", str, "")
    _need(payload, "seed", int, "")
    _need(payload, "versions", dict, "")
    summary = _need(payload, "summary", dict, "")
    count = _need(summary, "episodes", int, "summary.")
    if count < 1:
        raise InvalidEvalResultsError(f"eval results: summary.episodes is {count}; at least one episode is needed")
    returns = _need(summary, "return", dict, "summary.")
    mean_return = _need(returns, "mean", (int, float), "summary.return.")
    scores = _need(summary, "scores", dict, "summary.")
    episodes = _need(payload, "episodes", list, "")
    if len(episodes) != count:
        raise InvalidEvalResultsError(
            f"eval results: summary.episodes is {count} but {len(episodes)} episode records are given"
        )
    for i, episode in enumerate(episodes):
        if not isinstance(episode, dict):
            raise InvalidEvalResultsError(f"eval results: episodes[{i}] must be an object")
        _need(episode, "seed", int, f"episodes[{i}].")
        _need(episode, "return", (int, float), f"episodes[{i}].")
    observed = sum(float(e["return"]) for e in episodes) / count
    if not _close(observed, float(mean_return)):
        raise InvalidEvalResultsError(
            f"eval results: summary.return.mean is {mean_return} but the episodes' returns average {observed}"
        )
    for name, block in scores.items():
        if not isinstance(block, dict):
            raise InvalidEvalResultsError(f"eval results: summary.scores.{name} must be an object")
        for key in ("mean", "std"):
            _need(block, key, (int, float), f"summary.scores.{name}.")
        reference = _need(block, "reference", dict, f"summary.scores.{name}.")
        for key in ("min_return", "max_return"):
            _need(reference, key, (int, float), f"summary.scores.{name}.reference.")
        _need(reference, "source", str, f"summary.scores.{name}.reference.")
        per_episode = [e.get("scores", {}).get(name) for e in episodes]
        if all(isinstance(v, (int, float)) for v in per_episode):
            observed = sum(per_episode) / count
            if not _close(observed, float(block["mean"])):
                raise InvalidEvalResultsError(
                    f"eval results: summary.scores.{name}.mean is {block['mean']} but the episodes' scores "
                    f"average {observed}"
                )
    if checkpoint_env_id is not None and task != checkpoint_env_id:
        raise InvalidEvalResultsError(
            f"eval results are for task {task!r} but the checkpoint's environment is {checkpoint_env_id!r}"
        )
    payload.setdefault("date", utc_now())
    return payload


def results_summary(payload: Mapping[str, Any] | None) -> dict[str, Any]:
    """The registry's summary fields of an ``eval_results.json`` payload (all ``None`` without results)."""
    out: dict[str, Any] = {"task": None, "score_mean": None, "score_std": None, "score_sem": None,
                           "mean_return": None, "episodes": None, "date": None}
    if not payload:
        return out
    summary = payload.get("summary") or {}
    score = (summary.get("scores") or {}).get(PRIMARY_SCORE) or {}
    out.update(
        task=payload.get("task"),
        score_mean=score.get("mean"),
        score_std=score.get("std"),
        score_sem=score.get("stderr"),
        mean_return=(summary.get("return") or {}).get("mean"),
        episodes=summary.get("episodes"),
        date=payload.get("date"),
    )
    return out


# ------------------------------------------------------------------------------------------- YAML emitter

_PLAIN_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")


def _scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write the non-finite number {value!r} into the model card")
        text = repr(value)
        # YAML 1.1 readers (PyYAML) take a float only with a '.' in the mantissa: 1e-05 -> 1.0e-05
        if "e" in text and "." not in text:
            text = text.replace("e", ".0e")
        return text
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid YAML double-quoted scalar
    raise TypeError(f"cannot write {type(value).__name__} into the model card front matter")


def _key(key: Any) -> str:
    key = str(key)
    return key if _PLAIN_KEY.fullmatch(key) and key not in ("true", "false", "null", "yes", "no", "on", "off") \
        else json.dumps(key)


def _is_block(value: Any) -> bool:
    return isinstance(value, (Mapping, list, tuple)) and len(value) > 0


def _yaml_lines(value: Any, indent: int) -> list[str]:
    pad = " " * indent
    lines: list[str] = []
    if isinstance(value, Mapping):
        for key, item in value.items():
            if _is_block(item):
                lines.append(f"{pad}{_key(key)}:")
                lines.extend(_yaml_lines(item, indent + 2))
            elif isinstance(item, Mapping):
                lines.append(f"{pad}{_key(key)}: {{}}")
            elif isinstance(item, (list, tuple)):
                lines.append(f"{pad}{_key(key)}: []")
            else:
                lines.append(f"{pad}{_key(key)}: {_scalar(item)}")
    elif isinstance(value, (list, tuple)):
        for item in value:
            if _is_block(item):
                nested = _yaml_lines(item, indent + 2)
                nested[0] = f"{pad}- {nested[0][indent + 2:]}"
                lines.extend(nested)
            else:
                lines.append(f"{pad}- {_scalar(item) if not isinstance(item, (Mapping, list, tuple)) else '[]'}")
    else:
        lines.append(f"{pad}{_scalar(value)}")
    return lines


def to_yaml(data: Mapping[str, Any]) -> str:
    """Block-style YAML for nested dicts/lists of strings, numbers, booleans and ``None``."""
    return "\n".join(_yaml_lines(data, 0)) + "\n"


# ------------------------------------------------------------------------------------------- model card


def model_index(policy_id: str, payload: Mapping[str, Any], dataset_id: str | None) -> list[dict[str, Any]]:
    """The Hugging Face ``model-index`` of one evaluation: D4RL normalised score (when the task has one) and mean
    return, to 6 significant digits, with std, SEM and episode count as metric args."""
    summary = payload["summary"]
    task = payload["task"]
    count = summary["episodes"]
    metrics: list[dict[str, Any]] = []
    score = summary["scores"].get(PRIMARY_SCORE)
    if score is not None:
        metrics.append({
            "type": "d4rl_normalized_score",
            "name": "D4RL normalised score",
            "value": _rounded(score["mean"]),
            "args": {"std": _rounded(score["std"]), "sem": _rounded(score.get("stderr")), "episodes": count},
            "verified": False,
        })
    returns = summary["return"]
    metrics.append({
        "type": "mean_reward",
        "name": "mean return",
        "value": _rounded(returns["mean"]),
        "args": {"std": _rounded(returns.get("std")), "sem": _rounded(returns.get("stderr")), "episodes": count},
        "verified": False,
    })
    dataset = dataset_id or task
    return [{
        "name": policy_id,
        "results": [{
            "task": {"type": "reinforcement-learning", "name": f"offline reinforcement learning on {task}"},
            "dataset": {"type": dataset, "name": dataset, "config": task},
            "metrics": metrics,
        }],
    }]


def _rounded(value: Any, digits: int = 6) -> float | None:
    """``value`` to ``digits`` significant digits (``None`` stays ``None``)."""
    return None if value is None else float(f"{float(value):.{digits}g}")


def _fmt(value: Any, digits: int = 1) -> str:
    return "n/a" if value is None else f"{float(value):.{digits}f}"


def contents_lines(contents: CheckpointContents) -> list[str]:
    """The model card's ``## Contents`` section: which networks the revision holds, what it lacks and where the
    full checkpoint was."""
    lines = ["## Contents", ""]
    optimizer = (" It carries optimiser state (`optimizer.safetensors`) for resuming training."
                 if contents.optimizer_state else "")
    if contents.algorithm == "bc":
        lines.append(f"{'Slim revision: o' if contents.slim else 'O'}ne behaviour-cloning policy network, "
                     f"all the BC policy needs.{optimizer or ' No optimiser state.'}")
    elif not contents.omitted:
        lines.append("Full checkpoint: every YOEO network (" + ", ".join(f"`{m}`" for m in contents.modules)
                     + f"), the value ensemble for `Critic.value_quantiles` included.{optimizer}")
    else:
        held = ", ".join(f"`{m}`" for m in contents.modules)
        lines.append(f"Slim revision: `model.safetensors` holds {held} only, what the published policies need, "
                     "and no optimiser state.")
        lines.append("")
        lines += [f"- holds `{m}`: {MODULE_ROLES[m]}" for m in contents.modules]
        lines += [f"- lacks `{m}`: {MODULE_ROLES[m]}" for m in contents.omitted]
        lines.append("")
        lines.append("Using what it lacks (value quantiles, resuming training"
                     + (", the actor policy" if "actor" in contents.omitted else "")
                     + (", the non-parametric policy, Q values" if "q" in contents.omitted else "")
                     + ") raises `MissingModuleError`.")
    if contents.storage_dtype != "float32":
        lines += ["", f"The network tensors are stored as {contents.storage_dtype} (half the size of float32) and "
                      "loaded as float32."]
    full = contents.full_checkpoint
    if full and full.get("path"):
        model = (full.get("files") or {}).get("model.safetensors") or {}
        digest = f" (`model.safetensors` sha256 `{model['sha256']}`, {model.get('bytes')} bytes)" \
            if model.get("sha256") else ""
        lines += ["", f"The full checkpoint was published from `{full['path']}`{digest}."]
    lines.append("")
    return lines


def nonparametric_dataset_lines(dataset_id: str | None, record: Mapping[str, Any]) -> list[str]:
    """What the model card says about the non-parametric policy's dataset: it is not in the revision, which one
    it is, and how to make it again (``yoeo datasets generate ID`` for a dataset generated by this project)."""
    from ..generation.manifest import regenerate_command

    if not dataset_id:
        return ["The non-parametric policy picks among its training dataset's actions; this checkpoint records "
                "no dataset, so pass it: `load_policy(id, kind='nonparametric', dataset=ds)`.", ""]
    size = f"{record.get('num_transitions')} transitions, sha256 `{record.get('sha256')}`"
    source = record.get("source") if isinstance(record.get("source"), Mapping) else {}
    if source.get("format") == "minari":
        where = f"from the local Minari store (`{source.get('id') or dataset_id}`)"
    elif source.get("format") == "d4rl_hdf5" and source.get("path"):
        where = f"from the D4RL file `{source['path']}`"
    else:
        where = None
    found = (f"`load_policy(id, kind='nonparametric')` loads it {where}, checks its sha256, and otherwise fails "
             "saying how to get it; or pass it" if where else "it has no source the loader can reach, so pass it")
    lines = [f"The non-parametric policy picks among the actions of its training dataset `{dataset_id}` ({size}), "
             f"which this revision does not include: {found}: `load_policy(id, kind='nonparametric', dataset=ds)`."]
    command = regenerate_command(dataset_id)
    if command:
        lines += ["", f"The dataset was generated by this project; make it again with `{command}` (recipe and "
                      "seeds in its manifest, `yoeo datasets list`). Made on another machine, its floating-point "
                      "values and so its sha256 differ from the recorded ones; load that generation with "
                      "`load_policy(id, kind='nonparametric', verify_dataset=False)` (`--unverified-dataset` for "
                      "`yoeo evaluate` and `yoeo quickstart`)."]
    return [*lines, ""]


#: config fields that say how a run was executed (capture, logging, precision of matmuls), not what was trained
_EXECUTION_FIELDS = frozenset({"capture", "compile_losses", "diagnostics_states", "log_interval", "seed",
                               "snapshot_interval", "tf32", "weight_grad_splits",
                               "weight_grad_split_max_fan_in"})


def differences_from_defaults(checkpoint_config: Mapping[str, Any]) -> list[tuple[str, Any]] | None:
    """``(field, value)`` for every hyperparameter of a checkpoint's training config that differs from the
    defaults (for YOEO the paper's for its dataset, ``YOEOConfig.for_dataset``; BCConfig's for BC), execution
    settings such as ``capture`` or ``seed`` aside, in field order. ``None`` when the checkpoint records no
    training config."""
    import dataclasses

    if checkpoint_config.get("algorithm") == "bc":
        from ..bc import BCConfig
        recorded, default = checkpoint_config.get("bc_config"), BCConfig()
    else:
        dataset_id = (checkpoint_config.get("dataset") or {}).get("id") or ""
        recorded, default = checkpoint_config.get("yoeo_config"), YOEOConfig.for_dataset(str(dataset_id))
    if not isinstance(recorded, Mapping):
        return None
    defaults = flatten_config(json.loads(json.dumps(dataclasses.asdict(default))))
    return [(name, value) for name, value in flatten_config(json.loads(json.dumps(recorded))).items()
            if name.split(".")[-1] not in _EXECUTION_FIELDS and name in defaults and defaults[name] != value]


def configuration_line(checkpoint_config: Mapping[str, Any]) -> str | None:
    """The model card's Provenance line naming the hyperparameters that differ from the defaults."""
    differences = differences_from_defaults(checkpoint_config)
    if differences is None:
        return None
    defaults = ("BC's defaults" if checkpoint_config.get("algorithm") == "bc"
                else "the paper's defaults for its dataset")
    if not differences:
        return f"- configuration: {defaults}"
    return (f"- configuration, where it differs from {defaults}: "
            + ", ".join(f"`{name}` {json.dumps(value)}" for name, value in differences))


def render_model_card(
    policy_id: str,
    checkpoint_config: Mapping[str, Any],
    payload: Mapping[str, Any] | None,
    policy_kind: str | None,
    derived_from: str | None = None,
    notes: Sequence[str] = (),
) -> str:
    """The ``README.md`` of a registry entry: YAML front matter (with ``model-index`` when evaluated), then a
    description, the results table, the publisher's ``notes`` (Markdown lines, e.g. a section of per-seed
    results), how to load it (for YOEO: which dataset the non-parametric policy needs and how to make it again)
    and where it came from."""
    env_id = checkpoint_config.get("env_id")
    dataset = checkpoint_config.get("dataset") or {}
    dataset_id = dataset.get("id")
    bc = checkpoint_config.get("algorithm") == "bc"
    contents = checkpoint_contents(checkpoint_config)
    front: dict[str, Any] = {
        "library_name": "yoeo-policies",
        "pipeline_tag": "reinforcement-learning",
        "tags": [t for t in ("reinforcement-learning", "offline-reinforcement-learning",
                             "behavior-cloning" if bc else "yoeo", env_id) if t],
    }
    if payload is not None:
        front["model-index"] = model_index(policy_id, payload, dataset_id)

    where = f"for `{env_id or 'unknown env'}`, trained on dataset `{dataset_id or 'unknown'}`"
    if bc:
        description = (f"A behaviour-cloning (BC) baseline {where}: YOEO's actor network regressed onto the "
                       "dataset's actions (mean squared error), the reference that shows what YOEO adds. "
                       "Policy kind: bc.")
        usage = f"policy = load_policy({policy_id!r})  # the BC policy"
    else:
        kind = policy_kind or "actor (default) or nonparametric"
        description = (f"A YOEO (You Only Evaluate Once, Goo & Niekum 2021) offline RL checkpoint {where}. "
                       f"Policy kind: {kind}.")
        if "actor" not in contents.modules:
            usage = f"policy = load_policy({policy_id!r}, kind='nonparametric')  # this revision has no actor"
        elif "q" not in contents.modules:
            usage = f"policy = load_policy({policy_id!r})  # the actor; this revision has no Q ensemble"
        elif policy_kind == "nonparametric":
            usage = (f"policy = load_policy({policy_id!r})  # the non-parametric policy (needs its dataset, see "
                     "below); kind='actor' for the actor")
        else:
            usage = f"policy = load_policy({policy_id!r})  # kind='nonparametric' for the dataset-action policy"
    lines = [
        "---", to_yaml(front).rstrip("\n"), "---", "",
        f"# {policy_id}", "",
        description, "",
    ]
    if payload is None:
        lines += ["## Evaluation", "", "Not evaluated yet: this revision carries no `eval_results.json`.", ""]
    else:
        summary = payload["summary"]
        returns = summary["return"]
        lines += [
            "## Evaluation", "",
            f"{summary['episodes']} episodes of `{payload['task']}` on the `{payload['backend']}` backend "
            f"(device `{payload.get('device', 'n/a')}`), episode i reset with seed {payload['seed']} + i, "
            f"evaluated {payload.get('date', 'n/a')}.", "",
            "| metric | mean | std | SEM |", "| --- | --- | --- | --- |",
            f"| return | {_fmt(returns['mean'])} | {_fmt(returns.get('std'))} | {_fmt(returns.get('stderr'))} |",
        ]
        for name, block in summary["scores"].items():
            lines.append(f"| {name} normalised score | {_fmt(block['mean'])} | {_fmt(block['std'])} | "
                         f"{_fmt(block.get('stderr'))} |")
        lines.append("")
        for name, block in summary["scores"].items():
            ref = block["reference"]
            steps = f", first {ref['episode_steps']} steps of each episode" if ref.get("episode_steps") else ""
            lines.append(f"- {name} score = 100 (R - {ref['min_return']:g}) / ({ref['max_return']:g} - "
                         f"{ref['min_return']:g}), source: {ref['source']}{steps}")
        versions = payload.get("versions") or {}
        if versions:
            lines.append("- versions: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
        lines += ["- per-episode seeds and returns: `eval_results.json`", ""]
    training = checkpoint_config.get("training") or {}
    if notes:
        lines += [*notes, ""] if notes[-1] != "" else list(notes)
    lines += contents_lines(contents)
    lines += ["## Usage", "", "```python", "from yoeo_policies import load_policy", "",
              usage,
              "action = policy(observation)", "```", ""]
    if not bc and "q" in contents.modules:
        lines += nonparametric_dataset_lines(dataset_id, dataset)
    lines += ["## Provenance", ""]
    if dataset:
        lines.append(f"- dataset: `{dataset_id}`, {dataset.get('num_transitions')} transitions, sha256 "
                     f"`{dataset.get('sha256')}`")
    if training:
        lines.append("- training: " + ", ".join(f"{k} {v}" for k, v in sorted(training.items())))
    configuration = configuration_line(checkpoint_config)
    if configuration:
        lines.append(configuration)
    if derived_from:
        lines.append(f"- same checkpoint as `{derived_from}`, with evaluation results attached")
    lines.append("- files and their sha256: `manifest.json`")
    return "\n".join(lines) + "\n"
