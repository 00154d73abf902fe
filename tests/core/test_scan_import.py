"""Scan import: formats, frame detection and overrides, repairs, masks, alignment, distances, bad files.

The scans are made here from body-space bodies: placed in a file frame (units,
up axis, facing, off-origin), subdivided (another topology), with holes punched
and noise added, written with trimesh.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

from shapemask_studio.core import scan_import
from shapemask_studio.core.errors import Cancelled, ShapeMaskError
from shapemask_studio.core.export import to_canonical
from shapemask_studio.core.inference import Predictor
from shapemask_studio.core.masks import iou
from shapemask_studio.core.nets import Branch, JointMaskNet

HEIGHT_M = 1.75
# Rows: where the canonical X, Y, Z axes point in the file's axes (file = canonical @ M).
FRAMES = {
    ("+z", "-y"): np.eye(3),
    ("+z", "+y"): np.array([[-1, 0, 0], [0, -1, 0], [0, 0, 1.0]]),
    ("+z", "-x"): np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]),
    ("+z", "+x"): np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]]),
    ("+y", "+x"): np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0.0]]),
    ("+y", "+z"): np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]),
    ("+y", "-z"): np.array([[-1, 0, 0], [0, 0, 1], [0, 1, 0.0]]),
}
UNIT_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}


def _turned(deg: float, axis) -> np.ndarray:
    """A rotation by ``deg`` about canonical axis ``axis`` (0, 1, 2, or a vector) (for row vectors: ``p @ R``)."""
    k = np.eye(3)[axis] if np.isscalar(axis) else np.asarray(axis, np.float64) / np.linalg.norm(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    th = np.radians(deg)  # (Rodrigues' formula, transposed for row vectors)
    return (np.eye(3) + np.sin(th) * cross + (1 - np.cos(th)) * cross @ cross).T


def make_scan(space, coeffs, path, unit="mm", up="+y", facing="+x", holes=4, noise_mm=2.0, subdivide=True,
              offset=(310.0, -1200.0, 45.0), seed=0, turn_deg=0.0, lean_deg=0.0, lean_axis=0, vertices=None):
    """Write a scan of a body-space body (or of ``vertices``, canonical, metres); returns its canonical vertices
    (metres) before the file transform (and before the body is turned by ``turn_deg`` about its up axis and
    leant by ``lean_deg`` about ``lean_axis``, by default its left-right one)."""
    rng = np.random.default_rng(seed)
    v = to_canonical(space.to_vertices(coeffs), HEIGHT_M * 100) if vertices is None else vertices
    f = space.faces.astype(np.int64)
    if subdivide:
        v, f = trimesh.remesh.subdivide(v, f)
    for _ in range(holes):
        centre = v[rng.integers(len(v))]
        near = np.linalg.norm(v - centre, axis=1) < 0.03
        f = f[~near[f].any(axis=1)]
    noisy = (v + rng.normal(0, noise_mm / 1000, v.shape)) @ _turned(turn_deg, 2) @ _turned(lean_deg, lean_axis)
    m = FRAMES[(up, facing)]
    assert np.isclose(np.linalg.det(m), 1.0)
    file_v = noisy @ m / UNIT_M[unit] + np.asarray(offset)
    trimesh.Trimesh(file_v, f, process=False).export(str(path))
    return v


@pytest.fixture(scope="module")
def body_coeffs(body_space):
    return body_space.sample(1, np.random.default_rng(3))[0]


@pytest.fixture(scope="module")
def random_predictor(body_space):
    torch.manual_seed(0)
    return Predictor(body_space, Branch(), Branch(), JointMaskNet())


@pytest.fixture(scope="module")
def ply_scan(tmp_path_factory, body_space, body_coeffs):
    path = tmp_path_factory.mktemp("scan") / "person.ply"
    truth = make_scan(body_space, body_coeffs, path)
    return path, truth


def _orientation_error_m(scan, truth_canonical):
    """Mean distance from the scan's canonical vertices to the true body, after matching bounding boxes.

    A right orientation gives the noise (~2 mm), a wrong one several centimetres."""
    def centred(p):
        return p - (p.min(axis=0) + p.max(axis=0)) / 2

    t, s = centred(truth_canonical), centred(scan.vertices)
    return float(cKDTree(t).query(s[::7])[0].mean())


# ------------------------------------------------------------------ frames
@pytest.mark.parametrize("suffix,unit,up,facing", [
    (".ply", "mm", "+y", "+x"),
    (".obj", "cm", "+z", "-x"),
    (".stl", "m", "+y", "-z"),
    (".off", "cm", "+y", "+z"),
    (".glb", "mm", "+z", "+y"),
    (".obj", "m", "+z", "-y"),
])
def test_detects_unit_up_and_facing(tmp_path, body_space, body_coeffs, suffix, unit, up, facing):
    path = tmp_path / f"scan{suffix}"
    truth = make_scan(body_space, body_coeffs, path, unit=unit, up=up, facing=facing, subdivide=suffix != ".glb")
    scan = scan_import.load_scan(path)
    d = scan.detected
    assert (d["unit"], d["up"], d["facing"]) == (unit, up, facing), d
    assert d["unit_source"] == d["up_source"] == "detected"
    assert "turn_deg" not in d and "upright_deg" not in d, "along the file's axes: neither turned nor stood up"
    assert scan.height_m == pytest.approx(HEIGHT_M, abs=0.01)
    assert d["height_m"] == pytest.approx(HEIGHT_M, abs=0.01)
    assert scan.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert _orientation_error_m(scan, truth) < 0.01, "canonical frame: Z up, facing -Y, +X the body's left"


@pytest.mark.parametrize("turn_deg,lean_deg,lean_axis", [(25.0, 0.0, 0), (-40.0, 0.0, 0), (0.0, 12.0, 0),
                                                         (20.0, -10.0, 0), (0.0, 15.0, (1, 1, 0)), (44.0, 0.0, 0)])
def test_a_scan_turned_or_leaning_from_the_files_axes_is_squared_and_stood_up(tmp_path, body_space, body_coeffs,
                                                                              turn_deg, lean_deg, lean_axis):
    """A phone scan comes at any turn about the vertical, often leaning: read along the file's axes, a body
    turned 20 deg fitted with IoU 0.76 / 0.80 and lay 215 mm from the scan at the 95th percentile (45 deg: 0.42 /
    0.52), one leaning 10 deg had a chest of 95.9 cm for 116.8. The facings tried are the turned axes."""
    path = tmp_path / "scan.ply"
    truth = make_scan(body_space, body_coeffs, path, unit="mm", up="+z", facing="-y", turn_deg=turn_deg,
                      lean_deg=lean_deg, lean_axis=lean_axis)
    scan = scan_import.load_scan(path)
    d = scan.detected
    if turn_deg:
        assert abs(abs(d["turn_deg"]) - abs(turn_deg)) < 5, d
        assert any(n.startswith("turned") for n in scan.notices), scan.notices
    if lean_deg:
        assert abs(d["upright_deg"] - abs(lean_deg)) < 5, d
        assert any(n.startswith("stood upright") for n in scan.notices), scan.notices
    assert scan.height_m == pytest.approx(HEIGHT_M, abs=0.03)
    assert _orientation_error_m(scan, truth) < 0.02, "canonical frame: Z up, facing -Y, whatever the turn"
    mesh = trimesh.load(str(path), process=False)  # (the frame maps the file's points onto the scan's)
    in_file = mesh.vertices[np.unique(mesh.faces)][::50]
    # (but for the few that cleaning drops: specks that the holes cut off)
    assert np.mean(cKDTree(scan.vertices).query(scan.from_scan_frame(in_file))[0] < 1e-6) > 0.95
    if lean_deg:  # (a lean about a diagonal is not read as a turn)
        assert "turn_deg" not in d or turn_deg, d


@pytest.mark.parametrize("raised_deg", [45.0, 70.0])
def test_an_up_axis_or_facing_given_is_taken_as_it_is_and_a_raised_arm_is_no_lean(tmp_path, body_space,
                                                                                   body_coeffs, trained_predictor,
                                                                                   raised_deg):
    """One arm raised sideways moves the whole body's principal axis (by 6 to 12 deg at 45 deg, 9 to 24 at 90) and
    turns the line of the shoulders (14 deg at 45): an upright scan was "stood upright" or "turned" askew. And an axis given (--up, --facing; the Scan panel) is the file's, as it is."""
    path = tmp_path / "scan.ply"
    v = to_canonical(body_space.to_vertices(body_coeffs), HEIGHT_M * 100)
    arm = body_space.part_mask("arm_l")
    a = v[arm]
    pivot = np.array([a[a[:, 2] > a[:, 2].max() - 0.05, 0].mean(), a[:, 1].mean(), a[:, 2].max() - 0.03])
    v[arm] = (a - pivot) @ _turned(-raised_deg, 1) + pivot  # (the left arm, +x, raised)
    assert v[arm][:, 2].mean() > a[:, 2].mean() + 0.1
    truth = make_scan(body_space, None, path, unit="mm", up="+z", facing="-y", vertices=v)
    scan = scan_import.load_scan(path)
    assert "upright_deg" not in scan.detected, scan.detected
    # (the shoulders' line, the arm in it, reads as a turn; the networks' fit of the file's axes wins over it)
    if "turn_deg" in scan.detected:
        fitted = scan_import.load_scan(path, predictor=trained_predictor)
        assert "turn_deg" not in fitted.detected and fitted.notices[-1].startswith("read along the file's axes"), \
            fitted.detected
        assert _orientation_error_m(fitted, truth) < 0.01
    make_scan(body_space, body_coeffs, path, unit="mm", up="+z", facing="-y", turn_deg=20.0, lean_deg=14.0)
    for kw in ({"up": "z"}, {"facing": "-y"}):
        given = scan_import.load_scan(path, **kw)
        assert ("upright_deg" in given.detected) is ("up" not in kw), (kw, given.detected)
        assert ("turn_deg" in given.detected) is ("facing" not in kw), (kw, given.detected)


