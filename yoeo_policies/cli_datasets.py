"""``yoeo datasets list`` and ``yoeo datasets generate ID``: the generated-dataset commands."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def _format(value: Any, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def cmd_list(args: argparse.Namespace) -> int:
    """Print one line per manifest; unavailable datasets say why underneath."""
    from .generation import dataset_rows

    rows = dataset_rows(args.manifests)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    headers = ["id", "env", "recipe", "generated", "episodes", "transitions", "data score"]
    table = [
        [row["id"], row["env"], row["recipe"], row["generated"], _format(row["episodes"]),
         _format(row["transitions"]), _format(row["score"])]
        for row in rows
    ]
    widths = [max(len(h), *(len(r[i]) for r in table)) if table else len(h) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
    for row, cells in zip(rows, table):
        print("  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip())
        if row["note"]:
            print(f"    ({row['note']})")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    """Generate one dataset and print its generation record."""
    from .generation import find_manifest, generate_dataset

    manifest = find_manifest(args.id, args.manifests)
    if args.tiny:
        manifest = manifest.tiny_manifest()
    try:
        result = generate_dataset(
            manifest,
            size=args.size,
            seed=args.seed,
            device=args.device,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            work_dir=args.work_dir,
        )
    except FileExistsError as error:  # the top-level handler reports ValueError/FileNotFoundError/KeyError only
        print(f"yoeo datasets generate: error: {error}", file=sys.stderr)
        return 2
    record = result.record
    print(
        f"{record.minari_id}: {record.episodes} episodes, {record.transitions} transitions, mean return "
        f"{record.mean_return:.1f}, data score {_format(record.normalised_score)}, "
        f"{record.generation_time_s:.1f} s on {record.machine.get('cpu')} ({record.machine.get('cpu_count')} cores)"
    )
    print(f"sha256 {record.sha256}")
    if result.manifest_written is not None:
        print(f"manifest updated: {result.manifest_written}")
    else:
        print("manifest left unchanged (not a full-size run of a manifest file); the record is stored with the data")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``datasets list`` and ``datasets generate`` to the ``yoeo`` parser."""
    datasets = subparsers.add_parser("datasets", help="datasets generated here by the D4RL recipes (list, generate)")
    sub = datasets.add_subparsers(dest="datasets_command", required=True)

    p = sub.add_parser("list", help="every dataset manifest: id, env, recipe, generated?, size, data score")
    p.add_argument("--manifests", default=None, help="manifest directory (default: $YOEO_DATASETS_DIR or datasets/)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("generate", help="generate one dataset into the local Minari root (MINARI_DATASETS_PATH)")
    p.add_argument("id", help="dataset id, e.g. yoeo-gen/door/human-v0")
    p.add_argument("--size", type=int, default=None,
                   help="transitions (default: the manifest's target; another size is stored as ...-n<SIZE>-vN)")
    p.add_argument("--tiny", action="store_true", help="the manifest's tiny variant (stored as ...-tiny-vN)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the manifest's)")
    p.add_argument("--device", default="cpu", help="torch device for training/inference inside the recipe")
    p.add_argument("--overwrite", action="store_true", help="replace local data with the same id")
    p.add_argument("--work-dir", default=None,
                   help="directory for intermediate files (default: ~/.cache/yoeo-policies/generation/...)")
    p.add_argument("--manifests", default=None, help="manifest directory (default: $YOEO_DATASETS_DIR or datasets/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_generate)
