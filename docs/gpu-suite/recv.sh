# copy carried pack parts (.carry/cN/<dataset>/*) into /tmp/packs/<dataset>/ and list what is complete
for d in .carry/c*/*/; do n=$(basename $d); mkdir -p /tmp/packs/$n; cp $d* /tmp/packs/$n/; done
python3 - <<'PY'
import json, pathlib
for p in sorted(pathlib.Path("/tmp/packs").glob("*/pack.json")):
    m = json.loads(p.read_text()); have = sum((p.parent / x["name"]).exists() for x in m["parts"])
    print(p.parent.name, f"{have}/{len(m['parts'])}", "complete" if have == len(m["parts"]) else "")
PY