def test_a_gltf_with_its_buffers_beside_it_loads_under_a_name_that_is_not_utf8(tmp_path, body_space, body_coeffs):
    """A .gltf keeps its vertices in .bin files beside it: they are found in its folder, also where its own name
    is not UTF-8 (read through the open file then)."""
    glb = tmp_path / "scan.glb"
    make_scan(body_space, body_coeffs, glb, unit="m", up="+z", facing="-y", subdivide=False, holes=0)
    files = trimesh.load(str(glb), force="mesh", process=False).export(file_type="gltf")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    odd = os.fsdecode(os.fsencode(str(tmp_path)) + b"/caf\xe9.gltf")
    os.replace(tmp_path / "model.gltf", odd)
    assert len(files) > 1 and any(n.endswith(".bin") for n in files)
    scan = scan_import.load_scan(odd)
    assert scan.height_m == pytest.approx(HEIGHT_M, abs=0.01)


def test_a_scan_in_inches_is_a_person_of_its_height(tmp_path, body_space, body_coeffs):
    path = tmp_path / "scan.obj"
    make_scan(body_space, body_coeffs, path, unit="in", up="+z", facing="-y", subdivide=False)
    scan = scan_import.load_scan(path)
    assert scan.detected["unit"] == "in" and scan.height_m == pytest.approx(HEIGHT_M, abs=0.01)
    assert not any("unit" in n for n in scan.notices)


def _t_pose(space, vertices, arm_scale=1.25, lift_deg=60.0):
    """The arms raised about the shoulders towards the horizontal and lengthened: an arm span past the height."""
    v = vertices.copy()
    for name, side in (("arm_l", 1.0), ("arm_r", -1.0)):
        m = space.part_mask(name)
        a = v[m]
        top = a[:, 2].max()
        pivot = np.array([a[a[:, 2] > top - 0.05, 0].mean(), a[:, 1].mean(), top - 0.03])
        th = np.radians(lift_deg) * side
        rot = np.array([[np.cos(th), 0, -np.sin(th)], [0, 1, 0], [np.sin(th), 0, np.cos(th)]])
        v[m] = arm_scale * (a - pivot) @ rot.T + pivot
    return v


@pytest.mark.parametrize("up,facing", [("+z", "-y"), ("+y", "+x"), ("+z", "+x")])
def test_a_t_pose_wider_than_tall_is_stood_up_by_its_spread_not_its_longest_axis(body_space, body_coeffs, up,
                                                                                facing):
    v = _t_pose(body_space, to_canonical(body_space.to_vertices(body_coeffs), HEIGHT_M * 100))
    span, height = np.ptp(v[:, 0]), np.ptp(v[:, 2])
    assert span > 1.05 * height  # the longest axis is the arms'
    file_v = v @ FRAMES[(up, facing)]
    samples, _ = scan_import.sample_surface(file_v, body_space.faces, 20000, seed=0)
    got, info = scan_import.detect_up(samples)
    assert scan_import._axis_name(got) == up and info["up_by"] == "spread", info
    # standing with the arms down: the longest axis, as before
    plain = to_canonical(body_space.to_vertices(body_coeffs), HEIGHT_M * 100) @ FRAMES[(up, facing)]
    got, info = scan_import.detect_up(scan_import.sample_surface(plain, body_space.faces, 20000, seed=0)[0])
    assert scan_import._axis_name(got) == up and info["up_by"] == "extent", info


def test_scan_frame_round_trip(ply_scan):
    path, _ = ply_scan
    scan = scan_import.load_scan(path)
    raw = trimesh.load(str(path), process=False)
    back = scan.to_scan_frame(scan.vertices)
    dist, _ = cKDTree(raw.vertices).query(back)
    assert dist.max() < 1e-6, "canonical vertices map back onto the file's vertices"
    np.testing.assert_allclose(scan.from_scan_frame(back), scan.vertices, atol=1e-9)
    assert np.isclose(np.linalg.det(scan.rotation), 1.0), "a rotation, never a mirror"


def test_loading_stops_between_its_stages_when_asked(ply_scan, random_predictor):
    """The app's worker asks at each stage whether to stop (the window closes): the load raises Cancelled at
    the next stage rather than running on for seconds."""
    path, _ = ply_scan
    for stop_at in (1, 2, 3, 5):
        asked = []

        def should_stop():
            asked.append(True)
            return len(asked) >= stop_at

        with pytest.raises(Cancelled):
            scan_import.load_scan(path, predictor=random_predictor, should_stop=should_stop)
        assert len(asked) == stop_at
    asked = []
    scan_import.load_scan(path, predictor=random_predictor, should_stop=lambda: asked.append(True) or False)
    assert len(asked) == 3 + 4, "after reading, after cleaning, before the facings and before each of the four"


def test_overrides_win(tmp_path, body_space, body_coeffs):
    path = tmp_path / "scan.obj"
    make_scan(body_space, body_coeffs, path, unit="cm", up="+z", facing="-x", subdivide=False)
    scan = scan_import.load_scan(path, unit="cm", up="z", facing="+y")
    d = scan.detected
    assert (d["unit"], d["up"], d["facing"]) == ("cm", "+z", "+y")
    assert d["unit_source"] == d["up_source"] == d["facing_source"] == "given"
    assert scan.height_m == pytest.approx(HEIGHT_M, rel=0.01)


def test_a_given_unit_that_makes_no_person_is_refused_with_the_right_one(tmp_path, body_space, body_coeffs):
    path = tmp_path / "scan.obj"
    make_scan(body_space, body_coeffs, path, unit="cm", up="+z", facing="-x", subdivide=False)
    with pytest.raises(ShapeMaskError, match=r"in the unit given \(mm\) the scan is 0\.1\d+ m tall.*\(cm would make it"):
        scan_import.load_scan(path, unit="mm")


@pytest.mark.parametrize("kwargs,match", [
    ({"unit": "inch"}, "unit"), ({"up": "w"}, "up"), ({"facing": "sideways"}, "facing"),
    ({"up": "z", "facing": "-z"}, "up axis"),
])
def test_bad_overrides_raise(ply_scan, kwargs, match):
    with pytest.raises(ShapeMaskError, match=match):
        scan_import.load_scan(ply_scan[0], **kwargs)


