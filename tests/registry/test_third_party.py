"""A plugin package outside the repo adds a kind by declaring an entry point; no file of ravla changes.

The test writes a small distribution, installs it with pip into a directory of its own, and runs
ravla in a subprocess with that directory on its path: exactly how a user's package is found.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PYPROJECT = """
[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "ravla-contrib-demo"
version = "0.3.1"

[project.entry-points."ravla.retrievers"]
random-proj = "ravla_contrib_demo.retriever:RandomProjection"
stray = "ravla_contrib_demo.retriever:Stray"

[project.entry-points."ravla.indexes"]
broken = "ravla_contrib_demo.broken:BrokenIndex"
"""

RETRIEVER = '''
"""A retriever that embeds tokens with a fixed random projection."""
import torch
from pydantic import Field
from ravla.registry import Options
from ravla.retrievers.base import Retriever, masked_mean


class RandomProjection(Retriever):
    class Options(Options):
        dim: int = Field(64, ge=1)
        seed: int = 0

    def __init__(self, options, *, token_dim, **context):
        super().__init__()
        self.options, self.dim = options, options.dim
        g = torch.Generator().manual_seed(options.seed)
        self.register_buffer("weight", torch.randn(token_dim, options.dim, generator=g))

    def embed(self, tokens, images=None):  # TokenBatch (B, N, E) -> (B, dim)
        z = masked_mean(tokens.tokens, tokens.mask) @ self.weight
        return torch.nn.functional.normalize(z, dim=-1)


class Stray:  # embeds, but is no Retriever: the registry refuses it by name
    class Options(Options):
        pass

    def embed(self, tokens, images=None):
        return tokens
'''


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("contrib")
    pkg = root / "src" / "ravla_contrib_demo"
    pkg.mkdir(parents=True)
    (root / "src" / "pyproject.toml").write_text(PYPROJECT)
    (pkg / "__init__.py").write_text("")
    (pkg / "retriever.py").write_text(RETRIEVER)
    (pkg / "broken.py").write_text("import not_a_real_module_xyz\n")
    site = root / "site"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(site),
            str(root / "src"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return site


def run(site: Path, *args: str, code: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)}
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "ravla.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


@pytest.mark.slow
def test_listed_with_its_distribution_and_options(site):
    r = run(site, "plugins")
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if "random-proj" in line)
    assert "ravla-contrib-demo" in row and "dim=64" in row
    # the broken plugin is reported by name with its error, and the rest still load
    assert "indexes/broken (ravla-contrib-demo" in r.stderr and "not_a_real_module_xyz" in r.stderr
    # a kind that does not fit its group's interface is reported the same way, with what is wrong
    assert (
        "retrievers/stray (ravla-contrib-demo, ravla_contrib_demo.retriever:Stray) failed to load: does not "
        "subclass ravla.retrievers.base.Retriever"
    ) in " ".join(r.stderr.split())  # rich wraps long lines
    assert any("action-aware" in line and "failed" not in line for line in r.stdout.splitlines())


@pytest.mark.slow
def test_usable_from_a_spec(site, tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text("name: contrib\nembodiment: {kind: ur5e}\nretriever: {kind: random-proj, dim: 32}\n")
    code = textwrap.dedent(f"""
        import torch, ravla
        from ravla.registry import registry
        spec = ravla.load_spec({str(spec)!r})
        from ravla.backbones.base import TokenBatch
        r = registry().build("retrievers", spec.retriever, token_dim=16)
        mask, is_text = torch.ones(3, 5, dtype=torch.bool), torch.zeros(5, dtype=torch.bool)
        z = r.embed(TokenBatch(torch.randn(3, 5, 16), mask, is_text))
        print(spec.retriever.kind, spec.retriever.options.dim, tuple(z.shape))
    """)
    r = run(site, code=code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["random-proj", "32", "(3,", "32)"]
    spec.write_text("name: contrib\nembodiment: {kind: ur5e}\nretriever: {kind: random-proj, dims: 32}\n")
    r = run(site, "validate", str(spec))
    assert r.returncode == 2 and "retriever.dims: extra field not permitted" in r.stderr
    spec.write_text("name: contrib\nembodiment: {kind: ur5e}\nindex: {kind: broken}\n")
    r = run(site, "validate", str(spec))
    assert r.returncode == 2 and "index.kind: indexes kind 'broken' from ravla-contrib-demo failed to load" in r.stderr
    spec.write_text("name: contrib\nembodiment: {kind: ur5e}\nretriever: {kind: stray}\n")
    r = run(site, "validate", str(spec))
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(
        "retriever.kind: retriever 'stray' (ravla-contrib-demo) does not subclass ravla.retrievers.base.Retriever"
    )
