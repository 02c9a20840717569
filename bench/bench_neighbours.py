"""Nearest-neighbour backends for the non-parametric policy: build time, query latency and recall@k.

Usage: ``python bench/bench_neighbours.py [--sizes 200000x17,200000x45] [--k 100] [--device cpu|cuda]``

States are AR(1) random walks (rho = 0.995, one walk per 1000-step episode) with per-dimension scales drawn
log-uniformly in [0.1, 10], like MuJoCo positions and velocities; queries are states of held-out episodes of the
same process. Recall@k is measured against float64 brute force on 1000 queries. Everything runs on one thread
(builds are seeded and single-threaded, the only way hnswlib and Annoy are reproducible).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from yoeo_policies.neighbours import ExactIndex, HNSWIndex, IVFIndex  # noqa: E402

Search = Callable[[np.ndarray, int], np.ndarray]


def random_walk_states(num: int, dim: int, seed: int, episode_len: int = 1000, rho: float = 0.995) -> np.ndarray:
    """``num`` states of AR(1) walks restarted every ``episode_len`` steps; per-dimension scales fixed by ``dim``."""
    scales = np.exp(np.random.default_rng(dim).uniform(np.log(0.1), np.log(10.0), dim))
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((num, dim)) * np.sqrt(1 - rho**2)
    states = np.empty((num, dim))
    x = rng.standard_normal(dim)
    for t in range(num):
        if t % episode_len == 0:
            x = rng.standard_normal(dim)
        x = rho * x + noise[t]
        states[t] = x
    return (states * scales).astype(np.float32)


def build_hnswlib(states: np.ndarray, M: int = 16, ef_construction: int = 100, ef: int = 400) -> Search:
    index = HNSWIndex(states, M, ef_construction, ef)
    return lambda q, k: index.search(q, k).numpy()


def build_faiss_hnsw(states: np.ndarray, M: int = 16, ef_construction: int = 100, ef: int = 200) -> Search:
    import faiss

    index = faiss.IndexHNSWFlat(states.shape[1], M)
    index.hnsw.efConstruction = ef_construction
    index.add(states)
    index.hnsw.efSearch = ef
    return lambda q, k: index.search(q, k)[1]


def build_faiss_ivf(states: np.ndarray, nprobe: int = 64) -> Search:
    index = IVFIndex(states, nprobe=nprobe)
    return lambda q, k: index.search(q, k).numpy()


def build_annoy(states: np.ndarray, trees: int = 30, search_k: int = -1) -> Search:
    from annoy import AnnoyIndex

    index = AnnoyIndex(states.shape[1], "euclidean")
    index.set_seed(0)
    for i, row in enumerate(states):
        index.add_item(i, row)
    index.build(trees, n_jobs=1)
    return lambda q, k: np.array([index.get_nns_by_vector(row, k, search_k=search_k) for row in q])


def build_exact(states: np.ndarray, device: str = "cpu") -> Search:
    index = ExactIndex(states, device)

    def search(q: np.ndarray, k: int) -> np.ndarray:
        result = index.search(torch.from_numpy(q).to(device), k)
        return result.cpu().numpy()

    return search


def timed(fn: Callable[[], object], device: str) -> tuple[float, object]:
    if device == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    out = fn()
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start, out


def float64_truth(states: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """Exact neighbours from float64 ``cdist`` (no matmul expansion): the reference for every backend."""
    x = torch.from_numpy(states).double()
    rows = [torch.cdist(torch.from_numpy(q).double(), x, compute_mode="donot_use_mm_for_euclid_dist")
            .topk(k, dim=1, largest=False).indices for q in np.array_split(queries, max(1, len(queries) // 50))]
    return torch.cat(rows).numpy()


def recall(found: np.ndarray, truth: np.ndarray) -> float:
    hits = sum(len(np.intersect1d(f, t)) for f, t in zip(found, truth))
    return hits / truth.size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="200000x17,200000x45")
    parser.add_argument("--k", type=int, default=100)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--device", default="cpu", help="device of the exact torch index")
    parser.add_argument("--backends", default="exact,hnswlib,faiss-hnsw,faiss-ivf,annoy")
    args = parser.parse_args()
    torch.set_num_threads(1)
    import faiss

    faiss.omp_set_num_threads(1)
    backends: dict[str, Callable[[np.ndarray], Search]] = {
        "exact": lambda s: build_exact(s, args.device),
        "hnswlib": build_hnswlib,
        "faiss-hnsw": build_faiss_hnsw,
        "faiss-ivf": build_faiss_ivf,
        "annoy": build_annoy,
    }
    labels = {
        "exact": f"exact torch ({args.device})",
        "hnswlib": "hnswlib M=16 efC=100 ef=400",
        "faiss-hnsw": "faiss HNSWFlat M=16 efC=100 ef=200",
        "faiss-ivf": "faiss IVFFlat nlist~2sqrt(N) nprobe=64",
        "annoy": "annoy 30 trees, search_k=n*k",
    }
    print(f"k = {args.k}, {args.queries} queries, 1 thread, torch {torch.__version__}")
    header = (f"{'states':>10} | {'backend':<38} | {'build s':>8} | {'1 query ms':>10} | {'100 q ms':>9} | "
              f"{'recall@k':>8}")
    print(header)
    print("-" * len(header))
    for size in args.sizes.split(","):
        num, dim = (int(x) for x in size.split("x"))
        states = random_walk_states(num, dim, seed=0)
        queries = random_walk_states(args.queries, dim, seed=1)
        truth = float64_truth(states, queries, args.k)
        for name in args.backends.split(","):
            build_s, search = timed(lambda: backends[name](states), args.device)
            search(queries[:10], args.k)  # warm-up
            single = [timed(lambda i=i: search(queries[i:i + 1], args.k), args.device)[0] for i in range(200)]
            batch = [timed(lambda i=i: search(queries[i:i + 100], args.k), args.device)[0]
                     for i in range(0, 500, 100)]
            found = search(queries, args.k)
            print(f"{size:>10} | {labels[name]:<38} | {build_s:8.2f} | {1e3 * np.median(single):10.3f} | "
                  f"{1e3 * np.median(batch):9.2f} | {recall(found, truth):8.4f}", flush=True)


if __name__ == "__main__":
    main()