def test_an_implausible_height_is_reported(tmp_path, body_space, body_coeffs):
    path = tmp_path / "tiny.ply"
    make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False)
    mesh = trimesh.load(str(path), process=False)
    trimesh.Trimesh(mesh.vertices * 0.3, mesh.faces, process=False).export(str(path))  # 52 cm tall
    scan = scan_import.load_scan(path)
    assert any("--unit" in n for n in scan.notices)


# ------------------------------------------------------------------ repairs
def test_cleaning_drops_specks_and_merges_split_corners(tmp_path, body_space, body_coeffs):
    path = tmp_path / "specks.stl"  # STL stores each triangle's corners apart
    make_scan(body_space, body_coeffs, path, unit="mm", up="+z", facing="-y", subdivide=False, holes=0)
    mesh = trimesh.load(str(path), process=False)
    speck = trimesh.creation.icosphere(subdivisions=1, radius=8.0)  # 8 mm, far away
    speck.apply_translation(mesh.vertices.mean(axis=0) + [900.0, 0, 0])
    trimesh.util.concatenate([mesh, speck]).export(str(path))
    scan = scan_import.load_scan(path)
    assert any("loose pieces (" in n for n in scan.notices), scan.notices
    assert np.ptp(scan.vertices[:, 0]) < 1.2, "the speck is gone"


def test_a_piece_apart_from_the_body_is_dropped_and_a_hand_cut_off_is_kept(tmp_path, body_space, body_coeffs):
    """A bit of the rig 25 cm over the head, too large to be a speck, would set the scan's height (and the
    body's stature and framing): it is dropped. A hand that a 2 cm gap in the scan cut off stays."""
    path = tmp_path / "rig.ply"
    truth = make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False, holes=0,
                      noise_mm=0.0, offset=(0.0, 0.0, 0.0))
    mesh = trimesh.load(str(path), process=False)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    hand = np.flatnonzero(v[:, 0] == v[:, 0].max())[0]  # the outermost finger tip: cut the hand off
    wrist = np.linalg.norm(v - v[hand], axis=1)
    f = f[~(((wrist > 0.16) & (wrist < 0.18))[f]).any(axis=1)]
    rig = trimesh.creation.box((0.12, 0.12, 0.01))  # 0.4 % of the body's area
    rig.apply_translation([0.0, 0.0, v[:, 2].max() + 0.25])
    trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), rig]).export(str(path))
    scan = scan_import.load_scan(path)
    assert any(n.startswith("dropped 1 loose piece apart from the body (12 faces") for n in scan.notices), \
        scan.notices
    assert abs(scan.height_m - HEIGHT_M) < 0.005, scan.height_m
    kept = np.isin(np.arange(len(v)), f)
    assert np.ptp(scan.vertices[:, 0]) == pytest.approx(np.ptp(v[kept, 0]), abs=1e-6), "the hand is kept"
    assert np.ptp(truth[:, 0]) == pytest.approx(np.ptp(v[:, 0]), abs=1e-6)


def _plain_scan(body_space, body_coeffs, path):
    """A scan of the test body (metres, Z up, facing -Y, no holes or noise) written to ``path`` -> (it loaded,
    its file's vertices, faces)."""
    make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False, holes=0,
              noise_mm=0.0, offset=(0.0, 0.0, 0.0))
    mesh = trimesh.load(str(path), process=False)
    return scan_import.load_scan(path), np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _with_triangles(v, f, points, triangles):
    """A mesh's vertices and faces with ``points`` added and ``triangles`` (indices past ``len(v)`` name them)."""
    return np.vstack([v, points]), np.vstack([f, np.asarray(triangles, np.int64)])


def test_a_spike_triangle_is_dropped_and_a_long_one_within_the_scan_kept(tmp_path, body_space, body_coeffs):
    """One artefact triangle joining the crown to a point 1.5 m over the head made a 3.25 m giant (no unit
    fitted); one 30 cm under the feet turned the body upside down. Each is dropped, with a notice. Long
    triangles within the rest (hand to hand over the crown; a sole's hole filled from a point 1 cm under it)
    stay."""
    path = tmp_path / "spike.ply"
    alone, v, f = _plain_scan(body_space, body_coeffs, path)
    for end, reach_m in ((int(np.argmax(v[:, 2])), 1.5), (int(np.argmin(v[:, 2])), -0.3)):
        beside = next(i for i in f[np.any(f == end, axis=1)][0] if i != end)
        sv, sf = _with_triangles(v, f, [v[end] + [0.0, 0.0, reach_m]], [[end, beside, len(v)]])
        trimesh.Trimesh(sv * 1000.0, sf, process=False).export(str(path))  # (in mm)
        scan = scan_import.load_scan(path)
        spikes = [n for n in scan.notices if "spike" in n]
        assert len(spikes) == 1 and spikes[0].startswith("dropped 1 spike triangle ("), scan.notices
        assert f"reaching {abs(reach_m) * 1000:.3g} file units" in spikes[0]
        assert (scan.detected["unit"], scan.detected["up"]) == ("mm", "+z"), scan.detected
        assert abs(scan.height_m - HEIGHT_M) < 0.005 and len(scan.faces) == len(alone.faces)

    left, right, crown = int(np.argmax(v[:, 0])), int(np.argmin(v[:, 0])), int(np.argmax(v[:, 2]))
    sole = v[:, 2] < v[:, 2].min() + 0.01
    heel, toe = (int(np.flatnonzero(sole)[k]) for k in (np.argmax(v[sole, 1]), np.argmin(v[sole, 1])))
    under = np.append((v[heel, :2] + v[toe, :2]) / 2, v[:, 2].min() - 0.01)
    sv, sf = _with_triangles(v, f, [under], [[left, right, crown], [heel, toe, len(v)]])
    lengths = np.linalg.norm(sv[sf] - sv[np.roll(sf, 1, axis=1)], axis=2)
    assert (lengths[-2:].max(axis=1) > scan_import.SPIKE_EDGE_RATIO * np.median(lengths[:-2])).all()
    trimesh.Trimesh(sv, sf, process=False).export(str(path))
    scan = scan_import.load_scan(path)
    assert not any("spike" in n for n in scan.notices), scan.notices
    assert len(scan.faces) == len(alone.faces) + 2 and scan.height_m == pytest.approx(HEIGHT_M + 0.01, abs=0.005)


def test_a_second_person_in_the_scan_is_dropped_and_a_body_cut_in_two_is_kept(tmp_path, body_space, body_coeffs):
    """Two people side by side, the second a bit smaller: the scan keeps the larger one and says so. A body that
    a missing strip across the waist cut in two large pieces is one figure and stays whole."""
    path = tmp_path / "two.ply"
    alone, v, f = _plain_scan(body_space, body_coeffs, path)
    other = v * 0.9 + [1.2, 0.0, 0.0]  # 1.2 m to the side, 10% smaller
    trimesh.Trimesh(np.vstack([v, other]), np.vstack([f, f + len(v)]), process=False).export(str(path))
    scan = scan_import.load_scan(path)
    assert any(n.startswith("the scan holds 2 separate figures: kept the largest") for n in scan.notices), \
        scan.notices
    assert abs(scan.height_m - HEIGHT_M) < 0.005, scan.height_m
    assert np.ptp(scan.vertices[:, 0]) == pytest.approx(np.ptp(v[:, 0]), abs=1e-6), "only the larger body"
    assert len(scan.faces) == len(alone.faces), "the body keeps the small pieces it keeps alone"

    z = v[:, 2]
    waist = z.min() + 0.55 * np.ptp(z)
    cut = f[~((np.abs(z - waist) < 0.02)[f]).any(axis=1)]  # a 4 cm strip missing all round
    trimesh.Trimesh(v, cut, process=False).export(str(path))
    piece = scan_import.vertex_components(len(v), cut)[cut[:, 0]]
    area = np.bincount(piece, scan_import.face_areas(v, cut))
    assert np.sum(area > 0.2 * area.sum()) == 2, "the strip cuts the body in two large pieces"
    scan = scan_import.load_scan(path)
    assert not any("figures" in n or "apart" in n for n in scan.notices), scan.notices
    assert abs(scan.height_m - HEIGHT_M) < 0.005, scan.height_m


