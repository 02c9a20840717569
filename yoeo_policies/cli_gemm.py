"""``yoeo gemm-table``: record this GPU's gemm table, or show a table and which one this machine would use."""

from __future__ import annotations

import argparse
from typing import Any

from . import gemm_table


def cmd_gemm_record(args: argparse.Namespace) -> int:
    """Record (or continue) the gemm table of this GPU for the paper's training step."""
    from .gemm_recording import record_training_step_table, table_summary

    document = record_training_step_table(args.out, args.obs_dim, args.act_dim, args.device)
    print(table_summary(document))
    return 0


def cmd_gemm_show(args: argparse.Namespace) -> int:
    """Summarise a table file, or the table the default compilation would use on this machine's GPU."""
    import torch

    from .gemm_recording import table_summary

    path = args.path
    if path is None:
        if not torch.cuda.is_available():
            print("no CUDA device here: gemm tables serve CUDA GPUs only (compile_autotune='table' compiles as 'off')")
            return 0
        device = torch.device("cuda")
        path = gemm_table.find_table(device)
        if path is None:
            print(f"no gemm table for {gemm_table.capability_name(device)} in "
                  f"{', '.join(str(d) for d in gemm_table.table_dirs())}: the matmuls use cuBLAS; "
                  "record one with `yoeo gemm-table record`")
            return 0
        print(f"this GPU ({torch.cuda.get_device_name(device)}) uses {path}")
    print(table_summary(gemm_table.read_table(path)))
    return 0


def add_commands(subparsers: Any) -> None:
    """Add ``gemm-table record`` and ``gemm-table show`` to the ``yoeo`` parser's sub-commands."""
    p = subparsers.add_parser("gemm-table", help="the tuned matmul kernels of the training step (record, show)")
    commands = p.add_subparsers(dest="gemm_command", required=True)
    q = commands.add_parser(
        "record", help="record this GPU's gemm table (minutes; continues a table cut short)",
        description="Compile the training step with Inductor's matmul autotuning and record the winning kernel of "
                    "every matmul, so that compile_autotune='table' (the default) uses them without benchmarking.")
    q.add_argument("--out", default=None, help="table file (default: sm<capability>.json in $YOEO_GEMM_TABLE_DIR, "
                                               "else in the package's table directory)")
    q.add_argument("--obs-dim", type=int, default=11, help="observation size (default 11, Hopper)")
    q.add_argument("--act-dim", type=int, default=3, help="action size (default 3, Hopper)")
    q.add_argument("--device", default="cuda")
    q.set_defaults(func=cmd_gemm_record)
    q = commands.add_parser("show", help="summarise a gemm table, or say which one this machine's GPU uses")
    q.add_argument("path", nargs="?", default=None, help="table file (default: the one this GPU would use)")
    q.set_defaults(func=cmd_gemm_show)
