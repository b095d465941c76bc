"""``mambaplace localize``: free text -> the best-matching cells of a map, and a position in each.

The text is split into hint sentences at sentence ends (``.``, ``!``, ``?``, ``;`` or a line
break); a sentence without final punctuation gets a ``.`` as the training hints have. The
models take exactly 6 hints (``scene.NUM_HINTS``): with more, the first 6 are used; with fewer,
they are repeated cyclically (h1 h2 h3 -> h1 h2 h3 h1 h2 h3). Both cases print a warning to
stderr, as do words outside the training vocabulary (they become ``<unk>``). With the ``t5``
backbone the sentences are encoded through the frozen-T5 feature cache.

The map is the ``--split`` cells of the dataset ``--map`` (all its scenes pooled). The coarse
model ranks them; with a fine checkpoint the fine model then regresses the position in each of
the top K cells (objects in stored order, as at evaluation; the K candidates form one batch in
rank order, like the reference ``run_fine``). Without a fine checkpoint the position is the cell
centre, and the output says so.

``--json`` prints::

    {"query": text, "hints": [6 sentences], "position": "fine" | "cell_center",
     "results": [{"rank": 1, "scene": name, "cell_id": id, "score": s, "x": m, "y": m}, ...]}

with x, y world metres.

The text is the positional argument, ``-`` to read it from stdin, or ``--file PATH`` (exactly one
of the two; at most ``MAX_QUERY_BYTES``, UTF-8). ``--plot P.png`` writes the figure after the
results are printed (a failure to write it is then a one-line error, exit code 2). Non-finite
model outputs are a one-line error naming the checkpoint, never ``NaN`` in the JSON.
"""

from __future__ import annotations

import json
import re
import sys
import numpy as np

from mambaplace_jax import config_keys
from mambaplace_jax.data import batching, text
from mambaplace_jax.data import scene as sm
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.eval import embed, guards, metrics, plots
from mambaplace_jax.eval.pipeline import cells_to_world
from mambaplace_jax.eval.workdir import StageModel, load_workdir
from mambaplace_jax.errors import UserError
from mambaplace_jax.parallel import data_mesh
from mambaplace_jax.workdir import t5_cache

_SENTENCE_END = re.compile(r"(?<=[.!?;])\s+|\s*\n\s*")
MAX_QUERY_BYTES = 1 << 20  # a description is a few sentences; the models read 6 of them


def split_hints(query: str, num_hints: int = sm.NUM_HINTS) -> tuple[list[str], list[str]]:
    """(``num_hints`` hint sentences, warnings) from free text; see the module docstring."""
    sentences = [s.strip() for s in _SENTENCE_END.split(query.strip())]
    sentences = [s if s[-1] in ".!?;" else s + "." for s in sentences if s]
    if not sentences:
        raise UserError("the text is empty; describe the place in sentences such as "
                        "\"The pose is north of a gray pole.\"")
    warnings = []
    if len(sentences) > num_hints:
        warnings.append(f"{len(sentences)} sentences given; the models take {num_hints} hints, "
                        f"using the first {num_hints}")
        sentences = sentences[:num_hints]
    elif len(sentences) < num_hints:
        warnings.append(f"{len(sentences)} sentence(s) given; the models take {num_hints} hints, "
                        "repeating them cyclically")
        sentences = [sentences[i % len(sentences)] for i in range(num_hints)]
    return sentences, warnings


def unknown_words(tokenizer: text.WordTokenizer, hints: list[str]) -> list[str]:
    """Words of ``hints`` outside the vocabulary (each once, in order)."""
    seen = dict.fromkeys(w for h in hints for w in text.split_words(h)
                         if tokenizer.ids(w) == [text.UNK_ID])
    return list(seen)