def test_a_floor_under_the_feet_is_dropped(tmp_path, body_space, body_coeffs):
    """A photogrammetry scan holds the floor too (here a 3 x 3 m slab, 2 cm thick, 5 mm under the feet): it is
    flat, so it is dropped, and the body's height, up axis and masks are as without it."""
    path = tmp_path / "floor.ply"
    alone, v, f = _plain_scan(body_space, body_coeffs, path)
    floor = trimesh.creation.box((3.0, 3.0, 0.02))
    floor.apply_translation([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min() - 0.015])
    trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), floor]).export(str(path))
    scan = scan_import.load_scan(path)
    assert any(n.startswith("dropped 1 large flat piece (a floor, a wall: 12 faces)") for n in scan.notices), \
        scan.notices
    assert scan.detected["up"] == "+z" and abs(scan.height_m - HEIGHT_M) < 0.005, scan.detected
    assert len(scan.faces) == len(alone.faces) and scan.notices[1:] == alone.notices


@pytest.mark.parametrize("kind", ["turntable", "huge floor"])
def test_a_turntable_or_a_floor_of_many_times_the_bodys_area_is_dropped(tmp_path, body_space, body_coeffs, kind):
    """A turntable under the feet (a disc 80 cm wide and 2 cm thick: its own spread is 5 % as thin as wide) and
    a floor of 6 x 6 m (more than 19 times the body's area: beside it no piece of the body is a large share of
    the scan's) are flat pieces, dropped; the body is as without them."""
    path = tmp_path / "floor.ply"
    alone, v, f = _plain_scan(body_space, body_coeffs, path)
    if kind == "turntable":
        floor = trimesh.creation.cylinder(radius=0.4, height=0.02, sections=64)
        floor = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(floor.vertices, floor.faces, 0.03))
    else:
        floor = trimesh.creation.box((6.0, 6.0, 0.01))
        floor = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(floor.vertices, floor.faces, 0.3))
    floor.apply_translation([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min() - 0.012])
    trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), floor]).export(str(path))
    scan = scan_import.load_scan(path)
    assert any(n.startswith("dropped 1 large flat piece") for n in scan.notices), scan.notices
    assert scan.detected["up"] == "+z" and abs(scan.height_m - HEIGHT_M) < 0.005, scan.detected
    assert len(scan.faces) == len(alone.faces)


@pytest.mark.parametrize("kind", ["sky dome", "room's box", "low room"])
def test_a_piece_round_the_whole_scene_is_dropped(tmp_path, body_space, body_coeffs, kind):
    """A glTF scene's sky dome (a sphere of 10 m round the body) was kept as the person, the body dropped as a
    speck beside it ("0.2 m tall ... pass --unit"); so was a room's box round it, floor apart."""
    path = tmp_path / "scene.ply"
    alone, v, f = _plain_scan(body_space, body_coeffs, path)
    if kind == "sky dome":
        round_ = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    else:  # (a room's box 6 x 5 x 2.5 m is 0.44 as thick as wide)
        round_ = trimesh.creation.box((5.0, 4.0, 3.0) if kind == "room's box" else (6.0, 5.0, 2.5))
        round_ = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(round_.vertices, round_.faces, 0.5))
    # (the dome centred on the scene, the rooms' floors 10 cm under the feet)
    centre_z = v[:, 2].min() + (1.3 if kind == "sky dome" else round_.extents[2] / 2 - 0.1)
    round_.apply_translation([v[:, 0].mean(), v[:, 1].mean(), centre_z])
    trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), round_]).export(str(path))
    scan = scan_import.load_scan(path)
    assert any(n.startswith("dropped 1 large piece round the whole scene") for n in scan.notices), scan.notices
    assert scan.detected["up"] == "+z" and abs(scan.height_m - HEIGHT_M) < 0.005, scan.detected
    assert len(scan.faces) == len(alone.faces)


def test_a_body_round_its_own_eyes_is_no_room(tmp_path, body_space, body_coeffs):
    """The mesh's eyes are pieces of their own, inside the head: a body cut off at the shins is thick enough and
    twice as long as they, its box round theirs; it was dropped as a room round the scene."""
    path = tmp_path / "cut.ply"
    alone, v, f = _plain_scan(body_space, body_coeffs, path)
    cut = f[(v[f][:, :, 2] > v[:, 2].min() + 0.3).all(axis=1)]
    trimesh.Trimesh(v, cut, process=False).export(str(path))
    scan = scan_import.load_scan(path)
    assert not any("round the whole scene" in n for n in scan.notices), scan.notices
    assert scan.height_m == pytest.approx(HEIGHT_M - 0.3, abs=0.03)
    # Specks near the skin all round it (their mean lies deep in the torso) are no room's contents either (cut at
    # the thighs, the body is as thick as a room: 0.3 of its width).
    cut = f[(v[f][:, :, 2] > v[:, 2].min() + 0.6).all(axis=1)]
    keep = np.unique(cut)
    rng = np.random.default_rng(0)
    specks = [trimesh.creation.icosphere(subdivisions=0, radius=0.004).apply_translation(
        v[i] + 0.02 * rng.standard_normal(3)) for i in rng.choice(keep, 12, replace=False)]
    trimesh.util.concatenate([trimesh.Trimesh(v, cut, process=False), *specks]).export(str(path))
    scan = scan_import.load_scan(path)
    assert not any("round the whole scene" in n for n in scan.notices), scan.notices
    assert scan.height_m == pytest.approx(HEIGHT_M - 0.6, abs=0.03)


def test_a_glbs_texture_bytes_are_its_images_own_views_once_within_its_buffers():
    """Counted once per image that names it, also where the mesh's own accessor reads that view, and past the
    buffers' length, a crafted GLB's "texture" took its size under the limits."""
    doc = {"buffers": [{"byteLength": 1000}],
           "bufferViews": [{"byteLength": 600}, {"byteLength": 300}, {"byteLength": 5000}],
           "accessors": [{"bufferView": 0}], "images": [{"bufferView": 0}, {"bufferView": 1}, {"bufferView": 1}]}
    assert scan_import._glb_image_bytes(doc) == 300
    doc["images"].append({"bufferView": 2})
    assert scan_import._glb_image_bytes(doc) == 1000, "at most the buffers"
    assert scan_import._glb_image_bytes({"images": [{"bufferView": True}], "bufferViews": [{"byteLength": 9}]}) == 0


def test_a_large_piece_apart_is_dropped_and_a_hand_cut_off_twice_is_kept(tmp_path, body_space, body_coeffs):
    """A box of the rig 20 cm over the head, 10 % of the scan's area (too large for a loose piece, too small for
    a second person), would make the body 2 m tall or turn it upside down: it is dropped. A hand that holes cut
    off at the wrist, beside a forearm that another cut off at the elbow, lies near the body through the
    forearm: both stay."""
    path = tmp_path / "rig.ply"
    make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False, holes=0,
              noise_mm=0.0, offset=(0.0, 0.0, 0.0))
    mesh = trimesh.load(str(path), process=False)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    tip = np.linalg.norm(v - v[np.flatnonzero(v[:, 0] == v[:, 0].max())[0]], axis=1)
    f = f[~((((tip > 0.16) & (tip < 0.18)) | ((tip > 0.40) & (tip < 0.42)))[f]).any(axis=1)]
    rig = trimesh.creation.box((0.3, 0.2, 0.1))
    rig = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(rig.vertices, rig.faces, 0.02))
    rig.apply_translation([0.0, 0.0, v[:, 2].max() + 0.25])
    body_area = scan_import.face_areas(v, f).sum()
    assert 0.05 < rig.area / (rig.area + body_area) < 0.2
    trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), rig]).export(str(path))
    scan = scan_import.load_scan(path)
    assert any(n.startswith(f"dropped 1 loose piece apart from the body ({len(rig.faces)} faces") for n in scan.notices), \
        scan.notices
    assert scan.detected["up"] == "+z" and abs(scan.height_m - HEIGHT_M) < 0.005, scan.detected
    kept = np.isin(np.arange(len(v)), f)
    assert np.ptp(scan.vertices[:, 0]) == pytest.approx(np.ptp(v[kept, 0]), abs=1e-6), "the hand is kept"


