"""Run every Python block of README.md and of docs/ (fenced ```python or ```py), file by
file: each file's blocks in order, in one namespace, from the repository root, so that the
documentation cannot drift from the code. Exits non-zero naming the block that failed.

A block that cannot run here (it needs a cluster, or stands for the user's own files) is
preceded by a marker that says why, which the site does not show:

    <!-- no-run: it needs a SLURM cluster -->

Such blocks are listed, not run; a marker without a reason, or one that no block follows,
is an error.

    python .ci/readme_snippets.py               # README.md, then docs/**/*.md
    python .ci/readme_snippets.py docs/sweeps.md  # the blocks of some files only
"""

import os
import pathlib
import re
import sys
import time
import traceback

root = pathlib.Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"^```(?:python|py)[ \t]*\n(.*?)^```[ \t]*$", flags=re.S | re.M)
MARKER = re.compile(r"^<!--\s*no-run:(.*?)-->", flags=re.S | re.M)  # at a line's start


def blocks(text: str, name: str):
    """(line of the fence, code, reason not to run or None) for each Python block."""
    found, previous_end, markers = [], 0, 0
    for match in BLOCK.finditer(text):
        line = text.count("\n", 0, match.start()) + 1
        before = text[previous_end : match.start()].rstrip()
        marker = MARKER.search(before)
        reason = None
        if marker is not None and marker.end() == len(before):
            reason = " ".join(marker.group(1).split())
            if not reason:
                sys.exit(f"{name}:{line}: a no-run marker must say why")
            markers += 1
        found.append((line, match.group(1), reason))
        previous_end = match.end()
    if markers != len(MARKER.findall(text)):
        sys.exit(f"{name}: a no-run marker that no Python block follows")
    return found


def main(argv: list[str]) -> None:
    os.chdir(root)
    if argv:
        files = [pathlib.Path(a).resolve() for a in argv]
    else:
        files = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    ran = skipped = 0
    start_all, cpu_all = time.perf_counter(), time.process_time()
    for path in files:
        name = path.relative_to(root).as_posix()
        text = path.read_text()
        found = blocks(text, name)
        if path.name == "README.md" and not any(r is None for _, _, r in found):
            sys.exit(f"{name} has no Python block to run")
        namespace: dict = {"__name__": "__snippet__"}
        for i, (line, code, reason) in enumerate(found, start=1):
            where = f"{name} python block {i} (line {line})"
            if reason is not None:
                print(f"{where}: not run: {reason}")
                skipped += 1
                continue
            start, cpu = time.perf_counter(), time.process_time()
            try:
                # Padded so that a traceback names the line of the markdown file.
                exec(compile("\n" * line + code, name, "exec"), namespace)
            except Exception:
                traceback.print_exc()
                sys.exit(f"{where} failed")
            wall, cpu = time.perf_counter() - start, time.process_time() - cpu
            print(f"{where}: ok, {wall:.1f} s ({cpu:.1f} s of CPU)", flush=True)
            ran += 1
    wall, cpu = time.perf_counter() - start_all, time.process_time() - cpu_all
    print(f"{ran} python blocks ran, {skipped} not run, in {wall:.1f} s ({cpu:.1f} s of CPU)")


if __name__ == "__main__":
    main(sys.argv[1:])
