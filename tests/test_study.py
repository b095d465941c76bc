"""The study runner (benchmarks/study.py) and the training-data fraction it varies."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks import study
from mambaplace_jax.data import store
from mambaplace_jax.data.split_view import SplitData

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- train_fraction

def test_train_fraction_keeps_whole_cells_deterministically_and_nested(tiny_city):
    ds = store.load_dataset(tiny_city)
    train = SplitData(ds, "train")
    again = SplitData(store.load_dataset(tiny_city), "train")
    kept = {}
    for f in (0.125, 0.25, 0.5):
        sub = train.fraction(f)
        assert sub.num_cells == round(f * train.num_cells)
        np.testing.assert_array_equal(sub.cell_id, again.fraction(f).cell_id)  # deterministic
        ids = set(zip(sub.cell_scene.tolist(), sub.cell_id.tolist()))
        kept[f] = ids
        whole = set(zip(train.cell_scene.tolist(), train.cell_id.tolist()))
        assert ids <= whole  # training cells only: no val / test cell can appear
        # whole cells: every pose of a kept cell and all its objects, renumbered consistently
        full_cells = np.flatnonzero(np.isin(train.cell_id, sub.cell_id))
        assert sub.num_poses == np.isin(train.pose_cell, full_cells).sum()
        assert sub.num_objects == train.cell_num_objects[full_cells].sum()
        assert sub.cell_obj_start[-1] == sub.num_objects
        for c in range(sub.num_cells):
            lo, hi = sub.cell_obj_start[c], sub.cell_obj_start[c + 1]
            assert (sub.obj_cell[lo:hi] == c).all()
        hit = sub.hint_object >= 0
        cells_of_hints = np.broadcast_to(sub.pose_cell[:, None], hit.shape)
        assert (sub.obj_cell[sub.hint_object[hit]] == cells_of_hints[hit]).all()
        nb = sub.cell_neighbors[sub.cell_neighbors >= 0]
        assert nb.max(initial=0) < sub.num_cells
        assert sub.split == f"train (fraction {f:g})"
    assert kept[0.125] <= kept[0.25] <= kept[0.5]  # the same subset grows with F
    assert train.fraction(1.0) is train
    with pytest.raises(ValueError, match="fraction"):
        train.fraction(0.0)


def test_train_fraction_flag_is_validated_and_recorded(tiny_city, tmp_path):
    from mambaplace_jax import config as cfg
    from mambaplace_jax.errors import ConfigError
    from mambaplace_jax.train import loop

    config = cfg.load_config_file(str(REPO / "configs/tiny.py"))
    for bad in ("0", "1.5", "-0.1"):
        with pytest.raises(ConfigError, match="data.train_fraction"):
            cfg.validate(cfg.apply_overrides(config.copy_and_resolve_references(),
                                             [f"data.train_fraction={bad}"]))
    config = cfg.apply_overrides(config, ["data.train_fraction=0.25", "train.max_steps=1",
                                          "data.prefetch=0", f"data.dir={tiny_city}"])
    cfg.validate(config)
    lines = []
    loop.train_and_evaluate(config, str(tmp_path / "w"), "coarse", log=lines.append)
    train = SplitData(store.load_dataset(tiny_city), "train")
    sub = train.fraction(0.25)
    assert (f"data.train_fraction=0.25: {sub.num_poses} of {train.num_poses} poses, "
            f"{sub.num_cells} of {train.num_cells} cells") in lines
    assert json.loads((tmp_path / "w" / "config.json").read_text())["data"]["train_fraction"] == 0.25


# ----------------------------------------------------------------------------- the runner

def test_a_step_cut_short_resumes_and_counts_its_time(tmp_path):
    """A killed attempt (a log and a start, no /usr/bin/time report) is continued with
    --resume; a finished step is never run again."""
    script = tmp_path / "step.py"
    script.write_text("import sys, pathlib\n"
                      "pathlib.Path(sys.argv[1]).write_text(' '.join(sys.argv[2:]))\n")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "coarse.attempt0.start").write_text(f"{time.time() - 30:.1f}\n")
    (run_dir / "coarse.attempt0.log").write_text("killed\n")
    cmd = [sys.executable, str(script), str(tmp_path / "argv")]
    rec = study.run_step(run_dir, "coarse", cmd, resumable=True)
    assert (tmp_path / "argv").read_text() == "--resume"
    assert rec["attempts"] == 2 and rec["wall_s"] >= 29 and rec["peak_rss_bytes"] > 0
    assert rec["command"] == f"python {script} {tmp_path / 'argv'}"  # as typed, without --resume
    (tmp_path / "argv").unlink()
    assert study.run_step(run_dir, "coarse", cmd, resumable=True) == rec
    assert not (tmp_path / "argv").exists()
    # A pause of the study from 5 s to 15 s into the killed attempt is not its time; one that
    # began before the attempt started did not stop it.
    start = float((run_dir / "coarse.attempt0.start").read_text())
    pauses = tmp_path / "pauses.log"
    pauses.write_text(f"{start - 100} stop 1\n{start - 50} cont 2\n{start + 5} stop 3\n"
                      f"{start + 15} cont 4\n{start + 1e6} stop 5\n")
    assert study.read_pauses(pauses) == [(start - 100, start - 50), (start + 5, start + 15)]
    again = study.step_record(run_dir, "coarse", rec["command"], study.read_pauses(pauses))
    assert again["paused_s"] == 10 and again["wall_s"] == pytest.approx(rec["wall_s"] - 10, abs=0.2)


def test_a_failed_step_is_an_error_and_not_marked_done(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with pytest.raises(RuntimeError, match="exit 3"):
        study.run_step(run_dir, "fine", [sys.executable, "-c", "raise SystemExit(3)"],
                       resumable=True)
    assert not (run_dir / "fine.done.json").exists()


def test_grid_has_each_run_once_and_names_its_phases():
    runs = study.grid()
    assert len({r.name for r in runs}) == len(runs)
    phases = {p for r in runs for p in r.phases}
    assert phases == {"curves", "main", "scaling"}
    main = [r for r in runs if "main" in r.phases]
    assert {(r.family, r.seed) for r in main} == {(f, s) for f in study.FAMILIES
                                                  for s in study.SEEDS}
    assert runs[0].phases[0] == "curves"
    scaling = {(r.seed, r.train_fraction) for r in runs if "scaling" in r.phases}
    assert scaling == {(s, f) for s in study.SEEDS for f in study.FRACTIONS}
    names = [r.name for r in runs]  # seed 0's scaling and the release seeds before seeds 1-2's
    assert names.index("mambaplace_release-s0-c12-f8") < names.index("mambaplace-s1-c12-f8-tf0.125")
    assert max(names.index(f"text2loc-s0-c12-f8-tf{f:g}") for f in study.FRACTIONS[:-1]) < \
        names.index("mambaplace-s1-c12-f8-tf0.125")


def test_bits_round_trip():
    bits = np.random.default_rng(0).random(1001) < 0.3
    np.testing.assert_array_equal(study.unpack(study.pack(bits), len(bits)), bits)


# ----------------------------------------------------------------------------- the tables

def _fake_run(family, seed, r5, loc, n=4000, fraction=1.0, poses=1000):
    """A run JSON of the runner's schema whose per-query hits give recalls r5 / loc."""
    rng = np.random.default_rng([seed, len(family)])
    hits5 = rng.random(n) < r5
    loc1 = hits5 & (rng.random(n) < loc / r5)
    ev = {"retrieval_recall": {"1": hits5.mean() / 2, "3": hits5.mean() * 0.8,
                               "5": float(hits5.mean())},
          "localization_recall": {k: {e: float(loc1.mean()) for e in ("5", "10", "15")}
                                  for k in ("1", "5", "10")},
          "fine_mean_error_m": 4.0, "num_queries": n}
    queries = {"n": n, "r5": study.pack(hits5), "loc1_5m": study.pack(loc1)}
    step = {"command": "x", "attempts": 1, "wall_s": 600.0, "peak_rss_bytes": 2e9}
    return {"run": f"{family}-s{seed}-tf{fraction}", "family": family, "seed": seed,
            "train_fraction": fraction, "coarse_epochs": study.COARSE_EPOCHS,
            "fine_epochs": study.FINE_EPOCHS, "overrides": [], "phases": ["main"],
            "params": {"coarse": 10, "fine": 5}, "coarse_samples_per_s": 100.0,
            "fine_samples_per_s": 200.0, "train_poses": poses,
            "coarse_val": [{"epoch": e, "val_r5": 0.5 + e / 100, "val_pos_cos": 0.6,
                            "train_scene_r5": 0.7} for e in range(3)],
            "fine_val": [{"epoch": 0, "val_mean_error": 0.1}],
            "steps": {"coarse": step, "fine": step, "evaluate_val": step, "evaluate_test": step},
            "evaluate_val": ev, "evaluate_test": ev, "queries_test": queries,
            "evaluate_test_queries_per_s": 50.0}


