"""Offline datasets: one episode format, its sources, observation adapters and the n-step sampler."""

from .adapters import (
    DictFlattenAdapter,
    IdentityAdapter,
    ObservationAdapter,
    adapter_for_space,
    adapter_from_json,
)
from .episodes import Episode, EpisodeDataset, concatenate, from_arrays
from .nstep import NStepBatch, NStepSampler, NStepTables, build_nstep_tables
from .sources import (
    DatasetUnavailableError,
    delete_minari_dataset,
    load_d4rl_hdf5,
    load_minari,
    write_minari_dataset,
)
from .synthetic import (
    collect_hopper_dataset,
    contextual_bandit_best_action,
    contextual_bandit_dataset,
    contextual_bandit_reward,
    hopper_stand_action,
)

__all__ = [
    "DatasetUnavailableError",
    "DictFlattenAdapter",
    "Episode",
    "EpisodeDataset",
    "IdentityAdapter",
    "NStepBatch",
    "NStepSampler",
    "NStepTables",
    "ObservationAdapter",
    "adapter_for_space",
    "adapter_from_json",
    "build_nstep_tables",
    "collect_hopper_dataset",
    "concatenate",
    "contextual_bandit_best_action",
    "contextual_bandit_dataset",
    "contextual_bandit_reward",
    "delete_minari_dataset",
    "from_arrays",
    "hopper_stand_action",
    "load_d4rl_hdf5",
    "load_minari",
    "write_minari_dataset",
]
