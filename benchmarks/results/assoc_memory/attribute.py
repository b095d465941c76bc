"""Where the associative scan's extra fwd+bwd memory goes: XLA's buffer assignment, both modes.

    python benchmarks/results/assoc_memory/attribute.py [L] > benchmarks/results/assoc_memory/L2048.txt

Compiles ``mem.py``'s fwd+bwd, each mode in a fresh subprocess with ``--xla_dump_to``, and
lists every value of at least 1 MiB in XLA's preallocated temporary buffer by offset: values at
the same offset were live at different times, so the highest offset + size is the buffer's size
(``memory_analysis().temp_size_in_bytes``).
"""

import glob
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.abspath(os.path.join(HERE, "..", "..", ".."))


def main(length: int) -> None:
    for mode in ("sequential", "associative"):
        with tempfile.TemporaryDirectory() as dump:
            env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"--xla_dump_to={dump}"}
            r = subprocess.run([sys.executable, os.path.join(HERE, "mem.py"), str(length), mode],
                               env=env, cwd=REPO, capture_output=True, text=True, check=True)
            print(f"== {mode}, L={length}: {r.stdout.strip()}")
            (path,) = glob.glob(f"{dump}/*jit__lambda*after_optimizations-buffer-assignment.txt")
            hlo = open(path.replace("-buffer-assignment", "")).read()
            text = open(path).read()
            temp = re.search(r"^allocation \d+: size \d+, preallocated-temp:\n(.*?)(?=^allocation|\Z)",
                             text, re.S | re.M).group(1)
            rows = set()
            for name, size, offset in re.findall(
                    r"value: <\d+ (\S+?)(?:\{[\d,]*\})? [^>]*> \(size=(\d+),offset=(\d+)\)", temp):
                if int(size) >= 1 << 20:
                    op = re.search(rf"%{re.escape(name)} = (\S+).*?op_name=\"([^\"]*)\"", hlo)
                    what = f"{op.group(1)} {op.group(2)}" if op else "(loop value)"
                    rows.add((int(offset), int(size), name, what[:110]))
            for offset, size, name, what in sorted(rows):
                print(f"  offset {offset / 2**20:6.1f} MiB  size {size / 2**20:5.1f}  {name}: {what}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2048)
