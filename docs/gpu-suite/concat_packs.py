"""Session 10: a medium-expert pack assembled from medium and expert packs regenerated on 2026-12-21.

    python docs/gpu-suite/concat_packs.py OUT_DIR DATASET_ID PACK [PACK ...]

`yoeo datasets pack ID --from ...` checks the assembly against the manifest's sha256, which records the
2026-12-13 generation; the regenerated medium and expert data differ from it in floating point (see
docs/gpu-suite/README.md, session 10), so this assembles them in the recipe's order (medium, then expert) and
records the parts' sha256 instead. Prints the assembled dataset's sha256.
"""
import sys

from yoeo_policies.data.episodes import concatenate
from yoeo_policies.data.pack import read_pack, write_pack

out, dataset_id, sources = sys.argv[1], sys.argv[2], sys.argv[3:]
parts = [read_pack(p) for p in sources]
assembled = concatenate(parts, dataset_id)
assembled.metadata["assembled_from"] = [{"dataset_id": p.dataset_id, "sha256": p.sha256(),
                                         "transitions": p.num_transitions} for p in parts]
write_pack(assembled, out, part_mib=60, overwrite=True)
print(dataset_id, assembled.num_transitions, "transitions, sha256", assembled.sha256())
