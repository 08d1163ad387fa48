"""The run folder's contract with the files around it: what a job may never write over or delete.

A job's inputs can sit inside its output folder (``jaxface track d/cam.mp4 --out d``). Whatever the options
(``--force``, ``--resume``, ``--video``), nothing the job writes or deletes may be one of its inputs: a video file,
a folder of frames or anything inside one. :class:`InputGuard` knows the inputs of one job and answers, for a path
the job is about to write or delete, whether it is one of them (the same file by device and inode, so hard links and
symbolic links to an input count too, or a path inside an input folder).
"""

import os
from pathlib import Path


def _identity(path: str | Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def _real(path: str | Path) -> str:
    return os.path.normcase(os.path.realpath(str(path)))


class InputGuard:
    """The inputs of one job (paths; arrays and other in-memory cameras are nobody's file), for ``protects``."""

    def __init__(self, inputs=()):
        self._files: set[tuple[int, int]] = set()
        self._folders: list[str] = []
        for item in inputs:
            if not isinstance(item, (str, Path)):
                continue
            if os.path.isdir(item):
                self._folders.append(_real(item).rstrip(os.sep) + os.sep)
            ident = _identity(item)
            if ident is not None:
                self._files.add(ident)

    def protects(self, path: str | Path) -> bool:
        """Whether ``path`` is an input, a link to one, or inside an input folder (it need not exist)."""
        ident = _identity(path)
        if ident is not None and ident in self._files:
            return True
        real = _real(path)
        return any((real + os.sep).startswith(folder) for folder in self._folders)

    def problem(self, paths) -> str | None:
        """A message naming the first of ``paths`` (outputs this job is about to write) that is an input, or None."""
        for path in paths:
            if self.protects(path):
                return (
                    f"the output {path} would overwrite an input of this job (a camera's video or frame folder): "
                    "nothing was changed; choose another output folder (--out) or move the input out of it"
                )
        return None

    def holds_input(self, folder: str | Path) -> bool:
        """Whether deleting the tree ``folder`` would delete an input (the folder is, or holds, one)."""
        if self.protects(folder):
            return True
        if not self._files or not os.path.isdir(folder) or os.path.islink(folder):
            return False
        for root, dirs, files in os.walk(folder):
            if any(self.protects(os.path.join(root, n)) for n in (*dirs, *files)):
                return True
        return False
