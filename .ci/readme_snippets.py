"""Run every ```python block of README.md, in order, in one namespace, from the repository
root: the documentation cannot drift from the code. Exits non-zero naming the block.
Blocks fenced ```py are examples that need what CI lacks (a cluster) and are not run."""

import pathlib
import re
import sys
import time
import traceback

root = pathlib.Path(__file__).resolve().parents[1]
text = (root / "README.md").read_text()
blocks = re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)
if not blocks:
    sys.exit("README.md has no ```python blocks")
namespace: dict = {"__name__": "__readme__"}
for i, code in enumerate(blocks, start=1):
    line = text[: text.index(code)].count("\n") + 1
    start = time.perf_counter()
    try:
        exec(compile(code, f"README.md:{line}", "exec"), namespace)
    except Exception:
        traceback.print_exc()
        sys.exit(f"README.md python block {i} (line {line}) failed")
    print(f"README.md python block {i} (line {line}): ok, {time.perf_counter() - start:.1f} s")
print(f"README.md: all {len(blocks)} python blocks ran")
