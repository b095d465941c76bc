"""Every user-facing failure of ``mambaplace`` and ``train.py`` is one line on stderr, exit code 2,
and no result is lost or invalid (printed before plots, never NaN in JSON).

One tiny coarse work dir is trained once per module (2 steps); the bad inputs are built in each
test. Most runs are in-process (``cli.main`` / ``train.py``'s ``main``); one subprocess per entry
point checks the real exit status.
"""

import errno
import importlib.util
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mambaplace_jax import cli
from mambaplace_jax import config as cfg
from mambaplace_jax import errors
from mambaplace_jax.eval import plots

REPO = Path(__file__).resolve().parents[1]
TINY = str(REPO / "configs" / "tiny.py")
QUERY = "The pose is north of a gray pole. The pose is east of a dark-green vegetation."
ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}


def _load_train_script():
    spec = importlib.util.spec_from_file_location("train_script", REPO / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


train_script = _load_train_script()


def _cli(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _train(capsys, *argv):
    rc = train_script.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line(rc, err, prog):
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    assert "Traceback" not in err and "\x1b" not in err
    return lines[0]


@pytest.fixture(scope="module")
def workdir(tiny_city, tmp_path_factory):
    """A tiny coarse work dir trained by train.py (2 steps)."""
    w = tmp_path_factory.mktemp("trained") / "w"
    rc = train_script.main(["--stage", "coarse", "--config", TINY, "--workdir", str(w),
                            "--data", str(tiny_city), "--config.train.max_steps=2",
                            "--config.data.prefetch=0", "--no-evaluate"])
    assert rc == 0
    return w


@pytest.fixture(scope="module")
def no_val_city(tiny_city, tmp_path_factory):
    """The tiny city without its val scene: the val split has no scenes."""
    root = tmp_path_factory.mktemp("no_val") / "city"
    shutil.copytree(tiny_city, root)
    manifest = json.loads((root / "manifest.json").read_text())
    for name in manifest["splits"]["val"]:
        del manifest["scenes"][name]
        shutil.rmtree(root / "scenes" / name)
    manifest["splits"]["val"] = []
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


# ----------------------------------------------------------------------------- A: config

@pytest.mark.parametrize("args, message", [
    (["--config", TINY + ":bogus"], "unknown model family 'bogus'"),
    (["--config", str(REPO / "configs" / "mambaplace.py") + ":huge"], "unknown size 'huge'"),
    (["--config.model.family=bogus"], "--config.model.family='bogus'"),
    (["--config.train.coarse.batch_size=0"], "--config.train.coarse.batch_size=0: must be"),
    (["--config.model.coarse_embed_dim=-4"], "--config.model.coarse_embed_dim=-4"),
    (["--config.train.coarse.epochs=0"], "--config.train.coarse.epochs=0: must be an integer >= 1"),
    (["--config.train.fine.epochs=0"], "--config.train.fine.epochs=0"),
    (["--config.model.text.intra_heads=3"], "not divisible by --config.model.text.intra_heads=3"),
    (["--config.model.scan_mode=fast"], "--config.model.scan_mode='fast': choose one of"),
    (["--config.model.dropout=1.5"], "--config.model.dropout=1.5"),
    (["--config.eval.retrieval_k=(1, 50)"], "at most max(eval.top_k)"),
    (["--config.model.object_features=('bogus',)"], "model config: object_features"),
    (["--config.model.text.tam_head=bogus"], "--config.model.text.tam_head='bogus'"),
    (["--config.model.pointnet.fps_start=last"], "--config.model.pointnet.fps_start='last'"),
])
def test_bad_config_is_one_line_before_anything_is_written(tiny_city, tmp_path, capsys, args,
                                                           message):
    base = ["--config", TINY] if "--config" not in args else []
    rc, _, err = _train(capsys, "--stage", "coarse", *base, *args, "--workdir", tmp_path / "w",
                        "--data", tiny_city)
    line = _one_line(rc, err, "train.py")
    assert message in line, line
    assert not (tmp_path / "w").exists()


def test_every_shipped_config_validates():
    for family in cfg.FAMILIES:
        for size in cfg.SIZES:
            cfg.validate(cfg.base_config(family, size))
    for path in sorted((REPO / "configs").glob("*.py")):
        cfg.validate(cfg.load_config_file(str(path)))


def test_config_error_is_a_user_error():
    assert issubclass(cfg.ConfigError, errors.UserError)
    with pytest.raises(cfg.ConfigError, match="unknown size"):
        cfg.base_config("mambaplace", "huge")


def test_train_py_process_exits_2_with_one_line(tiny_city, tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--stage", "coarse", "--config",
                        TINY, "--config.train.coarse.epochs=0", "--workdir", str(tmp_path / "w"),
                        "--data", str(tiny_city)], capture_output=True, text=True, env=ENV,
                       cwd=tmp_path)
    _one_line(r.returncode, r.stderr, "train.py")
    assert not (tmp_path / "w").exists()


def test_split_without_scenes(no_val_city, workdir, tmp_path, capsys):
    rc, _, err = _train(capsys, "--stage", "coarse", "--config", TINY, "--workdir",
                        tmp_path / "w", "--data", no_val_city)
    assert "no scenes in its val split" in _one_line(rc, err, "train.py")
    assert not (tmp_path / "w").exists()
    rc, _, err = _cli(capsys, "evaluate", "--workdir", workdir, "--data", no_val_city)
    assert "no scenes" in _one_line(rc, err, "mambaplace evaluate")
    rc, _, err = _cli(capsys, "localize", QUERY, "--workdir", workdir, "--map", no_val_city,
                      "--split", "val")
    assert "no scenes" in _one_line(rc, err, "mambaplace localize")


# ----------------------------------------------------------------------------- A: OS errors

@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC, errno.ELOOP, errno.EIO])
def test_os_errors_are_one_line_in_both_entry_points(workdir, tiny_city, tmp_path, capsys,
                                                     monkeypatch, code):
    from mambaplace_jax.eval import evaluate
    from mambaplace_jax.train import loop

    def fail(*a, **k):
        raise OSError(code, os.strerror(code), str(tmp_path / "x"))

    monkeypatch.setattr(loop, "train_and_evaluate", fail)
    rc, _, err = _train(capsys, "--stage", "coarse", "--config", TINY, "--workdir",
                        tmp_path / "w", "--data", tiny_city)
    assert _one_line(rc, err, "train.py") == \
        f"train.py: error: {tmp_path / 'x'}: {os.strerror(code)}"
    monkeypatch.setattr(evaluate, "load_workdir", fail)
    rc, _, err = _cli(capsys, "evaluate", "--workdir", workdir)
    assert os.strerror(code) in _one_line(rc, err, "mambaplace evaluate")