def test_a_limb_that_a_hole_cuts_through_stays_in_the_masks(tmp_path, body_space, body_coeffs):
    """Holes right round both knees leave the shins apart from the body in the rendered views: they are body
    (the scan's pieces near it were kept), so the masks keep them and the repair says so (as a drawing's repair
    keeps parts that a gap cuts off near the body; it kept the largest part alone)."""
    from shapemask_studio.core.masks import clean_mask, render_view

    path = tmp_path / "knees.ply"
    make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False, holes=0,
              noise_mm=0.0, offset=(0.0, 0.0, 0.0))
    mesh = trimesh.load(str(path), process=False)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    legs = np.isin(body_space.parts, [body_space.part_names.index(n) for n in ("leg_l", "leg_r")])
    knee = legs & (np.abs(v[:, 2] - v[:, 2].min() - 0.27 * np.ptp(v[:, 2])) < 0.012)
    trimesh.Trimesh(v, f[~knee[f].any(axis=1)], process=False).export(str(path))
    scan = scan_import.load_scan(path)
    raw, _ = render_view(scan.vertices, scan.faces, "front", 480, close_profile=False)
    drawing, _ = clean_mask(raw, view="front")
    kept, report = scan_import._clean_scan_view(scan, raw, "front")
    assert [s["parts"] for s in report.steps if s["step"] == "keep_parts"] == [3], report.steps
    rows = np.flatnonzero(kept.any(axis=1))
    assert rows[-1] - rows[0] > 0.97 * raw.shape[0] - 10, "the shins and feet are kept"
    np.testing.assert_array_equal(drawing, kept)


def test_nan_vertices_are_dropped_with_a_notice(tmp_path, body_space, body_coeffs):
    path = tmp_path / "nan.ply"
    make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False, holes=0)
    mesh = trimesh.load(str(path), process=False)
    v = np.array(mesh.vertices)
    v[::500] = np.nan
    trimesh.Trimesh(v, mesh.faces, process=False).export(str(path))
    scan = scan_import.load_scan(path)
    assert np.all(np.isfinite(scan.vertices))
    assert any("non-finite" in n for n in scan.notices)


def test_an_obj_face_naming_a_missing_vertex_is_dropped_not_the_whole_scan(tmp_path, body_space, body_coeffs):
    """trimesh's OBJ reader fails whole on one face index past the vertices: the scan loads without that face
    (and one with a negative index back past the first vertex), and the notice says so."""
    path = tmp_path / "body.obj"
    make_scan(body_space, body_coeffs, path, unit="m", up="+z", facing="-y", subdivide=False, holes=0)
    whole = len(scan_import.load_scan(path).faces)
    lines = path.read_text().splitlines()
    n_vertices = sum(line.startswith("v ") for line in lines)
    faces = [i for i, line in enumerate(lines) if line.startswith("f ")]
    lines[faces[10]] = f"f 1 2 {n_vertices + 5}"
    lines[faces[20]] = f"f -1 -2 -{n_vertices + 1}"
    path.write_text("\n".join(lines) + "\n")
    scan = scan_import.load_scan(path)
    assert any("dropped 2 faces naming a vertex the file does not have" in n for n in scan.notices), scan.notices
    assert whole - 2 <= len(scan.faces) <= whole
    assert 1.5 < scan.height_m < 2.1


@pytest.mark.parametrize("scale", [1e200, 1e-9])
def test_a_scan_in_no_plausible_unit_is_refused_clearly(tmp_path, body_space, body_coeffs, scale):
    """Coordinates so large that its areas overflow (or so small that they vanish) are a clear error, not an
    internal one."""
    made, path = tmp_path / "made.ply", tmp_path / "scaled.obj"  # (OBJ: text, float64, as such files come)
    make_scan(body_space, body_coeffs, made, unit="m", up="+z", facing="-y", subdivide=False, holes=0)
    mesh = trimesh.load(str(made), process=False)
    trimesh.Trimesh(np.array(mesh.vertices) * scale, mesh.faces, process=False).export(str(path))
    with pytest.raises(ShapeMaskError, match="check the file's scale"):
        scan_import.load_scan(path)


def test_huge_scans_are_decimated(tmp_path, body_space, body_coeffs, monkeypatch):
    path = tmp_path / "big.ply"
    make_scan(body_space, body_coeffs, path, unit="mm", up="+y", facing="+x")
    monkeypatch.setattr(scan_import, "MAX_FACES", 40_000)
    monkeypatch.setattr(scan_import, "DECIMATE_TO_FACES", 20_000)
    scan = scan_import.load_scan(path)
    assert len(scan.faces) < 30_000
    assert any("decimated" in n for n in scan.notices)
    assert (scan.detected["unit"], scan.detected["up"], scan.detected["facing"]) == ("mm", "+y", "+x")


def test_cluster_decimate_keeps_the_shape():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    v, f = scan_import.cluster_decimate(np.asarray(mesh.vertices), np.asarray(mesh.faces), 2000)
    assert 500 < len(f) < 2600 and f.max() < len(v)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=0.03)


# ------------------------------------------------------------------ masks
def test_scan_masks_match_the_bodys_own(ply_scan, random_predictor, body_space, body_coeffs):
    scan = scan_import.load_scan(ply_scan[0])
    masks = scan_import.scan_masks(scan, random_predictor)
    assert masks.front.shape == masks.lateral.shape == (128, 128) and masks.front.dtype == np.float32
    assert masks.front_raw.dtype == bool and masks.front_clean.dtype == bool
    truth_front, truth_lateral = random_predictor.renderer.masks(body_space.to_vertices(body_coeffs))
    assert iou(masks.front, truth_front) > 0.93
    assert iou(masks.lateral, truth_lateral) > 0.88, "arms and right leg removed, profile closed"
    steps = {s["step"] for s in masks.repairs["front"] + masks.repairs["lateral"]}
    assert "fill_holes" in steps, "the removed arm leaves holes that are filled and reported"
    assert masks.detected["lateral_removed_faces"] > 0


def test_scan_masks_for_networks_of_the_whole_lateral_layout_keep_every_face(ply_scan, body_space, body_coeffs):
    whole = Predictor(body_space, Branch(), Branch(), JointMaskNet(), lateral_layout="whole")
    scan = scan_import.load_scan(ply_scan[0])
    masks = scan_import.scan_masks(scan, whole)
    truth_front, truth_lateral = whole.renderer.masks(body_space.to_vertices(body_coeffs))
    assert iou(masks.front, truth_front) > 0.93
    assert iou(masks.lateral, truth_lateral) > 0.93, "the whole side silhouette, arms included"
    assert masks.detected["lateral_removed_faces"] == 0 and masks.detected["lateral_faces"] == len(scan.faces)
    paper_lateral = Predictor(body_space, Branch(), Branch(), JointMaskNet()).renderer.masks(
        body_space.to_vertices(body_coeffs))[1]
    assert iou(masks.lateral, paper_lateral) < iou(masks.lateral, truth_lateral)


def test_fit_and_distance_to_the_scan(ply_scan, random_predictor, body_coeffs):
    scan = scan_import.load_scan(ply_scan[0])
    true = random_predictor.from_coeffs(body_coeffs, "truth", render=False)
    body = scan_import.fit_to_scan(true, scan)
    assert body.shape == (13718, 3)
    d = scan_import.distance_to_scan(body, scan)
    stats = scan_import.distance_stats(d)
    assert stats["mean_mm"] < 4.0 and stats["p95_mm"] < 10.0, stats
    moved = scan_import.distance_to_scan(body + [0.0, 0.05, 0.0], scan)
    assert moved.mean() > 5 * d.mean()
    # The body written back in the file's frame overlays the file's vertices.
    raw = trimesh.load(str(ply_scan[0]), process=False)
    in_file = scan.to_scan_frame(body)
    assert np.median(cKDTree(raw.vertices).query(in_file)[0]) < 10.0  # mm


