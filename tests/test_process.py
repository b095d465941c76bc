"""The entry points re-run themselves with glibc's huge-page tunable (``mambaplace_jax.process``)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHOW = ("import json, os, sys; from mambaplace_jax.process import exec_with_huge_pages; "
        "exec_with_huge_pages(); print(json.dumps([os.environ.get('GLIBC_TUNABLES'), sys.argv[1:], "
        "sys.flags.dont_write_bytecode]))")


def run(*args, **env):
    base = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "MAMBAPLACE_HUGE_PAGES")}
    p = subprocess.run([sys.executable, *args], cwd=ROOT, env={**base, **env}, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc tunable: Linux only")
def test_reexec_sets_the_tunable_and_keeps_flags_and_arguments():
    tunables, argv, no_bytecode = json.loads(run("-B", "-c", SHOW, "a", "--b=c"))
    assert tunables == "glibc.malloc.hugetlb=1" and argv == ["a", "--b=c"] and no_bytecode
    # other tunables are kept; one already set, or the opt-out, means no re-run
    assert json.loads(run("-c", SHOW, GLIBC_TUNABLES="glibc.malloc.arena_max=2"))[0] == \
        "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert json.loads(run("-c", SHOW, GLIBC_TUNABLES="glibc.malloc.hugetlb=0"))[0] == "glibc.malloc.hugetlb=0"
    assert json.loads(run("-c", SHOW, MAMBAPLACE_HUGE_PAGES="0"))[0] is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc tunable: Linux only")
def test_entry_points_rerun_under_the_tunable(tmp_path):
    """``train.py``, ``python -m mambaplace_jax.cli`` and the ``mambaplace`` script start twice:
    as invoked, then re-run with the tunable (a ``sitecustomize`` logs every interpreter start)."""
    log = tmp_path / "starts.log"
    (tmp_path / "sitecustomize.py").write_text(
        f"import os\nwith open({str(log)!r}, 'a') as f: f.write(str(os.environ.get('GLIBC_TUNABLES')) + '\\n')\n")
    script = Path(sys.executable).with_name("mambaplace")
    cmds = [[sys.executable, "train.py", "--help"], [sys.executable, "-m", "mambaplace_jax.cli", "--help"]]
    cmds += [[str(script), "--help"]] if script.exists() else []
    for cmd in cmds:
        log.write_text("")
        env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
        p = subprocess.run(cmd, cwd=ROOT, env={**env, "PYTHONPATH": str(tmp_path)}, capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 0 and "usage:" in p.stdout, (cmd, p.stderr)
        assert log.read_text().split() == ["None", "glibc.malloc.hugetlb=1"], cmd
