"""Tuned matmul kernels for the compiled losses, chosen once per GPU architecture instead of at every compilation.

Inductor's matmul autotuning (``max_autotune_gemm``) benchmarks Triton matmul templates, whose bias and activation
epilogues fuse into the matmul, against the BLAS kernels; on an H100 that makes the YOEO step 13-16% faster but costs
minutes of benchmarking per compilation. A *gemm table* records which kernel and tile configuration won for every
matmul of a compilation. Compiling with the table (``YOEOLearner.compile_losses(autotune="table")``) takes those
choices without benchmarking, through Inductor's lookup-table choices; a matmul the table does not list keeps the BLAS
kernel, as without autotuning.

Tables are JSON (no pickle) files, one per CUDA compute capability (``sm90.json``), with the sha256 of their entries:
shipped in ``yoeo_policies/gemm_tables/``, or your own in a directory named by ``$YOEO_GEMM_TABLE_DIR``.
``yoeo gemm-table record`` (:mod:`yoeo_policies.gemm_recording`) records one on a GPU.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import json
import math
import numbers
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from ._io import atomic_write_json
from .config import AUTOTUNE_INDUCTOR_OPTIONS

TABLE_FORMAT = "yoeo-gemm-table/1"
TABLE_DIR = Path(__file__).with_name("gemm_tables")
_KEY_ANNOTATION = "yoeo_gemm_table_key"


class GemmTableError(ValueError):
    """A gemm table file that is missing, malformed or fails its checksum."""


def capability_name(device: torch.device | str | int | None = None) -> str:
    """The CUDA compute capability of ``device`` as a table name, e.g. ``"sm90"`` for an H100 or H200."""
    major, minor = torch.cuda.get_device_capability(device)
    return f"sm{major}{minor}"


def entries_sha256(entries: dict[str, list[dict[str, Any]]]) -> str:
    """sha256 of the canonical JSON of a table's entries (sorted keys, no whitespace)."""
    canonical = json.dumps(entries, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def validate_table(document: Any, source: str = "gemm table") -> dict[str, list[dict[str, Any]]]:
    """Check a table document's format, entry types and checksum; returns its entries.

    Raises :class:`GemmTableError` naming ``source`` and the first problem found.
    """
    if not isinstance(document, dict):
        raise GemmTableError(f"{source}: expected a JSON object, got {type(document).__name__}")
    if document.get("format") != TABLE_FORMAT:
        raise GemmTableError(f"{source}: format is {document.get('format')!r}, expected {TABLE_FORMAT!r}")
    entries = document.get("entries")
    if not isinstance(entries, dict):
        raise GemmTableError(f"{source}: 'entries' must be an object mapping lookup keys to config lists")
    for key, configs in entries.items():
        if not isinstance(configs, list) or not configs:
            raise GemmTableError(f"{source}: entry {key[:80]!r} must be a non-empty list of configs")
        for config in configs:
            if not isinstance(config, dict) or not isinstance(config.get("template_id"), str):
                raise GemmTableError(f"{source}: entry {key[:80]!r} has a config without a string 'template_id'")
    recorded = document.get("entries_sha256")
    if recorded != entries_sha256(entries):
        raise GemmTableError(f"{source}: entries_sha256 does not match the entries (edited or truncated file)")
    return entries


def read_table(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate a table file; returns the whole document."""
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GemmTableError(f"gemm table {path} does not exist") from None
    except json.JSONDecodeError as error:
        raise GemmTableError(f"gemm table {path} is not valid JSON: {error}") from None
    validate_table(document, str(path))
    return document


def write_table(document: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Validate ``document`` and write it to ``path`` atomically."""
    validate_table(document, str(path))
    atomic_write_json(path, document)
    return Path(path)


def make_table_document(entries: dict[str, list[dict[str, Any]]], device: torch.device,
                        **metadata: Any) -> dict[str, Any]:
    """A table document for ``entries`` recorded on ``device`` (CUDA), with versions and the entries' checksum."""
    try:
        import triton
        triton_version = triton.__version__
    except ImportError:  # pragma: no cover - CUDA torch ships triton
        triton_version = None
    return {
        "format": TABLE_FORMAT, "capability": capability_name(device),
        "device_name": torch.cuda.get_device_name(device), "torch": torch.__version__, "triton": triton_version,
        **metadata, "entries": entries, "entries_sha256": entries_sha256(entries),
    }


TABLE_DIR_ENV = "YOEO_GEMM_TABLE_DIR"


def table_dirs() -> list[Path]:
    """Where tables are looked for, first match wins: the directories in ``$YOEO_GEMM_TABLE_DIR`` (``os.pathsep``
    separated; for tables recorded on your own GPUs), then the shipped :data:`TABLE_DIR`."""
    extra = [Path(part) for part in os.environ.get(TABLE_DIR_ENV, "").split(os.pathsep) if part]
    return [*extra, TABLE_DIR]


def find_table(device: torch.device) -> Path | None:
    """The table for ``device``'s compute capability (``sm90.json``) in :func:`table_dirs`, or ``None`` (not a
    CUDA device, or no table for it)."""
    if device.type != "cuda" or not torch.cuda.is_available():
        return None
    name = f"{capability_name(device)}.json"
    return next((directory / name for directory in table_dirs() if (directory / name).is_file()), None)


def table_for_compile(device: torch.device, autotune: str) -> Path | None:
    """The table a compilation of the losses with ``compile_autotune=autotune`` on ``device`` uses: the
    :func:`find_table` one for ``"table"`` where this torch supports tables (:func:`lookup_supported`), else none."""
    return find_table(device) if autotune == "table" and lookup_supported() else None


def describe_table(path: Path | None) -> dict[str, Any] | None:
    """What a run records of the table it compiled with: file name, compute capability, torch version and the
    entries' sha256 (``None`` for no table)."""
    if path is None:
        return None
    document = read_table(path)
    return {"file": path.name, "capability": document.get("capability"), "torch": document.get("torch"),
            "entries_sha256": document["entries_sha256"], "complete": document.get("complete")}


@functools.cache
def lookup_supported() -> bool:
    """Whether this torch has what the tables need: Inductor's lookup-table choices (torch 2.11 and 2.13 have
    them) and compiling a backward graph with its forward. Where it does not, ``compile_autotune="table"``
    compiles as ``"off"``."""
    if importlib.util.find_spec("torch._inductor.lookup_table") is None:
        return False
    return hasattr(torch._functorch.config, "force_non_lazy_backward_lowering")


def json_params(params: dict[str, Any]) -> dict[str, Any]:
    """The JSON-representable entries of a template's kwargs (ints, floats, bools, strings, None).

    Others (dtypes, epilogue functions) do not depend on the tile configuration; the lookup takes them from the
    template's own defaults.
    """
    kept: dict[str, Any] = {}
    for name, value in params.items():
        if value is None or isinstance(value, (bool, str)):
            kept[name] = value
        elif isinstance(value, numbers.Integral):
            kept[name] = int(value)
        elif isinstance(value, numbers.Real) and math.isfinite(float(value)):
            kept[name] = float(value)
    return kept


@functools.cache
def _choices_classes() -> tuple[type, type]:
    """The recording and table-lookup ``InductorChoices`` classes (built on first use: Inductor is heavy to import)."""
    from torch._inductor.choices import InductorChoices
    from torch._inductor.lookup_table import LookupTableChoices
    from torch._inductor.select_algorithm import ExternKernelChoice

    class RecordingChoices(LookupTableChoices):
        """Choices for recording: a matmul already in ``table`` takes its recorded kernel, any other gets Inductor's
        full set of candidates, each tagged with the matmul's lookup key for :func:`record_winner`."""

        def __init__(self, table: dict[str, list[dict[str, Any]]] | None = None) -> None:
            super().__init__()
            self.table = {} if table is None else table

        def _get_lookup_table(self) -> dict[str, list[dict[str, Any]]]:
            return self.table

        def _finalize_template_configs(self, template_choices, kernel_inputs, templates, op_name,
                                       kwarg_overrides=None):
            key = self.make_lookup_key(kernel_inputs, op_name)
            if key is None or key not in self.table:
                choices = InductorChoices._finalize_template_configs(self, template_choices, kernel_inputs,
                                                                     templates, op_name, kwarg_overrides)
            else:
                choices = super()._finalize_template_configs(template_choices, kernel_inputs, templates, op_name,
                                                             kwarg_overrides)
            for choice in choices:
                choice.annotations[_KEY_ANNOTATION] = key
            return choices

        def uuid(self) -> str:
            return "yoeo-gemm-table-recording/2"

    class TableChoices(LookupTableChoices):
        """Lookup-table choices where a matmul the table does not list keeps the BLAS kernels only.

        Inductor's own lookup-table choices autotune such a matmul in full; here it is compiled as without
        autotuning, so that a table recorded for one network's shapes never slows another's compilation. With no
        table in Inductor's config (``lookup_table.table``) this behaves as Inductor's default choices.
        """

        def _finalize_template_configs(self, template_choices, kernel_inputs, templates, op_name,
                                       kwarg_overrides=None):
            table = self._get_lookup_table()
            key = self.make_lookup_key(kernel_inputs, op_name) if table else None
            if key is None:
                return InductorChoices._finalize_template_configs(self, template_choices, kernel_inputs, templates,
                                                                  op_name, kwarg_overrides)
            if key in table:
                found = self.lookup_template_configs(kernel_inputs, op_name, [t.uid for t in templates],
                                                     {t.uid: getattr(t, "src_hash", None) for t in templates})
                if found:
                    return self._create_lookup_choices(found, templates, kernel_inputs, op_name)
            externs = {t.uid for t in templates if isinstance(t, ExternKernelChoice)}
            return [choice for uid, generator in template_choices.items() if uid in externs for choice in generator]

        def uuid(self) -> str:
            return "yoeo-gemm-table-lookup/1"

    return RecordingChoices, TableChoices


def install_table_choices() -> None:
    """Make this thread's Inductor use :class:`TableChoices` (a no-op where it already does).

    Inductor compiles lazily, at a compiled function's first call, and reads its choices handler then; the handler
    acts only on compilations whose config carries a ``lookup_table.table``, so it stays installed.
    """
    from torch._inductor.virtualized import V

    _, table_choices = _choices_classes()
    if not isinstance(V.choices, table_choices):
        V.set_choices_handler(table_choices())


def table_compile_options(entries: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """``torch.compile`` Inductor options that compile the matmuls in ``entries`` with their recorded kernels."""
    return {**AUTOTUNE_INDUCTOR_OPTIONS["table"], "lookup_table.table": entries}


def record_winner(entries: dict[str, list[dict[str, Any]]], best: dict[str, float],
                  timings: dict[Any, float]) -> bool:
    """Enter the fastest of one autotuned matmul's choices (``timings``: choice -> ms) into ``entries``; returns
    whether an entry was added or replaced.

    A choice names its template and configuration through Inductor's ``ktc`` annotation and its lookup key through
    the recording choices' annotation; where one key is autotuned twice, the faster winner (``best``) stays.
    """
    finite = {choice: t for choice, t in timings.items() if math.isfinite(t)}
    if not finite:
        return False
    winner = min(finite, key=finite.__getitem__)
    annotations = getattr(winner, "annotations", None) or {}
    template_choice, key = annotations.get("ktc"), annotations.get(_KEY_ANNOTATION)
    if template_choice is None or key is None or finite[winner] >= best.get(key, math.inf):
        return False
    entry = {"template_id": template_choice.template.uid, **json_params(template_choice.params.to_kwargs())}
    source_hash = getattr(template_choice.template, "src_hash", None)
    if isinstance(source_hash, str):
        entry["template_hash"] = source_hash
    best[key] = finite[winner]
    entries[key] = [entry]
    return True


@contextlib.contextmanager
def recording_choices(
    entries: dict[str, list[dict[str, Any]]] | None = None,
    on_entry: Callable[[dict[str, list[dict[str, Any]]]], None] | None = None,
) -> Iterator[dict[str, list[dict[str, Any]]]]:
    """Record the winning kernel of every matmul Inductor autotunes inside; yields the entries as they fill.

    ``entries``: a table recorded earlier (e.g. by a recording cut short), whose matmuls take their recorded kernel
    instead of being autotuned again; new winners are added to it. A matmul met twice is autotuned once.
    ``on_entry(entries)`` is called after every new entry, e.g. to save the table as it grows.

    Compile with matmul autotuning (``max_autotune_gemm``) inside, backward graphs included (Inductor's choices
    handler is per thread: :meth:`YOEOLearner.compile_losses` compiles a backward with its forward, in the calling
    thread). Inductor's caches are disabled meanwhile, so that every matmul is benchmarked and recorded rather than
    read back from an earlier compilation.
    """
    from torch._inductor import config as inductor_config
    from torch._inductor import select_algorithm
    from torch._inductor.virtualized import V

    recording_class, _ = _choices_classes()
    entries = {} if entries is None else entries
    best: dict[str, float] = {}

    def feedback(timings: dict[Any, float], name: str, *_: Any) -> None:
        if record_winner(entries, best, timings) and on_entry is not None:
            on_entry(entries)

    selector = select_algorithm.get_algorithm_selector_cache()
    selector.add_feedback_saver(feedback)
    try:
        with V.set_choices_handler(recording_class(entries)), inductor_config.patch(force_disable_caches=True):
            yield entries
    finally:
        if feedback in selector.feedback_saver_fns:
            selector.feedback_saver_fns.remove(feedback)


def record_table(compile_and_run: Callable[[], None], device: torch.device,
                 entries: dict[str, list[dict[str, Any]]] | None = None,
                 on_entry: Callable[[dict[str, list[dict[str, Any]]]], None] | None = None,
                 **metadata: Any) -> dict[str, Any]:
    """Run ``compile_and_run`` (which compiles with ``max_autotune_gemm``) while recording; returns the document.

    ``entries`` and ``on_entry`` as in :func:`recording_choices` (continue a table; save it as it grows).
    """
    if device.type != "cuda":
        raise ValueError(f"gemm tables are recorded on a CUDA device, got {device}")
    with recording_choices(entries, on_entry) as recorded:
        compile_and_run()
    if not recorded:
        raise RuntimeError("no matmul was autotuned: compile with max_autotune_gemm inside record_table")
    return make_table_document(dict(sorted(recorded.items())), device, **metadata)
