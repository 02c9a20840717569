"""Every YOEO hyperparameter in one place, with the paper's values (Table A.1) as defaults."""

from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

CPU_COMPILE_MIN_STEPS = 20_000
"""``compile_losses="auto"`` compiles on the CPU for runs with a stage at least this long (see
:meth:`YOEOConfig.compiles_losses_on`)."""


CAPTURE_MODES = ("auto", "cuda-graph", "none")
"""``capture`` of a training config: replay each step from a CUDA graph on CUDA (``"auto"``), always (``"cuda-graph"``,
CUDA only) or never (``"none"``)."""


CUDA_WEIGHT_GRAD_SPLITS = 3
"""``weight_grad_splits="auto"`` on CUDA (:meth:`YOEOConfig.weight_grad_splits_on`). On an H100, with the shipped gemm
table and compiled stage-2 gathers, 3 made a captured step 0.277-0.281 ms in stage 1 (against 0.290-0.294 unsplit)
and 0.299-0.302 ms in stage 2 (against 0.310-0.313), three processes; 2 and 4 were slower in stage 2 (0.308-0.309,
0.303). ``docs/benchmarks/2026-12-22-s22/``."""


def cxx_compiler_available() -> bool:
    """Whether a C++ compiler for Inductor's CPU backend is on the ``PATH`` (``$CXX``, ``g++``, ``clang++``, ``c++``)."""
    return any(shutil.which(name) for name in (os.environ.get("CXX", ""), "g++", "clang++", "c++") if name)


@dataclass
class ValueConfig:
    """Stage 1: the ensemble of implicit-quantile state-value distributions ``Y_psi`` of the behaviour policy."""

    ensemble_size: int = 5  # number of Y members (paper: 5)
    hidden: tuple[int, ...] = (256, 256)  # E_psi and F_psi hidden widths
    feature_dim: int = 64  # |F|, width of E_psi's output and of T_psi
    num_cosines: int = 64  # cosine basis functions [cos(pi i tau)]_{i=0}^{63}
    num_quantiles: int = 16  # N, quantile levels sampled for the prediction
    num_target_quantiles: int = 16  # N', quantile levels sampled for the target
    huber_kappa: float = 1.0  # kappa of the quantile Huber loss
    lr: float = 1e-4  # Adam learning rate
    adam_eps: float = 1e-8  # Adam epsilon (TF default in the authors' code)
    target_update_rate: float = 0.005  # EMA rate of the target network (polyak 0.995)
    steps: int = 1_000_000  # gradient steps


@dataclass
class ActionValueConfig:
    """Stage 2: the Q ensemble regressed onto the fixed Y, with the pessimistic regulariser, and the actor."""

    ensemble_size: int = 5  # Q members; Q_e is paired with Y_e (needs ensemble_size <= value ensemble)
    hidden: tuple[int, ...] = (256, 256)  # Q widths (swish)
    lr: float = 1e-3  # AdamW learning rate
    weight_decay: float = 1e-8  # decoupled decay per step on kernels only, not scaled by lr (TFA AdamW)
    target_quantile: float = 0.5  # Y level used as the bootstrap value: the median (paper, Eq. 2)
    td_loss: Literal["squared", "huber"] = "squared"  # paper: 1/2 |.|^2; authors' code: Huber(delta=1)
    regularizer_weight: float = 0.1  # lambda (1.0 for medium-expert datasets)
    use_actor_regularizer: bool = True  # active term: actor actions against Y(s; tau_1)
    use_uniform_regularizer: bool = True  # passive term: uniform actions against Y(s; tau_2)
    actor_quantile: float = 0.9  # tau_1
    uniform_quantile: float = 0.1  # tau_2
    num_action_samples: int = 10  # n_b, actions sampled per state from each distribution
    regularizer_temperature: float = 1.0  # T of the soft constraint (the paper's log-sum-exp is T = 1)
    actor_noise_std: float = 0.3  # TD3 noise sigma on actor actions
    actor_noise_clip: float = 0.5  # TD3 noise clip
    steps: int = 1_000_000  # gradient steps


