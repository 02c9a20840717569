"""Do CUDA graphs replayed on several streams at once draw repeated random numbers?

    python bench/graph_rng_race.py --json rng_race.json

A `train-suite` on CUDA replays every run's captured training step on the run's own stream, the runs at the same
time, and all of them draw from the device's default generator. Where torch keeps the graph-safe RNG state per
generator rather than per capture (pytorch/pytorch#172390; torch 2.13 keeps it per capture), every replay writes
the generator's seed and offset into one pair of device tensors that all the graphs read, on its own stream: a
graph on another stream that reads them later gets that replay's offset instead of its own. Then runs draw the same
numbers, and a run can repeat its own draws from one step to the next.

Each of ``--streams`` graphs does ``--work`` matrix products (so that its random draw comes well after its replay
began), then draws ``--size`` uniform numbers. Every graph is replayed ``--replays`` times, the graphs in turn as a
suite does, and every draw is kept. Rows: the generator the graphs draw from (the shared default, or one generator
per graph registered with it, where this torch has ``CUDAGraph.register_generator_state``), whether the graphs
replay on their own streams (as a suite's runs do) or all on one, and the number of draws that repeat an earlier
draw of any graph. With correct graph-safe RNG every count is 0; the two other rows are the candidate fixes. A CUDA check, not a
timing; it exits with a message on a machine without CUDA.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from yoeo_policies.text_table import text_table  # noqa: E402


def repeated_draws(draws: torch.Tensor) -> int:
    """How many rows of ``draws`` (one draw per row) equal an earlier row: rows minus distinct rows."""
    if draws.ndim != 2:
        raise ValueError(f"draws must be 2-D (one draw per row), got shape {tuple(draws.shape)}")
    return int(draws.shape[0] - torch.unique(draws, dim=0).shape[0])


def probe(streams: int, replays: int, work: int, size: int, own_generators: bool, one_stream: bool = False,
          seed: int = 0) -> dict:
    """Capture ``streams`` graphs, replay them in turn on their own streams (``one_stream``: all on one stream,
    so that the replays run one after the other), and count the repeated draws."""
    device = torch.device("cuda")
    torch.manual_seed(seed)
    graphs, draws_of, histories, lanes = [], [], [], []
    for index in range(streams):
        weights = torch.randn(256, 256, device=device) / 16.0
        generator = None
        if own_generators:
            generator = torch.Generator(device=device)
            generator.manual_seed(seed + 1 + index)
        draw = torch.empty(size, device=device)
        graph = torch.cuda.CUDAGraph()
        if generator is not None:
            graph.register_generator_state(generator)

        def step(weights=weights, draw=draw, generator=generator) -> None:
            hidden = weights
            for _ in range(work):
                hidden = torch.tanh(hidden @ weights)
            draw.copy_(torch.rand(size, device=device, generator=generator))

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # the warm-up a capture needs, as CapturedStep does
            step()
        torch.cuda.current_stream().wait_stream(side)
        with torch.cuda.graph(graph):
            step()
        graphs.append(graph)
        draws_of.append(draw)
        histories.append(torch.empty(replays, size, device=device))
        lanes.append(lanes[0] if one_stream and lanes else torch.cuda.Stream())
    for lane in lanes:
        lane.wait_stream(torch.cuda.current_stream())
    for step in range(replays):
        for graph, draw, history, lane in zip(graphs, draws_of, histories, lanes):
            with torch.cuda.stream(lane):
                graph.replay()
                history[step].copy_(draw)
    torch.cuda.synchronize()
    within = sum(repeated_draws(history) for history in histories)
    return {
        "streams": streams, "replays": replays, "work": work, "size": size,
        "generator": "one per graph" if own_generators else "shared default",
        "replayed_on": "one stream" if one_stream else "own streams",
        "draws": streams * replays,
        "repeated_draws": repeated_draws(torch.cat(histories)),
        "repeated_within_a_graph": within,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 2, 3], help="graphs (and streams) at once")
    parser.add_argument("--replays", type=int, default=400, help="replays of each graph")
    parser.add_argument("--work", type=int, default=40, help="matrix products before each graph's draw")
    parser.add_argument("--size", type=int, default=64, help="uniform numbers per draw")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    if min(args.streams) < 1 or args.replays < 1 or args.work < 0 or args.size < 1:
        parser.error("--streams, --replays and --size must be >= 1 and --work >= 0")
    if not torch.cuda.is_available():
        print("graph_rng_race.py needs a CUDA device; this machine has none", file=sys.stderr)
        return 2
    can_register = hasattr(torch.cuda.CUDAGraph, "register_generator_state")
    variants = [(False, False), (False, True)] + ([(True, False)] if can_register else [])
    rows = [probe(n, args.replays, args.work, args.size, own, one) for own, one in variants for n in args.streams]
    header = ["generator", "replayed on", "graphs", "draws", "repeated draws", "repeated within a graph"]
    print(f"torch {torch.__version__} on {torch.cuda.get_device_name()}; {args.replays} replays per graph, "
          f"{args.work} matrix products before each draw of {args.size}")
    for line in text_table(header, [[r["generator"], r["replayed_on"], str(r["streams"]), str(r["draws"]),
                                     str(r["repeated_draws"]), str(r["repeated_within_a_graph"])] for r in rows]):
        print(line)
    if args.json:
        meta = {"torch": torch.__version__, "device": torch.cuda.get_device_name(), "rows": rows,
                "register_generator_state": can_register}
        args.json.write_text(json.dumps(meta, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
