"""``yoeo datasets list``, ``yoeo datasets generate ID`` and ``yoeo datasets pack ID``: the dataset commands."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

#: Default budget of one carry directory (``--carry-mib``): a device call carries at most 64 MiB, working tree and
#: every other carried path included, so 16 MiB stay free for those.
DEFAULT_CARRY_MIB = 48
DEFAULT_PART_MIB = 60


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
            record=args.record,
            from_parts=False if args.run_recipe else None,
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
    if "assembled_from" in record.recipe_stats:
        print(f"assembled from the local {' + '.join(manifest.parts)} (--run-recipe runs the recipe instead)")
    if result.manifest_written is not None:
        print(f"manifest updated: {result.manifest_written}")
    recorded = manifest.generated
    if result.matches_manifest is True:
        print(f"the same data as the manifest's record ({recorded.generated_at})")  # type: ignore[union-attr]
    elif result.matches_manifest is False and result.manifest_written is None:
        print(f"another generation than the manifest's record ({recorded.generated_at}, sha256 "  # type: ignore[union-attr]
              f"{recorded.sha256}; bit-for-bit only with the same package versions and processor): the "  # type: ignore[union-attr]
              "non-parametric policies trained on the recorded data need --unverified-dataset with these")
    if result.manifest_written is None:
        print("manifest left unchanged; the record is stored with the data"
              + (" (--record writes it into the manifest)"
                 if manifest.path is not None and record.minari_id == manifest.dataset_id else ""))
    return 0


def _load_for_pack(spec: str, manifests: str | None):
    """A generated id (``yoeo-gen/...``) through ``load_generated`` (checked against its recorded sha256), anything
    else as ``yoeo train --dataset`` resolves it."""
    from .generation import DATASET_NAMESPACE, load_generated

    if spec.startswith(f"{DATASET_NAMESPACE}/"):
        return load_generated(spec, manifests=manifests)
    from .cli import _load_dataset

    return _load_dataset(spec, download=False)


def _carry_notes(path: Path) -> list[str]:
    """Warnings about a carry directory the device call could not take as it is."""
    if path.is_absolute():
        return [f"{path} is absolute; carry takes paths relative to the repository root"]
    try:
        ignored = subprocess.run(["git", "check-ignore", "-q", str(path)], capture_output=True, check=False)
    except OSError:  # no git here
        return []
    if ignored.returncode == 1:
        return [f"{path} is not ignored by git, so it would travel with the working tree in every call; put it "
                "under an ignored folder such as .carry/ or add it to .git/info/exclude"]
    return []


def cmd_pack(args: argparse.Namespace) -> int:
    """Write a dataset pack, print its parts and sizes, and optionally spread it over carry directories."""
    from .data.pack import MIB, spread_pack, write_pack

    if args.carry_mib is not None and args.carry_dirs is None:
        raise ValueError("--carry-mib needs --carry-dirs PREFIX")
    carry_mib = args.carry_mib if args.carry_mib is not None else DEFAULT_CARRY_MIB
    part_mib = args.part_mib
    if part_mib is None:
        part_mib = min(DEFAULT_PART_MIB, carry_mib) if args.carry_dirs else DEFAULT_PART_MIB
    if part_mib < 1 or carry_mib < 1:
        raise ValueError("--part-mib and --carry-mib must be at least 1")
    if args.carry_dirs and part_mib > carry_mib:
        raise ValueError(f"--part-mib {part_mib} is larger than --carry-mib {carry_mib}: a part could not be carried")

    out = Path(args.out)
    if out.exists() and not args.overwrite:  # before loading: a large dataset takes a while
        print(f"yoeo datasets pack: error: {out} already exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    if args.parts:
        from .generation import assemble_generated

        dataset = assemble_generated(args.id, [_load_for_pack(spec, args.manifests) for spec in args.parts],
                                     manifests=args.manifests)
    else:
        dataset = _load_for_pack(args.id, args.manifests)
    try:
        summary = write_pack(dataset, args.out, part_mib, overwrite=args.overwrite)
        carried = spread_pack(summary.directory, args.carry_dirs, carry_mib, remote_dir=args.remote_dir) \
            if args.carry_dirs else []
    except FileExistsError as error:  # the top-level handler reports ValueError/FileNotFoundError/KeyError only
        print(f"yoeo datasets pack: error: {error}", file=sys.stderr)
        return 2
    print(f"{summary.directory}: {summary.dataset_id}, {summary.episodes} episodes, {summary.transitions} "
          f"transitions, sha256 {summary.sha256}")
    if dataset.metadata.get("matches_manifest") is False:
        print("note: another generation than the manifest's record (data generated with other package versions or "
              "on another processor); policies trained on the recorded data need --unverified-dataset with it")
    width = max(len(part.name) for part in summary.parts)
    for part in summary.parts:
        print(f"  {part.name.ljust(width)}  {part.size:>11,d} bytes  {part.size / MIB:6.2f} MiB")
    print(f"  {'pack.json'.ljust(width)}  {summary.manifest_size:>11,d} bytes")
    print(f"  {len(summary.parts)} part(s) of at most {part_mib} MiB, {summary.total_bytes / MIB:.2f} MiB in all")
    if carried:
        remote = args.remote_dir or f"/tmp/packs/{summary.directory.resolve().name}"
        print(f"{len(carried)} carry director{'y' if len(carried) == 1 else 'ies'} of at most {carry_mib} MiB, one "
              "device call each (on the same warm machine): carry the directory, run the line")
        for k, carry in enumerate(carried, start=1):
            print(f"  call {k}: carry [{json.dumps(str(carry.path))}]  {carry.size / MIB:.2f} MiB "
                  f"({', '.join(carry.files)})")
            print(f"    {carry.command}")
        print(f"then train from the copy (read_pack checks every part): "
              f"python3 -m yoeo_policies.cli train --dataset pack:{remote} ...")
        for note in _carry_notes(carried[0].path):
            print(f"note: {note}")
        stale = Path(f"{args.carry_dirs}{len(carried) + 1}")
        if stale.exists():
            print(f"note: {stale} is left from an earlier pack; it is not part of this one")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``datasets list``, ``datasets generate`` and ``datasets pack`` to the ``yoeo`` parser."""
    datasets = subparsers.add_parser("datasets",
                                     help="datasets generated here by the D4RL recipes (list, generate, pack)")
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
    p.add_argument("--record", action="store_true",
                   help="write this full-size run's record into the manifest file, replacing the reference record "
                        "there (maintainers: the data become the reference generation)")
    p.add_argument("--run-recipe", action="store_true",
                   help="run the recipe even where the dataset could be assembled from its local parts "
                        "(medium-expert from the local medium and expert)")
    p.add_argument("--work-dir", default=None,
                   help="directory for intermediate files (default: ~/.cache/yoeo-policies/generation/...)")
    p.add_argument("--manifests", default=None, help="manifest directory (default: $YOEO_DATASETS_DIR or datasets/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("pack", help="write a dataset as a compact, checksummed pack (safetensors parts + pack.json) "
                                     "for `yoeo train --dataset pack:DIR` on machines without Minari")
    p.add_argument("id", help="generated dataset id (checked against its sha256), Minari id, D4RL HDF5 path, "
                              "synthetic:hopper[:STEPS] or another pack")
    p.add_argument("--out", required=True, help="pack directory to write")
    p.add_argument("--from", dest="parts", nargs="+", default=None, metavar="SPEC",
                   help="build the generated dataset ID from these datasets (packs, ids), concatenated in order and "
                        "checked against ID's recorded sha256, or against the parts its manifest lists for data "
                        "generated elsewhere: medium-expert from its medium and expert")
    p.add_argument("--part-mib", type=int, default=None,
                   help=f"largest part file in MiB (default {DEFAULT_PART_MIB}, at most --carry-mib)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing pack at --out")
    p.add_argument("--carry-dirs", default=None, metavar="PREFIX",
                   help="also spread the pack over PREFIX1/, PREFIX2/, ... (hard links), each under --carry-mib, "
                        "and print the per-call copy commands")
    p.add_argument("--carry-mib", type=int, default=None,
                   help=f"budget of one carry directory in MiB (default {DEFAULT_CARRY_MIB})")
    p.add_argument("--remote-dir", default=None,
                   help="directory the printed commands copy into (default /tmp/packs/<name of --out>)")
    p.add_argument("--manifests", default=None, help="manifest directory (default: $YOEO_DATASETS_DIR or datasets/)")
    p.set_defaults(func=cmd_pack)
