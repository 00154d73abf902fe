"""The shipped weights load and beat the mean body on stored held-out test masks."""

import numpy as np
import pytest
import torch

from shapemask_studio.core.body_space import MM_PER_UNIT
from shapemask_studio.core.inference import Predictor, ViewCache
from shapemask_studio.core.nets import Int8Linear, int8_linear_available
from shapemask_studio.core.resources import resource_path


@pytest.fixture(scope="module")
def samples():
    z = np.load(resource_path("samples", "realworld_samples.npz"))
    h, w = z["shape"]
    unpack = lambda a: np.unpackbits(a, axis=-1)[..., :w].astype(bool)
    return unpack(z["front"]), unpack(z["lateral"]), z["vertices"].astype(np.float32)


#: mean vertex error (mm at 1.70 m) the shipped weights must stay under on the ten sample bodies: v18 is at
#: 4.5 (joint), 11.9 (frontal), 16.5 (lateral) there, the mean body at 31; the bounds leave a retrain as good
#: some room, and catch one that is much worse (a net 4 times worse passed the old bound, 0.8 x the mean body's)
SAMPLE_ERROR_BOUNDS_MM = {"joint": 6.5, "frontal": 14.0, "lateral": 19.0}


def test_shipped_weights_are_as_accurate_as_shipped(samples):
    p = Predictor.load()
    fronts, lats, verts = samples
    base = np.linalg.norm(p.space.mean[None] - verts, axis=-1).mean(axis=1) * MM_PER_UNIT
    means = {}
    for net, kw in (("joint", lambda i: dict(front=fronts[i], lateral=lats[i])),
                    ("frontal", lambda i: dict(front=fronts[i])), ("lateral", lambda i: dict(lateral=lats[i]))):
        err = []
        for i in range(len(verts)):
            r = p.predict(**kw(i), render=False)
            assert r.net == net
            err.append(np.linalg.norm(r.vertices - verts[i], axis=1).mean() * MM_PER_UNIT)
        means[net] = float(np.mean(err))
        assert means[net] < min(SAMPLE_ERROR_BOUNDS_MM[net], 0.8 * base.mean()), (net, means[net], base.mean())
    assert means["joint"] < min(means["frontal"], means["lateral"]), means


def test_sample_pngs_reconstruct(tmp_path):
    p = Predictor.load()
    r = p.predict(front=resource_path("samples", "front_0.png"), lateral=resource_path("samples", "lateral_0.png"))
    assert r.net == "joint" and r.iou["front"] > 0.8 and r.iou["lateral"] > 0.8


def test_the_fast_path_gives_nearly_the_fp32_body(samples, monkeypatch):
    """bf16 convolutions and int8 fully connected weights (where the CPU has bf16 units) move a
    vertex by well under a millimetre on average: small beside the networks' ~10 mm error."""
    fronts, lats, _ = samples
    monkeypatch.setenv("SHAPEMASK_BF16", "0")
    exact = Predictor.load()
    assert exact.info["convs"] == "fp32" and exact.info["fully_connected"] == "fp32"
    monkeypatch.setenv("SHAPEMASK_BF16", "1")
    fast = Predictor.load()
    assert fast.info["convs"] == "bf16"
    if int8_linear_available():
        assert fast.info["fully_connected"] == "int8 weights"
        assert any(isinstance(m, Int8Linear) for m in fast.frontal.modules())
        # (a linear joint head, JointArgs.linear, stays fp32; its residual MLP, JointArgs.residual, does not)
        a = fast.joint.args
        assert any(isinstance(m, Int8Linear) for m in fast.joint.modules()) == (not a.linear or bool(a.residual))
        if a.linear:
            assert type(fast.joint.fc) is torch.nn.Linear
    diffs = []
    for i in range(min(8, len(fronts))):
        a = exact.predict(front=fronts[i], lateral=lats[i], render=False).vertices
        b = fast.predict(front=fronts[i], lateral=lats[i], render=False).vertices
        diffs.append(np.linalg.norm(a - b, axis=1).mean() * MM_PER_UNIT)
    assert 0.0 < np.mean(diffs) < 1.0, diffs


