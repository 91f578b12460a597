"""Record what every configs/*.yaml resolves to, and the hashes the stages are keyed by.

tests/spec/data/resolved-configs.json was written by this script with main's code at d6c2b7b, the
spec resolved by hand before it became a typed model of its plugins (issue 17 item 6), so that
test_typed_spec can check the typed spec resolves every shipped config to exactly the same data and
the same section hashes (a changed hash would re-run every stage of an existing store). It was run
in an export of that commit with this file copied in:

    git archive main | tar -x -C /tmp/main && cp tests/spec/data/record_resolved.py /tmp/main/tests/spec/data/
    (cd /tmp/main && python tests/spec/data/record_resolved.py) > tests/spec/data/resolved-configs.json

Re-record it (here, with the current code) only for a deliberate change of a default or a new
config, and say so in the commit.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from ravla.spec import load_spec

ROOT = Path(__file__).parents[3]


def record() -> dict:
    commit = (
        subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
        or "an export (no git)"
    )
    out: dict = {
        "_comment": f"written by tests/spec/data/record_resolved.py at {commit} (see its docstring)",
        "configs": {},
    }
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        spec = load_spec(path)
        resolved = spec.resolved()
        out["configs"][path.name] = {
            "resolved": resolved,
            "section_hash": {k: spec.section_hash(k) for k in resolved},
            "fit_dump": {m.name: m.fit_dump() for m in spec.methods},
        }
    return out


if __name__ == "__main__":
    print(json.dumps(record(), indent=1, sort_keys=False))
