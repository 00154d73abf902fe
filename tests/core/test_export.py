"""Export: canonical frame, OBJ round trips through trimesh, the measurements CSV, skeleton JSON, heatmap colours,
atomic writes."""

from __future__ import annotations

import io
import json
import os
import stat

import numpy as np
import pytest
import trimesh

from shapemask_studio.core import export
from shapemask_studio.core.errors import ShapeMaskError

N_VERTICES = 13718


def _load_obj(text: str) -> trimesh.Trimesh:
    return trimesh.load(io.BytesIO(text.encode()), file_type="obj", process=False)


# ------------------------------------------------------------ canonical frame
@pytest.mark.parametrize("height_cm", [170.0, 152.5, 201.0])
def test_to_canonical_stands_on_the_floor_at_the_stature(sampled_bodies, height_cm):
    for v in sampled_bodies:
        c = export.to_canonical(v, height_cm)
        assert c.shape == v.shape and c.dtype == np.float64
        assert c[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        assert c[:, 2].max() == pytest.approx(height_cm / 100, rel=1e-9)
        np.testing.assert_allclose(c[:, :2].mean(axis=0), 0.0, atol=1e-9)
        # A uniform scale: proportions are kept.
        ratio = np.ptp(c, axis=0) / np.ptp(v.astype(np.float64), axis=0)
        np.testing.assert_allclose(ratio, ratio[2], rtol=1e-6)


def test_to_canonical_keeps_axes(body_space):
    c = export.to_canonical(body_space.mean)
    left = body_space.part_mask("arm_l")
    assert c[left, 0].mean() > 0, "+X stays the body's left"
    head = body_space.part_mask("head")
    assert c[head, 2].mean() > 1.4


@pytest.mark.parametrize("bad_height", [0, -170, 20, 1000, float("nan"), "tall"])
def test_implausible_heights_raise(body_space, bad_height):
    with pytest.raises(ShapeMaskError, match="height"):
        export.to_canonical(body_space.mean, bad_height)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((5, 2)), np.full((5, 3), np.nan), np.ones((5, 3))],
                         ids=["empty", "2d", "nan", "flat"])
def test_to_canonical_rejects_bad_vertices(bad):
    with pytest.raises(ShapeMaskError):
        export.to_canonical(bad)


# ------------------------------------------------------------------------ OBJ
def test_obj_round_trip_through_trimesh(body_space, sampled_bodies):
    v = export.to_canonical(sampled_bodies[0], 181.0)
    text = export.to_obj(v, body_space.faces, header="a body\nsecond line")
    assert text.startswith("# a body\n# second line\n")
    mesh = _load_obj(text)
    assert len(mesh.vertices) == N_VERTICES
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-8, rtol=1e-8)
    np.testing.assert_array_equal(mesh.faces, body_space.faces)


def test_obj_float32_vertices_round_trip_exactly(body_space):
    v = body_space.mean
    mesh = _load_obj(export.to_obj(v, body_space.faces))
    np.testing.assert_array_equal(mesh.vertices.astype(np.float32), v)


def test_obj_of_a_body_far_from_the_origin_keeps_its_shape(body_space):
    """In a scan's frame a body may lie far out (survey coordinates in mm): the file keeps a millionth of its
    size, not 9 digits of its distance (10 mm steps at 5e9 mm)."""
    v = body_space.mean.astype(np.float64) * 1700.0 + [5.1e8, 5.4e9, 2.5e5]
    mesh = _load_obj(export.to_obj(v, body_space.faces))
    assert np.abs(np.asarray(mesh.vertices) - v).max() < 1e-3 * 1700.0 / 1000


def test_obj_with_vertex_colours(body_space):
    v = export.to_canonical(body_space.mean)
    colors = export.heatmap_colors(v[:, 2])
    mesh = _load_obj(export.to_obj(v, body_space.faces, colors))
    assert len(mesh.vertices) == N_VERTICES
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-8)
    rgb = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
    np.testing.assert_allclose(rgb, colors, atol=1 / 255 + 1e-3)


