"""Drive ravla from Python: load a spec with overrides, run stages, read the store.

python docs/api_example.py configs/quickstart.yaml
"""

from __future__ import annotations

import sys

import ravla


def main(spec_path: str) -> None:
    spec = ravla.load_spec(spec_path, ["context.demos_per_task=2"])
    print("spec", spec.name, "methods:", [m.name for m in spec.methods])
    for result in ravla.compose(spec, until="collect"):
        print(f"{result.name:<14} {result.status:<8} {result.seconds:6.1f}s")
    store = ravla.open_store(spec)
    episodes = store.episodes
    print(len(episodes), "episodes,", int(episodes.episode_ends[-1]), "frames")
    for split in ("train", "context"):
        tasks = sorted({episodes.meta(i).task for i in episodes.select(split=split)})
        print(f"  {split}: {', '.join(tasks)}")
    first = episodes.get(0)
    print("  first episode:", first.meta.instruction, {k: v.shape for k, v in first.data.items()})
    print(
        "normalisation of the actions (mean):",
        [round(x, 3) for x in store.manifest()["normalization"]["action"]["mean"]],
    )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "configs/quickstart.yaml")
