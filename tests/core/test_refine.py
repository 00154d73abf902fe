"""Silhouette refinement: the projection matches the renderer, it improves bodies, it reports, it cancels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from shapemask_studio.core.body_space import vertex_error_mm
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.inference import Predictor
from shapemask_studio.core.masks import MASK_PX
from shapemask_studio.core.nets import Branch, JointMaskNet
from shapemask_studio.core.refine import REFINE_KEY, RefineConfig, _Adam, project_framed, refine

NO_GATE = dict(min_start_iou=0.0, single_view_min_start_iou=0.0, single_view=True)  #: refine whatever the masks


@pytest.fixture(scope="module")
def random_predictor(body_space):
    """Untrained networks: enough for everything but accuracy."""
    torch.manual_seed(0)
    return Predictor(body_space, Branch(), Branch(), JointMaskNet())


def _mean_body_prediction(predictor, target_vertices, views=("front", "lateral")):
    front, lateral = predictor.renderer.masks(target_vertices)
    inputs = {k: m for k, m in (("front", front), ("lateral", lateral)) if k in views}
    return predictor.from_coeffs(np.zeros(predictor.space.n_components, np.float32), "joint", inputs=inputs)


# ------------------------------------------------------------------ projection
@pytest.mark.parametrize("view", ["front", "lateral"])
def test_projection_lands_on_the_rendered_mask(random_predictor, sampled_bodies, view):
    r = random_predictor.renderer
    used = r.used_front if view == "front" else r.used_lateral
    for v in sampled_bodies:
        masks = dict(zip(("front", "lateral"), r.masks(v, body_rows=480)))
        on = masks[view] > 0.5
        xy = project_framed(torch.as_tensor(v[used]), view).numpy()
        rows, cols = np.nonzero(on)
        # The body's bounding box is where frame_mask put the rendered body's (within a pixel).
        assert xy[:, 1].min() == pytest.approx(rows.min(), abs=1.0)
        assert xy[:, 1].max() == pytest.approx(rows.max() + 1, abs=1.0)
        assert xy[:, 0].min() == pytest.approx(cols.min(), abs=1.0)
        assert xy[:, 0].max() == pytest.approx(cols.max() + 1, abs=1.0)
        grown = ndimage.binary_dilation(on, iterations=1)
        c = np.clip(xy[:, 0].astype(int), 0, MASK_PX - 1)
        rr = np.clip(xy[:, 1].astype(int), 0, MASK_PX - 1)
        assert grown[rr, c].mean() > 0.98  # fingers thinner than a pixel vanish at 128 px


# ------------------------------------------------------------------ behaviour
@pytest.mark.parametrize("views", [("front", "lateral"), ("front",), ("lateral",)])
def test_refine_moves_the_mean_body_towards_the_masks(random_predictor, sampled_bodies, views):
    target = sampled_bodies[0]
    start = _mean_body_prediction(random_predictor, target, views)
    # all 40 steps, however busy the machine, and from the mean body (far from the masks: no gate)
    unbounded = RefineConfig(max_seconds=0.0, patience=0, **NO_GATE)
    out = refine(random_predictor, start, iterations=40, config=unbounded)
    record = out.repairs[REFINE_KEY][0]
    assert record["kept"] == "refined" and record["iterations"] == 40 and not record["cancelled"]
    assert record["stopped_early"] == ""
    assert set(record["iou_before"]) == set(views) == set(out.iou)
    assert np.mean(list(out.iou.values())) > np.mean(list(record["iou_before"].values())) + 0.02
    assert vertex_error_mm(out.vertices, target).mean() < vertex_error_mm(start.vertices, target).mean()
    assert out.timings_ms[REFINE_KEY] > 0
    assert out.coeffs.shape == start.coeffs.shape and out.coeffs.dtype == np.float32
    assert set(out.masks) == {"front", "lateral"}, "both views are rendered, the missing one too"
    assert out.net == start.net


def test_a_body_refined_against_its_own_masks_stays_where_it_is(random_predictor, sampled_bodies):
    """The true body is where the loss is lowest: refined against its own rendered masks (all gates off, every
    step taken), a body barely moves. The chamfer to the nearest vertex (the old loss) has a floor that more
    vertices on the outline lower: it inflated the body and moved it several times as far."""
    space = random_predictor.space
    unbounded = dict(max_seconds=0.0, patience=0, min_iou_gain=-1.0, **NO_GATE)
    moved = {}
    for chamfer, every in (("edges", 5), ("vertices", 1)):
        errs = []
        for v in sampled_bodies[:2]:
            coeffs = space.project(v).astype(np.float32)
            body = space.to_vertices(coeffs)
            front, lateral = random_predictor.renderer.masks(body, body_rows=480)
            start = random_predictor.from_coeffs(coeffs, "joint", inputs={"front": front, "lateral": lateral})
            out = refine(random_predictor, start, iterations=40,
                         config=RefineConfig(chamfer_to=chamfer, nearest_every=every, **unbounded))
            errs.append(vertex_error_mm(out.vertices, body).mean())
        moved[chamfer] = float(np.mean(errs))
    assert moved["edges"] < 2.0 and moved["edges"] < 0.6 * moved["vertices"], moved


def test_masks_far_from_the_body_are_left_as_predicted(random_predictor, sampled_bodies):
    start = _mean_body_prediction(random_predictor, sampled_bodies[0])
    iou = np.mean(list(start.iou.values()))
    assert iou < RefineConfig().min_start_iou  # the mean body misses a sampled body's outline
    out = refine(random_predictor, start, iterations=40)
    record = out.repairs[REFINE_KEY][0]
    assert record["stopped_early"] == "noisy masks" and record["iterations"] == 0 and record["kept"] == "initial"
    np.testing.assert_array_equal(out.coeffs, start.coeffs)
    forced = refine(random_predictor, start, iterations=40, config=RefineConfig(**NO_GATE))
    assert forced.repairs[REFINE_KEY][0]["iterations"] > 0
    passed = refine(random_predictor, start, iterations=5, config=RefineConfig(min_start_iou=iou - 1e-3))
    assert passed.repairs[REFINE_KEY][0]["stopped_early"] != "noisy masks"


def test_one_mask_has_its_own_gate_and_repaired_masks_are_left_as_predicted(random_predictor, body_space,
                                                                             sampled_bodies):
    from shapemask_studio.core.refine import not_refined_reason

    true = body_space.project(sampled_bodies[1])
    masks = dict(zip(("front", "lateral"), random_predictor.renderer.masks(sampled_bodies[1])))
    one = random_predictor.from_coeffs(true, "frontal", inputs={"front": masks["front"]})
    iou = one.iou["front"]
    # By default one mask is not refined at all, and the record says so.
    default = refine(random_predictor, one, iterations=3)
    record = default.repairs[REFINE_KEY][0]
    assert record["stopped_early"] == "one mask" and record["iterations"] == 0 and record["kept"] == "initial"
    assert "one mask" in not_refined_reason(record)
    np.testing.assert_array_equal(default.coeffs, one.coeffs)
    gated = refine(random_predictor, one, iterations=3, config=RefineConfig(min_start_iou=0.0, single_view=True,
                                                                            single_view_min_start_iou=iou + 1e-3))
    assert gated.repairs[REFINE_KEY][0]["stopped_early"] == "noisy masks"
    assert gated.repairs[REFINE_KEY][0]["min_start_iou"] == pytest.approx(iou + 1e-3)
    free = refine(random_predictor, one, iterations=3, config=RefineConfig(min_start_iou=1.0, single_view=True,
                                                                           single_view_min_start_iou=iou - 1e-3))
    assert free.repairs[REFINE_KEY][0]["stopped_early"] != "noisy masks"
    # Masks that needed specks or holes removed are hand-made: whatever their IoU, they are not fitted.
    both = random_predictor.from_coeffs(true, "joint", inputs=masks)
    both.repairs = {"front": [{"step": "close_gaps", "changed_px": 3}],
                    "lateral": [{"step": "remove_specks", "changed_px": 9, "components_removed": 2}]}
    out = refine(random_predictor, both, iterations=3, config=RefineConfig(**NO_GATE))
    record = out.repairs[REFINE_KEY][0]
    assert record["stopped_early"] == "noisy masks" and record["hand_made_repairs"] == ["remove_specks"]
    assert "remove specks" in not_refined_reason(record)
    np.testing.assert_array_equal(out.coeffs, both.coeffs)
    both.repairs = {"front": [{"step": "close_gaps", "changed_px": 3}]}  # a rendered mask's only repair
    assert refine(random_predictor, both, iterations=3, config=RefineConfig(**NO_GATE)).repairs[REFINE_KEY][0][
        "hand_made_repairs"] == []


def test_refine_never_returns_a_worse_silhouette(random_predictor, body_space, sampled_bodies):
    true = body_space.project(sampled_bodies[1])
    start = random_predictor.from_coeffs(true, "joint", inputs=dict(zip(
        ("front", "lateral"), random_predictor.renderer.masks(sampled_bodies[1]))))
    out = refine(random_predictor, start, iterations=15)
    record = out.repairs[REFINE_KEY][0]
    assert np.mean(list(out.iou.values())) >= np.mean(list(record["iou_before"].values())) - 1e-4  # rounded to 4 places
    if record["kept"] == "initial":
        np.testing.assert_array_equal(out.coeffs, start.coeffs)
    else:
        assert np.mean(list(out.iou.values())) >= np.mean(list(record["iou_before"].values())) + 0.01 - 1e-4


def test_a_small_iou_gain_keeps_the_network_body(random_predictor, sampled_bodies):
    from shapemask_studio.core.refine import kept_initial_reason

    start = _mean_body_prediction(random_predictor, sampled_bodies[0])
    free = dict(max_seconds=0.0, patience=0, **NO_GATE)
    out = refine(random_predictor, start, iterations=20, config=RefineConfig(min_iou_gain=0.0, **free))
    record = out.repairs[REFINE_KEY][0]
    gain = np.mean(list(record["iou_after"].values())) - np.mean(list(record["iou_before"].values()))
    assert record["kept"] == "refined" and gain > 0.005 and kept_initial_reason(record) == ""
    # The same steps, but the gain asked for is more than they give: the network's body stays.
    strict = refine(random_predictor, start, iterations=20, config=RefineConfig(min_iou_gain=gain + 0.01, **free))
    record = strict.repairs[REFINE_KEY][0]
    assert record["kept"] == "initial" and record["iterations"] == 20
    assert record["min_iou_gain"] == pytest.approx(gain + 0.01)
    np.testing.assert_array_equal(strict.coeffs, start.coeffs)
    assert f"under {gain + 0.01}" in kept_initial_reason(record)


def test_refine_reports_progress_and_cancels(random_predictor, sampled_bodies):
    start = _mean_body_prediction(random_predictor, sampled_bodies[2])
    calls = []
    unbounded = RefineConfig(max_seconds=0.0, patience=0, **NO_GATE)
    out = refine(random_predictor, start, iterations=12, callback=lambda i, n: calls.append((i, n)), config=unbounded)
    assert calls == [(i, 12) for i in range(1, 13)]

    steps = []
    stopped = refine(random_predictor, start, iterations=50, callback=lambda i, n: steps.append(i),
                     should_stop=lambda: len(steps) >= 5, config=unbounded)
    record = stopped.repairs[REFINE_KEY][0]
    assert record["cancelled"] and record["iterations"] == 5
    budget = refine(random_predictor, start, iterations=10_000,
                    config=RefineConfig(max_seconds=0.05, patience=0, **NO_GATE))
    record = budget.repairs[REFINE_KEY][0]
    assert record["stopped_early"] == "time budget" and 0 < record["iterations"] < 10_000
    now = refine(random_predictor, start, iterations=50, should_stop=lambda: True)
    assert now.repairs[REFINE_KEY][0]["iterations"] == 0
    np.testing.assert_array_equal(now.coeffs, start.coeffs)
    assert out is not start and start.repairs == {}, "the input prediction is left alone"


def test_refine_keeps_the_repairs_and_timings(random_predictor, sampled_bodies):
    front, _ = random_predictor.renderer.render(sampled_bodies[0], body_rows=300)
    pred = random_predictor.predict(front=front)
    out = refine(random_predictor, pred, iterations=3)
    assert out.repairs["front"] == pred.repairs["front"]
    assert {"prepare", "network", REFINE_KEY} <= set(out.timings_ms)


def test_its_adam_steps_as_torch_optim_adam():
    # (refine steps its own Adam: torch.optim's first use imports torch._dynamo, seconds on a small CPU)
    g = torch.Generator().manual_seed(0)
    start = torch.randn(50, generator=g)
    ours, theirs = start.clone().requires_grad_(True), start.clone().requires_grad_(True)
    opt_ours, opt_theirs = _Adam(ours, 0.05), torch.optim.Adam([theirs], lr=0.05)
    target = torch.randn(50, generator=g)
    for _ in range(40):
        for w, opt in ((ours, opt_ours), (theirs, opt_theirs)):
            opt.zero_grad()
            ((w - target) ** 4).sum().backward()
            opt.step()
    torch.testing.assert_close(ours.detach(), theirs.detach(), rtol=0, atol=1e-7)
    assert (ours.detach() - start).abs().mean() > 0.1  # (it moved)


def test_refine_needs_input_masks(random_predictor):
    bare = random_predictor.from_coeffs(np.zeros(50, np.float32))
    with pytest.raises(ShapeMaskError, match="no input masks"):
        refine(random_predictor, bare)


# ------------------------------------------------------------ trained networks
def test_trained_reconstruction_beats_the_mean_body_and_refinement_does_not_hurt(trained_predictor):
    p = trained_predictor
    space = p.space
    coeffs = space.sample(4, np.random.default_rng(20261214))
    errors = {"mean": [], "predicted": [], "refined": []}
    for c in coeffs:
        v = space.to_vertices(c)
        front, lateral = p.renderer.render(v, body_rows=400)
        pred = p.predict(front=front, lateral=lateral)
        out = refine(p, pred)
        errors["mean"].append(vertex_error_mm(space.mean, v).mean())
        errors["predicted"].append(vertex_error_mm(pred.vertices, v).mean())
        errors["refined"].append(vertex_error_mm(out.vertices, v).mean())
    mean = {k: float(np.mean(e)) for k, e in errors.items()}
    assert mean["predicted"] < mean["mean"], mean
    assert mean["refined"] <= mean["predicted"] + 0.25, mean


@pytest.mark.parametrize("bad", [{"band_every": 0}, {"nearest_every": 0}, {"target_upsample": 0},
                                 {"lr": float("nan")}, {"max_seconds": -1}, {"band_every": 7},
                                 {"band_every": 10.5}, {"patience": True}, {"min_start_iou": 7.0},
                                 {"chamfer_to": "faces"}])
def test_a_config_that_cannot_work_is_refused_when_made(bad):
    """(It divided by zero, or crashed on mismatched band sizes, some steps into a refinement.)"""
    with pytest.raises(ShapeMaskError, match="RefineConfig"):
        RefineConfig(**bad)


def test_a_config_of_numpy_numbers_is_taken():
    cfg = RefineConfig(lr=np.float32(0.05), patience=np.int64(3), min_iou_gain=-1.0)
    assert cfg.patience == 3
