"""Lateral masks of either layout: the reader tells them apart and each goes to its own weights."""

import shutil

import numpy as np
import pytest

from shapemask_studio.core.body_space import MM_PER_UNIT
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.inference import LAYOUT_READER, Predictor, ViewCache
from shapemask_studio.core.layout import LayoutReader, layout_features
from shapemask_studio.core.masks import MaskRenderer, prepare_mask
from shapemask_studio.core.resources import resource_path


@pytest.fixture(scope="module")
def predictor():
    return Predictor.load()


@pytest.fixture(scope="module")
def bodies():
    """Six held-out real-world bodies (exact meshes), their frontal masks and both lateral layouts' masks."""
    z = np.load(resource_path("samples", "realworld_samples.npz"))
    verts = z["vertices"][:6].astype(np.float64)
    from shapemask_studio.core.body_space import BodySpace

    space = BodySpace.load()
    r = {lay: MaskRenderer(space.faces, space.parts, lateral_layout=lay) for lay in ("whole", "paper")}
    fronts = [r["whole"].view(v, "front") for v in verts]
    laterals = {lay: [r[lay].view(v, "lateral") for v in verts] for lay in r}
    return verts.astype(np.float32), fronts, laterals


def _mm(pred, v) -> float:
    return float(np.linalg.norm(pred.vertices - v, axis=1).mean() * MM_PER_UNIT)


def test_the_shipped_reader_tells_the_layouts_apart(bodies):
    reader = LayoutReader.load(resource_path("weights", LAYOUT_READER))
    _, _, laterals = bodies
    for layout, masks in laterals.items():
        for m in masks:
            framed = prepare_mask(m, "lateral")[0]
            assert reader.layout(framed) == layout
            # it reads the framed coverage: the same mask drawn at a quarter of the size reads the same
            small = m[::4, ::4]
            assert reader.layout(prepare_mask(small, "lateral")[0]) == layout
    assert layout_features(np.ones((3, 128, 128))).shape == (3, 1024)
    with pytest.raises(ValueError, match="128x128"):
        layout_features(np.ones((64, 64)))


def test_a_paper_layout_lateral_mask_goes_to_the_paper_weights(predictor, bodies):
    """DESIGN.md's lateral layout (the arms and the right leg left out) read by the weights of the whole
    side silhouette gives a body about twice as far off; read by its own weights, it does not."""
    verts, fronts, laterals = bodies
    assert predictor.lateral_layout == "whole" and predictor.info["other_layouts"] == ["paper"]
    routed, forced, whole = [], [], []
    for v, f, lp, lw in zip(verts, fronts, laterals["paper"], laterals["whole"]):
        r = predictor.predict(front=f, lateral=lp)
        assert r.lateral_layout == "paper" and r.net == "joint"
        assert r.iou["lateral"] > 0.8  # its own mask drawn in the paper layout, as the input is
        routed.append(_mm(r, v))
        wrong = predictor.predict(front=f, lateral=lp, lateral_layout="whole")
        assert wrong.lateral_layout == "whole" and wrong.iou["lateral"] < r.iou["lateral"]
        forced.append(_mm(wrong, v))
        w = predictor.predict(front=f, lateral=lw)
        assert w.lateral_layout == "whole"
        whole.append(_mm(w, v))
        assert predictor.predict(lateral=lp).lateral_layout == "paper"  # LateralNet too
        assert predictor.predict(front=f).lateral_layout is None  # no lateral mask: nothing to read
        # FrontalNet beside a paper-layout mask: the same body as from the front alone (the whole set's
        # FrontalNet), its own lateral mask drawn in the paper layout for the IoU and the outlines
        frontal = predictor.predict(front=f, lateral=lp, net="frontal")
        assert frontal.lateral_layout == "paper" and frontal.iou["lateral"] > 0.8
        np.testing.assert_array_equal(frontal.coeffs, predictor.predict(front=f).coeffs)
    assert np.mean(routed) < 0.7 * np.mean(forced), (routed, forced)
    assert np.mean(whole) < np.mean(routed)  # the whole silhouette holds more: the shipped set's own layout
    paper = predictor.for_layout("paper")
    assert paper is predictor.for_layout("paper") and paper.lateral_layout == "paper"
    np.testing.assert_array_equal(predictor.predict(front=fronts[0], lateral=laterals["paper"][0]).coeffs,
                                  paper.predict(front=fronts[0], lateral=laterals["paper"][0]).coeffs)
    with pytest.raises(ShapeMaskError, match="lateral_layout must be one of"):
        predictor.predict(front=fronts[0], lateral=laterals["paper"][0], lateral_layout="sideways")