def test_memory_error_is_one_line(workdir, capsys, monkeypatch):
    from mambaplace_jax.eval import evaluate

    def fail(*a, **k):
        raise MemoryError

    monkeypatch.setattr(evaluate, "load_workdir", fail)
    rc, _, err = _cli(capsys, "evaluate", "--workdir", workdir)
    assert "out of memory" in _one_line(rc, err, "mambaplace evaluate")


def test_real_os_errors(workdir, tiny_city, tmp_path, capsys):
    loop_a, loop_b = tmp_path / "loop_a", tmp_path / "loop_b"
    loop_a.symlink_to(loop_b)
    loop_b.symlink_to(loop_a)
    rc, _, err = _cli(capsys, "localize", "--file", loop_a, "--workdir", workdir, "--map",
                      tiny_city)
    assert "symbolic links" in _one_line(rc, err, "mambaplace localize")
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    rc, _, err = _cli(capsys, "make-synthetic", "--preset", "tiny", "--out", a_file)
    assert "is a file" in _one_line(rc, err, "mambaplace make-synthetic")
    rc, _, err = _cli(capsys, "convert-text2loc", a_file, a_file, "--out", a_file)
    assert "is a file" in _one_line(rc, err, "mambaplace convert-text2loc")


def test_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["evaluate"])
    assert e.value.code == 2
    line = _one_line(2, capsys.readouterr().err, "mambaplace evaluate")
    assert "--workdir" in line
    with pytest.raises(SystemExit) as e:
        train_script.main(["--stage", "coarse", "--bogus"])
    assert e.value.code == 2
    assert "--bogus" in _one_line(2, capsys.readouterr().err, "train.py")


