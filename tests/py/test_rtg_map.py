"""`pdt rtg-map` (Figure 3 right): a model fine-tuned on a real maze2d-umaze recording, its RTG
head queried at every free cell, drawn as PNG and SVG."""

from __future__ import annotations

import json
from xml.etree import ElementTree

import pytest

import pdtlib
from pdtlib import check_ok
from test_bad_input import assert_clean_error

# maze2d-umaze: "#####", "#GOO#", "###O#", "#OOO#", "#####"; the goal at (1, 1).
UMAZE_CELLS = {(1, 1): 0, (1, 2): 1, (1, 3): 2, (2, 3): 3, (3, 3): 4, (3, 2): 5, (3, 1): 6}

TINY = """[model]
embed_dim = 16
n_layer = 1
context = 5
rtg_bins = 8
[train]
batch_size = 16
warmup_steps = 5
"""


@pytest.fixture(scope="module")
def maze(tmp_path_factory, pdt):
    d = tmp_path_factory.mktemp("rtgmap")
    raw = d / "maze2d-umaze-v1.hdf5"
    run = lambda *a: check_ok(pdtlib.run_pdt(pdt, *a))  # noqa: E731
    run("collect", "maze2d-umaze", "--steps", "3000", "-o", raw)
    run("convert", raw, "-o", d / "umaze")
    (d / "tiny.toml").write_text(TINY)
    run("pretrain", "--data", d / "umaze", "--steps", "60", "--config", d / "tiny.toml",
        "--out", d / "pre.mpk", "--threads", "1")
    run("finetune", "--checkpoint", d / "pre.mpk", "--data", d / "umaze", "--trajectories", "all",
        "--epochs", "1", "--steps-per-epoch", "60", "--eval-episodes", "1", "--out", d / "ft.mpk",
        "--threads", "1")
    return d


def rtg_map(pdt, *args) -> dict:
    return json.loads(check_ok(pdtlib.run_pdt(pdt, "rtg-map", *args, "--json")).stdout)


def test_every_free_cell_gets_the_heads_value(pdt, maze):
    m = rtg_map(pdt, "--checkpoint", maze / "ft.mpk", "-o", maze / "map.png")
    assert m["env"] == "maze2d-umaze-v1" and tuple(m["goal"]) == (1, 1) and m["samples"] == 10
    cells = {(c["row"], c["col"]): c for c in m["cells"]}
    assert {k: c["steps_to_goal"] for k, c in cells.items()} == UMAZE_CELLS
    assert [k for k, c in cells.items() if c["goal"]] == [(1, 1)]
    # The expected best of ten draws is never below the distribution's mean; with one draw it is
    # the mean itself.
    for c in cells.values():
        assert c["best"] >= c["mean"] - 1e-9, c
    one = rtg_map(pdt, "--checkpoint", maze / "ft.mpk", "-o", maze / "one.png", "--samples", "1")
    for c in one["cells"]:
        assert c["best"] == pytest.approx(c["mean"], rel=1e-9, abs=1e-9), c
    # Deterministic: the same checkpoint gives the same map.
    again = rtg_map(pdt, "--checkpoint", maze / "ft.mpk", "-o", maze / "map.png", "--force")
    assert again["cells"] == m["cells"]
    assert m["spearman"] is None or -1.0 <= m["spearman"] <= 1.0


def test_the_map_is_drawn_as_png_and_svg(pdt, maze):
    from PIL import Image

    rtg_map(pdt, "--checkpoint", maze / "ft.mpk", "-o", maze / "fig.png")
    with Image.open(maze / "fig.png") as im:
        im.load()
        assert im.size == (720, 5 * 64 + 94)
        assert len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 10
    rtg_map(pdt, "--checkpoint", maze / "ft.mpk", "-o", maze / "fig.svg")
    svg = ElementTree.parse(maze / "fig.svg").getroot()
    texts = {(t.text or "").strip() for t in svg.iter() if t.tag.endswith("text")}
    assert "goal" in texts, texts
    assert not list(maze.glob("*.partial*"))


def test_bad_requests_get_one_line(pdt, maze):
    run = lambda *a: pdtlib.run_pdt(pdt, "rtg-map", *a)  # noqa: E731
    assert_clean_error(run("--checkpoint", maze / "pre.mpk", "-o", maze / "x.png"),
                       "no trained RTG head")
    assert_clean_error(run("--checkpoint", maze / "ft.mpk", "--env", "hopper", "-o", maze / "x.png"),
                       "not one")
    assert_clean_error(run("--checkpoint", maze / "ft.mpk", "-o", maze / "x.jpg"), ".png or .svg")
    (maze / "taken.png").write_bytes(b"keep")
    assert_clean_error(run("--checkpoint", maze / "ft.mpk", "-o", maze / "taken.png"),
                       "already exists")
    assert (maze / "taken.png").read_bytes() == b"keep"
    assert not (maze / "x.png").exists()