@pytest.mark.parametrize("case", ["nan", "bad_index", "float_faces", "colour_shape", "vertex_shape"])
def test_obj_rejects_bad_input(body_space, case):
    v = body_space.mean.astype(np.float64)
    f = body_space.faces
    kwargs = {}
    if case == "nan":
        v = v.copy()
        v[3] = np.nan
    elif case == "bad_index":
        f = f.copy()
        f[0, 0] = len(v)
    elif case == "float_faces":
        f = f.astype(np.float64)
    elif case == "colour_shape":
        kwargs["colors"] = np.zeros((3, 3))
    else:
        v = v[:, :2]
    with pytest.raises(ShapeMaskError):
        export.to_obj(v, f, **kwargs)


# ------------------------------------------------------------- measurements
def test_measurements_csv_reads_back_with_its_names_and_numbers(tmp_path):
    """UTF-8 with a byte-order mark (so that Excel reads a name such as Zoë's as it is), comma-separated with
    decimal points: Python's csv module, and pandas where it is installed, read the table back as written."""
    import csv

    from shapemask_studio.core.measure import DEFINITIONS

    values = {"stature": 176.0, "chest": 101.26, "calf": float("nan")}
    data = export.measurements_csv(values, "front Zoë_前.png, joint net, stature 176 cm")
    assert isinstance(data, bytes) and data.startswith(b"\xef\xbb\xbfmeasurement,cm,definition\n")
    path = tmp_path / "m.csv"
    export.write_atomic(path, data)
    with open(path, encoding="utf-8-sig", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["measurement", "cm", "definition"]
    assert rows[1:] == [["stature", "176.0", DEFINITIONS["stature"]], ["chest", "101.3", DEFINITIONS["chest"]],
                        ["calf", "", DEFINITIONS["calf"]], ["source", "", "front Zoë_前.png, joint net, stature 176 cm"]]
    try:
        import pandas
    except ImportError:
        return
    table = pandas.read_csv(path)
    assert list(table.columns) == ["measurement", "cm", "definition"]
    assert table["cm"].iloc[1] == pytest.approx(101.3) and table["definition"].iloc[3].startswith("front Zoë_前")


# ------------------------------------------------------------------- skeleton
def test_skeleton_json_uses_the_body_transform(body_space, sampled_bodies):
    coeffs = body_space.project(sampled_bodies[1])
    joints = body_space.joints(coeffs)
    v = sampled_bodies[1]
    data = json.loads(export.skeleton_json(joints, v, body_space.joint_names, body_space.joint_parents, 165.0))
    assert data["units"] == "m" and data["height_cm"] == 165.0
    names = [j["name"] for j in data["joints"]]
    assert names == list(body_space.joint_names)
    parents = {j["name"]: j["parent"] for j in data["joints"]}
    assert parents["pelvis"] is None and parents["knee_l"] == "hip_l"
    pos = np.array([j["position"] for j in data["joints"]])
    v64 = v.astype(np.float64)
    offset = np.array([v64[:, 0].mean(), v64[:, 1].mean(), v64[:, 2].min()])
    scale = 1.65 / np.ptp(v64[:, 2])
    np.testing.assert_allclose(pos, (joints - offset) * scale, atol=1e-5)
    body = export.to_canonical(v, 165.0)
    assert np.all(pos >= body.min(axis=0) - 0.02) and np.all(pos <= body.max(axis=0) + 0.02)


def test_skeleton_json_rejects_mismatched_lengths(body_space):
    with pytest.raises(ShapeMaskError):
        export.skeleton_json(np.zeros((3, 3)), body_space.mean, ["a", "b"], [-1, 0])


# -------------------------------------------------------------------- heatmap
def test_heatmap_colors():
    values = np.array([0.0, 5.0, 10.0, np.nan, 20.0])
    rgb = export.heatmap_colors(values, vmax=10.0)
    assert rgb.shape == (5, 3) and np.all((rgb >= 0) & (rgb <= 1))
    np.testing.assert_allclose(rgb[3], export.NO_VALUE_RGB)
    np.testing.assert_allclose(rgb[4], rgb[2])  # clipped at vmax
    assert not np.allclose(rgb[0], rgb[2])
    default = export.heatmap_colors(values)
    np.testing.assert_allclose(default[4], rgb[2])  # default vmax: the largest value
    assert export.heatmap_colors(np.full(4, np.nan)).shape == (4, 3)


# --------------------------------------------------------------------- writes
def test_write_atomic_writes_and_replaces(tmp_path):
    path = tmp_path / "body.obj"
    export.write_atomic(path, "first")
    export.write_atomic(path, b"second")
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["body.obj"], "no temporary files left"


def test_writing_over_a_link_or_a_private_file_keeps_it_so(tmp_path):
    """A file saved again through a symbolic link is written where the link points (the link stays one), and
    a file written over keeps its permissions."""
    real = tmp_path / "real.smsession"
    real.write_text("old")
    real.chmod(0o600)
    link = tmp_path / "link.smsession"
    link.symlink_to(real)
    export.write_atomic(link, "new")
    assert link.is_symlink() and real.read_text() == "new"
    assert stat.S_IMODE(real.stat().st_mode) == 0o600


def test_a_read_only_file_is_not_written_over(tmp_path):
    """A rename needs only the folder's permission (and root ignores the file's): it replaced a file its owner
    had made read-only."""
    kept = tmp_path / "body.obj"
    kept.write_text("the user's")
    kept.chmod(0o444)
    other = tmp_path / "skeleton.json"
    with pytest.raises(ShapeMaskError, match="body.obj is read-only"):
        export.write_all_atomic({other: "new", kept: "new"})
    assert kept.read_text() == "the user's" and not other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["body.obj"], "no temporary file is left"


def test_obj_opens_smooth_shaded_and_says_how_to_open_it_upright(body_space, sampled_bodies):
    text = export.to_obj(export.to_canonical(sampled_bodies[0], 170.0), body_space.faces,
                         header=export.CANONICAL_FRAME_NOTE)
    assert "\ns 1\nf " in text and "Up axis Z, Forward axis Y" in text.splitlines()[0]
    assert len(_load_obj(text).faces) == len(body_space.faces)


def test_write_atomic_into_a_missing_folder_raises(tmp_path):
    with pytest.raises(ShapeMaskError, match="folder"):
        export.write_atomic(tmp_path / "missing" / "x.obj", "data")
    assert list(tmp_path.iterdir()) == []


def test_write_all_atomic_writes_nothing_when_one_fails(tmp_path):
    (tmp_path / "adir").mkdir()
    files = {tmp_path / "a.obj": "a", tmp_path / "adir": "b"}
    with pytest.raises(ShapeMaskError):
        export.write_all_atomic(files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir"]
    assert list((tmp_path / "adir").iterdir()) == []


def test_write_atomic_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    path = tmp_path / "body.obj"
    path.write_text("old")

    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export.os, "fsync", broken_fsync)
    with pytest.raises(ShapeMaskError, match="No space"):
        export.write_atomic(path, "new")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["body.obj"]


def test_written_files_get_the_usual_permissions(tmp_path):
    """Not the 0600 of the temporary file they were staged in: other tools and users may read them."""
    old = os.umask(0o022)
    try:
        export.write_all_atomic({tmp_path / "a.obj": "v 0 0 0\n"})
    finally:
        os.umask(old)
    assert (tmp_path / "a.obj").stat().st_mode & 0o777 == 0o644


def test_a_write_error_names_the_users_file_not_the_temporary_one(tmp_path, monkeypatch):
    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", str(src))

    monkeypatch.setattr(export.os, "replace", refuse)
    with pytest.raises(ShapeMaskError, match=r"cannot write .*body\.obj: Permission denied") as info:
        export.write_all_atomic({tmp_path / "body.obj": "v 0 0 0\n"})
    assert ".tmp" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_a_rename_failing_midway_puts_the_replaced_files_back(tmp_path, monkeypatch):
    """All files or none, even when the second rename fails after the first one replaced a file."""
    (tmp_path / "a.obj").write_text("old a")
    (tmp_path / "b.json").write_text("old b")
    real = os.replace
    calls = []

    def second_into_place_fails(src, dst):
        if str(src).endswith(".tmp"):  # a staged file moving into place
            calls.append(dst)
            if len(calls) == 2:
                raise OSError(5, "Input/output error", str(dst))
        real(src, dst)

    monkeypatch.setattr(export.os, "replace", second_into_place_fails)
    files = {tmp_path / "a.obj": "new a", tmp_path / "b.json": "new b", tmp_path / "c.png": b"new c"}
    with pytest.raises(ShapeMaskError, match="Input/output error"):
        export.write_all_atomic(files)
    assert (tmp_path / "a.obj").read_text() == "old a" and (tmp_path / "b.json").read_text() == "old b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.obj", "b.json"]
    monkeypatch.setattr(export.os, "replace", real)
    export.write_all_atomic(files)  # and when nothing fails, every file is new and nothing is left over
    assert (tmp_path / "a.obj").read_text() == "new a" and (tmp_path / "c.png").read_bytes() == b"new c"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.obj", "b.json", "c.png"]


