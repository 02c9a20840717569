"""Reference returns for normalised scores: D4RL's table, plus any the policy's dataset carries."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping


@dataclass(frozen=True)
class ReferenceScore:
    """A pair of reference returns; the normalised score is ``100 * (R - min) / (max - min)``.

    Attributes:
        name: which reference this is (``"d4rl"`` or ``"dataset:<id>"``), named in every report.
        min_return: the return that scores 0 (D4RL: a random policy).
        max_return: the return that scores 100 (D4RL: an expert policy).
        source: where the numbers come from.
        episode_steps: when set, ``R`` is the return of the first ``episode_steps`` steps of each
            episode, because the reference was measured with episodes of that length.
        note: anything a reader must know to compare the score.
    """

    name: str
    min_return: float
    max_return: float
    source: str
    episode_steps: int | None = None
    note: str = ""

    def __post_init__(self) -> None:
        if not self.max_return > self.min_return:
            raise ValueError(f"reference {self.name!r}: max_return must exceed min_return")

    def normalise(self, episode_return: float) -> float:
        """``100 * (R - min) / (max - min)``."""
        return 100.0 * (episode_return - self.min_return) / (self.max_return - self.min_return)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return asdict(self)


_D4RL_SOURCE = "D4RL d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE"

D4RL_REFERENCES: dict[str, ReferenceScore] = {
    "Hopper-v5": ReferenceScore("d4rl", -20.272305, 3234.3, _D4RL_SOURCE),
    "HalfCheetah-v5": ReferenceScore("d4rl", -280.178953, 12135.0, _D4RL_SOURCE),
    "Walker2d-v5": ReferenceScore("d4rl", 1.629008, 4592.3, _D4RL_SOURCE),
    "AdroitHandPen-v1": ReferenceScore(
        "d4rl", 96.262799, 3076.8331017826877, _D4RL_SOURCE, episode_steps=100,
        note="D4RL measured pen with 100-step episodes; AdroitHandPen-v1 runs 200, so the D4RL score "
        "uses the return of the first 100 steps of each episode (the return column is all 200)",
    ),
    "AdroitHandDoor-v1": ReferenceScore("d4rl", -56.512833, 2880.5693087298737, _D4RL_SOURCE),
    "AdroitHandHammer-v1": ReferenceScore("d4rl", -274.856578, 12794.134825156867, _D4RL_SOURCE),
    "AdroitHandRelocate-v1": ReferenceScore("d4rl", -6.425911, 4233.877797728884, _D4RL_SOURCE),
    "FrankaKitchen-v1": ReferenceScore(
        "d4rl", 0.0, 4.0, _D4RL_SOURCE,
        note="tasks completed out of microwave, kettle, light switch and slide cabinet",
    ),
}
"""D4RL reference returns keyed by the Gymnasium id each task reproduces."""


def dataset_references(policy: Any, dataset_id: str | None = None) -> list[ReferenceScore]:
    """Reference returns the policy's dataset carries, if the policy exposes them.

    Looks for ``policy.dataset`` (an object with ``ref_min_score``/``ref_max_score``, like
    :class:`yoeo_policies.data.episodes.EpisodeDataset`), then ``ref_min_score``/``ref_max_score`` on
    the policy itself, then the same keys in a ``policy.metadata`` mapping.
    """
    candidates: list[tuple[Any, str | None]] = []
    dataset = getattr(policy, "dataset", None)
    if dataset is not None:
        candidates.append((dataset, getattr(dataset, "dataset_id", None)))
    candidates.append((policy, getattr(policy, "dataset_id", None)))
    metadata = getattr(policy, "metadata", None)
    if isinstance(metadata, Mapping):
        candidates.append((metadata, metadata.get("dataset_id")))
    for holder, found_id in candidates:
        low, high = _get(holder, "ref_min_score"), _get(holder, "ref_max_score")
        if low is not None and high is not None:
            name = f"dataset:{dataset_id or found_id or 'unnamed'}"
            return [ReferenceScore(name, float(low), float(high), "the policy's dataset")]
    return []


def _get(holder: Any, key: str) -> Any:
    if isinstance(holder, Mapping):
        return holder.get(key)
    return getattr(holder, key, None)
