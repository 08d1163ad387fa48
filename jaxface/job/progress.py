"""The one progress display of a run: a tqdm bar on stderr, for the loop's steps and for the segmented and Ray
drivers' segments. Off unless stderr is a terminal (or the caller asks); ``jaxface track --quiet`` turns it off."""

import sys

from tqdm import tqdm


class Progress:
    """A bar of ``total`` ``unit`` (None: unknown, a counter), redrawn at most twice a second.

    ``update(done, note)`` moves it to ``done`` (absolute, so a resumed run starts where it was) with ``note`` after
    the bar (e.g. "212.4 camera-frames/s"); ``advance(n, note)`` moves it on by ``n``; ``skip(n)`` takes ``n`` out of the total (work a resumed run already
    has); ``close()`` ends the line."""

    def __init__(self, total: int | None, enabled: bool, unit: str = "frame", start: int = 0):
        self.enabled = bool(enabled)
        self.bar = tqdm(
            total=total or None,
            initial=start,
            unit=unit,
            file=sys.stderr,
            disable=not self.enabled,
            mininterval=0.5,
            dynamic_ncols=True,
            smoothing=0.1,
        )

    def update(self, done: int, note: str | None = None) -> None:
        if not self.enabled:
            return
        if note is not None:
            self.bar.set_postfix_str(note, refresh=False)
        self.bar.update(done - self.bar.n)

    def advance(self, n: int, note: str | None = None) -> None:
        """Move on by ``n`` (relative)."""
        if self.enabled:
            self.update(self.bar.n + n, note)

    def skip(self, n: int) -> None:
        if self.enabled and self.bar.total is not None:
            self.bar.total = max(0, self.bar.total - n)
            self.bar.refresh()

    def close(self) -> None:
        self.bar.close()
