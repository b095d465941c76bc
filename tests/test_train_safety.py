"""Nothing lost, nothing silently wrong in training: verified checkpoints with a fallback to the
newest good step, no non-finite state on disk, one writer per work dir."""

import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from mambaplace_jax import config as cfg
from mambaplace_jax.errors import UserError
from mambaplace_jax.eval.workdir import load_workdir
from mambaplace_jax.train import loop
from mambaplace_jax.checkpointing import (CheckpointError, Checkpointer,
                                                NonFiniteStateError)
from mambaplace_jax.train.workdir_lock import WorkdirLock

REPO = Path(__file__).resolve().parents[1]


def _config(city, steps):
    c = cfg.base_config("mambaplace", "tiny")
    c.data.dir, c.data.prefetch = str(city), 0
    c.train.coarse.checkpoint_every, c.train.max_steps = 5, steps
    return c


@pytest.fixture(scope="module")
def trained(tiny_city, tmp_path_factory):
    """A tiny coarse run of 12 steps: steps 10 and 12 kept, 12 the best (it has metrics)."""
    w = tmp_path_factory.mktemp("safety") / "w"
    loop.train_and_evaluate(_config(tiny_city, 12), str(w), "coarse", log=lambda *_: None)
    assert Checkpointer(str(w / "checkpoints" / "coarse")).steps() == [10, 12]
    return w


def _copy(trained, tmp_path):
    w = tmp_path / "w"
    shutil.copytree(trained, w)
    return w


def _biggest_state_file(w, step):
    files = [p for p in (w / "checkpoints" / "coarse" / str(step) / "model").rglob("*")
             if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def test_truncated_newest_step_resumes_from_the_newest_good_one(trained, tmp_path, tiny_city):
    w = _copy(trained, tmp_path)
    f = _biggest_state_file(w, 12)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    lines = []
    loop.train_and_evaluate(_config(tiny_city, 14), str(w), "coarse", resume=True,
                            log=lines.append)
    warning = [m for m in lines if m.startswith("warning: checkpoint step 12 is unusable")]
    assert len(warning) == 1 and "\n" not in warning[0] and str(f) in warning[0]
    assert any("resumed coarse from" in m and m.endswith("step 10") for m in lines)
    assert (w / "checkpoints" / "coarse.corrupt" / "12").is_dir()  # kept aside, not deleted
    assert 14 in Checkpointer(str(w / "checkpoints" / "coarse")).steps()


def test_flipped_bytes_are_never_restored_silently(trained, tmp_path, capsys):
    w = _copy(trained, tmp_path)
    f = _biggest_state_file(w, 12)
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    f.write_bytes(bytes(data))
    ck = Checkpointer(str(w / "checkpoints" / "coarse"))
    with pytest.raises(CheckpointError, match="has changed since it was saved"):
        ck.verify(12)
    ck.verify(10)
    ck.close()
    wd = load_workdir(w)  # evaluate / localize: the best step is damaged -> the newest good one
    assert wd.coarse.step == 10
    err = capsys.readouterr().err
    assert "warning: checkpoint step 12 is unusable" in err and len(err.strip().splitlines()) == 1
    f10 = _biggest_state_file(w, 10)
    f10.write_bytes(b"")
    with pytest.raises(CheckpointError, match="no usable checkpoint"):
        load_workdir(w)


def test_non_finite_states_are_never_written_nor_restored(tmp_path, monkeypatch):
    ck = Checkpointer(str(tmp_path / "ck"))
    good = {"w": jnp.ones((3,)), "step": jnp.zeros((), jnp.int32)}
    ck.save(1, good, {"x": 1})
    with pytest.raises(NonFiniteStateError):
        ck.save(2, {"w": jnp.array([1.0, jnp.nan, 2.0]), "step": jnp.zeros((), jnp.int32)}, {})
    assert ck.steps() == [1]
    # a NaN that reached the disk anyway (bypassing save's check) is refused on restore
    from mambaplace_jax import checkpointing

    monkeypatch.setattr(checkpointing, "_all_finite", lambda tree: True)
    ck.save(3, {"w": jnp.array([jnp.inf, 0.0, 0.0]), "step": jnp.zeros((), jnp.int32)}, {})
    monkeypatch.undo()
    with pytest.raises(CheckpointError, match="non-finite"):
        ck.restore(3, good)
    state, train, meta = ck.restore(1, good)
    np.testing.assert_array_equal(state["w"], 1.0)
    assert train is None
    assert meta == {"x": 1}
    ck.close()


def test_one_writer_per_work_dir_and_no_stale_locks(tmp_path, tiny_city):
    w = tmp_path / "w"
    w.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mambaplace_jax.train.workdir_lock import "
         "WorkdirLock\nwith WorkdirLock(sys.argv[1]):\n print('locked', flush=True)\n "
         "time.sleep(600)", str(w)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(UserError, match=f"in use by another writer .*pid {holder.pid}") as e:
            loop.train_and_evaluate(_config(tiny_city, 2), str(w), "coarse")
        assert "\n" not in str(e.value)
        assert not (w / "checkpoints").exists() and not (w / "config.json").exists()
    finally:
        holder.send_signal(signal.SIGKILL)  # dies holding the lock: the kernel releases it
        holder.wait()
    with WorkdirLock(w):
        with pytest.raises(UserError, match=f"pid {os.getpid()}"):
            WorkdirLock(w).__enter__()
    with WorkdirLock(w):  # released on exit
        pass


def test_resume_with_another_size_is_one_line_and_keeps_config_json(trained, tmp_path, tiny_city):
    w = _copy(trained, tmp_path)
    before = (w / "config.json").read_text()
    c = _config(tiny_city, 14)
    c.model.coarse_embed_dim = 48
    with pytest.raises(UserError, match="does not fit the coarse model of this config") as e:
        loop.train_and_evaluate(c, str(w), "coarse", resume=True, log=lambda *_: None)
    assert "\n" not in str(e.value)
    assert re.search(r"model: params\.\S+ is \(\d+(, \d+)*\) in the checkpoint, \(\d+(, \d+)*\) in the model",
                     str(e.value)), str(e.value)
    assert (w / "config.json").read_text() == before
