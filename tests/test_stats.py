"""``mambaplace data-stats``: numbers recomputed from the scene-model objects, not the arrays."""

import collections
import json

import pytest

from mambaplace_jax import cli
from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import stats, store
from scene_factory import make_scene

SCENES = {  # split -> scenes
    "train": [make_scene("2013_05_28_drive_0000_sync", n_cells=3, n_poses=5, seed=0),
              make_scene("2013_05_28_drive_0002_sync", n_cells=2, n_poses=4, seed=1)],
    "val": [],
    "test": [make_scene("2013_05_28_drive_0009_sync", n_cells=4, n_poses=3, seed=2)],
}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    arrays = [(s.name, store.validate(store.scene_to_arrays(s), s.name)[0])
              for scenes in SCENES.values() for s in scenes]
    return store.write_dataset(tmp_path_factory.mktemp("stats") / "ds", arrays, source="test")


def expected() -> dict:
    splits = {}
    classes, colors, directions = (collections.Counter() for _ in range(3))
    for split, scenes in SCENES.items():
        objs = [o for s in scenes for c in s.cells for o in c.objects]
        hints = [h for s in scenes for p in s.poses for h in p.hints]
        splits[split] = {"scenes": [s.name for s in scenes],
                         "cells": sum(len(s.cells) for s in scenes),
                         "poses": sum(len(s.poses) for s in scenes),
                         "objects": len(objs), "points": sum(len(o.xyz) for o in objs),
                         "hints": len(hints),
                         "unmatched_hints": sum(not h.is_matched for h in hints)}
        classes.update(o.label for o in objs)
        colors.update(h.object_color_text for h in hints)
        directions.update(h.direction for h in hints)
    return {"splits": splits,
            "classes": {c: classes[c] for c in sm.CLASSES},
            "colors": {c: colors[c] for c in sm.COLOR_WORDS},
            "directions": {d: directions[d] for d in sm.DIRECTIONS}}


def test_dataset_stats_matches_independent_count(root):
    got = stats.dataset_stats(store.load_dataset(root))
    want = expected()
    assert got == want
    assert list(got) == ["splits", "classes", "colors", "directions"]
    assert list(got["splits"]) == ["train", "val", "test"]
    assert got["splits"]["train"]["hints"] == 6 * 9 and got["splits"]["val"]["cells"] == 0
    # sanity: the factory's scenes do exercise several classes, colours and directions
    assert sum(v > 0 for v in got["classes"].values()) > 3
    assert sum(got["colors"].values()) == sum(got["directions"].values()) == 6 * 12


def test_cli_json_and_table(root, capsys):
    assert cli.main(["data-stats", str(root), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == expected()
    assert all(type(v) is int for v in out["classes"].values())

    assert cli.main(["data-stats", str(root)]) == 0
    table = capsys.readouterr().out
    want = expected()["splits"]
    header, *rows = table.splitlines()[:5]
    assert header.split() == ["split", "scenes", "cells", "poses", "objects", "points", "hints",
                              "unmatched_hints"]
    for row, split in zip(rows, ("train", "val", "test")):
        s = want[split]
        assert row.split() == [split, str(len(s["scenes"]))] + [
            str(s[k]) for k in ("cells", "poses", "objects", "points", "hints", "unmatched_hints")]
    assert rows[3].split()[0] == "total"
    assert "objects per class:" in table and "hint directions:" in table


def test_cli_errors(tmp_path, capsys):
    assert cli.main(["data-stats", str(tmp_path)]) == 2
    assert "no manifest" in capsys.readouterr().err


@pytest.mark.parametrize("error", [OSError(5, "Input/output error"), MemoryError()])
def test_cli_os_and_memory_errors_are_one_line(root, capsys, monkeypatch, error):
    def fail(*a, **k):
        raise error

    monkeypatch.setattr(store, "load_dataset", fail)
    assert cli.main(["data-stats", str(root)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mambaplace data-stats: error: ")
    assert ("Input/output error" if isinstance(error, OSError) else "out of memory") in err
