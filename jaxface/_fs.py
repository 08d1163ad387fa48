"""Small file-system helpers shared by the writers that must survive a kill (weights folders, job checkpoints)."""

import errno
import hashlib
import os
import tempfile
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


def current_umask() -> int:
    """The process's umask, read without changing it where /proc allows (os.umask can only be read by setting it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_all(f, data: bytes, path) -> None:
    """Write all of ``data`` to ``f`` (a raw, unbuffered file's writes may be partial); an OSError names ``path``."""
    view = memoryview(data)
    try:
        while view:
            n = f.write(view)
            if not n:
                raise OSError(errno.EIO, "write returned no progress")
            view = view[n:]
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc


def write_bytes_atomically(
    path: Path, data: bytes, *, durable: bool = True, temp: Path | None = None, open_file=None
) -> None:
    """Replace ``path`` by ``data`` through a temporary file beside it, renamed once: readers see the old file or
    the new one, and a failed write leaves no half-written file (it raises OSError). The one atomic writer of
    jaxface.

    ``durable``: the data and the rename are synced before returning (a crash then keeps the new file).
    ``temp``: a fixed temporary name (a run folder's manifest lists it), written through ``open_file(temp)``
    (default: ``open(temp, "wb")``) with the mode that gives; without it, a uniquely named temporary file with the
    usual mode (0666 less the umask)."""
    path = Path(path)
    if temp is None:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
        f = os.fdopen(fd, "wb")
    else:
        tmp = temp
        f = open_file(tmp) if open_file is not None else open(tmp, "wb")
    try:
        with f:
            write_all(f, data, tmp)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        if temp is None:
            os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    if durable and temp is not None:
        fsync_dir(path.parent)


def write_text_atomically(path: Path, text: str, *, durable: bool = True) -> None:
    """:func:`write_bytes_atomically` of ``text`` as UTF-8."""
    write_bytes_atomically(path, text.encode("utf-8"), durable=durable)


def file_sha256(path, follow_links: bool = True) -> str:
    """The sha256 (hex) of a file, read in 1 MiB chunks; ``follow_links=False`` refuses a symbolic link at the last
    component (OSError ELOOP), as for the files of a run folder. The one file digest of the package."""
    flags = os.O_RDONLY | (0 if follow_links else getattr(os, "O_NOFOLLOW", 0))
    h = hashlib.sha256()
    with open(os.open(path, flags), "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