def hint_fields(config, tokenizer: text.WordTokenizer, hints: list[str], rows: int) -> dict:
    """The text keys of a batch of ``rows`` identical queries (H = len(hints) hints).

    ``hint_ids`` / ``hint_mask`` (rows, H, T); with the ``t5`` backbone also ``hint_t5``
    (rows, H, L, W) float32 and ``hint_t5_mask`` (rows, H, L) bool.
    """
    ids, mask = tokenizer.encode_batch(hints, config.data.token_len)
    out = {"hint_ids": np.repeat(ids[None], rows, 0), "hint_mask": np.repeat(mask[None], rows, 0)}
    t = config.model.text
    if t.backbone == "t5":
        if not t.t5_dir:
            raise UserError("this work dir uses the t5 text backbone but its config has no "
                            f"{config_keys.T5_DIR}")
        cache = t5_cache(config)
        feats, fmask = cache.features(hints)
        out["hint_t5"] = np.repeat(feats[None].astype(np.float32), rows, 0)
        out["hint_t5_mask"] = np.repeat(fmask[None].astype(bool), rows, 0)
    return out


def encode_query(coarse: StageModel, tokenizer, hints: list[str]) -> np.ndarray:
    """(D,) text embedding of one query (a batch of eval.batch_size rows, the first valid)."""
    config = coarse.config
    bs = config.eval.batch_size
    mesh = data_mesh(bs)
    batch = hint_fields(config, tokenizer, hints, bs)
    batch["valid"] = np.arange(bs) == 0
    return coarse.encoder(mesh).encode_text(batch, mesh)[0]


def fine_positions(fine: StageModel, data: SplitData, tokenizer, hints: list[str],
                   cells: np.ndarray) -> np.ndarray:
    """Cell-normalized fine predictions (K, 2) of the query in cells (K,) (one batch, rank order)."""
    config = fine.config
    k = len(cells)
    mesh = data_mesh(k)
    slots = batching.cell_slots(data, cells, config.data.max_objects_fine)
    batch = batching.object_block(data, slots, config.data.num_points,
                                  np.random.default_rng([config.seed, 3]),
                                  reference_pad_objects=bool(config.model.reference_quirks))
    h = len(hints)
    batch.update(hint_fields(config, tokenizer, hints, k))
    batch.update(hint_matched=np.zeros((k, h), bool),
                 hint_object_slot=np.full((k, h), -1, np.int32),
                 cell_index=np.asarray(cells, np.int32), pose_index=np.full(k, -1, np.int32),
                 pose_xy=np.zeros((k, 2), np.float32), valid=np.ones(k, bool))
    return fine.encoder(mesh).fine(batch, mesh)


def localize(wd, data: SplitData, query: str, top_k: int, *, warn=None
             ) -> tuple[dict, np.ndarray]:
    """(the ``--json`` object of the module docstring, the top cells' indices (K,) in ``data``)."""
    warn = warn or (lambda m: print(f"mambaplace localize: warning: {m}", file=sys.stderr))
    hints, warnings = split_hints(query)
    for w in warnings:
        warn(w)
    unk = unknown_words(wd.tokenizer, hints)
    if unk:
        warn("words outside the training vocabulary (read as <unk>): " + ", ".join(unk))
    config = wd.config
    cell_emb = embed.embed_cells(wd.coarse.encoder(data_mesh(config.eval.batch_size)), data,
                                 config, seed=int(config.seed))
    guards.check_finite(cell_emb, "cell embeddings", wd.coarse, wd.path)
    q = guards.check_finite(encode_query(wd.coarse, wd.tokenizer, hints), "text embeddings",
                            wd.coarse, wd.path)
    top = metrics.top_k_cells(q[None], cell_emb, top_k)[0]
    scores = guards.check_finite(cell_emb[top] @ q, "scores", wd.coarse, wd.path)
    if wd.fine is not None:
        pred = guards.check_finite(fine_positions(wd.fine, data, wd.tokenizer, hints, top),
                                   "positions", wd.fine, wd.path)
        xy = cells_to_world(data, top, pred)
        position = "fine"
    else:
        bbox = data.cell_bbox_w[top]
        xy = (bbox[:, :2] + bbox[:, 3:5]) / 2
        position = "cell_center"
    results = [{"rank": r + 1, "scene": data.scene_names[int(data.cell_scene[c])],
                "cell_id": str(data.cell_id[c]), "score": float(s),
                "x": float(p[0]), "y": float(p[1])}
               for r, (c, s, p) in enumerate(zip(top, scores, xy))]
    return {"query": query, "hints": hints, "position": position, "results": results}, top