# ----------------------------------------------------------------------------- A/B: work dirs

@pytest.mark.parametrize("name, content, message", [
    ("config.json", "[" * 100_000, "corrupt config.json"),  # deeper than the JSON parser goes
    ("config.json", "[1, 2]", "corrupt config.json"),
    ("config.json", '{"model": {"family": ["x"]}}', "corrupt config.json"),
    ("config.json", "{", "corrupt config.json"),
    ("tokenizer.json", "null", "corrupt tokenizer.json"),
    ("tokenizer.json", '"words"', "corrupt tokenizer.json"),
    ("tokenizer.json", "[1]", "corrupt tokenizer.json"),
])
def test_corrupt_work_dir_files(workdir, tiny_city, tmp_path, capsys, name, content, message):
    bad = tmp_path / "bad"
    shutil.copytree(workdir, bad)
    (bad / name).write_text(content)
    rc, _, err = _cli(capsys, "evaluate", "--workdir", bad)
    assert message in _one_line(rc, err, "mambaplace evaluate")
    rc, _, err = _cli(capsys, "localize", QUERY, "--workdir", bad, "--map", tiny_city)
    assert message in _one_line(rc, err, "mambaplace localize")


def test_work_dir_that_is_a_file(tiny_city, tmp_path, capsys):
    f = tmp_path / "w"
    f.write_text("not a folder")
    rc, _, err = _cli(capsys, "evaluate", "--workdir", f)
    line = _one_line(rc, err, "mambaplace evaluate")
    assert "is a file" in line and "does not exist" not in line
    rc, _, err = _cli(capsys, "localize", QUERY, "--workdir", f, "--map", tiny_city)
    assert "is a file" in _one_line(rc, err, "mambaplace localize")
    rc, _, err = _train(capsys, "--stage", "coarse", "--config", TINY, "--workdir", f,
                        "--data", tiny_city, "--config.train.max_steps=1")
    assert "is a file" in _one_line(rc, err, "train.py")


# ----------------------------------------------------------------------------- A: --plot

@pytest.mark.parametrize("plot, message", [
    ("x.txt", "give a file name ending in .png"),
    ("x", "give a file name ending in .png"),
    ("missing/x.png", "does not exist"),
])
def test_plot_path_is_checked_first(workdir, tiny_city, tmp_path, capsys, plot, message):
    rc, out, err = _cli(capsys, "localize", QUERY, "--workdir", workdir, "--map", tiny_city,
                        "--plot", tmp_path / plot)
    assert message in _one_line(rc, err, "mambaplace localize")
    assert out == "" and list(tmp_path.iterdir()) == []  # nothing written, nothing claimed


# ----------------------------------------------------------------------------- B/A: convert

@pytest.fixture(scope="module")
def t2l_files(tmp_path_factory):
    """Tiny random Text2Loc coarse / fine state dicts (see test_convert_text2loc)."""
    torch = pytest.importorskip("torch")
    import test_models_parity as t2l

    root = tmp_path_factory.mktemp("t2l")
    torch.manual_seed(0)
    modules = {"coarse": t2l.randomize(t2l.Coarse(24), 1), "fine": t2l.randomize(t2l.Fine(16), 2)}
    sds = {}
    for name, module in modules.items():
        sds[name] = {k: v for k, v in module.state_dict().items() if "llm_model" not in k}
        torch.save(sds[name], root / f"{name}.pth")
    return root, sds, modules


KEY = "object_encoder.pos_encoder.0.0.weight"  # a Linear weight (64, 3): torch (out, in)


def _convert_variant(t2l_files, tmp_path, capsys, change):
    import torch

    root, sds, _ = t2l_files
    sd = {k: v.clone() for k, v in sds["coarse"].items()}
    change(sd)
    torch.save(sd, tmp_path / "coarse.pth")
    rc, _, err = _cli(capsys, "convert-text2loc", tmp_path / "coarse.pth", root / "fine.pth",
                      "--out", tmp_path / "out")
    line = _one_line(rc, err, "mambaplace convert-text2loc")
    assert not (tmp_path / "out").exists()
    return line


