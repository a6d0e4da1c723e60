"""Independent check of an `alignsim view` recording, with the rerun-sdk whose version the `rerun`
crate has (run it with the python of tools/rerun_venv.sh): `rerun rrd verify` must accept the
file, then every chunk is read back and summarised for the caller to compare with the source.

Usage: python check_rrd.py FILE.rrd
Prints one JSON object on stdout: per entity path, the archetype components logged and how many
time points; the phase state changes as (frame, state); the TCP z and gripper scalars per frame;
the alignment steps. Exits 1 naming the problem on stderr.
"""

import json
import subprocess
import sys
from collections import defaultdict

import rerun as rr


def main(path):
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", path], capture_output=True, text=True
    )
    if verify.returncode != 0:
        print(f"rerun rrd verify failed:\n{verify.stdout}\n{verify.stderr}", file=sys.stderr)
        return 1
    entities = defaultdict(lambda: {"components": set(), "rows": 0, "static": False})
    states = defaultdict(list)
    scalars = defaultdict(dict)
    for chunk in rr.experimental.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        entity = chunk.entity_path.lstrip("/")
        e = entities[entity]
        e["static"] |= chunk.is_static
        e["rows"] += batch.num_rows
        names = batch.schema.names
        index = "frame" if "frame" in names else ("alignment_step" if "alignment_step" in names else None)
        for name in names:
            if ":" in name:
                e["components"].add(name)
        for name in names:
            if name.endswith("StateChange:state"):
                for t, v in zip(batch.column(index).to_pylist(), batch.column(name).to_pylist()):
                    states[entity].append([t, v[0] if v else None])
            if name.endswith("Scalars:scalars") and index is not None:
                for t, v in zip(batch.column(index).to_pylist(), batch.column(name).to_pylist()):
                    scalars[entity][t] = v[0] if v else None
    summary = {
        "verify": (verify.stdout.strip() or verify.stderr.strip()).splitlines()[-1],
        "entities": {
            k: {"components": sorted(v["components"]), "rows": v["rows"], "static": v["static"]}
            for k, v in sorted(entities.items())
        },
        "states": {k: sorted(v) for k, v in states.items()},
        "scalars": {k: [[t, v[t]] for t in sorted(v)] for k, v in scalars.items()},
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
