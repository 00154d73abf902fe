"""The shipped weights load and beat the mean body on stored held-out test masks."""

import numpy as np
import pytest

from shapemask_studio.core.body_space import MM_PER_UNIT
from shapemask_studio.core.inference import Predictor
from shapemask_studio.core.nets import Int8Linear, int8_linear_available
from shapemask_studio.core.resources import resource_path


@pytest.fixture(scope="module")
def samples():
    z = np.load(resource_path("samples", "realworld_samples.npz"))
    h, w = z["shape"]
    unpack = lambda a: np.unpackbits(a, axis=-1)[..., :w].astype(bool)
    return unpack(z["front"]), unpack(z["lateral"]), z["vertices"].astype(np.float32)


def test_shipped_weights_beat_the_mean_body(samples):
    p = Predictor.load()
    fronts, lats, verts = samples
    base = np.linalg.norm(p.space.mean[None] - verts, axis=-1).mean(axis=1) * MM_PER_UNIT
    for net, kw in (("joint", lambda i: dict(front=fronts[i], lateral=lats[i])),
                    ("frontal", lambda i: dict(front=fronts[i])), ("lateral", lambda i: dict(lateral=lats[i]))):
        err = []
        for i in range(len(verts)):
            r = p.predict(**kw(i), render=False)
            assert r.net == net
            err.append(np.linalg.norm(r.vertices - verts[i], axis=1).mean() * MM_PER_UNIT)
        err = np.array(err)
        assert err.mean() < 0.8 * base.mean(), (net, err.mean(), base.mean())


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
        assert any(isinstance(m, Int8Linear) for m in fast.joint.modules())
    diffs = []
    for i in range(min(8, len(fronts))):
        a = exact.predict(front=fronts[i], lateral=lats[i], render=False).vertices
        b = fast.predict(front=fronts[i], lateral=lats[i], render=False).vertices
        diffs.append(np.linalg.norm(a - b, axis=1).mean() * MM_PER_UNIT)
    assert 0.0 < np.mean(diffs) < 1.0, diffs