@dataclass
class ActorConfig:
    """The deterministic actor ``pi_phi`` that climbs min-ensemble Q."""

    hidden: tuple[int, ...] = (256, 256)  # widths (swish), tanh output
    lr: float = 3e-4  # Adam learning rate
    adam_eps: float = 1e-7  # Keras Adam epsilon, as in the authors' code
    aggregation: Literal["min", "mean"] = "min"  # how the ensemble is reduced for the actor's objective


@dataclass
class NonParametricConfig:
    """The non-parametric policy pi~: argmax of min-ensemble Q over the actions of the nearest dataset states."""

    num_neighbours: int = 100  # nearest dataset states whose actions are the candidates
    index: Literal["auto", "exact", "ivf", "hnsw"] = "auto"  # exact on CUDA, faiss IVF (approximate) on the CPU


#: The Inductor config values each autotune mode of ``compile_losses`` sets besides ``fallback_random``; "table"
#: sets them only where this GPU has a gemm table, whose entries become ``lookup_table.table``.
AUTOTUNE_INDUCTOR_OPTIONS: dict[str, dict[str, object]] = {
    "off": {},
    "table": {"max_autotune_gemm": True, "lookup_table.table": None},
    "gemm": {"max_autotune_gemm": True},
    "full": {"max_autotune": True, "max_autotune_gemm": True},
}
#: Per autotune mode, the names ``YOEOLearner.compile_losses(autotune)`` sets itself, which extra Inductor options
#: may not set (:func:`check_inductor_options`).
COMPILE_OPTIONS_SET_BY_AUTOTUNE: dict[str, frozenset[str]] = {
    mode: frozenset({"fallback_random", *values}) for mode, values in AUTOTUNE_INDUCTOR_OPTIONS.items()}


def check_inductor_options(options: Mapping[str, object], autotune: str | None = None,
                           label: str = "inductor_options") -> dict[str, object]:
    """``options`` as a dict, once every name is one of Inductor's config values (dotted: ``triton.x``) and
    every value has that config value's type, and (with ``autotune``) none is a name that
    ``compile_losses(autotune)`` sets itself; raises ``ValueError`` naming the first that is not (and the
    options as ``label``)."""
    if not isinstance(options, Mapping):
        raise ValueError(f"{label} must map Inductor config names to values, got {options!r}")
    checked: dict[str, object] = dict(options)
    if not checked:
        return checked
    import torch._inductor.config as inductor_config

    known = inductor_config.get_config_copy()
    for name, value in checked.items():
        if name not in known:
            raise ValueError(f"{label}: Inductor has no config value {name!r}")
        default = known[name]
        if default is not None and not isinstance(value, type(default)):
            raise ValueError(f"{label}: {name} takes a {type(default).__name__} "
                             f"(its default is {default!r}), got {value!r}")
    if autotune is not None:
        clashes = sorted(set(checked) & COMPILE_OPTIONS_SET_BY_AUTOTUNE[autotune])
        if clashes:
            raise ValueError(f"{label} may not set {', '.join(clashes)}: compile_losses(autotune="
                             f"{autotune!r}) sets it")
    return checked


