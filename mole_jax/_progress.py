"""Progress meters: one abstraction for every long-running command (simulate, sweep,
calibrate, figures), host-side, on stderr.

A meter is driven as ``init(label, total)``, then ``step(done, info)`` any number of
times, then ``close(info)``; `AbstractProgressMeter.phase` wraps the three around a block
of work whose length is unknown (compiling, writing). Two variants:

- `QuietProgressMeter`: prints nothing (``--quiet``, library use).
- `TextProgressMeter`: on a terminal, one line updated in place (a bar when the total is
  known, a spinner with the elapsed time when it is not); elsewhere (CI logs, pipes) one
  plain line per event, so logs stay readable.

The shape follows diffrax's progress meters (``init``/``step``/``close``), but these run on
the host between compiled calls, not inside them.
"""

import abc
import contextlib
import sys
import threading
import time
from collections.abc import Iterator
from typing import TextIO


class AbstractProgressMeter(abc.ABC):
    """Reports the progress of one task at a time: ``init``, ``step``..., ``close``."""

    @abc.abstractmethod
    def init(self, label: str, total: int | None = None, unit: str = "") -> None:
        """Start a task: ``label`` says what runs, ``total`` how many ``unit`` it has
        (None: unknown; shown as a spinner with elapsed time)."""

    @abc.abstractmethod
    def step(self, done: int, info: str = "") -> None:
        """``done`` of ``total`` finished; ``info`` is a short status (a loss, a rate)."""

    @abc.abstractmethod
    def close(self, info: str = "") -> None:
        """End the task; ``info`` is appended to its last line."""

    @abc.abstractmethod
    def message(self, text: str) -> None:
        """A one-off line (a warning, what is about to happen)."""

    @contextlib.contextmanager
    def phase(self, label: str) -> Iterator[None]:
        """``init(label)`` before the block, ``close()`` after it, even on error."""
        self.init(label)
        try:
            yield
        finally:
            self.close()


class QuietProgressMeter(AbstractProgressMeter):
    """Prints nothing."""

    def init(self, label, total=None, unit=""):
        pass

    def step(self, done, info=""):
        pass

    def close(self, info=""):
        pass

    def message(self, text):
        pass


class TextProgressMeter(AbstractProgressMeter):
    """Progress as text on ``stream`` (default stderr).

    **Arguments:**

    - `stream`: where to write (default ``sys.stderr``).
    - `width`: characters of the bar.
    - `tty`: update lines in place (default: whether ``stream`` is a terminal).
    """

    #: Off a terminal, at most one step line per this many seconds (and always the last).
    plain_interval_s: float = 1.0

    def __init__(self, stream: TextIO | None = None, width: int = 30, tty: bool | None = None):
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = (hasattr(self.stream, "isatty") and self.stream.isatty()) if tty is None else tty
        self._label = ""
        self._total: int | None = None
        self._unit = ""
        self._start = 0.0
        self._stop: threading.Event | None = None
        self._thread: threading.Thread | None = None
        self._last_line = -float("inf")
        self._lock = threading.Lock()

    def _write(self, text: str) -> None:
        with self._lock:
            self.stream.write(text)
            self.stream.flush()

    def _elapsed(self) -> float:
        return time.perf_counter() - self._start

    def init(self, label, total=None, unit=""):
        self._label, self._total, self._unit = label, total, unit
        self._start = time.perf_counter()
        self._last_line = -float("inf")
        if total is None and self.tty:
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._spin, daemon=True)
            self._thread.start()
        elif total is None or not self.tty:
            self._write(f"... {label}\n")

    def _spin(self) -> None:
        frames, i = "|/-\\", 0
        while not self._stop.wait(0.2):
            self._write(f"\r{frames[i % 4]} {self._label} ({self._elapsed():.1f} s)")
            i += 1

    def _bar(self, done: int) -> str:
        frac = done / self._total if self._total else 1.0
        full = round(frac * self.width)
        return "[" + "#" * full + "." * (self.width - full) + "]"

    def step(self, done, info=""):
        if self._total is None:
            return
        unit = f" {self._unit}" if self._unit else ""
        line = f"{self._bar(done)} {done}/{self._total}{unit}, {self._elapsed():.1f} s"
        if info:
            line += f", {info}"
        if self.tty:
            self._write(f"\r{self._label}: {line}")
        elif done >= self._total or self._elapsed() - self._last_line >= self.plain_interval_s:
            self._last_line = self._elapsed()
            self._write(f"    {line}\n")

    def close(self, info=""):
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = self._stop = None
        tail = f"{self._elapsed():.1f} s" + (f", {info}" if info else "")
        if self.tty:
            self._write(f"\r  {self._label}: {tail}\033[K\n")
        else:
            self._write(f"    done in {tail}\n")

    def message(self, text):
        # On a terminal a task's line may be in place (a message from another thread):
        # the message replaces it, and the task's next step draws it again below.
        self._write(f"\r\033[K... {text}\n" if self.tty else f"... {text}\n")


def progress_meter(quiet: bool = False) -> AbstractProgressMeter:
    """The meter a command uses: `QuietProgressMeter` if ``quiet``, else text on stderr."""
    return QuietProgressMeter() if quiet else TextProgressMeter()


@contextlib.contextmanager
def phase(message: str, *, stream: TextIO | None = None, quiet: bool = False):
    """TRANSITIONAL: ``progress_meter(quiet).phase(message)``; callers are being moved."""
    meter = QuietProgressMeter() if quiet else TextProgressMeter(stream)
    with meter.phase(message):
        yield
