"""Where the third-party weights, fixtures and data live (never inside the repository).

One helper for the whole project: ``JAXFACE_SHARED`` if set, else ``../shared`` next to the repository.
"""

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_dir() -> Path | None:
    """The shared folder, or None when it does not exist here."""
    env = os.environ.get("JAXFACE_SHARED")
    path = Path(env) if env else _REPO_ROOT.parent / "shared"
    return path if path.is_dir() else None


def shared_path(*parts: str) -> Path | None:
    """A path inside the shared folder, or None when the folder or the path is absent."""
    root = shared_dir()
    if root is None:
        return None
    path = root.joinpath(*parts)
    return path if path.exists() else None