def test_the_y_up_frame_is_the_canonical_one_turned_upright_for_y_up_programs(body_space, sampled_bodies):
    v = export.to_canonical(sampled_bodies[0], 170.0)
    y = export.to_y_up(v)
    assert y[:, 1].min() == pytest.approx(0.0) and np.ptp(y[:, 1]) == pytest.approx(1.70)  # standing on y = 0
    np.testing.assert_allclose(y[:, 0], v[:, 0])  # +X stays the body's left (a rotation, not a mirror)
    feet = v[:, 2] < 0.03  # the toes, which point to -Y in the canonical frame, point to +Z
    assert np.argmax(y[feet, 2]) == np.argmin(v[feet, 1])
    skel = json.loads(export.skeleton_json(body_space.joint_mean, body_space.mean, body_space.joint_names,
                                           body_space.joint_parents, 170.0, y_up=True))
    assert skel["frame"].startswith("Y up") and min(j["position"][1] for j in skel["joints"]) > 0


@pytest.mark.parametrize("y_up", [False, True])
def test_obj_reads_in_assimp_as_written(tmp_path, body_space, sampled_bodies, y_up):
    """Many 3D tools import OBJ through Assimp (and Blender's importer reads the same `v x y z r g b` lines): its
    own reader, through `assimp export`, must find the body's vertices, faces and colours as written. Needs
    `assimp` (Debian's assimp-utils: `scripts/setup.sh --test` installs it)."""
    import shutil
    import subprocess

    if shutil.which("assimp") is None:
        pytest.skip("assimp is not installed (Debian's assimp-utils)")
    v = export.to_export_frame(sampled_bodies[0], 176.0, y_up)
    colors = export.heatmap_colors(np.linalg.norm(v - v.mean(axis=0), axis=1))
    obj, ply = tmp_path / "body.obj", tmp_path / "back.ply"
    obj.write_text(export.to_obj(v, body_space.faces, colors, header=export.frame_note(y_up)))
    subprocess.run(["assimp", "export", str(obj), str(ply)], check=True, capture_output=True, timeout=120)
    back = trimesh.load(str(ply), process=False)
    assert len(back.faces) == len(body_space.faces)
    # (assimp writes each face's corners apart: the same points, each as often as faces meet there; as float32)
    from scipy.spatial import cKDTree

    got = np.asarray(back.vertices, np.float64)
    assert cKDTree(got).query(v)[0].max() < 2e-6 and cKDTree(v).query(got)[0].max() < 2e-6
    up = 1 if y_up else 2
    assert np.ptp(back.vertices[:, up]) == pytest.approx(1.76, abs=1e-4)
    first = np.flatnonzero(np.all(np.abs(np.asarray(back.vertices) - v[0]) < 2e-6, axis=1))[0]
    np.testing.assert_allclose(np.asarray(back.visual.vertex_colors)[first, :3] / 255.0, colors[0], atol=1 / 255 + 1e-3)