def test_a_body_far_from_a_cut_off_scan_is_warned_about(tmp_path, ply_scan, random_predictor, body_space,
                                                          body_coeffs):
    """A scan with its feet cut off is as tall as what is left: the body, placed to that height, lies 10 cm
    from it in places (p95), which the masks' fit did not show. Warned about, saying to give the stature
    unless given; a body on a whole scan is not."""
    true = random_predictor.from_coeffs(body_coeffs, "truth", render=False)
    whole = scan_import.load_scan(ply_scan[0])
    assert scan_import.distance_warning(scan_import.distance_to_scan(scan_import.fit_to_scan(true, whole), whole)) \
        is None
    path = tmp_path / "no_feet.ply"
    _, v, f = _plain_scan(body_space, body_coeffs, path)
    trimesh.Trimesh(v, f[(v[f][:, :, 2] > v[:, 2].min() + 0.15).all(axis=1)], process=False).export(str(path))
    cut = scan_import.load_scan(path)
    d = scan_import.distance_to_scan(scan_import.fit_to_scan(true, cut), cut)
    p95 = scan_import.distance_stats(d)["p95_mm"]
    assert p95 > scan_import.FAR_FROM_SCAN_P95_MM
    warning = scan_import.distance_warning(d)
    assert warning.startswith(f"the fitted body lies far from the scan in places (p95 {p95:.1f} mm): is the scan "
                              "cut off (the feet, the head)")
    assert "--height-cm" in warning and "--up, --facing" in warning
    assert "--height-cm" not in scan_import.distance_warning(d, stature_given=True)


def test_distance_is_exact_on_a_square():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    scan = scan_import.Scan(v, f, 1.0, np.eye(3), np.zeros(3))
    pts = np.array([[0.5, 0.5, 0.2], [0.25, 0.75, -0.1], [1.5, 0.5, 0.0], [2.0, 2.0, 1.0]])
    expected = np.array([0.2, 0.1, 0.5, np.sqrt(3.0)]) * 1000
    np.testing.assert_allclose(scan_import.distance_to_scan(pts, scan), expected, rtol=1e-9, atol=1e-6)


def test_facing_by_network_fit_with_trained_weights(tmp_path, body_space, body_coeffs):
    try:
        predictor = Predictor.load()
    except ShapeMaskError as exc:
        pytest.skip(f"no trained weights: {exc}")
    path = tmp_path / "scan.ply"
    make_scan(body_space, body_coeffs, path, unit="cm", up="+z", facing="+y", subdivide=False)
    scan = scan_import.load_scan(path, predictor=predictor)
    assert scan.detected["facing"] == "+y"
    scores = scan.detected["facing_fit_iou"]
    assert set(scores) == {"+x", "-x", "+y", "-y"} and max(scores, key=scores.get) == "+y"


# ------------------------------------------------------------------ bad files
def test_bad_files_raise(tmp_path):
    cases = {"missing.ply": None, "empty.obj": b"", "garbage.ply": b"\x00\x01not a mesh" * 50,
             "garbage.glb": b"glTF" + bytes(200), "text.stl": b"solid nothing\nendsolid\n",
             "scan.xyz": b"1 2 3\n", "only_vertices.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\n",
             "nan.obj": b"v nan nan nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" * 200}
    for name, data in cases.items():
        path = tmp_path / name
        if data is not None:
            path.write_bytes(data)
        with pytest.raises(ShapeMaskError):
            scan_import.load_scan(path)


def test_a_cut_off_obj_says_so(tmp_path):
    """A text scan that stops mid-line (a copy cut off) is refused with that said, not with numpy's words."""
    full = tmp_path / "full.obj"
    trimesh.creation.icosphere(subdivisions=3).export(str(full))
    text = full.read_bytes()
    cut = tmp_path / "cut.obj"
    cut.write_bytes(text[: int(len(text) * 0.3)].rstrip(b"\n").rstrip(b"0123456789. -") + b" 1")  # no face left
    with pytest.raises(ShapeMaskError, match="cut off") as err:
        scan_import.load_scan(cut)
    assert "cut.obj" in str(err.value)
    cut.write_bytes(text[: int(len(text) * 0.3)].rstrip(b"\n").rstrip(b"0123456789. -") + b" 1 2")  # a bad vertex
    with pytest.raises(ShapeMaskError, match="cut off") as err:
        scan_import.load_scan(cut)
    assert "broadcast" not in str(err.value)
    cut.write_bytes(text[: int(len(text) * 0.9)].rstrip(b"\n").rstrip(b"0123456789 ") + b" 1")  # among the faces
    with pytest.raises(ShapeMaskError, match="cut.obj: it looks cut off"):  # what is there would read, but part
        scan_import.load_scan(cut)  # of the body is missing: a body made from it would be wrong
    assert not any("cut off" in n for n in scan_import.load_scan(full).notices)


def test_a_whole_obj_without_a_final_line_break_is_not_called_cut_off(tmp_path):
    """Many exporters leave the last line break off: a file whose last line is a whole record loads with no
    "cut off" notice; one whose last face lost a corner is refused as cut off."""
    text = trimesh.exchange.obj.export_obj(trimesh.creation.icosphere(subdivisions=3)).rstrip("\n")
    path = tmp_path / "whole.obj"
    path.write_text(text)
    assert not text.endswith("\n") and text.splitlines()[-1].startswith("f ")
    assert not any("cut off" in n for n in scan_import.load_scan(path).notices)
    path.write_text(text + "\n# made by hand")
    assert not any("cut off" in n for n in scan_import.load_scan(path).notices)
    path.write_text(text.rsplit(" ", 1)[0])  # the last face with two corners
    with pytest.raises(ShapeMaskError, match="cut off"):
        scan_import.load_scan(path)
    off = tmp_path / "whole.off"
    off.write_text(trimesh.exchange.off.export_off(trimesh.creation.icosphere(subdivisions=3)).rstrip("\n"))
    assert not scan_import._cut_off_reason(off)


@pytest.mark.parametrize("kept", [0.6, 0.05])
def test_a_cut_off_binary_stl_says_so(tmp_path, kept):
    """A binary STL holding fewer triangles than its header counts: refused, or loaded with a notice, but
    said to be cut off (not "has no vertices"); an ASCII STL and a whole one are not."""
    full = tmp_path / "full.stl"
    trimesh.creation.icosphere(subdivisions=4).export(str(full))
    data = full.read_bytes()
    cut = tmp_path / "cut.stl"
    cut.write_bytes(data[: int(len(data) * kept)])
    _refused_or_loaded_as_cut_off(cut)
    ascii_stl = tmp_path / "text.stl"
    ascii_stl.write_bytes(trimesh.exchange.stl.export_stl_ascii(trimesh.creation.icosphere(subdivisions=3)).encode())
    for whole in (full, ascii_stl):
        assert not scan_import._cut_off_reason(whole)
    assert scan_import._cut_off_reason(cut)
    text = ascii_stl.read_bytes()  # an ASCII STL cut off: no "endsolid" line at its end
    cut_text = tmp_path / "cut_text.stl"
    cut_text.write_bytes(text[: int(len(text) * kept)])
    assert scan_import._cut_off_reason(cut_text)
    _refused_or_loaded_as_cut_off(cut_text)


@pytest.mark.parametrize("case", ["capitals", "byte order mark", "600 blank lines", "NULs", "CRLF and spaces",
                                  "all of them"])