def test_convert_transposed_weight_shows_both_orientations(t2l_files, tmp_path, capsys):
    def transpose(sd):
        sd[KEY] = sd[KEY].T.contiguous()

    line = _convert_variant(t2l_files, tmp_path, capsys, transpose)
    assert f"{KEY} is transposed: (3, 64) where the model needs (64, 3)" in line
    assert "(3, 64) vs (3, 64)" not in line


def test_convert_rank_3_tensor(t2l_files, tmp_path, capsys):
    def add_axis(sd):
        sd[KEY] = sd[KEY][None]

    line = _convert_variant(t2l_files, tmp_path, capsys, add_axis)
    assert f"{KEY} is 3-D (1, 64, 3)" in line and "(64, 3)" in line


def test_convert_refuses_non_finite_weights(t2l_files, tmp_path, capsys):
    def nan(sd):
        sd[KEY].fill_(float("nan"))

    line = _convert_variant(t2l_files, tmp_path, capsys, nan)
    assert f"tensor {KEY} holds 192 non-finite values" in line


def test_convert_refuses_pickled_objects_without_torch_advice(t2l_files, tmp_path, capsys):
    import torch

    root, _, modules = t2l_files
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pth")  # a whole module, not weights
    rc, _, err = _cli(capsys, "convert-text2loc", tmp_path / "module.pth", root / "fine.pth",
                      "--out", tmp_path / "out")
    line = _one_line(rc, err, "mambaplace convert-text2loc")
    assert "not a plain state dict" in line and "refused for safety" in line
    assert "weights_only=False" not in line and "weights_only` set to `False" not in line
    assert "trust" not in line


def test_relayed_messages_lose_ansi_codes(t2l_files, tmp_path, capsys, monkeypatch):
    import torch

    root, _, _ = t2l_files
    (tmp_path / "c.pth").write_bytes(b"x")

    def load(*a, **k):
        raise RuntimeError("\x1b[1mPytorchStreamReader failed\x1b[0m\n reading zip archive")

    monkeypatch.setattr(torch, "load", load)
    rc, _, err = _cli(capsys, "convert-text2loc", tmp_path / "c.pth", root / "fine.pth",
                      "--out", tmp_path / "out")
    assert "PytorchStreamReader failed reading zip archive" in \
        _one_line(rc, err, "mambaplace convert-text2loc")
    assert errors.one_line("\x1b[31mred\x1b[0m\n\tline\x1b]0;title\x07") == "red line"


# ----------------------------------------------------------------------------- C: one handler

def test_one_handler_for_both_entry_points(capsys):
    def raising(e):
        def f():
            raise e
        return f

    assert errors.run_main("p", raising(errors.UserError("bad\n  thing"))) == 2
    assert capsys.readouterr().err == "p: error: bad thing\n"
    assert errors.run_main("p", raising(OSError(errno.ENOSPC, "No space left on device",
                                                "/d/f"))) == 2
    assert capsys.readouterr().err == "p: error: /d/f: No space left on device\n"
    assert errors.run_main("p", raising(MemoryError())) == 2
    assert capsys.readouterr().err.startswith("p: error: out of memory")
    with pytest.raises(ZeroDivisionError):  # a bug traces back
        errors.run_main("p", raising(ZeroDivisionError()))
    assert errors.run_main("p", lambda: None) == 0


# ----------------------------------------------------------------------------- D: results

def test_evaluate_prints_results_when_plots_cannot_be_written(workdir, capsys, monkeypatch):
    def read_only(fig, path, dpi):
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    monkeypatch.setattr(plots, "_save", read_only)
    rc, out, err = _cli(capsys, "evaluate", "--workdir", workdir, "--json")
    assert rc == 0, err
    res = json.loads(out)  # the complete results, valid JSON
    assert res["split"] == "val" and set(res["retrieval_recall"]) == {"1", "3", "5"}
    warnings = [ln for ln in err.splitlines() if ln.startswith("mambaplace evaluate: warning:")]
    assert len(warnings) == 1 and "Read-only file system" in warnings[0]
    assert "recall_vs_k_val.png" in warnings[0] and "tsne_val.png" in warnings[0]
    assert "error" not in err and "wrote" not in err


