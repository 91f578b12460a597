"""``ravla schema`` is built from what is installed: a third-party kind appears with its options, a
plugin that fails to load is left out and named on stderr.

The package is installed the way pip leaves one, a module beside a ``.dist-info`` directory with its
``entry_points.txt``, in a directory put first on the path of a ``ravla schema`` subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jsonschema

MODULE = '''
from typing import Literal

from pydantic import Field

from ravla.grounding.base import Grounding
from ravla.registry import Options


class Dropout(Grounding):
    """Drops retrieved segments at random."""

    class Options(Options):
        rate: float = Field(0.1, ge=0, le=1)
        mode: Literal["segment", "step"] = "segment"

    def __init__(self, options, **context):
        self.options = options

    def layer_memories(self, obs, ctx, n_cross):
        return [obs] * n_cross


class Kinded:
    class Options(Options):
        kind: str = "mine"  # names the kind in a spec: cannot be an option too

    def __init__(self, options, **context):
        self.options = options

    def episodes(self, tasks, *, split, per_task=None, seed_base=0):
        return iter(())

    def stats(self):
        return {}
'''


def install(site: Path) -> None:
    (site / "schema_demo.py").write_text(MODULE)
    (site / "schema_demo_broken.py").write_text("import not_a_real_module_xyz\n")
    info = site / "ravla_schema_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ravla-schema-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[ravla.grounding]\ndropout = schema_demo:Dropout\n\n"
        "[ravla.indexes]\nbroken = schema_demo_broken:Broken\n\n"
        "[ravla.sources]\nkinded = schema_demo:Kinded\n"
    )


def test_an_installed_kind_is_in_the_schema_and_a_broken_one_is_named(tmp_path):
    install(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "schema"], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr
    schema = json.loads(r.stdout)
    grounding = schema["$defs"]["MethodSpec"]["properties"]["grounding"]
    assert grounding["discriminator"]["mapping"]["dropout"] == "#/$defs/GroundingDropout"
    dropout = schema["$defs"]["GroundingDropout"]
    assert dropout["description"] == "grounding 'dropout' (ravla-schema-demo): Drops retrieved segments at random."
    assert dropout["properties"]["rate"] == {
        "default": 0.1,
        "maximum": 1,
        "minimum": 0,
        "title": "Rate",
        "type": "number",
    }
    assert "broken" not in schema["properties"]["index"]["discriminator"]["mapping"]
    assert "indexes/broken (ravla-schema-demo) failed to load" in r.stderr and "not_a_real_module_xyz" in r.stderr
    assert "kinded" not in schema["properties"]["source"]["discriminator"]["mapping"]
    assert "sources kind 'kinded' (ravla-schema-demo): its Options define 'kind'" in r.stderr
    validator = jsonschema.Draft202012Validator(schema)
    spec = {"name": "x", "methods": [{"name": "d", "grounding": {"kind": "dropout", "rate": 0.5}}]}
    assert list(validator.iter_errors(spec)) == []
    spec["methods"][0]["grounding"]["mode"] = "frame"
    assert [list(e.absolute_path) for e in validator.iter_errors(spec)] == [["methods", 0, "grounding"]]
    # and the spec itself: the new kind validates with its own options, the broken one is refused by name
    p = tmp_path / "spec.yaml"
    p.write_text(
        "name: x\nembodiment: {kind: ur5e}\nindex: {kind: broken}\n"
        "methods: [{name: d, grounding: {kind: dropout, rate: 0.5}}]\n"
    )
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "validate", str(p)], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 2 and "index.kind: indexes kind 'broken' from ravla-schema-demo failed to load" in r.stderr
    p.write_text(p.read_text().replace("index: {kind: broken}", "source: {kind: kinded}"))
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "validate", str(p)], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 2 and "source.kind: sources kind 'kinded' defines an option 'kind'" in r.stderr
    p.write_text(p.read_text().replace("source: {kind: kinded}\n", ""))
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "validate", str(p)], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr
    assert "grounding: {kind: dropout, rate: 0.5, mode: segment}" in r.stdout
