"""Small file-system helpers shared by the writers that must survive a kill (weights folders, job checkpoints)."""

import os
from pathlib import Path


def fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable. Not possible on every platform (the rename itself is atomic anyway),
    so failures are ignored."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
