"""Session 25: pick the training plan from the reductions profile. Prints PLAN_FF if Inductor's deterministic
reduction pick keeps stage 2 (library logsumexp) under 0.3 ms in every process while the default does not in
some process, else PLAN_DEFAULT:  python3 reductions_pick.py PROFILE_JSON PLAN_DEFAULT PLAN_FF"""
import json, sys
rows = [r for r in json.load(open(sys.argv[1]))["combined"] if r["stage"] == "stage 2" and r["soft_bound"] == "logsumexp"]
worst = {("ff" if "force_filter" in r["inductor_options"] else "default"): max(r["wall_ms"]) for r in rows}
print(f"stage 2 worst process: {worst}", file=sys.stderr)
print(sys.argv[3] if worst.get("ff", 1.0) < 0.3 <= worst.get("default", 0.0) else sys.argv[2])
