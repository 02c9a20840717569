"""The CUDA-graph RNG probe counts repeated draws correctly and refuses to run without CUDA."""

from __future__ import annotations

import pytest
import torch
from bench_support import load_bench_script


def test_repeated_draws_counts_rows_that_equal_an_earlier_row() -> None:
    repeated_draws = load_bench_script("graph_rng_race").repeated_draws
    a, b, c = torch.tensor([0.1, 0.2]), torch.tensor([0.3, 0.4]), torch.tensor([0.1, 0.5])
    assert repeated_draws(torch.stack([a, b, c])) == 0  # c shares one number with a, not the draw
    assert repeated_draws(torch.stack([a, b, a, a, b])) == 3
    assert repeated_draws(torch.stack([a])) == 0


def test_repeated_draws_needs_one_draw_per_row() -> None:
    with pytest.raises(ValueError, match="must be 2-D"):
        load_bench_script("graph_rng_race").repeated_draws(torch.zeros(4))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_without_cuda_it_says_so_and_exits_2(capsys) -> None:
    assert load_bench_script("graph_rng_race").main(["--replays", "2"]) == 2
    assert "needs a CUDA device" in capsys.readouterr().err


def test_bad_counts_are_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        load_bench_script("graph_rng_race").main(["--streams", "0"])
    assert "--streams, --replays and --size must be >= 1" in capsys.readouterr().err