def test_a_whole_ascii_stl_however_written_is_not_called_cut_off(tmp_path, case):
    """Keywords in capitals (SOLID, FACET, ENDSOLID) made a text STL read as a binary one "holding fewer
    triangles than its header counts"; blank lines, NULs or spaces after ``endsolid`` (600 newlines) hid it
    from the check of the last 512 bytes; a byte order mark hid ``solid``. The reader loads each: so does this.
    Cut off, each is still said to be."""
    text = trimesh.exchange.stl.export_stl_ascii(trimesh.creation.icosphere(subdivisions=3)).encode()
    data = {"capitals": text.upper(), "byte order mark": b"\xef\xbb\xbf" + text, "600 blank lines": text + b"\n" * 600,
            "NULs": text + bytes(5000), "CRLF and spaces": text.replace(b"\n", b"\r\n") + b" \r\n\t" * 300,
            "all of them": b"\xef\xbb\xbf" + text.upper().replace(b"\n", b"\r\n") + b"\r\n" * 300 + bytes(70000)}[case]
    path = tmp_path / "scan.stl"
    path.write_bytes(data)
    assert scan_import._text_stl(path) and scan_import._cut_off_reason(path) is None
    assert len(scan_import.read_mesh(path)[1]) == 1280
    path.write_bytes(data[: int(len(text) * 0.7)])
    assert scan_import._cut_off_reason(path) == "it has no endsolid line at its end"


@pytest.mark.parametrize("suffix", [".obj", ".off"])
def test_a_text_obj_or_off_padded_with_nuls_is_not_called_cut_off(tmp_path, suffix):
    """A whole file that NULs pad (a copy's zeros) after its last line break is whole; one cut off in a line
    before them is not."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    text = (trimesh.exchange.obj.export_obj(mesh) if suffix == ".obj" else trimesh.exchange.off.export_off(mesh))
    path = tmp_path / f"scan{suffix}"
    path.write_bytes(text.encode() + bytes(5000))
    assert scan_import._cut_off_reason(path) is None
    assert len(scan_import.read_mesh(path)[1]) == 1280
    path.write_bytes(text.rstrip("\n").rsplit(" ", 2)[0].encode() + bytes(5000))  # the last face lost 2 corners
    assert scan_import._cut_off_reason(path)


def test_a_binary_stl_whose_header_begins_solid_is_binary(tmp_path):
    """(SolidWorks begins a binary STL's header with "solid"; one of the exact size of its count is binary.)"""
    data = bytearray(trimesh.exchange.stl.export_stl(trimesh.creation.icosphere(subdivisions=3)))
    data[:80] = b"SOLID part1 facet".ljust(80, b" ")
    path = tmp_path / "scan.stl"
    path.write_bytes(bytes(data))
    assert not scan_import._text_stl(path) and scan_import._cut_off_reason(path) is None
    assert len(scan_import.read_mesh(path)[1]) == 1280


def test_a_binary_ply_cut_off_says_so(tmp_path):
    """A binary PLY holding fewer bytes than its header counts (its vertices, and three corners a face) is
    refused as cut off, not with the reader's words; a whole one, with vertex colours too, loads."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.visual.vertex_colors = np.full((len(mesh.vertices), 4), 200, np.uint8)
    data = trimesh.exchange.ply.export_ply(mesh)
    whole = tmp_path / "whole.ply"
    whole.write_bytes(data)
    assert scan_import._cut_off_reason(whole) is None
    scan_import.read_mesh(whole)
    cut = tmp_path / "cut.ply"
    for kept in (len(data) - 1, len(data) // 2):
        cut.write_bytes(data[:kept])
        with pytest.raises(ShapeMaskError, match=r"cut.ply: it looks cut off \(it holds fewer bytes than its header"):
            scan_import.load_scan(cut)


@pytest.mark.parametrize("suffix", [".off", ".ply"])
def test_a_text_off_or_ply_cut_at_a_line_break_says_so(tmp_path, suffix):
    """A text OFF or PLY cut off where a line ends: its header counts more vertices and faces than it holds, so
    it is refused as cut off (not with the reader's "cannot reshape array"); the whole file loads."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    data = (trimesh.exchange.off.export_off(mesh).encode() if suffix == ".off"
            else trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    whole = tmp_path / f"whole{suffix}"
    whole.write_bytes(data)
    assert scan_import._cut_off_reason(whole) is None
    scan_import.read_mesh(whole)
    cut = tmp_path / f"cut{suffix}"
    part = data[: int(len(data) * 0.7)]
    cut.write_bytes(part[: part.rindex(b"\n") + 1])
    with pytest.raises(ShapeMaskError, match="fewer lines than its header counts") as err:
        scan_import.load_scan(cut)
    assert "reshape" not in str(err.value)


def _refused_or_loaded_as_cut_off(path):
    """A cut-off scan is refused with that said (and its name, and for a binary STL no "line")."""
    with pytest.raises(ShapeMaskError, match="cut off") as err:
        scan_import.load_scan(path)
    assert path.name in str(err.value)
    if not scan_import._text_stl(path):
        assert "fewer triangles than its header counts" in str(err.value) and "line" not in str(err.value)


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_point_cloud_says_so(tmp_path, suffix):
    path = tmp_path / f"cloud{suffix}"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(100, 3))).export(str(path))
    with pytest.raises(ShapeMaskError, match="point cloud"):
        scan_import.load_scan(path)


def test_too_large_files_are_refused(tmp_path, monkeypatch):
    path = tmp_path / "big.obj"
    path.write_bytes(b"v 0 0 0\n" * 1000)
    monkeypatch.setattr(scan_import, "MAX_FILE_BYTES", 1000)
    with pytest.raises(ShapeMaskError, match="too large"):
        scan_import.load_scan(path)


def test_a_gltfs_buffers_count_towards_the_size_limit_and_must_be_there(tmp_path, monkeypatch):
    """A 600-byte .gltf naming a 2 GiB .bin loaded it (10 s, 2.2 GB of memory): only the .gltf's size was checked."""
    import json

    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": "data.bin", "byteLength": 4000}]}
    path = tmp_path / "scan.gltf"
    path.write_text(json.dumps(doc))
    with pytest.raises(ShapeMaskError, match="data.bin it refers to is not beside it"):
        scan_import.load_scan(path)
    (tmp_path / "data.bin").write_bytes(bytes(4000))
    monkeypatch.setattr(scan_import, "MAX_FILE_BYTES", 2000)
    with pytest.raises(ShapeMaskError, match="too large"):
        scan_import.load_scan(path)


def test_a_glbs_textures_do_not_count_towards_the_size_and_memory_limits(tmp_path, monkeypatch):
    """Textures are never read: a phone scan's GLB, mostly its texture, was refused as too large to load (30
    times its size, the texture's included), with the advice to decimate a mesh that is small."""
    import PIL.Image

    mesh = trimesh.creation.icosphere(subdivisions=3)
    noise = np.random.default_rng(0).integers(0, 255, (512, 512, 3), dtype=np.uint8)  # (a PNG that stays large)
    glb = tmp_path / "textured.glb"
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False, visual=trimesh.visual.TextureVisuals(
        uv=mesh.vertices[:, :2] / 2 + 0.5, image=PIL.Image.fromarray(noise))).export(str(glb))
    plain = tmp_path / "plain.glb"
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(str(plain))
    assert glb.stat().st_size > 10 * plain.stat().st_size
    monkeypatch.setattr(scan_import, "available_memory_bytes",
                        lambda: scan_import.LOAD_BYTES_PER_FILE_BYTE * (plain.stat().st_size + 65536))
    assert len(scan_import.read_mesh(glb)[1]) == len(mesh.faces)
    monkeypatch.setattr(scan_import, "available_memory_bytes", lambda: scan_import.LOAD_BYTES_PER_FILE_BYTE * 100)
    with pytest.raises(ShapeMaskError, match="more than the"):
        scan_import.read_mesh(glb)


