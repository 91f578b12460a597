# ravla from Python: the quickstart's stages, its store, and one action chunk from a trained policy.
# The same spec as `ravla compose configs/quickstart.yaml`, so after that command every stage is skipped.
import tqdm

import ravla

spec = ravla.load_spec("configs/quickstart.yaml")  # overrides as -o takes them: load_spec(path, ["seed=1"])
for stage in ravla.compose(spec, progress=tqdm.tqdm):  # bars with the running loss
    print(f"{stage.name:<14} {stage.status:<8} {stage.seconds:6.1f} s")

store = ravla.open_store(spec)
policy = ravla.load_policy(store, "ra-vla")
demo = store.episodes.get(store.episodes.select(split="context")[0])  # a held-out task's demonstration
obs = {
    "images": {key.removeprefix("image."): a[0] for key, a in demo.data.items() if key.startswith("image.")},
    "state": demo.data["state"][0],
    "instruction": demo.meta.instruction,
}
out = policy.infer(obs)
print("chunk", out["actions"].shape, "from segments of", sorted(set(out["segment_tasks"])))
