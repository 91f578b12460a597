"""The README's first command, timed side by side on two checkouts of ravla in one run.

Each checkout runs its own ``.venv/bin/ravla compose configs/quickstart.yaml`` (its own code, its
own quickstart spec) into a fresh store under a temporary folder, one after the other, alternating
the order each round; the stage times come from the stages' manifests (``<stage>/manifest.json``,
``seconds``) and the wall time from the clock. The load average before and after each run is
printed beside it, since on a shared machine it moves the absolute numbers.

    python scripts/bench_quickstart.py --baseline /tmp/ravla-main [--candidate .] [--rounds 1]

A checkout is a clone with ``bash scripts/setup.sh`` run in it. The output ends with each run's
results table (the last lines the compose printed), so that what the faster spec still ranks is
on the same page as its times.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate", "report")


def _rev(checkout: Path) -> str:
    out = subprocess.run(
        ["git", "-C", str(checkout), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True
    )
    dirty = subprocess.run(
        ["git", "-C", str(checkout), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    ).stdout.strip()
    return out.stdout.strip() + ("+dirty" if dirty else "")


def _store_name(spec: Path) -> str:
    for line in spec.read_text().splitlines():
        if line.startswith("name:"):
            return line.split(":", 1)[1].strip()
    raise SystemExit(f"error: {spec}: no top-level 'name:' line")


def run_one(checkout: Path, spec: str, root: Path, log: Path) -> dict:
    ravla = checkout / ".venv" / "bin" / "ravla"
    if not ravla.exists():
        raise SystemExit(f"error: {checkout}: no .venv/bin/ravla (run bash scripts/setup.sh there first)")
    cmd = [str(ravla), "compose", spec, "-o", f"store.root={root}"]
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    with log.open("w") as fh:
        rc = subprocess.run(cmd, cwd=checkout, stdout=fh, stderr=subprocess.STDOUT).returncode
    wall = time.monotonic() - t0
    load1 = os.getloadavg()[0]
    store = root / _store_name(checkout / spec)
    stages = {}
    for stage in STAGES:
        manifest = store / stage / "manifest.json"
        if manifest.exists():
            stages[stage] = float(json.loads(manifest.read_text())["seconds"])
    tail = log.read_text().splitlines()[-14:]
    return {
        "checkout": str(checkout),
        "rev": _rev(checkout),
        "rc": rc,
        "wall_s": round(wall, 1),
        "stages_s": stages,
        "stages_total_s": round(sum(stages.values()), 1),
        "load_before": round(load0, 2),
        "load_after": round(load1, 2),
        "log": str(log),
        "tail": tail,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="checkout to compare against")
    parser.add_argument("--candidate", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--spec", default="configs/quickstart.yaml")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="write every run as JSON here")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-quickstart-"))
    sides = {"baseline": args.baseline.resolve(), "candidate": args.candidate.resolve()}
    runs: list[dict] = []
    for r in range(args.rounds):
        order = list(sides) if r % 2 == 0 else list(sides)[::-1]
        for side in order:
            root = work / f"{side}-{r}"
            result = run_one(sides[side], args.spec, root, work / f"{side}-{r}.log")
            result.update(side=side, round=r)
            runs.append(result)
            print(
                f"round {r} {side:9s} {result['rev']}: rc={result['rc']} wall {result['wall_s']} s, "
                f"stages {result['stages_total_s']} s (load {result['load_before']} -> {result['load_after']})",
                flush=True,
            )
    print()
    header = f"{'stage':14s}" + "".join(f"{s + ' r' + str(x['round']):>16s}" for x in runs for s in [x["side"]])
    print(header)
    for stage in STAGES:
        print(f"{stage:14s}" + "".join(f"{x['stages_s'].get(stage, float('nan')):16.1f}" for x in runs))
    print(f"{'stages total':14s}" + "".join(f"{x['stages_total_s']:16.1f}" for x in runs))
    print(f"{'wall':14s}" + "".join(f"{x['wall_s']:16.1f}" for x in runs))
    for r in range(args.rounds):
        base = next(x for x in runs if x["round"] == r and x["side"] == "baseline")
        cand = next(x for x in runs if x["round"] == r and x["side"] == "candidate")
        print(
            f"round {r}: candidate / baseline stages {cand['stages_total_s'] / base['stages_total_s']:.3f}, "
            f"wall {cand['wall_s'] / base['wall_s']:.3f}"
        )
    for x in runs:
        print(f"\n--- round {x['round']} {x['side']} ({x['rev']}): the end of its output ---")
        print("\n".join(x["tail"]))
    if args.out:
        args.out.write_text(json.dumps(runs, indent=1))
    return 0 if all(x["rc"] == 0 for x in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
