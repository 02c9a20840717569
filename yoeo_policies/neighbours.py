"""Nearest dataset states (raw-state Euclidean) for the non-parametric policy's candidate actions.

``ExactIndex`` is brute force in torch (chunked distances + ``topk``) and keeps its tensors on its device; it is
the index on CUDA. On the CPU the default is an approximate faiss inverted file (``IVFIndex``); an hnswlib graph
(``HNSWIndex``) is also available. Every build is seeded and deterministic.

Choice of the CPU index, measured with ``bench/bench_neighbours.py`` (2 shared CPU cores, one thread, k = 100,
1000 held-out queries, AR(1) random-walk states with per-dimension scales, recall against float64 brute force;
latencies are the median per call; faiss 1.16.1, hnswlib 0.8.0, annoy 1.17.3, torch 2.13 CPU)::

    states    | backend                                | build s | 1 query ms | 100 q ms | recall@100
    200000x17 | exact torch (cpu)                      |    0.01 |      1.544 |   118.19 |     1.0000
    200000x17 | hnswlib M=16 efC=100 ef=400            |    9.20 |      0.177 |    15.35 |     1.0000
    200000x17 | faiss HNSWFlat M=16 efC=100 ef=200     |   16.51 |      0.100 |    12.72 |     0.9999
    200000x17 | faiss IVFFlat nlist=1024 nprobe=64     |    2.08 |      0.137 |    11.74 |     1.0000
    200000x17 | annoy 30 trees, search_k=n*k (paper)   |    6.67 |      0.286 |    29.04 |     0.9949
    200000x45 | exact torch (cpu)                      |    0.07 |      1.955 |   208.87 |     1.0000
    200000x45 | hnswlib M=16 efC=100 ef=400            |   15.40 |      0.132 |    27.67 |     0.9927
    200000x45 | faiss HNSWFlat M=16 efC=100 ef=200     |   35.90 |      0.078 |    13.50 |     0.9920
    200000x45 | faiss IVFFlat nlist=1024 nprobe=64     |    5.56 |      0.173 |    23.53 |     0.9940
    200000x45 | annoy 30 trees, search_k=n*k (paper)   |    7.05 |      0.209 |    33.00 |     0.9382

    1M x 17 (separate run): IVF (nlist=2048) builds in 6.7 s, recall 0.99998; hnswlib in 63 s, recall 1.0.

IVF wins on build time (3-9x faster than the graphs, which matters because the index is rebuilt every time a
policy is loaded, and the gap grows with the dataset) at recall >= 0.994 and query latencies within 2x of the best
(0.14-0.17 ms, negligible next to the Q pass over 100 candidates, ~4 ms on one core for the paper's networks). Its
build is deterministic without giving up threads (seeded k-means, nearest-centroid assignment), and a search is
exact inside the probed cells. Annoy (the paper's choice) has the lowest recall at 45 dimensions and is the
slowest to query; faiss HNSW has the best latency but the slowest build. Exact torch on the CPU is 10x slower per
query and needs no build; it is the reference and the CUDA index.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

import numpy as np
import torch

IndexKind = Literal["auto", "exact", "ivf", "hnsw"]


class NeighbourIndex(Protocol):
    """What the non-parametric policy needs from an index."""

    num_states: int
    dim: int
    device: torch.device

    def search(self, queries: torch.Tensor | np.ndarray, k: int) -> torch.Tensor:
        """Indices ``(B, min(k, num_states))`` (int64, on ``device``) of the nearest states, nearest first."""
        ...

    def to(self, device: str | torch.device) -> "NeighbourIndex":
        """The index on ``device`` (CPU-only indices refuse any other device)."""
        ...


def _as_float32_array(x: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=np.float32)


def _check_queries(queries: torch.Tensor | np.ndarray, dim: int) -> torch.Tensor | np.ndarray:
    if queries.ndim != 2 or queries.shape[1] != dim:
        raise ValueError(f"queries must have shape (B, {dim}), got {tuple(queries.shape)}")
    return queries


def _require_cpu(device: str | torch.device, name: str) -> None:
    if torch.device(device).type != "cpu":
        raise ValueError(f"{name} is CPU-only, got device {device}; use ExactIndex (kind='exact') on an accelerator")


class ExactIndex:
    """Brute-force Euclidean k-NN over ``states`` kept as a float32 tensor on ``device``.

    Distances are ranked by ``|x|^2 - 2 q.x`` (``|q|^2`` is constant per query), one ``addmm`` per chunk of states
    followed by ``topk`` and a running merge, so memory stays bounded by ``chunk_elements`` per chunk. States and
    queries are centred on the states' mean first, which keeps the expansion accurate when the states sit far from
    the origin.
    """

    def __init__(
        self, states: torch.Tensor | np.ndarray, device: str | torch.device = "cpu", chunk_elements: int = 1 << 24
    ) -> None:
        states = torch.as_tensor(states).to(device=device, dtype=torch.float32)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty (N, dim) array, got shape {tuple(states.shape)}")
        self.device = states.device
        self.num_states, self.dim = int(states.shape[0]), int(states.shape[1])
        self.mean = states.mean(dim=0)
        self.states = (states - self.mean).contiguous()
        self.sq_norms = self.states.square().sum(dim=1)
        self.chunk_elements = chunk_elements

    def to(self, device: str | torch.device) -> "ExactIndex":
        """Move the index's tensors to ``device`` (in place); returns ``self``."""
        device = torch.device(device)
        self.states, self.mean, self.sq_norms = (t.to(device) for t in (self.states, self.mean, self.sq_norms))
        self.device = self.states.device
        return self

    @torch.no_grad()
    def search(self, queries: torch.Tensor | np.ndarray, k: int) -> torch.Tensor:
        """Indices ``(B, min(k, N))`` of the nearest states, nearest first, on this index's device."""
        queries = _check_queries(torch.as_tensor(queries), self.dim)
        queries = queries.to(device=self.device, dtype=torch.float32) - self.mean
        k = min(k, self.num_states)
        chunk = max(k, self.chunk_elements // max(1, queries.shape[0]))
        best_d: torch.Tensor | None = None
        best_i: torch.Tensor | None = None
        for start in range(0, self.num_states, chunk):
            block = self.states[start:start + chunk]
            scores = torch.addmm(self.sq_norms[start:start + chunk], queries, block.T, alpha=-2.0)
            d, i = scores.topk(min(k, block.shape[0]), dim=1, largest=False, sorted=True)
            i = i + start
            if best_d is None or best_i is None:
                best_d, best_i = d, i
            else:
                best_d, order = torch.cat([best_d, d], 1).topk(k, dim=1, largest=False, sorted=True)
                best_i = torch.cat([best_i, i], 1).gather(1, order)
        assert best_i is not None
        return best_i


class IVFIndex:
    """Approximate Euclidean k-NN on the CPU: a faiss inverted file (k-means cells, exact distances inside cells).

    The build is deterministic (seeded k-means; every state goes to its nearest centroid) and a search is exact
    inside the ``nprobe`` cells nearest the query. A query whose probed cells hold fewer than ``k`` states is
    answered by probing every cell.

    Args:
        states: ``(N, dim)`` dataset states.
        nlist: number of cells; default a power of two near ``2 sqrt(N)``, at most ``N / 39`` (faiss' minimum
            training points per centroid).
        nprobe: cells visited per query.
        seed: k-means seed.
    """

    device = torch.device("cpu")

    def __init__(
        self, states: torch.Tensor | np.ndarray, nlist: int | None = None, nprobe: int = 64, seed: int = 0
    ) -> None:
        import faiss

        states = _as_float32_array(states)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty (N, dim) array, got shape {states.shape}")
        self.num_states, self.dim = int(states.shape[0]), int(states.shape[1])
        if nlist is None:
            nlist = max(1, min(2 ** round(math.log2(2 * math.sqrt(self.num_states))), self.num_states // 39))
        self.nlist, self.nprobe = nlist, min(nprobe, nlist)
        self._quantizer = faiss.IndexFlatL2(self.dim)
        self._index = faiss.IndexIVFFlat(self._quantizer, self.dim, nlist)
        self._index.cp.seed = seed
        self._index.train(states)
        self._index.add(states)
        self._index.nprobe = self.nprobe

    def to(self, device: str | torch.device) -> "IVFIndex":
        """The IVF index lives on the CPU; any other device is an error."""
        _require_cpu(device, "IVFIndex")
        return self

    def search(self, queries: torch.Tensor | np.ndarray, k: int) -> torch.Tensor:
        """Indices ``(B, min(k, N))`` (int64, CPU) of the approximately nearest states, nearest first."""
        queries = _check_queries(_as_float32_array(queries), self.dim)
        k = min(k, self.num_states)
        _, labels = self._index.search(queries, k)
        short = (labels < 0).any(axis=1)
        if short.any():
            self._index.nprobe = self.nlist
            try:
                labels[short] = self._index.search(np.ascontiguousarray(queries[short]), k)[1]
            finally:
                self._index.nprobe = self.nprobe
        return torch.from_numpy(labels.astype(np.int64))


class HNSWIndex:
    """Approximate Euclidean k-NN on the CPU with an hnswlib graph (seeded, single-threaded build: deterministic).

    Args:
        states: ``(N, dim)`` dataset states.
        M / ef_construction: graph degree and build beam width.
        ef_search: query beam width; raised to ``k`` when a query asks for more neighbours.
        seed: hnswlib's level-assignment seed.
    """

    device = torch.device("cpu")

    def __init__(
        self,
        states: torch.Tensor | np.ndarray,
        M: int = 16,
        ef_construction: int = 100,
        ef_search: int = 400,
        seed: int = 0,
    ) -> None:
        import hnswlib

        states = _as_float32_array(states)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty (N, dim) array, got shape {states.shape}")
        self.num_states, self.dim = int(states.shape[0]), int(states.shape[1])
        self.ef_search = ef_search
        self._index = hnswlib.Index(space="l2", dim=self.dim)
        self._index.init_index(max_elements=self.num_states, M=M, ef_construction=ef_construction, random_seed=seed)
        self._index.add_items(states, np.arange(self.num_states), num_threads=1)

    def to(self, device: str | torch.device) -> "HNSWIndex":
        """The HNSW index lives on the CPU; any other device is an error."""
        _require_cpu(device, "HNSWIndex")
        return self

    def search(self, queries: torch.Tensor | np.ndarray, k: int) -> torch.Tensor:
        """Indices ``(B, min(k, N))`` (int64, CPU) of the approximately nearest states, nearest first."""
        queries = _check_queries(_as_float32_array(queries), self.dim)
        k = min(k, self.num_states)
        self._index.set_ef(max(self.ef_search, k))
        labels, _ = self._index.knn_query(queries, k=k, num_threads=1)
        return torch.from_numpy(labels.astype(np.int64))


def build_index(
    states: torch.Tensor | np.ndarray, kind: IndexKind = "auto", device: str | torch.device = "cpu"
) -> ExactIndex | IVFIndex | HNSWIndex:
    """The nearest-neighbour index over ``states``.

    Args:
        states: ``(N, dim)`` dataset states (raw, unnormalised).
        kind: ``"exact"`` (torch brute force on ``device``), ``"ivf"`` (faiss IVF-Flat, CPU), ``"hnsw"``
            (hnswlib, CPU) or ``"auto"``: exact on an accelerator, IVF on the CPU.
        device: where queries arrive; the exact index keeps its tensors there.
    """
    device = torch.device(device)
    if kind == "auto":
        kind = "exact" if device.type != "cpu" else "ivf"
    if kind == "exact":
        return ExactIndex(states, device)
    if kind in ("ivf", "hnsw"):
        _require_cpu(device, f"the {kind!r} index")
        return IVFIndex(states) if kind == "ivf" else HNSWIndex(states)
    raise ValueError(f"unknown index kind {kind!r}; expected 'auto', 'exact', 'ivf' or 'hnsw'")
