"""ravla: retrieval-augmented VLA policies.

The Python API the CLI is a thin layer over. Imports are lazy so that light users (the policy
client on a robot computer) do not pay for torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ravla.errors import RavlaError
from ravla.version import __version__

if TYPE_CHECKING:
    from ravla.spec import Spec
    from ravla.store.base import Store

__all__ = ["RavlaError", "__version__", "load_spec", "compose", "open_store", "load_policy"]


def load_spec(path: Any, overrides: list[str] | tuple[str, ...] = ()) -> Spec:
    """Read, override and validate a YAML spec."""
    from ravla.spec import load_spec as _load

    return _load(path, overrides)


def compose(spec: Spec, *, until: str | None = None, force: Any = (), **kw: Any) -> list[Any]:
    """Run the stages of a spec; returns one StageResult per stage reached."""
    from ravla.runner import compose as _compose

    return _compose(spec, until=until, force=force, **kw)


def open_store(target: Any, **kw: Any) -> Store:
    """Open the store of a Spec, or of a store directory (``stores/<name>``)."""
    from ravla.store import open_store as _open

    return _open(target, **kw)


def load_policy(store: Any, method: str | None = None, **kw: Any) -> Any:
    """The composed policy of one method of a store, or of a bundle (``ravla export``; ``method``
    optional there), with ``infer(obs)`` and ``reset()``."""
    from ravla.policy.load import load_policy as _load

    return _load(store, method, **kw)
