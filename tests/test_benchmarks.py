"""The train-step benchmark's row schema and the device check's --dry-run (CPU, minimal sizes)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import train_step

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "train_step.json"


def check_rows(rows, *, need_timed=()):
    assert isinstance(rows, list) and rows
    for r in rows:
        assert set(train_step.ROW_KEYS) <= set(r), r
        assert r["family"] in train_step.FAMILIES
        assert r["stage"] in train_step.STAGES
        assert r["size"] in train_step.SIZES + ("tiny",)
        assert r["impl"] in train_step.IMPLS
        if r["step_ms"] is None:
            assert r.get("note"), r  # a row that did not run says why
            continue
        assert r["step_ms"] > 0 and r["samples_per_s"] > 0 and r["compile_s"] >= 0
        if r["gflops_per_step"] is not None:
            assert r["gflops_per_step"] > 0 and r["gflop_per_s"] > 0 and r["pct_of_matmul_peak"] > 0
    timed = {r["impl"] for r in rows if r["step_ms"] is not None}
    assert set(need_timed) <= timed


def test_finish_fills_every_column():
    rec = {"family": "text2loc", "stage": "coarse", "size": "small", "impl": "torch_eager",
           "batch": 4, "compile_s": 1.0, "times": [0.2, 0.1, 0.3]}
    out = train_step.finish(rec, peak=100.0, flops_by_key={("text2loc", "coarse", "small"): 2.0})
    assert out["step_ms"] == pytest.approx(200.0) and out["samples_per_s"] == pytest.approx(20.0)
    assert out["gflop_per_s"] == pytest.approx(10.0) and out["pct_of_matmul_peak"] == pytest.approx(10.0)
    check_rows([out])
    skipped = train_step.finish({"family": "mambaplace", "stage": "fine", "size": "paper",
                                 "impl": "torch_compile", "note": "timed out"}, 100.0, {})
    check_rows([skipped])


@pytest.mark.skipif(not RESULTS.exists(), reason="no recorded benchmark results")
def test_recorded_results_follow_the_schema():
    check_rows(json.loads(RESULTS.read_text()), need_timed=("jax", "torch_eager"))


@pytest.mark.slow
@pytest.mark.torch
def test_device_check_dry_run(tmp_path):
    pytest.importorskip("torch")
    env = {**os.environ, "PYTHON": sys.executable}
    p = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--dry-run", str(tmp_path)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["parts"]) == {"scan_vs_attention", "train_step", "train_run"}
    assert all(part["rc"] == 0 for part in summary["parts"].values())
    assert summary["parts"]["train_run"]["steps"] == 2
    rows = json.loads((tmp_path / "train_step.json").read_text())
    check_rows(rows, need_timed=("jax", "torch_eager"))
    assert {r["impl"] for r in rows} == {"jax", "torch_eager"}
    scan = json.loads((tmp_path / "scan_vs_attention.json").read_text())
    assert isinstance(scan, list) and scan
    assert json.loads((tmp_path / "env.json").read_text())["backend"] == "cpu"


def test_profile_scan_names_the_scan_loops(tmp_path):
    from benchmarks import profile_scan

    out = tmp_path / "ops.json"
    assert profile_scan.main(["--length", "8", "--batch", "2", "--d-inner", "8", "--d-state", "4",
                              "--json", str(out)]) == 0
    ops = json.loads(out.read_text())["ops"]
    assert any(name.startswith("while") for name, _, _ in ops)  # the recompute / reverse scans
    assert all(ms >= 0 and launches > 0 for _, ms, launches in ops)


def test_exp_step_times_every_exp_and_their_errors(tmp_path):
    from benchmarks import exp_step

    out = tmp_path / "exp.json"
    assert exp_step.main(["--length", "4", "--batch", "2", "--d-inner", "8", "--d-state", "4",
                          "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["exp"] for r in rows] == list(exp_step.EXPS)
    assert all(r["step_loop_ms"] > 0 for r in rows)
    assert all(0 < r["max_rel_error"] < 2 * 2.0**-24 for r in rows if "max_rel_error" in r)


def test_pointnet_block_sizes_are_compiled_as_their_own_programs():
    """Each ``--block-values`` variant is traced afresh (jit would otherwise reuse the first
    variant's trace, and every row would time the same program): one object per block needs
    fewer XLA temporaries than all of them in one block."""
    from benchmarks import pointnet as bench
    from mambaplace_jax.nn import pointnet

    default = pointnet.BLOCK_VALUES
    rows = bench.measure(2, 1, ["eval_fwd"], ["compact"], block_values=(1, 2**30))
    assert pointnet.BLOCK_VALUES == default  # restored
    assert [r["block_values"] for r in rows] == [1, 2**30]
    assert all(len(r["times"]) == 1 and r["seconds"] > 0 for r in rows)
    assert rows[0]["xla_temp_mib"] < rows[1]["xla_temp_mib"]
