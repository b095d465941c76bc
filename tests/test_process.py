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


def run(cmd, **env):
    """stdout of ``cmd`` (exit 0) in an environment without the tunable or the opt-out, plus ``env``."""
    base = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "MAMBAPLACE_HUGE_PAGES")}
    p = subprocess.run(cmd, cwd=ROOT, env={**base, **env}, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, (cmd, p.stderr)
    return p.stdout


def show(*args, **env):
    return json.loads(run([sys.executable, *args], **env))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc tunable: Linux only")
def test_reexec_sets_the_tunable_and_keeps_flags_and_arguments():
    tunables, argv, no_bytecode = show("-B", "-c", SHOW, "a", "--b=c")
    assert tunables == "glibc.malloc.hugetlb=1" and argv == ["a", "--b=c"] and no_bytecode
    # other tunables are kept; one already set, or the opt-out, means no re-run
    assert show("-c", SHOW, GLIBC_TUNABLES="glibc.malloc.arena_max=2")[0] == \
        "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert show("-c", SHOW, GLIBC_TUNABLES="glibc.malloc.hugetlb=0")[0] == "glibc.malloc.hugetlb=0"
    assert show("-c", SHOW, MAMBAPLACE_HUGE_PAGES="0")[0] is None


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
        assert "usage:" in run(cmd, PYTHONPATH=str(tmp_path))
        assert log.read_text().split() == ["None", "glibc.malloc.hugetlb=1"], cmd