def test_frozen_branches_give_nearly_the_same_body(samples):
    fronts, lats, _ = samples
    modules, frozen = Predictor.load(), Predictor.load(freeze=True)
    assert modules.info["branches"] == "modules" and frozen.info["branches"] == "frozen TorchScript"
    for i in range(min(4, len(fronts))):
        a = modules.predict(front=fronts[i], lateral=lats[i], render=False)
        b = frozen.predict(front=fronts[i], lateral=lats[i], render=False)
        assert np.linalg.norm(a.vertices - b.vertices, axis=1).mean() * MM_PER_UNIT < 0.5
        c = frozen.predict(front=fronts[i], render=False)  # a single view, another net
        assert c.net == "frontal" and np.isfinite(c.vertices).all()


def test_a_view_cache_reuses_the_unchanged_view_and_gives_the_same_body(samples):
    """As in the app: a stroke changes one view; the other view's input and descriptor are reused."""
    p = Predictor.load()
    fronts, lats, _ = samples
    cache = ViewCache()
    first = p.predict(front=fronts[0], lateral=lats[0], render=False, cache=cache)
    assert first.reused == ()
    stroke = fronts[0].copy()
    rows = np.flatnonzero(stroke.any(axis=1))
    r = rows[len(rows) // 2]
    edge = np.flatnonzero(stroke[r])[-1]
    stroke[r - 6:r + 6, edge:edge + 5] = True  # a bump on the frontal outline
    # The joint head reads the views' profiles: the cache keeps them too, so only the new frontal one is computed.
    assert p.joint.args.profiles
    np.testing.assert_array_equal(cache._views["lateral"][4], p.head_profile(cache._views["lateral"][1]))
    computed = []
    p.head_profile = lambda *a, f=p.head_profile: computed.append(1) or f(*a)
    again = p.predict(front=stroke, lateral=lats[0].copy(), render=False, cache=cache)
    assert again.reused == ("lateral",) and len(computed) == 1
    del p.head_profile
    plain = p.predict(front=stroke, lateral=lats[0], render=False)
    np.testing.assert_array_equal(again.coeffs, plain.coeffs)
    assert not np.array_equal(again.coeffs, first.coeffs)  # the changed view was run again
    # Single-view nets use the cached descriptor too; another view's mask is never taken for it.
    single = p.predict(lateral=lats[0], render=False, cache=cache)
    assert single.reused == ("lateral",) and single.net == "lateral"
    np.testing.assert_array_equal(single.coeffs, p.predict(lateral=lats[0], render=False).coeffs)
    other = p.predict(front=fronts[1], lateral=lats[1], render=False, cache=cache)
    assert other.reused == ()
    # A view cached by LateralNet: with a readout (v12) it read the view's profiles, which the joint head
    # then reuses; without one there are none, and the joint head computes them; the same body either way.
    fresh = ViewCache()
    p.predict(lateral=lats[1], render=False, cache=fresh)
    kept = fresh._views["lateral"][4]
    assert (kept is not None) == p.lateral.args.readout
    for entry in (fresh._views["lateral"], fresh._views["lateral"][:4] + (None,)):
        fresh._views["lateral"] = entry
        fresh._views.pop("front", None)
        computed.clear()
        p.head_profile = lambda *a, f=p.head_profile: computed.append(1) or f(*a)
        both = p.predict(front=fronts[1], lateral=lats[1], render=False, cache=fresh)
        del p.head_profile
        assert both.reused == ("lateral",) and len(computed) == (1 if entry[4] is not None else 2)
        np.testing.assert_array_equal(both.coeffs, other.coeffs)
    # A cache belongs to one Predictor: another one (e.g. reloaded weights) starts it afresh.
    q = Predictor.load()
    assert q.predict(front=fronts[1], lateral=lats[1], render=False, cache=cache).reused == ()


def test_should_stop_ends_a_prediction_between_stages(samples):
    p = Predictor.load(parallel_views=False)
    fronts, lats, _ = samples
    polls = []
    assert p.predict(front=fronts[0], lateral=lats[0], should_stop=lambda: polls.append(1) or len(polls) > 1) is None
    assert len(polls) == 2  # stopped inside the frontal trunk, after its first stage
    p.parallel_views = True  # each view's trunk polls on its own thread: the first "stop" ends both
    polls.clear()
    assert p.predict(front=fronts[0], lateral=lats[0], should_stop=lambda: polls.append(1) or len(polls) > 1) is None
    assert len(polls) <= 3
    r = p.predict(front=fronts[0], lateral=lats[0], render=False, should_stop=lambda: False)
    assert r is not None and r.net == "joint"


def test_views_side_by_side_give_the_same_result_and_errors(samples):
    """Predictor.parallel_views works on the lateral view on a second thread: the same bodies,
    own masks, IoU and repairs as one view after the other, and the same error first."""
    from shapemask_studio.core.errors import ShapeMaskError

    fronts, lats, _ = samples
    serial, parallel = Predictor.load(parallel_views=False), Predictor.load(parallel_views=True)
    for i in range(min(3, len(fronts))):
        a = serial.predict(front=fronts[i], lateral=lats[i])
        b = parallel.predict(front=fronts[i], lateral=lats[i])
        np.testing.assert_array_equal(a.coeffs, b.coeffs)
        for view in ("front", "lateral"):
            np.testing.assert_array_equal(a.masks[view], b.masks[view])
            np.testing.assert_array_equal(a.inputs[view], b.inputs[view])
        assert a.iou == b.iou and a.repairs == b.repairs
    one = parallel.predict(front=fronts[0])  # one mask: the ghost of the other view is still drawn
    assert one.net == "frontal" and set(one.masks) == {"front", "lateral"}
    empty = np.zeros_like(lats[0])
    for p in (serial, parallel):
        with pytest.raises(ShapeMaskError, match="lateral mask is empty"):
            p.predict(front=fronts[0], lateral=empty)
        with pytest.raises(ShapeMaskError, match="front mask is empty"):  # the frontal view's error first
            p.predict(front=np.zeros_like(fronts[0]), lateral=empty)
    assert parallel.predict(front=fronts[1], lateral=lats[1]).net == "joint"  # usable after an error


def test_a_frozen_frontal_branch_reads_the_mask_and_its_mirror_image_side_by_side(samples):
    """With only the frontal branch to run (a frontal mask alone, or a frontal stroke beside a cached
    lateral view), a frozen branch reads the mask on the calling thread and its mirror image on the
    second: the same bodies to the bit as the two readings one after the other, and a stop ends both."""
    fronts, lats, _ = samples
    serial = Predictor.load(freeze=True, parallel_views=False)
    parallel = Predictor.load(freeze=True, parallel_views=True)
    assert serial.frontal._frozen is not None and parallel._reads_halves_apart()
    assert not serial._reads_halves_apart() and not Predictor.load(parallel_views=True)._reads_halves_apart()
    cache_s, cache_p = ViewCache(), ViewCache()
    for i in range(min(3, len(fronts))):
        a, b = serial.predict(front=fronts[i], render=False), parallel.predict(front=fronts[i], render=False)
        np.testing.assert_array_equal(a.coeffs, b.coeffs)
        assert parallel._second._thread is not None  # the mirror image was read on the second thread
        for p, cache in ((serial, cache_s), (parallel, cache_p)):
            p.predict(front=fronts[i], lateral=lats[i], cache=cache, render=False)
        stroke = fronts[(i + 1) % len(fronts)]  # a frontal stroke: the lateral view comes from the cache
        a = serial.predict(front=stroke, lateral=lats[i], cache=cache_s, render=False)
        b = parallel.predict(front=stroke, lateral=lats[i], cache=cache_p, render=False)
        assert a.reused == b.reused == ("lateral",)
        np.testing.assert_array_equal(a.coeffs, b.coeffs)
        np.testing.assert_array_equal(cache_s._views["front"][3], cache_p._views["front"][3])
    # one call's choice over the predictor's (Predictor.predict's ``parallel``): the same body either way
    one = Predictor.load(freeze=True, parallel_views=True)
    a = one.predict(front=fronts[0], render=False, parallel=False)
    assert one._second._thread is None  # this call read both on the calling thread
    np.testing.assert_array_equal(a.coeffs, serial.predict(front=fronts[0], render=False, parallel=True).coeffs)
    assert serial._second._thread is not None  # and this one on two
    polls = []
    assert parallel.predict(front=fronts[0], should_stop=lambda: polls.append(1) or len(polls) > 1) is None
    assert len(polls) <= 4  # the poll before the branch, then each reading stops at its first stage
    assert parallel.predict(front=fronts[0], render=False).net == "frontal"  # usable after a stop


def test_views_side_by_side_only_where_torch_runs_on_one_thread(samples):
    import os

    import torch

    fronts, lats, _ = samples
    before = torch.get_num_threads()
    try:
        auto = Predictor.load()
        torch.set_num_threads(2)
        assert not auto.uses_two_threads()  # torch's own threads use the cores
        torch.set_num_threads(1)
        assert auto.uses_two_threads() == (len(os.sched_getaffinity(0)) >= 2)
        auto.parallel_views = True  # forced on, with torch on two threads: the second thread starts here
        torch.set_num_threads(2)
        auto.predict(front=fronts[0], lateral=lats[0])
        assert torch.get_num_threads() == 2  # it leaves the process-wide count as it was
    finally:
        torch.set_num_threads(before)


def test_a_stopped_prediction_keeps_the_views_it_finished(samples):
    fronts, lats, _ = samples
    p = Predictor.load(parallel_views=False)
    cache = ViewCache()
    polls = []
    n_front = 1 + len(p.frontal._stages)  # the poll before the branches, then one after each trunk stage
    stop_in_lateral = lambda: polls.append(1) or len(polls) > n_front
    assert p.predict(front=fronts[2], lateral=lats[2], cache=cache, should_stop=stop_in_lateral) is None
    again = p.predict(front=fronts[2], lateral=lats[2], cache=cache, render=False)
    assert again.reused == ("front",)  # the frontal branch had finished: it is not run again
    np.testing.assert_array_equal(again.coeffs, p.predict(front=fronts[2], lateral=lats[2], render=False).coeffs)


def test_frontal_net_gives_the_mirrored_body_for_a_mirrored_mask(samples):
    """FrontalNet reads the mask and its mirror image (core.nets.front_descriptors) and averages the
    two readings (with a readout, v12, each over both descriptors and the view's profiles): so a frontal
    mask flipped left-right gives the mirrored body, to the mirror's own rounding, and the branch's own
    head over one reading is a worse body than that on these held-out masks."""
    import torch

    p = Predictor.load()
    fronts, _, verts = samples
    err = lambda c, i: np.linalg.norm(p.space.to_vertices(c) - verts[i], axis=1).mean() * MM_PER_UNIT
    both, single = [], []
    for i, f in enumerate(fronts):
        c = p.predict(front=f, render=False).coeffs
        c_flipped = p.predict(front=f[:, ::-1], render=False).coeffs
        np.testing.assert_allclose(p.space.mirror(c_flipped), c, atol=0.02 * p.space.sigma.max())
        d = p.descriptor("front", p.prepare(f, "front")[0], mirror=True)
        assert d.shape == (1, 2 * p.frontal.args.descriptor)
        with torch.inference_mode():
            plain = p.frontal.head(d[:, :d.shape[1] // 2])
        both.append(err(c, i))
        single.append(err((plain * p._sigma).numpy()[0], i))
    assert np.mean(both) < np.mean(single), (np.mean(both), np.mean(single))


def test_a_joint_head_from_before_the_mirrored_front_still_loads_and_predicts(samples, tmp_path):
    """Weights made before ``JointArgs.front_mirror`` (three layers over 2 x 512 inputs, none of the later
    keys) still work: the head reads the unmirrored half of the frontal descriptor, and no profiles."""
    import shutil

    import torch

    from shapemask_studio.core.nets import JointArgs, JointMaskNet

    src = resource_path("weights")
    for name in ("frontal.pt", "lateral.pt"):
        shutil.copyfile(src / name, tmp_path / name)
    ck = torch.load(src / "joint.pt", weights_only=True)
    args = {k: v for k, v in ck["args"].items()
            if k not in ("front_mirror", "profiles", "linear", "outline", "residual")}  # (later keys)
    torch.manual_seed(0)
    old = JointMaskNet(JointArgs(**args)).eval()
    torch.save({**ck, "args": args, "state_dict": old.state_dict()}, tmp_path / "joint.pt")
    p = Predictor.load(tmp_path)
    assert not p.joint.args.front_mirror and p.joint.mlp[0].in_features == 2 * p.frontal.args.descriptor
    fronts, lats, _ = samples
    r = p.predict(front=fronts[0], lateral=lats[0], render=False)
    d_front = p.descriptor("front", r.inputs["front"])
    d_lat = p.descriptor("lateral", r.inputs["lateral"])
    with torch.inference_mode():
        expected = (p.joint(d_front[:, :p.frontal.args.descriptor], d_lat) * p._sigma).numpy()[0]
    np.testing.assert_allclose(r.coeffs, expected, rtol=1e-5, atol=1e-5)
    # Such a head needs no mirrored reading: the cached frontal descriptor lacks it, so FrontalNet
    # (which reads the mirror image) runs the frontal branch again, to the same body as without a cache.
    cache = ViewCache()
    p.predict(front=fronts[3], lateral=lats[3], cache=cache, render=False)
    assert cache._views["front"][3].shape[1] == p.frontal.args.descriptor
    alone = p.predict(front=fronts[3], cache=cache, render=False)
    assert alone.reused == ()
    np.testing.assert_array_equal(alone.coeffs, p.predict(front=fronts[3], render=False).coeffs)


def test_a_v10_joint_head_without_outlines_still_loads_and_predicts(samples, tmp_path):
    """Weights made before ``JointArgs.outline`` (the v10 head: profiles, one layer, no ``outline`` key)
    still work: the head reads the 384-wide profiles only."""
    import shutil

    import torch

    from shapemask_studio.core.nets import PROFILE, JointArgs, JointMaskNet, mask_profiles

    src = resource_path("weights")
    for name in ("frontal.pt", "lateral.pt"):
        shutil.copyfile(src / name, tmp_path / name)
    ck = torch.load(src / "joint.pt", weights_only=True)
    args = {k: v for k, v in ck["args"].items() if k not in ("outline", "residual")}
    torch.manual_seed(0)
    old = JointMaskNet(JointArgs(**{**args, "profiles": True, "linear": True})).eval()
    torch.save({**ck, "args": {**args, "profiles": True, "linear": True}, "state_dict": old.state_dict()},
               tmp_path / "joint.pt")
    p = Predictor.load(tmp_path)
    assert not p.joint.args.outline and p.joint.fc.in_features == 3 * p.frontal.args.descriptor + 2 * PROFILE
    fronts, lats, _ = samples
    r = p.predict(front=fronts[2], lateral=lats[2], render=False)
    d_front = p.descriptor("front", r.inputs["front"], mirror=True)
    d_lat = p.descriptor("lateral", r.inputs["lateral"])
    with torch.inference_mode():
        prof = [mask_profiles(torch.as_tensor(r.inputs[v])[None]) for v in ("front", "lateral")]
        expected = (p.joint(d_front, d_lat, *prof) * p._sigma).numpy()[0]
    np.testing.assert_allclose(r.coeffs, expected, rtol=1e-5, atol=1e-5)


def test_a_v14_joint_head_without_a_residual_mlp_still_loads_and_predicts(samples, tmp_path):
    """Weights made before ``JointArgs.residual`` (the v14 head: the ridge alone, no ``residual`` key) still
    work: the head predicts through its linear layer alone."""
    import shutil

    from shapemask_studio.core.nets import head_profiles

    src = resource_path("weights")
    for name in ("frontal.pt", "lateral.pt"):
        shutil.copyfile(src / name, tmp_path / name)
    ck = torch.load(src / "joint.pt", weights_only=True)
    args = {k: v for k, v in ck["args"].items() if k != "residual"}
    state = {k: v for k, v in ck["state_dict"].items() if not k.startswith("res.")}
    torch.save({**ck, "args": args, "state_dict": state}, tmp_path / "joint.pt")
    p = Predictor.load(tmp_path)
    assert p.joint.args.residual == 0 and not hasattr(p.joint, "res")
    fronts, lats, _ = samples
    r = p.predict(front=fronts[2], lateral=lats[2], render=False)
    x = {v: r.inputs[v] for v in ("front", "lateral")}
    with torch.inference_mode():
        d_front = p.descriptor("front", x["front"], mirror=True)
        d_lat = p.descriptor("lateral", x["lateral"])
        prof = [head_profiles(torch.as_tensor(x[v])[None], p.joint.args.profile_width) for v in ("front", "lateral")]
        z = p.joint.inputs(d_front, d_lat, *prof)
        expected = (p.joint.fc(z) * p._sigma).numpy()[0]
    np.testing.assert_allclose(r.coeffs, expected, rtol=1e-5, atol=1e-5)
    if ck["args"].get("residual"):  # the shipped head's correction is not zero: its body differs
        shipped = Predictor.load().predict(front=fronts[2], lateral=lats[2], render=False)
        assert not np.allclose(r.coeffs, shipped.coeffs, atol=1e-3)


def test_the_joint_head_reads_the_framed_inputs_profiles(samples):
    """A head with ``JointArgs.profiles`` (the shipped one since v10) reads both framed inputs'
    coverage profiles beside the descriptors, the same in one prediction and in a batch."""
    import torch

    from shapemask_studio.core.nets import head_profiles

    fronts, lats, _ = samples
    p = Predictor.load()
    if not p.joint.args.profiles:
        pytest.skip("the shipped joint head reads no profiles")
    r = p.predict(front=fronts[1], lateral=lats[1], render=False)
    x = {v: r.inputs[v] for v in ("front", "lateral")}
    d_front = p.descriptor("front", x["front"], mirror=p.reads_mirror("joint"))
    d_lat = p.descriptor("lateral", x["lateral"])
    with torch.inference_mode():
        profiles = [head_profiles(torch.as_tensor(x[v])[None], p.joint.args.profile_width) for v in ("front", "lateral")]
        expected = (p.joint(d_front, d_lat, *profiles) * p._sigma).numpy()[0]
        without = (p.joint(d_front, d_lat, *[q * 0 for q in profiles]) * p._sigma).numpy()[0]
    np.testing.assert_allclose(r.coeffs, expected, rtol=1e-5, atol=1e-5)
    assert not np.allclose(r.coeffs, without, atol=1e-2)  # the profiles matter
    batch, _ = p.predict_inputs(np.stack([x["front"]] * 2), np.stack([x["lateral"]] * 2), "joint")
    np.testing.assert_allclose(batch[0], r.coeffs, rtol=1e-4, atol=1e-4)


def test_the_mirror_image_is_read_only_where_a_net_uses_it(samples):
    """A two-mask prediction reads the frontal mask's mirror image only where the joint head was trained
    on it (``JointArgs.front_mirror``, as the shipped head since v9); a descriptor cached without it makes
    FrontalNet run the frontal branch again, and one cached with it serves both nets."""
    fronts, lats, _ = samples
    p = Predictor.load()
    assert p.reads_mirror("frontal") and not p.reads_mirror("lateral")
    assert p.reads_mirror("joint") == p.joint.args.front_mirror
    cache = ViewCache()
    p.predict(front=fronts[3], lateral=lats[3], cache=cache, render=False)
    width = cache._views["front"][3].shape[1]
    assert width == (2 if p.joint.args.front_mirror else 1) * p.frontal.args.descriptor
    alone = p.predict(front=fronts[3], cache=cache, render=False)
    assert alone.reused == (() if width == p.frontal.args.descriptor else ("front",))
    np.testing.assert_array_equal(alone.coeffs, p.predict(front=fronts[3], render=False).coeffs)
    again = p.predict(front=fronts[3], lateral=lats[3], cache=cache, render=False)
    assert again.reused == ("front", "lateral")  # the descriptor with both readings serves the joint head too
