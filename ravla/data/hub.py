"""Hugging Face Hub ids where a local path is expected, as LeRobot users name things.

    ravla.load_policy("user/ra-vla-quickstart")          # a bundle ravla export --push-to-hub uploaded
    ravla buffer import lerobot/pusht --format lerobot --store stores/pusht

A target that is not a local path but reads as ``owner/name`` is fetched with
``huggingface_hub.snapshot_download`` (a model repo for a bundle, a dataset repo for a LeRobot
dataset) into the Hub's own cache (``HF_HUB_CACHE``, else ``HF_HOME/hub``): a snapshot already
there is used without a download, and with ``HF_HUB_OFFLINE=1`` nothing is downloaded at all.
What is returned is the snapshot directory, ``<cache>/<type>s--owner--name/snapshots/<commit>/``,
whose files are symlinks into that repo's ``blobs/`` (the cache's layout). Every way it can fail
is one line saying which: offline and not cached, no such repo (or a private or gated one without
a token), the Hub unreachable, an incomplete snapshot.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from ravla.errors import RavlaError
from ravla.version import __version__

# the Hub's repo id: owner/name, letters, digits and - _ . (no leading punctuation, no "--" or "..")
_HUB_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*")
RepoType = Literal["model", "dataset"]


def is_hub_id(target: object) -> bool:
    """``owner/name`` as the Hub spells a repo id (a path that exists locally is the caller's to prefer)."""
    s = str(target)
    return (
        bool(_HUB_ID.fullmatch(s))
        and "--" not in s
        and ".." not in s
        and not s.endswith((".yaml", ".yml", ".json", ".hdf5"))
    )


def blobs_of(snapshot: Path) -> Path:
    """The ``blobs/`` a cache snapshot's symlinks point into: ``<repo>/snapshots/<rev>`` → ``<repo>/blobs``."""
    return Path(snapshot).parent.parent / "blobs"


def is_cache_snapshot(d: Path) -> bool:
    """``d`` is a snapshot directory of the Hub cache's layout: ``<repo>/snapshots/<rev>`` beside ``<repo>/blobs``
    and ``<repo>/refs``."""
    d = Path(d)
    return d.parent.name == "snapshots" and blobs_of(d).is_dir() and (d.parent.parent / "refs").is_dir()


def snapshot(repo_id: str, repo_type: RepoType, *, what: str) -> Path:
    """The local snapshot directory of Hub repo ``repo_id``, downloaded unless cached (or offline).

    what: the thing expected there, for messages ("a ravla bundle", "a LeRobot dataset")."""
    head = f"neither a local path nor a downloadable Hugging Face Hub {repo_type} id ({what}):"
    try:
        from huggingface_hub import constants, snapshot_download
        from huggingface_hub.errors import (
            GatedRepoError,
            HFValidationError,
            IncompleteSnapshotError,
            LocalEntryNotFoundError,
            RepositoryNotFoundError,
            RevisionNotFoundError,
        )
    except ImportError:
        raise RavlaError(
            f"{head} reading a Hub id needs huggingface_hub (pip install huggingface_hub)", where=repo_id
        ) from None
    kind = "datasets" if repo_type == "dataset" else "models"
    try:
        path = snapshot_download(repo_id, repo_type=repo_type, library_name="ravla", library_version=__version__)
    except IncompleteSnapshotError:
        raise RavlaError(
            f"{head} its cached snapshot is incomplete and the Hub cannot be reached to complete it "
            f"(cache {constants.HF_HUB_CACHE})",
            where=repo_id,
        ) from None
    except LocalEntryNotFoundError as exc:
        if constants.is_offline_mode():
            raise RavlaError(
                f"{head} offline (HF_HUB_OFFLINE is set) and not in the Hugging Face cache "
                f"({constants.HF_HUB_CACHE}), so nothing was downloaded: unset HF_HUB_OFFLINE, or fetch it "
                "where the Hub is reachable "
                f"(hf download {repo_id} --repo-type {repo_type})",
                where=repo_id,
            ) from None
        cause = exc.__cause__
        why = f"{type(cause).__name__}: {str(cause).splitlines()[0]}" if cause and str(cause) else "no connection"
        raise RavlaError(
            f"{head} the Hub could not be reached ({why}) and it is not in the Hugging Face cache "
            f"({constants.HF_HUB_CACHE})",
            where=repo_id,
        ) from None
    except GatedRepoError:
        raise RavlaError(
            f"{head} it is gated: accept its terms on huggingface.co/{kind}/{repo_id} and log in (hf auth login)",
            where=repo_id,
        ) from None
    except RepositoryNotFoundError:
        raise RavlaError(
            f"{head} not found, no such {repo_type} repo on the Hub (or a private one: log in with hf auth login)",
            where=repo_id,
        ) from None
    except RevisionNotFoundError:
        raise RavlaError(f"{head} it has no revision 'main' on the Hub", where=repo_id) from None
    except HFValidationError as exc:
        raise RavlaError(f"{head} it is not a valid repo id ({exc})", where=repo_id) from None
    except OSError as exc:  # the Hub answered with an error (HfHubHTTPError), or the cache is not writable
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise RavlaError(f"{head} its download failed ({type(exc).__name__}: {first})", where=repo_id) from None
    return Path(path)