def test_plot_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "curve.png"
    plots.plot_recall_vs_k(path, np.array([0.5, 0.7, 1.0]))
    before = path.read_bytes()
    from matplotlib.figure import Figure

    def disk_full(self, f, **k):
        f.write(b"\x89PNG partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", disk_full)
    with pytest.raises(OSError):
        plots.plot_recall_vs_k(path, np.array([0.1, 0.2, 0.3]))
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]


@pytest.fixture()
def nan_checkpoints(monkeypatch):
    """Work dirs load with every parameter NaN (a broken checkpoint)."""
    import dataclasses

    import jax

    from mambaplace_jax.eval import workdir as wdm

    real = wdm.load_stage

    def load_stage(*a, **k):
        sm = real(*a, **k)
        if sm is None:
            return None
        return dataclasses.replace(sm, params=jax.tree.map(lambda x: x * np.nan, sm.params),
                                   _encoders={})

    monkeypatch.setattr(wdm, "load_stage", load_stage)


def test_non_finite_outputs_name_the_checkpoint(workdir, tiny_city, capsys, nan_checkpoints):
    rc, out, err = _cli(capsys, "localize", QUERY, "--workdir", workdir, "--map", tiny_city,
                        "--json")
    err = "\n".join(ln for ln in err.splitlines() if ": warning: " not in ln)
    line = _one_line(rc, err, "mambaplace localize")
    assert "non-finite" in line and str(workdir) in line and "coarse checkpoint" in line
    assert out == ""  # never "score": NaN
    rc, out, err = _cli(capsys, "evaluate", "--workdir", workdir)
    line = _one_line(rc, err, "mambaplace evaluate")
    assert "non-finite" in line and str(workdir) in line and "LinAlgError" not in err
    assert "Retrieval recall" not in out


def test_localize_reads_stdin_and_file(workdir, tiny_city, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "stdin", io.StringIO(QUERY + "\n"))
    rc, out, err = _cli(capsys, "localize", "-", "--workdir", workdir, "--map", tiny_city,
                        "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["query"] == QUERY and res["hints"][:2] == QUERY.replace(". ", ".|").split("|")
    assert [r["rank"] for r in res["results"]] == [1, 2, 3, 4, 5]
    (tmp_path / "q.txt").write_text(QUERY + "\n", encoding="utf-8")
    plot = tmp_path / "top.png"
    rc, out, err = _cli(capsys, "localize", "--file", tmp_path / "q.txt", "--workdir", workdir,
                        "--map", tiny_city, "--plot", plot)
    assert rc == 0, err
    assert out.strip().endswith(f"wrote {plot}") and plot.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["q.txt", "top.png"]

    rc, _, err = _cli(capsys, "localize", QUERY, "--file", tmp_path / "q.txt", "--workdir",
                      workdir, "--map", tiny_city)
    assert "not both" in _one_line(rc, err, "mambaplace localize")
    rc, _, err = _cli(capsys, "localize", "--workdir", workdir, "--map", tiny_city)
    assert "--file" in _one_line(rc, err, "mambaplace localize")
    (tmp_path / "latin1.txt").write_bytes("caf\xe9".encode("latin-1"))
    rc, _, err = _cli(capsys, "localize", "--file", tmp_path / "latin1.txt", "--workdir",
                      workdir, "--map", tiny_city)
    assert "not UTF-8" in _one_line(rc, err, "mambaplace localize")


def test_cli_process_exits_2_with_one_line(tmp_path):
    f = tmp_path / "w"
    f.write_text("")
    r = subprocess.run([sys.executable, "-m", "mambaplace_jax.cli", "evaluate", "--workdir",
                        str(f)], capture_output=True, text=True, env=ENV, cwd=REPO)
    assert "is a file" in _one_line(r.returncode, r.stderr, "mambaplace evaluate")
