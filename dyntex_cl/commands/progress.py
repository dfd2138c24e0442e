"""Progress of a long job: a tqdm bar on a terminal; elsewhere ``Saved: PATH`` and ``openjd_progress: NN``.

Farm schedulers read the plain lines: OpenJD's ``openjd_progress`` (0-100), and the ``Saved:`` line
(Deadline, OpenCue and Flamenco log parsers pick the written file from it). A terminal gets a tqdm bar
with the frame rate; ``CI`` or a pipe gets the plain lines.
"""

from __future__ import annotations

import os
import sys
import threading


class Progress:
    """Counts saved frames (``saved``) and prints messages (``message``), thread-safe.

    Parameters
    ----------
    total : int
        Frames the job will save.
    quiet : bool
        Print nothing.
    stream : file, optional
        Where to print; standard output by default.
    """

    def __init__(self, total: int, *, quiet: bool = False, stream=None):
        self.total = max(int(total), 1)
        self.done = 0
        self.quiet = quiet
        self.stream = stream or sys.stdout
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty() and not os.environ.get("CI")
        self._last_pct = -1
        self._lock = threading.Lock()
        self._bar = None
        if self.tty and not quiet:
            from tqdm import tqdm

            self._bar = tqdm(total=int(total), file=self.stream, unit="frame", leave=True)

    def saved(self, path) -> None:
        """One more frame written, at ``path``."""
        with self._lock:
            self.done += 1
            if self.quiet:
                return
            if self._bar is not None:
                self._bar.update(1)
                if self.done >= self._bar.total:
                    self._bar.close()
                return
            self.stream.write(f"Saved: {path}\n")
            pct = int(100 * self.done / self.total)
            if pct != self._last_pct:
                self.stream.write(f"openjd_progress: {pct}\n")
                self._last_pct = pct
            self.stream.flush()

    def message(self, text: str) -> None:
        """A line of text that does not break the bar."""
        if self.quiet:
            return
        with self._lock:
            if self._bar is not None and not self._bar.disable:
                self._bar.write(text, file=self.stream)
            else:
                self.stream.write(text + "\n")
                self.stream.flush()
