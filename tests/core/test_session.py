"""Session files: round trip, and every kind of bad file gives a ShapeMaskError (never a crash)."""

from __future__ import annotations

import io
import json
import struct
import zipfile

import numpy as np
import pytest

from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.session import (
    HEADER_NAME,
    SESSION_FORMAT,
    SESSION_VERSION,
    SessionState,
    SubjectState,
    load_session,
    save_session,
)


def _state(shape=(256, 256), rng=None) -> SessionState:
    rng = rng or np.random.default_rng(0)
    subjects = {n: SubjectState(rng.random(shape) > 0.5, rng.random(shape) > 0.7, f"Subject {n}") for n in "AB"}
    return SessionState(subjects, active="B", settings={"radius_px": 7.5, "mirror": True, "net": "auto"},
                        reference_coeffs=np.linspace(-1, 1, 50).astype(np.float32))


def test_round_trip():
    st = _state()
    back = load_session(save_session(st))
    assert list(back.subjects) == ["A", "B"] and back.active == "B"
    for n in "AB":
        assert np.array_equal(back.subjects[n].front, st.subjects[n].front)
        assert np.array_equal(back.subjects[n].lateral, st.subjects[n].lateral)
        assert back.subjects[n].front.dtype == bool
    assert back.settings == st.settings and back.subjects["A"].label == "Subject A"
    np.testing.assert_array_equal(back.reference_coeffs, st.reference_coeffs)


def test_empty_and_other_sizes():
    st = SessionState({"A": SubjectState(np.zeros((128, 96), bool), np.zeros((128, 96), bool))})
    back = load_session(save_session(st))
    assert back.is_empty() and back.mask_shape == (128, 96) and back.reference_coeffs is None


def _rewrite(data: bytes, header_fn=None, drop=None, replace=None) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for name in src.namelist():
            if name == drop:
                continue
            content = src.read(name)
            if name == HEADER_NAME and header_fn:
                h = json.loads(content)
                header_fn(h)
                content = json.dumps(h).encode()
            if replace and name in replace:
                content = replace[name]
            zf.writestr(name, content)
    return out.getvalue()


def _bad_png(shape):
    import cv2

    return cv2.imencode(".png", np.zeros(shape, np.uint8))[1].tobytes()


def _other_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("x.txt", "x")
    return buf.getvalue()


