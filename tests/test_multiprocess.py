"""Multi-process training on ``jax.distributed``: two processes on localhost, one CPU device each.

The long tests (several runs of two processes) are marked slow; the short ones check the pieces
a multi-process run is built from: batch rows, flag checks.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import XLA_TEST_FLAGS, XLA_TWO_DEVICE_FLAGS

from mambaplace_jax import parallel
from mambaplace_jax.data import store, text
from mambaplace_jax.data.batching import BatchIterator
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.errors import UserError

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": XLA_TEST_FLAGS}


def test_the_rows_of_each_process_make_up_the_global_batch(tiny_city):
    train = SplitData(store.load_dataset(tiny_city), "train")
    tok = text.WordTokenizer.build(train.sentences())
    kw = dict(seed=3, shuffle=True, augment=True, tokenizer=tok, num_points=16)
    whole = BatchIterator(train, "coarse", 8, **kw)
    parts = [BatchIterator(train, "coarse", 8, rows=r, **kw) for r in [(0, 4), (4, 8)]]
    for _ in range(3):
        want = next(whole)
        got = [next(p) for p in parts]
        for k, v in want.items():
            np.testing.assert_array_equal(np.concatenate([g[k] for g in got]), v, err_msg=k)
    with pytest.raises(ValueError, match="rows"):
        BatchIterator(train, "coarse", 8, rows=(4, 9), **kw)


def test_partial_distributed_flags_are_refused():
    with pytest.raises(UserError, match="--coordinator"):
        parallel.initialize("localhost:1", None, 0)
    with pytest.raises(UserError, match="--process-id 2"):
        parallel.initialize("localhost:1", 2, 2)
    assert parallel.initialize() is False  # no flags, no cluster: one process


def _port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _cmd(workdir, data, *extra):
    return [sys.executable, str(REPO / "train.py"), "--stage", "coarse", "--config",
            str(REPO / "configs/tiny.py"), "--workdir", str(workdir), "--data", str(data),
            "--config.train.coarse.checkpoint_every=2", "--config.train.max_steps=8",
            "--config.data.prefetch=0", *extra]


def _start_two(workdir, data, *extra, timeout_s=120):
    port = _port()
    return [subprocess.Popen(
        _cmd(workdir, data, "--coordinator", f"localhost:{port}", "--num-processes", "2",
             "--process-id", str(i), "--distributed-timeout", str(timeout_s), *extra),
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in (0, 1)]


def _wait(procs, timeout=600):
    errs = [p.communicate(timeout=timeout)[1] for p in procs]
    return [p.returncode for p in procs], errs


def _losses(workdir):
    rows = [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in rows if "loss" in r and r.get("split") != "val"]


def _final_params(workdir):
    import jax
    import orbax.checkpoint as ocp

    from mambaplace_jax.checkpointing import Checkpointer

    step = Checkpointer(str(Path(workdir) / "checkpoints" / "coarse")).latest_step()
    path = Path(workdir) / "checkpoints" / "coarse" / str(step) / "model"
    # Saved over the devices of two processes: read onto this process's first device.
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device),
                          ocp.StandardCheckpointer().metadata(path).item_metadata)
    return step, jax.tree.leaves(ocp.StandardCheckpointer().restore(path, target)["params"])


def _val_rows(workdir):
    rows = [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r.get("split") == "val"]


def _wait_for_step(ckdir, step, procs, timeout=600):
    deadline = time.time() + timeout
    while time.time() < deadline and all(p.poll() is None for p in procs):
        if (ckdir / str(step) / "checksums.json").exists():
            return
        time.sleep(0.1)
    raise AssertionError(f"no checkpoint {step} in {ckdir}")


@pytest.mark.slow
def test_two_processes_train_as_one_with_two_devices_and_resume_exactly(tiny_city, tmp_path):
    one = tmp_path / "one"
    subprocess.run(_cmd(one, tiny_city), check=True, capture_output=True,
                   env={**ENV, "XLA_FLAGS": XLA_TWO_DEVICE_FLAGS})
    two = tmp_path / "two"
    codes, errs = _wait(_start_two(two, tiny_city))
    assert codes == [0, 0], errs[0][-2000:] + errs[1][-2000:]
    a, b = _losses(one), _losses(two)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, 9))
    np.testing.assert_allclose([x for _, x in b], [x for _, x in a], rtol=0, atol=1e-5)
    va, vb = _val_rows(one), _val_rows(two)
    assert len(va) == len(vb) == 1 and va[0].keys() == vb[0].keys()
    for k in va[0]:
        assert vb[0][k] == pytest.approx(va[0][k], abs=1e-5), k
    # evaluate reads the two-process checkpoint in one process
    from mambaplace_jax.eval.workdir import load_workdir

    assert load_workdir(two).coarse.step == 8

    # SIGKILL both after a checkpoint, then --resume both: the parameters of the full run.
    killed = tmp_path / "killed"
    procs = _start_two(killed, tiny_city)
    _wait_for_step(killed / "checkpoints" / "coarse", 4, procs)
    for p in procs:
        p.send_signal(signal.SIGKILL)
    _wait(procs)
    codes, errs = _wait(_start_two(killed, tiny_city, "--resume"))
    assert codes == [0, 0], errs[0][-2000:] + errs[1][-2000:]
    (sa, pa), (sb, pb) = _final_params(two), _final_params(killed)
    assert sa == sb == 8
    for x, y in zip(pa, pb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_a_lost_process_stops_the_other_with_one_line(tiny_city, tmp_path):
    w = tmp_path / "w"
    procs = _start_two(w, tiny_city, "--config.train.max_steps=400", timeout_s=10)
    _wait_for_step(w / "checkpoints" / "coarse", 2, procs)
    t0 = time.time()
    procs[1].send_signal(signal.SIGKILL)
    _, err = procs[0].communicate(timeout=300)
    procs[1].wait()
    assert procs[0].returncode == 5, err[-3000:]
    assert time.time() - t0 < 120
    line = [x for x in err.splitlines() if x.startswith("train.py: error:")]
    assert len(line) == 1 and "another process" in line[0] and "--resume" in line[0], err[-3000:]
