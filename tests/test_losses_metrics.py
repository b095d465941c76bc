import jax
import jax.numpy as jnp
import numpy as np

from mambaplace_jax.eval import metrics
from mambaplace_jax.train import losses


def _naive_contrastive(t, c, tau):
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    c = c / np.linalg.norm(c, axis=1, keepdims=True)
    s = np.exp(t @ c.T / tau)
    per = [-np.log(s[i, i] / s[:, i].sum()) - np.log(s[i, i] / s[i, :].sum()) for i in range(len(t))]
    return np.mean(per)


def test_contrastive_matches_reference_formula_and_ignores_padding():
    rng = np.random.default_rng(0)
    t, c = rng.normal(size=(6, 8)), rng.normal(size=(6, 8))
    with jax.enable_x64(True):
        got = losses.contrastive_loss(jnp.asarray(t), jnp.asarray(c), jnp.ones(6, bool), 0.1)
    np.testing.assert_allclose(float(got), _naive_contrastive(t, c, 0.1), rtol=1e-5)
    valid = np.array([1, 1, 1, 1, 0, 0], bool)
    got = losses.contrastive_loss(jnp.asarray(t, jnp.float32), jnp.asarray(c, jnp.float32),
                                  jnp.asarray(valid), 0.1)
    np.testing.assert_allclose(float(got), _naive_contrastive(t[:4], c[:4], 0.1), rtol=1e-5)
    g = jax.grad(lambda x: losses.contrastive_loss(x, jnp.asarray(c, jnp.float32),
                                                   jnp.asarray(valid), 0.1))(jnp.asarray(t, jnp.float32))
    assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)[4:]).max() == 0


def test_offset_and_cross_entropy():
    pred, tgt = jnp.array([[0.1, 0.2], [0.5, 0.5]]), jnp.array([[0.0, 0.0], [9.0, 9.0]])
    got = losses.offset_loss(pred, tgt, jnp.array([True, False]))
    np.testing.assert_allclose(float(got), 5 * (0.01 + 0.04) / 2, rtol=1e-6)
    logits = jnp.array([[2.0, 0.0], [0.0, 1.0]])
    got = losses.cross_entropy(logits, jnp.array([0, 1]), jnp.array([True, True]))
    want = -np.mean([np.log(np.exp(2) / (np.exp(2) + 1)), np.log(np.e / (1 + np.e))])
    np.testing.assert_allclose(float(got), want, rtol=1e-6)


def test_retrieval_and_localization_recall():
    text = np.eye(3, 4)
    cells = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0.9, 0.1, 0, 0]], np.float32)
    top = metrics.top_k_cells(text, cells, 3)
    assert top[0].tolist() == [0, 3, 1]  # ties: lower index first
    r = metrics.retrieval_recall(top, np.array([3, 2, 0]), ks=(1, 3))
    assert r == {"1": 1 / 3, "3": 1.0}
    pred = np.array([[[0, 0], [3, 4]], [[20, 0], [1, 0]]], float)
    pose = np.array([[3, 0], [0, 0]], float)
    same = np.array([[True, True], [True, False]])
    loc = metrics.localization_recall(pred, pose, same, ks=(1, 2), threshs=(3, 5))
    assert loc == {"1": {"3": 0.5, "5": 0.5}, "2": {"3": 0.5, "5": 0.5}}


def test_embedding_diagnostics_against_direct_formulas():
    rng = np.random.default_rng(0)
    t = rng.normal(size=(7, 5))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    c = rng.normal(size=(4, 5))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    gt = np.array([0, 1, 2, 3, 0, 1, 2])
    d = metrics.embedding_diagnostics(t, c, gt)
    cos = t @ t.T
    np.testing.assert_allclose(d["text_cos"], cos[~np.eye(7, dtype=bool)].mean(), rtol=1e-12)
    np.testing.assert_allclose(d["pos_cos"], np.mean([t[i] @ c[gt[i]] for i in range(7)]),
                               rtol=1e-12)
    lam = np.linalg.eigvalsh(np.cov(t.T))
    np.testing.assert_allclose(d["text_pr"], lam.sum() ** 2 / (lam ** 2).sum(), rtol=1e-9)
    # participation ratio: the 6 corners of a simplex span 5 equal directions -> 5; a line -> 1
    np.testing.assert_allclose(metrics.participation_ratio(np.eye(6)), 5.0)
    np.testing.assert_allclose(metrics.participation_ratio(np.outer(np.arange(5.0), [1, 2, 3])),
                               1.0)


def test_scene_retrieval_recall_ranks_only_the_query_scene():
    cells = np.array([[1.0, 0.0], [0.0, 1.0], [0.9, 0.1], [0.7, 0.7]])
    cell_scene = np.array([0, 0, 1, 1])
    texts = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    # query 0 (scene 0, true cell 1): cell 0 beats it -> rank 1; in-scene R@1 misses, R@2 hits.
    # query 1 (scene 1, true cell 2): cell 0 (scene 0) scores higher but is not in the scene.
    # query 2 (scene 1, true cell 2): cell 3 beats it -> rank 1.
    args = (texts, cells, np.array([1, 2, 2]), np.array([0, 1, 1]), cell_scene)
    assert metrics.scene_retrieval_recall(*args, k=1) == 1 / 3
    assert metrics.scene_retrieval_recall(*args, k=2) == 1.0


def test_top_k_cells_in_query_blocks_equals_one_full_sort():
    from mambaplace_jax.eval.metrics import top_k_cells

    rng = np.random.default_rng(0)
    text = rng.normal(size=(37, 8)).astype(np.float32)
    cells = rng.normal(size=(50, 8)).astype(np.float32)
    cells[7] = cells[3]  # exact ties: the lower cell index first
    want = np.argsort(-(text @ cells.T), axis=1, kind="stable")[:, :5]
    for block in (1, 5, 37, 1024):
        np.testing.assert_array_equal(top_k_cells(text, cells, 5, block=block), want)
    assert top_k_cells(text, cells[:3], 5).shape == (37, 3)