GOOD = save_session(_state((128, 128)))
BAD = {
    "empty": b"",
    "text": b"hello, not a session",
    "truncated": GOOD[: len(GOOD) // 2],
    "other zip": _other_zip(),
    "bad json": _rewrite(GOOD, replace={HEADER_NAME: b"{not json"}),
    "wrong format": _rewrite(GOOD, lambda h: h.update(format="something-else")),
    "newer version": _rewrite(GOOD, lambda h: h.update(version=SESSION_VERSION + 1)),
    "no version": _rewrite(GOOD, lambda h: h.pop("version")),
    "bad shape": _rewrite(GOOD, lambda h: h.update(mask_shape=[5, 5])),
    "huge shape": _rewrite(GOOD, lambda h: h.update(mask_shape=[100000, 100000])),
    "shape mismatch": _rewrite(GOOD, lambda h: h.update(mask_shape=[256, 256])),
    "png size": _rewrite(GOOD, replace={"masks/A_front.png": _bad_png((64, 64))}),
    "not png": _rewrite(GOOD, replace={"masks/A_front.png": b"GIF89a....................."}),
    "corrupt png": _rewrite(GOOD, replace={"masks/A_front.png": _bad_png((128, 128))[:40]}),
    "missing mask": _rewrite(GOOD, drop="masks/B_lateral.png"),
    "no subjects": _rewrite(GOOD, lambda h: h.update(subjects=[])),
    "bad subject": _rewrite(GOOD, lambda h: h.update(subjects=["A"])),
    "bad reference": _rewrite(GOOD, lambda h: h.update(reference_coeffs=["x"])),
    "nan reference": _rewrite(GOOD, lambda h: h.update(reference_coeffs=[float("nan")])),
    "huge reference": _rewrite(GOOD, lambda h: h.update(reference_coeffs=[10 ** 400])),
    "reference past float32": _rewrite(GOOD, lambda h: h.update(reference_coeffs=[1e39])),
    # (numpy takes a flag for 1.0 and parses strings of digits: neither is a body's coefficients)
    "flag reference": _rewrite(GOOD, lambda h: h.update(reference_coeffs=True)),
    "flags in the reference": _rewrite(GOOD, lambda h: h.update(reference_coeffs=[True, 0.5])),
    "digits as strings": _rewrite(GOOD, lambda h: h.update(reference_coeffs=["1", "2"])),
    "a number, not a list": _rewrite(GOOD, lambda h: h.update(reference_coeffs=0.5)),
    "integer past the digit limit": _rewrite(GOOD, replace={HEADER_NAME: json.dumps(
        {**json.loads(zipfile.ZipFile(io.BytesIO(GOOD)).read(HEADER_NAME)), "x": 0}).replace(
        '"x": 0', '"x": ' + "9" * 5000).encode()}),
}


def _damaged_header_streams(data: bytes) -> list[bytes]:
    """Copies of a session whose compressed header has one byte flipped, at several places."""
    info = zipfile.ZipFile(io.BytesIO(data)).getinfo(HEADER_NAME)
    assert info.compress_type == zipfile.ZIP_DEFLATED
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26:info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    out = []
    for at in range(start + 2, start + info.compress_size - 2, max(1, info.compress_size // 12)):
        damaged = bytearray(data)
        damaged[at] ^= 0xFF
        out.append(bytes(damaged))
    return out


BAD["header nested past the recursion limit"] = _rewrite(GOOD, replace={HEADER_NAME: b"[" * 200_000})
BAD["foreign subject name"] = _rewrite(GOOD, lambda h: h["subjects"][0].update(name="Alice Smith"))
for _i, _damaged in enumerate(_damaged_header_streams(GOOD)):
    BAD[f"damaged header stream {_i}"] = _damaged


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_raise_shapemask_error(name):
    with pytest.raises(ShapeMaskError) as exc:
        load_session(BAD[name])
    assert str(exc.value)


def test_messages_say_what_is_wrong():
    with pytest.raises(ShapeMaskError, match="not a ShapeMask session"):
        load_session(BAD["text"])
    with pytest.raises(ShapeMaskError, match="newer"):
        load_session(BAD["newer version"])
    with pytest.raises(ShapeMaskError, match="px"):
        load_session(BAD["png size"])


def test_an_archive_of_many_files_is_refused_before_its_list_is_read():
    """A zip of 100,000 files (a session holds 17 at most) is refused by the count in its end record: reading
    its list took seconds. A session with a few files more than its own (a note added by hand) still loads."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(HEADER_NAME, zipfile.ZipFile(io.BytesIO(GOOD)).read(HEADER_NAME))
        for i in range(100_000):
            zf.writestr(f"x{i}", b"")
    with pytest.raises(ShapeMaskError, match="holds more than 256 files"):
        load_session(buf.getvalue())
    buf = io.BytesIO(GOOD)
    with zipfile.ZipFile(buf, "a") as zf:
        for i in range(20):
            zf.writestr(f"notes/{i}.txt", b"a note")
    assert set(load_session(buf.getvalue()).subjects) == {"A", "B"}


def test_header_keys():
    h = json.loads(zipfile.ZipFile(io.BytesIO(GOOD)).read(HEADER_NAME))
    assert h["format"] == SESSION_FORMAT and h["version"] == SESSION_VERSION
    assert h["mask_shape"] == [128, 128] and {s["name"] for s in h["subjects"]} == {"A", "B"}


def test_save_refuses_bad_states():
    m = np.zeros((128, 128), bool)
    with pytest.raises(ShapeMaskError):
        save_session(SessionState({}))
    with pytest.raises(ShapeMaskError):
        save_session(SessionState({"A": SubjectState(m, np.zeros((64, 64), bool))}))
    with pytest.raises(ShapeMaskError):
        save_session(SessionState({"A": SubjectState(m, m)}, active="C"))
    with pytest.raises(ShapeMaskError):
        save_session(SessionState({"A": SubjectState(m, m)}, settings={"x": object()}))
    with pytest.raises(ShapeMaskError):
        save_session(SessionState({"A/../x": SubjectState(m, m)}, active="A/../x"))


def test_settings_that_no_setting_can_be_are_left_out():
    """Settings from another program or edited by hand: a list, a table in a table or with a list, an integer
    past a float's range or a non-finite number are left out (the app checks each setting it knows); plain
    values stay, and tables of them (each subject's stature)."""
    odd = {"radius_px": 10 ** 400, "lateral_layout": [], "net": {"x": {"y": 1}}, "side_layout": {"x": [1]},
           "tool": "eraser", "mirror": True, "height_cm": 172.5, "scan": None, "statures": {"A": 160, "B": 182.5}}
    state = load_session(_rewrite(GOOD, lambda h: h.update(settings=odd)))
    assert state.settings == {"tool": "eraser", "mirror": True, "height_cm": 172.5, "scan": None,
                              "statures": {"A": 160, "B": 182.5}}


@pytest.mark.parametrize("active", [["A"], {"A": 1}, 3, None, "Z"])
def test_an_odd_active_subject_falls_back_to_the_first(active):
    """A session whose "active" is not one of its subjects' names (another tool's, hand-edited) opens on the
    first subject; it is not an error and never a TypeError."""
    state = load_session(_rewrite(GOOD, lambda h: h.update(active=active)))
    assert state.active == next(iter(state.subjects))