@dataclass
class YOEOConfig:
    """The whole YOEO configuration; defaults are the paper's (Goo & Niekum 2021, Table A.1)."""

    gamma: float = 0.99  # discount
    n_step: int = 10  # n of the n-step returns for both stages
    batch_size: int = 100  # per ensemble member; each member draws its own batch
    truncation: Literal["bootstrap", "drop"] = "bootstrap"  # timeouts: shorter return + bootstrap, or drop (authors)
    seed: int = 0
    value: ValueConfig = field(default_factory=ValueConfig)
    action_value: ActionValueConfig = field(default_factory=ActionValueConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    nonparametric: NonParametricConfig = field(default_factory=NonParametricConfig)
    capture: Literal["auto", "cuda-graph", "none"] = "auto"  # CUDA-graph the training step on CUDA
    compile_losses: bool | Literal["auto"] = "auto"  # torch.compile the losses; "auto": on CUDA (faster there)
    # matmul kernels of the compiled losses: "table" those recorded in the gemm table of this GPU architecture
    # ($YOEO_GEMM_TABLE_DIR, then the shipped tables; Triton matmuls with fused epilogues, no benchmarking; BLAS
    # where the table has none or on the CPU), "gemm" Inductor's autotuning (minutes of compilation), "full" every
    # kernel tuned, "off" BLAS only
    compile_autotune: Literal["off", "table", "gemm", "full"] = "table"
    # further Inductor config values for the compiled losses, by dotted name, e.g.
    # {"test_configs.force_filter_reduction_configs": true}: each reduction's launch configuration picked without
    # timing, so the same in every process (docs/benchmarks/2026-12-25-s24/)
    compile_inductor_options: dict[str, Any] = field(default_factory=dict)
    tf32: bool = True  # CUDA float32 matmuls on TF32 tensor cores, as TensorFlow (the authors') does by default
    # row blocks of the ensembles' weight-gradient matmuls (GPU occupancy; same maths); "auto": 3 on CUDA with compiled
    # losses (the measured case), else 1
    weight_grad_splits: int | Literal["auto"] = "auto"
    weight_grad_split_max_fan_in: int | None = None  # split only layers with at most this many inputs (None: all)
    log_interval: int = 1000  # steps between logged metrics
    snapshot_interval: int = 0  # stage-2 steps between float16 policy snapshots (OUT/snapshots/; 0: none)
    diagnostics_states: int = 5000  # dataset states used for the Monte-Carlo diagnostics

    def __post_init__(self) -> None:
        for name, sub in (("value", ValueConfig), ("action_value", ActionValueConfig),
                          ("actor", ActorConfig), ("nonparametric", NonParametricConfig)):
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, _from_dict(sub, value))
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        checks = [
            (0.0 < self.gamma <= 1.0, "gamma must be in (0, 1]"),
            (self.n_step >= 1, "n_step must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.truncation in ("bootstrap", "drop"), "truncation must be 'bootstrap' or 'drop'"),
            (self.value.ensemble_size >= 1, "value.ensemble_size must be >= 1"),
            (1 <= self.action_value.ensemble_size <= self.value.ensemble_size,
             "action_value.ensemble_size must be between 1 and value.ensemble_size (Q_e is paired with Y_e)"),
            (self.action_value.td_loss in ("squared", "huber"), "action_value.td_loss must be 'squared' or 'huber'"),
            (self.action_value.regularizer_weight >= 0, "action_value.regularizer_weight (lambda) must be >= 0"),
            (0 < self.action_value.actor_quantile < 1, "action_value.actor_quantile (tau_1) must be in (0, 1)"),
            (0 < self.action_value.uniform_quantile < 1, "action_value.uniform_quantile (tau_2) must be in (0, 1)"),
            (self.action_value.num_action_samples >= 1, "action_value.num_action_samples must be >= 1"),
            (self.action_value.regularizer_temperature > 0, "action_value.regularizer_temperature must be > 0"),
            (self.actor.aggregation in ("min", "mean"), "actor.aggregation must be 'min' or 'mean'"),
            (self.nonparametric.num_neighbours >= 1, "nonparametric.num_neighbours must be >= 1"),
            (self.nonparametric.index in ("auto", "exact", "ivf", "hnsw"),
             "nonparametric.index must be auto, exact, ivf or hnsw"),
            (self.capture in CAPTURE_MODES, "capture must be auto, cuda-graph or none"),
            (self.compile_losses in ("auto", True, False), "compile_losses must be 'auto', true or false"),
            (self.compile_autotune in ("off", "table", "gemm", "full"),
             "compile_autotune must be 'off', 'table', 'gemm' or 'full'"),
            (self.value.steps >= 0 and self.action_value.steps >= 0, "steps must be >= 0"),
            (self.log_interval >= 1, "log_interval must be >= 1"),
            (is_count(self.snapshot_interval), "snapshot_interval must be an integer >= 0 (0: no snapshots)"),
            (self.weight_grad_splits == "auto" or is_count(self.weight_grad_splits, 1),
             "weight_grad_splits must be 'auto' or an integer >= 1"),
            (self.weight_grad_split_max_fan_in is None or is_count(self.weight_grad_split_max_fan_in, 1),
             "weight_grad_split_max_fan_in must be an integer >= 1 or null (every layer)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"invalid YOEOConfig: {message}")
        try:
            check_inductor_options(self.compile_inductor_options, self.compile_autotune, "compile_inductor_options")
        except ValueError as error:
            raise ValueError(f"invalid YOEOConfig: {error}") from None

    def compiles_losses_on(self, device: Any) -> bool:
        """Resolve ``compile_losses`` for a device. ``"auto"`` compiles on CUDA, and on the CPU when a stage runs at
        least :data:`CPU_COMPILE_MIN_STEPS` steps and a C++ compiler is installed (Inductor's CPU kernels are C++).

        On an H100 the compiled losses make a CUDA-graph step 16-18% faster (bench/bench_training.py). On 2 CPU
        cores compiling takes about 40 s and then saves about 20 ms per stage-1 step (66 -> 45 ms) and 7 ms per
        stage-2 step (47 -> 40 ms), so it pays from a few thousand steps on and costs more than it saves in short
        runs.
        """
        if self.compile_losses == "auto":
            kind = getattr(device, "type", str(device))
            if kind == "cuda":
                return True
            long_run = max(self.value.steps, self.action_value.steps) >= CPU_COMPILE_MIN_STEPS
            return kind == "cpu" and long_run and cxx_compiler_available()
        return bool(self.compile_losses)

    def compiles_on_cuda(self, device: Any) -> bool:
        """Whether ``device`` is CUDA and the losses are compiled there (:meth:`compiles_losses_on`): the step that
        the stage-2 gather compilation and :data:`CUDA_WEIGHT_GRAD_SPLITS` were measured in, and so where the
        trainer compiles the gathers and ``weight_grad_splits="auto"`` splits."""
        return getattr(device, "type", str(device)) == "cuda" and self.compiles_losses_on(device)

    def weight_grad_splits_on(self, device: Any) -> int:
        """Resolve ``weight_grad_splits`` for a device (``None``: not placed yet). ``"auto"`` gives
        :data:`CUDA_WEIGHT_GRAD_SPLITS` where :meth:`compiles_on_cuda`, and 1 (no split) otherwise: on the CPU one
        matmul over all rows is already the fastest, and eager CUDA steps were not timed with splits."""
        if self.weight_grad_splits != "auto":
            return int(self.weight_grad_splits)
        return CUDA_WEIGHT_GRAD_SPLITS if self.compiles_on_cuda(device) else 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "YOEOConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error, missing keys take defaults."""
        return _from_dict(cls, data)

    @classmethod
    def for_dataset(cls, dataset_id: str, **overrides: Any) -> "YOEOConfig":
        """The paper's configuration for a dataset: lambda = 1.0 for ``*-medium-expert*``, else 0.1."""
        config = cls(**overrides)
        if "medium-expert" in dataset_id or "medium_expert" in dataset_id:
            config.action_value.regularizer_weight = 1.0
        return config


def is_count(value: Any, minimum: int = 0) -> bool:
    """Whether ``value`` is an integer >= ``minimum`` (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


def flatten_config(data: Any, prefix: str = "") -> dict[str, Any]:
    """A nested config mapping as ``{"section.field": value}`` (leaves as they are)."""
    if isinstance(data, Mapping):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(flatten_config(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


def merge_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` applied; nested mappings are merged key by key (the rest is replaced)."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_overrides(merged[key], value)
        else:
            merged[key] = value
    return merged


def _from_dict(cls: type, data: dict[str, Any]) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {sorted(unknown)}; known: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        default = names[key].default
        if isinstance(value, list) and isinstance(default, tuple):
            value = tuple(value)
        if key == "hidden" and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)
