"""Import every recording of make_recordings.py with `sdpgd import` and compare with the original.

    python check_imports.py SDPGD_CLIENT_BIN DIR
"""

import json
import subprocess
import sys
from pathlib import Path

client, d = sys.argv[1], Path(sys.argv[2])
checks = 0


def check(cond, what):
    global checks
    if not cond:
        raise SystemExit(f"FAIL: {what}")
    checks += 1
    print(f"ok: {what}")


def sdpgd_import(path):
    out = d / (path.name.replace("/", "_") + ".run.json")
    p = subprocess.run([client, "import", str(path), "-o", str(out), "--set", "name=probe"], capture_output=True, text=True)
    return p, (json.loads(out.read_text()) if p.returncode == 0 else None)


def run_of(doc):
    """The run of an import's output (the run itself, or `{run, report}`)."""
    return doc["run"] if "run" in doc and "report" in doc else doc


p, original = sdpgd_import(d / "original.bag")
check(p.returncode == 0, f"the original bag imports ({p.stderr.strip()[:300]})")
base = run_of(original)
streams = sorted(k for k, v in base.items() if isinstance(v, dict) and "t" in v)
check({"depth", "dvl", "attitude"} <= set(streams) or len(streams) >= 3, f"the original has its streams: {streams}")

for name in ["ros1.mcap", "ros1.mcap.zstd", "original.bag.bz2", "ros2dir", "ros2db3"]:
    p, doc = sdpgd_import(d / name)
    check(p.returncode == 0, f"{name} imports ({p.stderr.strip()[:300]})")
    run = run_of(doc)
    for k in streams:
        check(run.get(k) == base[k], f"{name}: stream `{k}` identical to the original's, value by value")
    # `description` names the container (ROS1 bag / MCAP); everything else must be the same.
    others = {k: v for k, v in base.items() if k not in streams and k not in ("name", "description")}
    differ = sorted(k for k in others if run.get(k) != others[k])
    check(not differ, f"{name}: the run's other fields identical ({sorted(others)}); differ: "
          + "; ".join(f"{k}: {str(run.get(k))[:150]} vs {str(others[k])[:150]}" for k in differ))

for name, words in [("original.bag.gz", ["gzip", "gunzip"]), ("legacy.db3", ["sqlite3", ".db3", "message definitions", "mcap"]),
                    ("notabag", ["metadata.yaml"])]:
    p, _ = sdpgd_import(d / name)
    msg = p.stderr.strip()
    check(p.returncode != 0 and all(w in msg for w in words), f"{name} refused, naming {words}: {msg[:300]}")
    check("panicked" not in msg, f"{name}: no panic")

print(f"check_imports: {checks} checks passed")