def test_a_scan_needing_more_memory_than_the_machine_has_is_refused(tmp_path, monkeypatch):
    """A 133 MB PLY of 7 M faces took 3.1 GB to load: a file whose load would need more than the memory
    available (about LOAD_BYTES_PER_FILE_BYTE times its size) is refused first, saying so; where the available
    memory cannot be read, it loads as before."""
    path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=3).export(str(path))
    need = scan_import.LOAD_BYTES_PER_FILE_BYTE * path.stat().st_size
    monkeypatch.setattr(scan_import, "available_memory_bytes", lambda: need - 1)
    with pytest.raises(ShapeMaskError, match=r"sphere.ply is 0 MiB: loading it takes some 0.0 GiB of memory .*"
                                             r"more than the 0.0 GiB available: decimate it"):
        scan_import.read_mesh(path)
    for available in (need, None):
        monkeypatch.setattr(scan_import, "available_memory_bytes", lambda: available)
        assert len(scan_import.read_mesh(path)[1]) == 1280


def test_the_available_memory_is_read_from_meminfo(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       16314412 kB\nMemFree:  1000 kB\nMemAvailable:    2048 kB\n")
    assert scan_import.available_memory_bytes(str(meminfo)) == 2048 * 1024
    meminfo.write_text("MemTotal:       16314412 kB\nMemFree:  1000 kB\n")  # (kernels before 3.14)
    assert scan_import.available_memory_bytes(str(meminfo)) is None
    assert scan_import.available_memory_bytes(str(tmp_path / "none")) is None
    if os.path.exists("/proc/meminfo"):
        assert scan_import.available_memory_bytes() > 0


def test_textures_are_not_decoded_and_uv_seams_change_nothing(tmp_path, monkeypatch):
    """A texture is never used: an OBJ's or a GLB's is not decoded (an 8192 x 8192 one took 1.9 s and 1 GB).
    An OBJ whose corners each have their own texture coordinate (a seam everywhere) cleans to the mesh it
    makes without them."""
    import PIL.Image

    mesh = trimesh.creation.icosphere(subdivisions=3)
    plain = tmp_path / "plain.obj"
    plain.write_text(trimesh.exchange.obj.export_obj(mesh, include_texture=False, include_normals=False))
    PIL.Image.fromarray(np.full((64, 64, 3), 200, np.uint8)).save(tmp_path / "skin.png")
    (tmp_path / "skin.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
    corners = np.arange(3 * len(mesh.faces)).reshape(-1, 3) + 1
    textured = tmp_path / "textured.obj"
    textured.write_text("mtllib skin.mtl\nusemtl skin\n"
                        + "".join(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices)
                        + "".join(f"vt {u} {w}\n" for u, w in np.random.default_rng(0).random((corners.size, 2)))
                        + "".join(f"f {a}/{ta} {b}/{tb} {c}/{tc}\n"
                                  for (a, b, c), (ta, tb, tc) in zip(mesh.faces + 1, corners)))
    glb = tmp_path / "textured.glb"
    uv = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False, visual=trimesh.visual.TextureVisuals(
        uv=mesh.vertices[:, :2] / 2 + 0.5, image=PIL.Image.open(tmp_path / "skin.png")))
    uv.export(str(glb))
    opened = []
    real_open = PIL.Image.open
    monkeypatch.setattr(PIL.Image, "open", lambda *a, **k: opened.append(a) or real_open(*a, **k))
    v0, f0, _ = scan_import.clean_mesh(*scan_import.read_mesh(plain))
    v1, f1, _ = scan_import.clean_mesh(*scan_import.read_mesh(textured))
    assert len(v1) == len(v0) and len(f1) == len(f0) == len(mesh.faces)
    np.testing.assert_allclose(np.sort(v1[f1].reshape(-1, 9), axis=0), np.sort(v0[f0].reshape(-1, 9), axis=0))
    assert len(scan_import.read_mesh(glb)[1]) == len(mesh.faces)
    assert opened == [], "no texture decoded"


def _gltf_requiring(path, extension: str, drop_views: bool = True) -> None:
    """A glTF (.glb or .gltf) of a sphere whose JSON requires ``extension``, its accessors without their buffer
    views as a compressed file's are (the geometry is in the extension's own data)."""
    import json
    import struct

    files = trimesh.Scene(trimesh.creation.icosphere(subdivisions=3)).export(
        file_type=path.suffix[1:])
    if path.suffix == ".gltf":
        for name, data in files.items():
            (path.parent / name).write_bytes(data)
        doc, chunk = json.loads(files["model.gltf"]), None
    else:
        length, = struct.unpack("<I", files[12:16])
        doc, chunk = json.loads(files[20:20 + length]), files[20 + length:]
    doc["extensionsUsed"] = doc.get("extensionsUsed", []) + [extension]
    if drop_views:
        doc["extensionsRequired"] = [extension]
        for accessor in doc["accessors"]:
            accessor.pop("bufferView", None)
    text = json.dumps(doc).encode()
    if path.suffix == ".gltf":
        (path.parent / "model.gltf").replace(path)
        path.write_bytes(text)
        return
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + chunk
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
@pytest.mark.parametrize("extension,named", [("KHR_draco_mesh_compression", "Draco"),
                                             ("EXT_meshopt_compression", "meshopt")])
def test_a_compressed_gltf_is_refused_as_such(tmp_path, suffix, extension, named):
    """A Draco- or meshopt-compressed glTF was read as zeros and called empty or corrupt: it is refused as
    compressed, saying to export it uncompressed. One that uses an extension without requiring it loads."""
    path = tmp_path / f"scan{suffix}"
    _gltf_requiring(path, extension)
    with pytest.raises(ShapeMaskError, match=rf"scan{suffix}: its meshes are {named}-compressed, .*export it "
                                             "uncompressed"):
        scan_import.read_mesh(path)
    _gltf_requiring(path, extension, drop_views=False)
    assert len(scan_import.read_mesh(path)[1]) == 1280


@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(min_size=1, max_size=2000), suffix=st.sampled_from(scan_import.SUFFIXES))
def test_fuzzed_files_load_or_raise_a_clear_error(tmp_path, data, suffix):
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(data)
    try:
        scan = scan_import.load_scan(path)
    except ShapeMaskError as exc:
        assert str(exc)
    else:
        assert np.all(np.isfinite(scan.vertices))


@settings(max_examples=60)
@given(vertices=arrays(np.float64, st.tuples(st.integers(3, 60), st.just(3)),
                       elements=st.one_of(st.floats(-1e3, 1e3), st.sampled_from([np.nan, np.inf]))),
       faces=arrays(np.int64, st.tuples(st.integers(0, 300), st.just(3)), elements=st.integers(-2, 70)))
def test_fuzzed_meshes_clean_or_raise(vertices, faces):
    try:
        v, f, _ = scan_import.clean_mesh(vertices, faces)
    except ShapeMaskError:
        return
    assert np.all(np.isfinite(v)) and f.min() >= 0 and f.max() < len(v) and len(f) >= scan_import.MIN_FACES


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"])
def test_a_scan_whose_name_is_not_utf8_is_read_as_any_other(tmp_path, suffix):
    import os

    box = trimesh.creation.box()
    plain = tmp_path / f"plain{suffix}"
    box.export(plain)
    odd = os.fsdecode(os.fsencode(str(tmp_path)) + b"/sc\xffan" + suffix.encode())
    with open(odd, "wb") as fh:
        fh.write(plain.read_bytes())
    v0, f0 = scan_import.read_mesh(plain)
    v1, f1 = scan_import.read_mesh(odd)
    np.testing.assert_array_equal(v0, v1)
    np.testing.assert_array_equal(f0, f1)


def test_compacting_a_mesh_keeps_the_used_vertices_in_order_as_np_unique_does():
    """(It was np.unique, whose sort held the GIL for half a second on a 7 M-face scan.)"""
    from shapemask_studio.core.scan_import import _compact

    rng = np.random.default_rng(3)
    vertices = rng.random((500, 3))
    faces = rng.integers(0, 400, (300, 3))
    v, f = _compact(vertices, faces)
    used, inverse = np.unique(faces, return_inverse=True)
    np.testing.assert_array_equal(v, vertices[used])
    np.testing.assert_array_equal(f, inverse.reshape(-1, 3))
    assert f.dtype == np.int64 and f.max() == len(v) - 1