def format_table(out: dict) -> str:
    src = ("fine model" if out["position"] == "fine"
           else "cell centre; no fine checkpoint in this work dir")
    lines = ["hints: " + " | ".join(out["hints"]), "",
             f"{'rank':>4}  {'scene':<28} {'cell':<14} {'score':>7}  {'x (m)':>9} {'y (m)':>9}"]
    for r in out["results"]:
        lines.append(f"{r['rank']:>4}  {r['scene']:<28} {r['cell_id']:<14} {r['score']:7.4f}  "
                     f"{r['x']:9.2f} {r['y']:9.2f}")
    lines += ["", f"x, y: world metres ({src})"]
    return "\n".join(lines)


def plot_cells(path: str, data: SplitData, out: dict, cells_idx: np.ndarray, *,
               max_points: int = 300) -> None:
    """Top view of the result cells (objects coloured by mean rgb), the position marked."""
    rng = np.random.default_rng(0)
    cells = []
    for r, c in zip(out["results"], cells_idx):
        c = int(c)
        bbox, size = data.cell_bbox_w[c], data.cell_size[c]
        objects = []
        for o in range(int(data.cell_obj_start[c]), int(data.cell_obj_start[c + 1])):
            xyz, _ = data.object_points(o)
            if len(xyz) > max_points:
                xyz = xyz[rng.choice(len(xyz), max_points, replace=False)]
            objects.append((bbox[:2] + xyz[:, :2] * size, data.obj_color[o]))
        cells.append({"title": f"#{r['rank']} {r['cell_id']} (score {r['score']:.3f})",
                      "bbox": bbox, "objects": objects, "position": (r["x"], r["y"]),
                      "position_label": "fine" if out["position"] == "fine" else "cell centre"})
    plots.plot_localization(path, cells, title=out["query"][:120])


def read_query(text_arg: str | None, file: str | None, *, stdin=None) -> str:
    """The description: the argument, stdin for ``-``, or the contents of ``--file``."""
    if (text_arg is None) == (file is None):
        raise UserError("give the description either as the text argument (- reads it from "
                        "stdin) or with --file PATH" + (", not both" if file is not None else ""))
    if text_arg is not None and text_arg != "-":
        return text_arg
    where = "stdin" if file is None else f"--file {file}"
    try:
        if file is None:
            stdin = stdin or sys.stdin
            raw = getattr(stdin, "buffer", stdin).read(MAX_QUERY_BYTES + 1)
        else:
            with open(file, "rb") as f:
                raw = f.read(MAX_QUERY_BYTES + 1)
    except OSError as e:
        raise UserError(f"{where}: cannot read it ({e.strerror or e})") from None
    if len(raw) > MAX_QUERY_BYTES:
        raise UserError(f"{where}: longer than {MAX_QUERY_BYTES >> 20} MiB; a description is a "
                        "few sentences")
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise UserError(f"{where}: not UTF-8 text (byte {e.start})") from None
    return raw.strip()


def cli_localize(args) -> int:
    from mambaplace_jax.data import store

    if args.top_k < 1:
        raise UserError(f"--top-k must be at least 1, got {args.top_k}")
    plot = guards.check_plot_path(args.plot) if args.plot else None
    query = read_query(args.text, getattr(args, "file", None))
    wd = load_workdir(args.workdir)
    dataset = store.load_dataset(args.map, splits=[args.split])
    try:
        data = SplitData(dataset, args.split)
    except ValueError as e:
        raise UserError(f"--map {args.map}: {e}; choose another --split or --map") from None
    if data.num_cells == 0:
        raise UserError(f"--map {args.map}: split {args.split!r} has no cells; choose another "
                        "--split or --map")
    top_k = min(args.top_k, data.num_cells)
    if top_k < args.top_k:
        print(f"mambaplace localize: warning: the map has only {data.num_cells} cells; "
              f"showing {top_k}", file=sys.stderr)
    out, top = localize(wd, data, query, top_k)
    # The results first: a plot that cannot be written must not lose them.
    if args.json:
        print(json.dumps(out, allow_nan=False), flush=True)
    else:
        print(format_table(out), flush=True)
    if plot is not None:
        try:
            plot_cells(plot, data, out, top)
        except (OSError, MemoryError) as e:
            reason = e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__
            raise UserError(f"--plot {plot}: could not write it ({reason}); the results above "
                            "are complete") from None
        if not args.json:
            print(f"wrote {plot}")
    return 0
