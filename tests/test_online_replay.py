"""The device replay buffer: wraparound, sampling from filled rows only, validity masks, checkpoint round trip."""

from __future__ import annotations

import pytest
import torch

from yoeo_policies.online import ReplayBuffer


def _rows(start: int, n: int, obs_dim: int = 2, act_dim: int = 1) -> dict[str, torch.Tensor]:
    ids = torch.arange(start, start + n, dtype=torch.float32)
    return {"obs": ids[:, None].repeat(1, obs_dim), "actions": -ids[:, None].repeat(1, act_dim), "rewards": ids,
            "next_obs": ids[:, None].repeat(1, obs_dim) + 0.5, "terminated": (ids % 2 == 0).float()}


def _add(buffer: ReplayBuffer, rows: dict[str, torch.Tensor], valid: torch.Tensor | None = None) -> int:
    return buffer.add(rows["obs"], rows["actions"], rows["rewards"], rows["next_obs"], rows["terminated"], valid)


def test_wraparound_overwrites_the_oldest_rows_in_order():
    buffer = ReplayBuffer(5, 2, 1)
    _add(buffer, _rows(0, 3))
    assert len(buffer) == 3 and buffer.ptr == 3
    _add(buffer, _rows(3, 4))  # rows 3..6: 5 and 6 wrap onto slots 0 and 1
    assert len(buffer) == 5 and buffer.ptr == 2
    assert buffer.storage["rewards"].tolist() == [5, 6, 2, 3, 4]
    ordered = buffer.ordered()
    assert ordered["rewards"].tolist() == [2, 3, 4, 5, 6]
    torch.testing.assert_close(ordered["next_obs"][:, 0], ordered["obs"][:, 0] + 0.5)
    assert ordered["terminated"].tolist() == [1, 0, 1, 0, 1]
    _add(buffer, _rows(10, 12))  # more than the capacity at once: only the newest five stay
    assert buffer.ordered()["rewards"].tolist() == [17, 18, 19, 20, 21]


def test_sampling_draws_only_filled_rows_and_keeps_transitions_together():
    torch.manual_seed(0)
    buffer = ReplayBuffer(100, 2, 1)
    _add(buffer, _rows(0, 7))
    batch = buffer.sample(4000)
    ids = batch["rewards"]
    assert set(ids.long().tolist()) == set(range(7))  # every filled row, nothing beyond
    torch.testing.assert_close(batch["obs"][:, 0], ids)
    torch.testing.assert_close(batch["actions"][:, 0], -ids)
    torch.testing.assert_close(batch["next_obs"][:, 1], ids + 0.5)
    counts = torch.bincount(ids.long(), minlength=7).float()
    assert (counts - 4000 / 7).abs().max() < 120  # uniform


def test_invalid_rows_are_skipped_and_bad_shapes_refused():
    buffer = ReplayBuffer(10, 2, 1)
    written = _add(buffer, _rows(0, 4), valid=torch.tensor([True, False, True, False]))
    assert written == 2 and buffer.ordered()["rewards"].tolist() == [0, 2]
    rows = _rows(0, 3)
    rows["next_obs"] = rows["next_obs"][:, :1]
    with pytest.raises(ValueError, match="next_obs has shape"):
        _add(buffer, rows)


def test_state_round_trip_restores_contents_and_write_position():
    buffer = ReplayBuffer(6, 2, 1)
    _add(buffer, _rows(0, 8))
    tensors, meta = buffer.state()
    restored = ReplayBuffer(6, 2, 1)
    restored.load_state(tensors, meta)
    for name in buffer.storage:
        assert torch.equal(restored.storage[name], buffer.storage[name])
    _add(buffer, _rows(8, 2))
    _add(restored, _rows(8, 2))
    assert buffer.ordered()["rewards"].tolist() == restored.ordered()["rewards"].tolist() == [4, 5, 6, 7, 8, 9]
    torch.manual_seed(3)
    a = buffer.sample(16)["rewards"]
    torch.manual_seed(3)
    assert torch.equal(a, restored.sample(16)["rewards"])
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(7, 2, 1).load_state(tensors, meta)
