# copy carried pack parts (.carry/cN/<dataset>/*) into /tmp/packs/<dataset>/ (parts already there are skipped) and
# list what is complete
for d in .carry/c*/*/; do [ -d "$d" ] || continue; n=$(basename $d); mkdir -p /tmp/packs/$n; cp -n $d* /tmp/packs/$n/; done
python3 - <<'PY'
import json, pathlib
line = []
for p in sorted(pathlib.Path("/tmp/packs").glob("*/pack.json")):
    m = json.loads(p.read_text()); have = sum((p.parent / x["name"]).exists() for x in m["parts"])
    line.append(f"{p.parent.name} {have}/{len(m['parts'])}")
print("packs:", ", ".join(line))
PY