def test_tables_and_bootstrap_from_run_files_alone(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    for seed in (0, 1, 2):
        for fam, r5, loc in (("mambaplace", 0.60, 0.30), ("text2loc", 0.50, 0.25)):
            run = _fake_run(fam, seed, r5, loc)
            run["phases"] = ["curves", "main"] if seed == 0 else ["main"]
            (runs / f"{fam}-{seed}.json").write_text(json.dumps(run))
    (runs / "release-1.json").write_text(json.dumps(_fake_run("mambaplace_release", 1, 0.5, 0.25)))
    for frac, poses in ((0.25, 250), (0.5, 500)):
        run = _fake_run("text2loc", 0, 0.3 + frac / 4, 0.2, fraction=frac, poses=poses)
        (runs / f"t2l-{frac}.json").write_text(json.dumps(run))
    for seed in (0, 1):  # a second seed at one fraction, for mambaplace only
        run = _fake_run("mambaplace", seed, 0.5, 0.2, fraction=0.25, poses=250)
        (runs / f"mp-0.25-{seed}.json").write_text(json.dumps(run))
    md = tmp_path / "RESULTS.md"
    md.write_text(f"intro\n{study.TABLE_BEGIN}\nthe stale table\n{study.TABLE_END}\nafter\n")
    text = study.write_tables(tmp_path, md)
    doc = md.read_text()
    assert doc.startswith("intro\n") and doc.endswith("after\n") and "the stale table" not in doc
    assert text in doc
    assert "| `mambaplace` coarse R@5 | 0.500 | 0.510 | 0.520 |" in text  # the curves table
    s = json.loads((tmp_path / "summary.json").read_text())
    r5 = [study._metrics(json.loads((runs / f"mambaplace-{i}.json").read_text()), "test")["R@5"]
          for i in (0, 1, 2)]
    assert s["main"]["mambaplace"]["test"]["R@5"]["mean"] == pytest.approx(np.mean(r5))
    assert f"{np.mean(r5):.3f} ± {np.std(r5, ddof=1):.3f}" in text
    boot = {(b["a"], b["metric"]): b for b in s["bootstrap"]}
    assert set(boot) == {(a, m) for a in ("mambaplace", "mambaplace_release")
                         for m in ("r5", "loc1_5m")}
    assert boot["mambaplace_release", "r5"]["seed_pairs"] == [1]  # only the seeds both have
    assert abs(boot["mambaplace_release", "r5"]["difference"]) < 0.05  # 0.50 vs 0.50
    boot = {m: b for (a, m), b in boot.items() if a == "mambaplace"}
    lo, hi = boot["r5"]["ci95"]
    assert boot["r5"]["seed_pairs"] == [0, 1, 2] and lo < boot["r5"]["difference"] < hi
    assert 0.05 < lo < 0.10 < hi < 0.15  # the fake runs differ by 0.10 in R@5
    assert [p["train_poses"] for p in s["scaling"]["text2loc"]] == [250, 500, 1000]
    assert [p["seeds"] for p in s["scaling"]["text2loc"]] == [[0], [0], [0, 1, 2]]
    mp = {p["train_fraction"]: p for p in s["scaling"]["mambaplace"]}
    assert mp[0.25]["seeds"] == [0, 1] and mp[0.25]["R@5"] == pytest.approx(
        np.mean(mp[0.25]["R@5 per seed"])) and mp[0.25]["R@5 std"] is not None
    diff = {d["train_fraction"]: d for d in s["scaling_difference"]}
    assert set(diff) == {0.25, 1.0} and diff[0.25]["seeds"] == [0] and diff[1.0]["seeds"] == [0, 1, 2]
    t2l_025 = s["scaling"]["text2loc"][0]["R@5"]
    assert diff[0.25]["R@5"] == [pytest.approx(mp[0.25]["R@5 per seed"][0] - t2l_025)]
    assert all(0.05 < d < 0.15 for d in diff[1.0]["R@5"])  # 0.60 vs 0.50 per seed
    row = next(l for l in text.split("minus `text2loc`** (test")[1].splitlines()
               if l.startswith("| 1 | 0, 1, 2 |"))
    assert row.count("+0.") == 6  # three seed pairs, two metrics, one signed difference each
    costs = "| 10 / 5 | 100 | 200 | 0.8 min | 2.00 GB | 50 |"  # every scaling row has them
    row = next(l for l in text.splitlines() if l.startswith("| `text2loc` | 0.25 | 250 | 0 |"))
    assert row.endswith(costs)
    assert s["scaling"]["mambaplace"][0]["costs"]["peak RSS GB"] == pytest.approx(2.0)
    paths = study.plot(tmp_path)
    assert all(p.stat().st_size > 10_000 for p in paths)


# ----------------------------------------------------------------------------- end to end

@pytest.mark.slow
def test_runner_killed_mid_training_finishes_the_run_when_started_again(tiny_city, tmp_path):
    out, results = tmp_path / "out", tmp_path / "results"
    cmd = [sys.executable, str(REPO / "benchmarks" / "study.py"), "run", "--data", str(tiny_city),
           "--out", str(out), "--results", str(results), "--size", "tiny", "--epochs", "2", "1",
           "--phase", "main", "--only", "text2loc-s0-*"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckdir = out / "text2loc-s0-c2-f1" / "work" / "checkpoints" / "coarse"
    deadline = time.time() + 600
    while not (ckdir.is_dir() and any(p.name.isdigit() for p in ckdir.iterdir())):
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = json.loads((results / "runs" / "text2loc-s0-c2-f1.json").read_text())
    assert rec["steps"]["coarse"]["attempts"] == 2
    assert "--resume" not in rec["steps"]["coarse"]["command"]
    assert (out / "text2loc-s0-c2-f1" / "coarse.attempt1.log").read_text().count("resumed")
    assert rec["queries_test"]["n"] == rec["evaluate_test"]["num_queries"]
    assert len(rec["coarse_val"]) == 2 and rec["train_poses"] > 0


def test_the_ablation_runs_through_the_study_runner_and_reads_both_schemas():
    from benchmarks import ablation

    budget = ablation._BUDGET
    for v in ablation.VARIANTS:
        run = ablation.study_run(v, 1, budget)
        assert (run.fine_epochs > 0) == v.fine and run.train_fraction == 1
        record = {"seed": 1, "family": run.family, "overrides": list(run.overrides),
                  "coarse_epochs": run.coarse_epochs, "fine_epochs": run.fine_epochs}
        assert ablation.variant_of(record) == v.name
        assert "fine" in study.stage_commands(run, Path("w"), "d") or not v.fine
    table = ablation.table(REPO / "benchmarks" / "results" / "ablation")  # the older files
    assert "| `mambaplace` | the paper variant" in table and "| 3 | 864,640 |" in table
