"""Progress indication on stderr for anything that takes more than a moment."""

import contextlib
import sys
import threading
import time


@contextlib.contextmanager
def phase(message: str, *, stream=None, quiet: bool = False):
    """Show ``message`` with a spinner and elapsed time while the block runs.

    On a terminal the line updates in place; elsewhere (CI logs, pipes) one line is
    printed when the phase starts and one when it ends, so logs stay readable.
    """
    stream = stream or sys.stderr
    if quiet:
        yield
        return
    start = time.perf_counter()
    tty = hasattr(stream, "isatty") and stream.isatty()
    stop = threading.Event()
    if tty:

        def spin():
            frames = "|/-\\"
            i = 0
            while not stop.wait(0.2):
                elapsed = time.perf_counter() - start
                stream.write(f"\r{frames[i % 4]} {message} ({elapsed:.1f} s)")
                stream.flush()
                i += 1

        thread = threading.Thread(target=spin, daemon=True)
        thread.start()
    else:
        stream.write(f"... {message}\n")
        stream.flush()
    try:
        yield
    finally:
        stop.set()
        elapsed = time.perf_counter() - start
        if tty:
            thread.join()
            stream.write(f"\r  {message}: {elapsed:.1f} s\n")
        else:
            stream.write(f"    done in {elapsed:.1f} s\n")
        stream.flush()
