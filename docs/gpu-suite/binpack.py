"""Spread pack parts over .carry/cN/<dataset>/ (hard links), first bin smaller (shares a call with wheel part 4)."""
import os, shutil, sys
from pathlib import Path
repo = Path(__file__).resolve().parents[2]; packs = Path(sys.argv[3] if len(sys.argv) > 3 else "/tmp/packs")
order = sys.argv[1].split(",")
caps = [float(x) for x in sys.argv[2].split(",")]  # MiB per bin, last repeats
carry = repo / ".carry"
for d in carry.glob("c*"):
    shutil.rmtree(d)
items = []
for name in order:
    for f in sorted((packs / name).glob("part-*.safetensors")):
        items.append((name, f, f.stat().st_size / 2**20))
bins = [[]]; used = [0.0]
for name, f, mib in items:
    cap = caps[min(len(bins) - 1, len(caps) - 1)]
    if used[-1] + mib > cap:
        bins.append([]); used.append(0.0)
    bins[-1].append((name, f)); used[-1] += mib
for i, b in enumerate(bins, 1):
    for name, f in b:
        t = carry / f"c{i}" / name; t.mkdir(parents=True, exist_ok=True)
        os.link(f, t / f.name)
        if not (t / "pack.json").exists():
            shutil.copy(packs / name / "pack.json", t / "pack.json")
    print(f"c{i}: {used[i-1]:.1f} MiB", sorted({n for n, _ in b}))
