"""`mambaplace evaluate` / `localize`: JSON schema, numbers recomputed independently, plots, errors.

Two tiny work dirs are trained once per module (a couple of steps each): coarse only, and
coarse + fine.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mambaplace_jax import cli
from mambaplace_jax.errors import UserError
from mambaplace_jax import config as cfg
from mambaplace_jax.data import batching, store, text
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.eval import localize as loc
from mambaplace_jax.eval import pipeline, plots
from mambaplace_jax.eval.workdir import load_workdir
from mambaplace_jax.models import merge
from mambaplace_jax.train import loop

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
QUERY = ("The pose is north of a gray pole. The pose is east of a dark-green vegetation. "
         "The pose is on-top of a zorblax road")


def _config(tiny_city):
    c = cfg.load_config_file(str(REPO / "configs/tiny.py"))
    c.data.dir = str(tiny_city)
    c.data.prefetch = 0
    c.train.max_steps = 2
    return c


@pytest.fixture(scope="module")
def workdirs(tiny_city, tmp_path_factory):
    """(coarse-only work dir, coarse + fine work dir)."""
    root = tmp_path_factory.mktemp("evaluate")
    coarse, both = root / "coarse", root / "both"
    loop.train_and_evaluate(_config(tiny_city), str(coarse), "coarse", log=lambda m: None)
    shutil.copytree(coarse, both)
    loop.train_and_evaluate(_config(tiny_city), str(both), "fine", log=lambda m: None)
    return coarse, both


def _run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 1000


# ----------------------------------------------------------------------------- independent oracles

def _eager_first_batches(wd, data):
    """Cell and text embeddings of the first batch of each with the un-jitted, unsharded model
    (the same batches as evaluate draws)."""
    c = wd.config
    model = merge(wd.coarse.graphdef, wd.coarse.params, wd.coarse.rest)
    bs, common = c.eval.batch_size, dict(seed=c.seed, num_points=c.data.num_points,
                                         max_objects=c.data.max_objects_coarse)
    cells = next(batching.BatchIterator(data, "cells", bs, **common))
    texts = next(batching.BatchIterator(data, "coarse", bs, tokenizer=wd.tokenizer,
                                        max_tokens=c.data.token_len, **common))
    return np.asarray(model.encode_cells(cells)), np.asarray(model.encode_text(texts))


def _recall_loop(text_emb, cell_emb, gt, k):
    hits = 0
    for t, g in zip(text_emb, gt):
        scores = cell_emb @ t
        ranked = sorted(range(len(scores)), key=lambda j: (-scores[j], j))
        hits += g in ranked[:k]
    return hits / len(gt)


# ----------------------------------------------------------------------------- evaluate

def test_evaluate_json_matches_independent_recomputation(workdirs, tiny_city, capsys,
                                                         monkeypatch):
    _, both = workdirs
    seen, real_run = [], pipeline.run

    def spy(*args, **kwargs):
        seen.append(real_run(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(pipeline, "run", spy)
    rc, out, _ = _run(capsys, "evaluate", "--workdir", both, "--split", "test", "--json")
    assert rc == 0 and len(seen) == 1
    r = seen[0]  # what the command computed, for the checks below
    res = json.loads(out)
    assert list(res) == ["split", "num_queries", "num_cells", "retrieval_recall",
                         "localization_recall", "fine_mean_error_m"]
    assert list(res["retrieval_recall"]) == ["1", "3", "5"]
    assert list(res["localization_recall"]) == ["1", "5", "10"]
    assert all(list(v) == ["5", "10", "15"] for v in res["localization_recall"].values())

    data = SplitData(store.load_dataset(tiny_city), "test")
    assert (res["split"], res["num_queries"], res["num_cells"]) == ("test", data.num_poses,
                                                                    data.num_cells)
    wd = load_workdir(both)
    cell_emb, text_emb = _eager_first_batches(wd, data)
    np.testing.assert_allclose(r.cell_emb[:len(cell_emb)], cell_emb, rtol=0, atol=1e-5)
    np.testing.assert_allclose(r.text_emb[:len(text_emb)], text_emb, rtol=0, atol=1e-5)
    assert r.cell_emb.shape[0] == data.num_cells and r.text_emb.shape[0] == data.num_poses
    for k in (1, 3, 5):
        assert res["retrieval_recall"][str(k)] == pytest.approx(
            _recall_loop(r.text_emb, r.cell_emb, data.pose_cell, k), abs=1e-12)

    # Localization: the command's predictions, checked against the eager fine model on the
    # first batch of pairs, then the recall recomputed with the reference's cell-id-prefix rule.
    fc = wd.fine.config
    k_max = r.top.shape[1]
    bs = fc.eval.batch_size
    poses, cells = np.repeat(np.arange(data.num_poses), k_max)[:bs], r.top.reshape(-1)[:bs]
    batch = batching.fine_batch(
        data, poses, np.ones(bs, bool), np.random.default_rng([fc.seed, 2, 0]),
        tokens=text.HintTokens.from_tokenizer(wd.tokenizer, fc.data.token_len),
        num_points=fc.data.num_points, max_objects=fc.data.max_objects_fine, cells=cells,
        order="stored")
    fine = merge(wd.fine.graphdef, wd.fine.params, wd.fine.rest)
    pred = np.asarray(fine(batch))
    world = np.array([data.cell_bbox_w[c][:2] + p * 30.0 for c, p in zip(cells, pred)])
    np.testing.assert_allclose(r.pred_w.reshape(-1, 2)[:bs], world, rtol=0, atol=1e-3)

    for k in (1, 5, 10):
        for eps in (5, 10, 15):
            hits = 0
            for q in range(data.num_poses):
                prefix = str(data.cell_id[data.pose_cell[q]]).split("_")[0]
                d = [np.hypot(*(r.pred_w[q, j] - data.pose_w[q, :2]))
                     if str(data.cell_id[c]).split("_")[0] == prefix else np.inf
                     for j, c in enumerate(r.top[q, :k])]
                hits += min(d) <= eps
            assert res["localization_recall"][str(k)][str(eps)] == pytest.approx(
                hits / data.num_poses, abs=1e-12)
    gt_err = np.linalg.norm(r.gt_pred_w - data.pose_w[:, :2], axis=1).mean()
    assert res["fine_mean_error_m"] == pytest.approx(gt_err, rel=1e-6)
    assert _is_png(both / "recall_vs_k_test.png") and _is_png(both / "tsne_test.png")


def test_evaluate_without_fine_has_no_localization(workdirs, capsys):
    coarse, _ = workdirs
    rc, out, _ = _run(capsys, "evaluate", "--workdir", coarse, "--json")
    assert rc == 0
    res = json.loads(out)
    assert list(res) == ["split", "num_queries", "num_cells", "retrieval_recall"]
    assert res["split"] == "val"
    assert all(0.0 <= v <= 1.0 for v in res["retrieval_recall"].values())
    assert _is_png(coarse / "recall_vs_k_val.png") and _is_png(coarse / "tsne_val.png")

    rc, out, _ = _run(capsys, "evaluate", "--workdir", coarse)
    assert rc == 0
    assert "Retrieval recall (Table II" in out and "k=5" in out
    assert "Localization recall" not in out and "no fine checkpoint" in out
    assert f"{res['retrieval_recall']['5']:6.3f}" in out


# ----------------------------------------------------------------------------- localize

def test_localize_text_json_and_plot(workdirs, tiny_city, capsys, tmp_path):
    _, both = workdirs
    rc, out, err = _run(capsys, "localize", QUERY, "--workdir", both, "--map", tiny_city,
                        "--top-k", "3", "--json")
    assert rc == 0
    assert "repeating them cyclically" in err and "zorblax" in err
    res = json.loads(out)
    assert res["query"] == QUERY and res["position"] == "fine"
    assert len(res["hints"]) == 6 and res["hints"][3] == res["hints"][0]
    assert res["hints"][2] == "The pose is on-top of a zorblax road."
    assert [r["rank"] for r in res["results"]] == [1, 2, 3]
    scores = [r["score"] for r in res["results"]]
    assert scores == sorted(scores, reverse=True)
    data = SplitData(store.load_dataset(tiny_city), "test")
    assert all(r["cell_id"] in set(data.cell_id) and r["scene"] in data.scene_names
               for r in res["results"])
    assert set(res["results"][0]) == {"rank", "scene", "cell_id", "score", "x", "y"}

    # The same ranking from the encoders directly: the top score is the best over all cells.
    wd = load_workdir(both)
    _, top = loc.localize(wd, data, QUERY, 3, warn=lambda m: None)
    assert [str(data.cell_id[c]) for c in top] == [r["cell_id"] for r in res["results"]]

    png = tmp_path / "loc.png"
    rc, out, _ = _run(capsys, "localize", QUERY, "--workdir", both, "--map", tiny_city,
                      "--top-k", "2", "--plot", png)
    assert rc == 0 and _is_png(png)
    assert "rank" in out and "world metres (fine model)" in out
    assert res["results"][0]["cell_id"] in out


def test_localize_without_fine_reports_cell_centres(workdirs, tiny_city, capsys):
    coarse, _ = workdirs
    rc, out, _ = _run(capsys, "localize", QUERY, "--workdir", coarse, "--map", tiny_city,
                      "--split", "val", "--json")
    assert rc == 0
    res = json.loads(out)
    assert res["position"] == "cell_center"
    data = SplitData(store.load_dataset(tiny_city), "val")
    for r in res["results"]:
        c = list(data.cell_id).index(r["cell_id"])
        bbox = data.cell_bbox_w[c]
        assert (r["x"], r["y"]) == pytest.approx(((bbox[0] + bbox[3]) / 2, (bbox[1] + bbox[4]) / 2))


def test_split_hints():
    hints, warn = loc.split_hints("a b. c d!\n e f")
    assert hints == ["a b.", "c d!", "e f.", "a b.", "c d!", "e f."] and len(warn) == 1
    hints, warn = loc.split_hints(" ".join(f"h{i}." for i in range(8)))
    assert hints == [f"h{i}." for i in range(6)] and "first 6" in warn[0]
    hints, warn = loc.split_hints("1. 2. 3. 4. 5. 6.")
    assert len(hints) == 6 and warn == []
    with pytest.raises(UserError):
        loc.split_hints("  \n ")


def test_hint_fields_with_the_t5_backbone(tmp_path):
    from test_t5 import _numpy_checkpoint

    from mambaplace_jax.text.feature_cache import T5FeatureCache

    _numpy_checkpoint(tmp_path / "t5")
    c = cfg.base_config("mambaplace", "tiny")
    c.model.text.backbone, c.model.text.t5_dir = "t5", str(tmp_path / "t5")
    c.data.cache_dir = str(tmp_path / "cache")
    hints, _ = loc.split_hints(QUERY)
    tok = text.WordTokenizer.build(hints[:2])
    out = loc.hint_fields(c, tok, hints, 3)
    assert out["hint_ids"].shape == (3, 6, c.data.token_len)
    assert out["hint_t5"].shape == (3, 6, c.model.text.t5_max_len, 16)
    assert out["hint_t5"].dtype == np.float32 and out["hint_t5_mask"].dtype == bool
    feats, mask = T5FeatureCache(tmp_path / "other", tmp_path / "t5",
                                 c.model.text.t5_max_len).features(hints)
    np.testing.assert_allclose(out["hint_t5"][2], feats, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(out["hint_t5_mask"][1], mask.astype(bool))
    assert out["hint_ids"][0, 2].tolist().count(text.UNK_ID) == 3  # on-top, zorblax, road


# ----------------------------------------------------------------------------- errors

def _one_line_error(rc, err):
    lines = err.strip().splitlines()
    return rc == 2 and len(lines) == 1 and lines[0].startswith("mambaplace ")


def test_bad_inputs_exit_2_with_one_line(workdirs, tiny_city, tmp_path, capsys):
    coarse, _ = workdirs
    rc, _, err = _run(capsys, "evaluate", "--workdir", tmp_path / "nope")
    assert _one_line_error(rc, err) and "does not exist" in err

    empty = tmp_path / "empty"
    empty.mkdir()
    for name in ("config.json", "tokenizer.json"):
        shutil.copy(coarse / name, empty / name)
    rc, _, err = _run(capsys, "evaluate", "--workdir", empty)
    assert _one_line_error(rc, err) and "no coarse checkpoint" in err
    assert "python train.py --stage coarse --workdir" in err

    rc, _, err = _run(capsys, "localize", QUERY, "--workdir", coarse, "--map", tmp_path)
    assert _one_line_error(rc, err) and "manifest" in err

    rc, _, err = _run(capsys, "localize", QUERY, "--workdir", coarse, "--map", tiny_city,
                      "--top-k", "0")
    assert _one_line_error(rc, err)

    other = tmp_path / "other_family"
    shutil.copytree(coarse, other)
    c = json.loads((other / "config.json").read_text())
    c["model"]["family"] = "text2loc"
    (other / "config.json").write_text(json.dumps(c))
    rc, _, err = _run(capsys, "evaluate", "--workdir", other)
    assert _one_line_error(rc, err) and "'mambaplace'" in err and "'text2loc'" in err


def test_checkpoint_that_does_not_fit_the_model(workdirs, tmp_path, capsys):
    coarse, _ = workdirs
    bad = tmp_path / "misfit"
    shutil.copytree(coarse, bad)
    for meta in (bad / "checkpoints" / "coarse").glob("*/meta/metadata"):
        m = json.loads(meta.read_text())
        m["config"]["model"]["coarse_embed_dim"] = 48
        meta.write_text(json.dumps(m))
        (meta.parents[1] / "checksums.json").unlink()  # as a checkpoint saved before checksums
    rc, _, err = _run(capsys, "evaluate", "--workdir", bad)
    assert _one_line_error(rc, err) and "does not fit" in err and "coarse" in err


# ----------------------------------------------------------------------------- t-SNE

def test_conditional_p_hits_the_perplexity():
    x = np.random.default_rng(0).normal(size=(60, 5))
    sq = (x * x).sum(1)
    p = plots._conditional_p(np.maximum(sq[:, None] + sq[None] - 2 * x @ x.T, 0), 10.0)
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-12)
    assert np.all(np.diag(p) == 0)
    h = -(p * np.log(np.where(p > 0, p, 1))).sum(1)
    np.testing.assert_allclose(h, np.log(10.0), atol=1e-4)


def test_tsne_separates_clusters_and_lowers_kl():
    rng = np.random.default_rng(1)
    centres = rng.normal(scale=8.0, size=(3, 10))
    labels = np.repeat(np.arange(3), 40)
    x = centres[labels] + rng.normal(size=(120, 10))
    y = plots.tsne(x, perplexity=15, iters=300, seed=0)
    assert y.shape == (120, 2) and np.isfinite(y).all()
    d = ((y[:, None] - y[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    nn = np.argsort(d, axis=1)[:, :5]
    assert (labels[nn] == labels[:, None]).mean() > 0.95
    random = rng.normal(size=(120, 2))
    assert plots.tsne_kl(x, y, 15) < 0.5 * plots.tsne_kl(x, random, 15)