def test_a_view_cache_keeps_each_layouts_views(predictor, bodies):
    """A subject drawn in the paper layout: a stroke on the front reuses the lateral view of the paper
    weights (the whole set's cache entries do not push them out), and the layout is read once a mask."""
    _, fronts, laterals = bodies
    cache = ViewCache()
    lp = laterals["paper"][1]
    first = predictor.predict(front=fronts[1], lateral=lp, cache=cache)
    assert first.lateral_layout == "paper" and first.reused == ()
    read = []
    reader = predictor.layout_reader
    predictor.layout_reader = type("Counting", (), {"layout": lambda self, x: read.append(1) or reader.layout(x)})()
    try:
        again = predictor.predict(front=fronts[2], lateral=lp.copy(), cache=cache)
    finally:
        predictor.layout_reader = reader
    assert again.lateral_layout == "paper" and again.reused == ("lateral",) and read == []
    plain = predictor.predict(front=fronts[2], lateral=lp)
    np.testing.assert_array_equal(again.coeffs, plain.coeffs)
    # the whole layout's mask in the same cache, then the paper one again: each set's views are still there
    assert predictor.predict(front=fronts[2], lateral=laterals["whole"][1], cache=cache).lateral_layout == "whole"
    back = predictor.predict(front=fronts[2], lateral=lp, cache=cache)
    assert back.lateral_layout == "paper" and set(back.reused) == {"front", "lateral"}


def test_refinement_draws_the_layout_the_mask_was_read_in(predictor, bodies):
    from shapemask_studio.core.refine import REFINE_KEY, RefineConfig, refine

    _, fronts, laterals = bodies
    r = predictor.predict(front=fronts[3], lateral=laterals["paper"][3])
    out = refine(predictor, r, iterations=5, config=RefineConfig(min_start_iou=0.0))  # (no gate: it re-renders)
    assert out.lateral_layout == "paper"
    record = out.repairs[REFINE_KEY][0]
    # the paper weights' renderer draws the steps' bodies (the whole layout's, with the hands, fell to 0.48)
    assert record["iterations"] == 5 and record["iou_after"]["lateral"] > record["iou_before"]["lateral"] - 0.05


def test_missing_or_damaged_layout_files_are_said_clearly(tmp_path, bodies):
    _, fronts, laterals = bodies
    shipped = resource_path("weights")
    wdir = tmp_path / "weights"
    shutil.copytree(shipped, wdir)
    # the paper weights without the reader: refused at load, with what to do
    (wdir / LAYOUT_READER).unlink()
    with pytest.raises(ShapeMaskError, match="no layout.npz to tell the layouts apart"):
        Predictor.load(wdir)
    for junk, words in ((b"not a numpy file", "is corrupt or not one"), (None, "is not a layout reader")):
        if junk is None:
            np.savez(wdir / LAYOUT_READER, format=1, layouts=np.array(["whole", "paper"]),
                     weights=np.zeros(7, np.float32), bias=np.float32(0), shift=np.zeros(7), scale=np.ones(7))
        else:
            (wdir / LAYOUT_READER).write_bytes(junk)
        with pytest.raises(ShapeMaskError, match=words):
            Predictor.load(wdir)
    shutil.copy(shipped / LAYOUT_READER, wdir / LAYOUT_READER)
    # a damaged paper set: the whole layout's masks still work; a paper mask says which weights are bad
    (wdir / "paper" / "joint.pt").write_bytes(b"garbage")
    p = Predictor.load(wdir)
    assert p.predict(front=fronts[0], lateral=laterals["whole"][0]).lateral_layout == "whole"
    for _ in range(2):  # (said again on the next mask, not loaded again)
        with pytest.raises(ShapeMaskError, match=r"the weights for the paper lateral layout: cannot read weights "
                                                 r".*joint\.pt.*\(or choose the whole layout\)"):
            p.predict(front=fronts[0], lateral=laterals["paper"][0])
    assert list(p._layout_errors) == ["paper"]
    assert p.predict(front=fronts[0], lateral=laterals["paper"][0], lateral_layout="whole").lateral_layout == "whole"
    # the whole set's files where the paper set should be: refused, not read as the paper layout
    for n in ("frontal.pt", "lateral.pt", "joint.pt"):
        shutil.copy(shipped / n, wdir / "paper" / n)
    q = Predictor.load(wdir)
    with pytest.raises(ShapeMaskError, match="holds weights for the whole lateral layout, not the paper one"):
        q.predict(front=fronts[0], lateral=laterals["paper"][0])
    # FrontalNet needs no other weights: its body's own side mask is drawn in the layout read
    assert q.predict(front=fronts[0], lateral=laterals["paper"][0], net="frontal").lateral_layout == "paper"
    # weights without another set: a layout asked for that none of them reads
    only = tmp_path / "only"
    only.mkdir()
    for n in ("frontal.pt", "lateral.pt", "joint.pt"):
        shutil.copy(shipped / n, only / n)
    o = Predictor.load(only)
    assert o.layout_reader is None and o.predict(front=fronts[0], lateral=laterals["paper"][0]).lateral_layout == "whole"
    with pytest.raises(ShapeMaskError, match="no weights read lateral masks of the 'paper' layout here"):
        o.predict(front=fronts[0], lateral=laterals["paper"][0], lateral_layout="paper")
