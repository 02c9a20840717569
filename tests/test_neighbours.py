"""Nearest-neighbour indexes: exactness of the torch index, recall and determinism of the approximate ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yoeo_policies.neighbours import ExactIndex, HNSWIndex, IVFIndex, build_index


def brute_force(states: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    d = ((queries[:, None, :].astype(np.float64) - states[None].astype(np.float64)) ** 2).sum(-1)
    return np.argsort(d, axis=1, kind="stable")[:, :k]


def walk(num: int, dim: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = rng.standard_normal((num, dim)) * 0.1
    return np.cumsum(steps, axis=0).astype(np.float32) * np.linspace(0.5, 5.0, dim, dtype=np.float32)


def recall(found: np.ndarray, truth: np.ndarray) -> float:
    return sum(len(np.intersect1d(f, t)) for f, t in zip(found, truth)) / truth.size


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_exact_index_matches_brute_force_across_chunks(offset: float) -> None:
    rng = np.random.default_rng(0)
    states = (rng.standard_normal((1000, 7)) + offset).astype(np.float32)
    queries = (rng.standard_normal((13, 7)) + offset).astype(np.float32)
    truth = brute_force(states, queries, 10)
    index = ExactIndex(states, chunk_elements=13 * 97)  # forces 11 chunks and the running merge
    found = index.search(queries, 10)
    assert found.dtype == torch.int64 and found.shape == (13, 10)
    np.testing.assert_array_equal(found.numpy(), truth)
    np.testing.assert_array_equal(ExactIndex(states).search(torch.from_numpy(queries), 10).numpy(), truth)


def test_k_larger_than_dataset_and_bad_queries() -> None:
    states = np.arange(15, dtype=np.float32).reshape(5, 3)
    for index in (ExactIndex(states), IVFIndex(states), HNSWIndex(states)):
        out = index.search(states[:2], 100)
        assert out.shape == (2, 5)
        assert sorted(out[0].tolist()) == list(range(5)) and out[0, 0].item() == 0
        with pytest.raises(ValueError, match=r"shape \(B, 3\)"):
            index.search(np.zeros((2, 4), np.float32), 3)
        with pytest.raises(ValueError, match=r"shape \(B, 3\)"):
            index.search(np.zeros(3, np.float32), 3)


@pytest.mark.parametrize("cls", [IVFIndex, HNSWIndex])
def test_approximate_recall_close_to_exact_and_deterministic(cls: type) -> None:
    states, queries = walk(6000, 17, 0), walk(6000, 17, 0)[::60] + 0.05
    truth = ExactIndex(states).search(queries, 50).numpy()
    np.testing.assert_array_equal(truth, brute_force(states, queries, 50))
    found = cls(states).search(queries, 50).numpy()
    assert recall(found, truth) >= 0.97
    np.testing.assert_array_equal(cls(states).search(queries, 50).numpy(), found)


def test_ivf_probes_every_cell_when_the_probed_cells_are_short() -> None:
    states = walk(4000, 5, 1)
    index = IVFIndex(states, nlist=64, nprobe=1)
    found = index.search(states[:20], 200)
    assert (found >= 0).all()
    assert recall(found.numpy(), brute_force(states, states[:20], 200)) == 1.0


def test_build_index_kinds() -> None:
    states = walk(500, 4, 2)
    assert isinstance(build_index(states, "auto", "cpu"), IVFIndex)
    assert isinstance(build_index(states, "exact", "cpu"), ExactIndex)
    assert isinstance(build_index(states, "hnsw", "cpu"), HNSWIndex)
    with pytest.raises(ValueError, match="CPU-only"):
        build_index(states, "ivf", "cuda")
    with pytest.raises(ValueError, match="unknown index kind"):
        build_index(states, "annoy")  # type: ignore[arg-type]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_exact_index_on_cuda_keeps_tensors_on_device() -> None:
    states = walk(3000, 9, 3)
    index = build_index(states, "auto", "cuda")
    assert isinstance(index, ExactIndex)
    found = index.search(torch.from_numpy(states[:8]).cuda(), 20)
    assert found.is_cuda
    np.testing.assert_array_equal(found.cpu().numpy(), brute_force(states, states[:8], 20))
