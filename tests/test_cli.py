"""The ``shapemask`` CLI: reconstruct (masks or a scan), masks, swap; reports; errors that write nothing.

Runs against a resources folder with untrained (seeded) weights, so that it
tests the plumbing whether or not trained weights are present.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

from shapemask_studio import cli
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.export import to_canonical
from shapemask_studio.core.inference import WEIGHTS_FORMAT, Predictor
from shapemask_studio.core.nets import Branch, BranchArgs, JointMaskNet
from shapemask_studio.core.resources import resource_path, sha256_of

REPO = Path(__file__).resolve().parents[1]
N_VERTICES = 13718


def _write_weights(folder: Path, sha: str) -> None:
    torch.manual_seed(0)
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("frontal", "lateral"):
        net = Branch()
        torch.save({"format": WEIGHTS_FORMAT, "kind": "branch", "view": name, "args": asdict(net.args),
                    "state_dict": net.state_dict(), "body_space_sha256": sha, "preset": "cpu"}, folder / f"{name}.pt")
    joint = JointMaskNet()
    torch.save({"format": WEIGHTS_FORMAT, "kind": "joint", "args": asdict(joint.args),
                "state_dict": joint.state_dict(), "body_space_sha256": sha, "preset": "cpu"}, folder / "joint.pt")


@pytest.fixture(scope="session")
def resources(tmp_path_factory):
    """A resources folder: the shipped body space and untrained weights."""
    root = tmp_path_factory.mktemp("resources")
    space = resource_path("body_space.npz")
    (root / "body_space.npz").symlink_to(space)
    _write_weights(root / "weights", sha256_of(space))
    return root


@pytest.fixture(autouse=True)
def use_resources(resources, monkeypatch):
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(resources))
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)  # main() sets one thread for the process


@pytest.fixture(scope="session")
def inputs(tmp_path_factory, body_space):
    """Masks of two body-space bodies (PNG front, JPG lateral, any framing) and a Z-up cm scan of the first."""
    from shapemask_studio.core.masks import MaskRenderer

    root = tmp_path_factory.mktemp("inputs")
    renderer = MaskRenderer(body_space.faces, body_space.parts)
    coeffs = body_space.sample(2, np.random.default_rng(11))
    files = {}
    for who, c in zip("ab", coeffs):
        front, lateral = renderer.render(body_space.to_vertices(c), body_rows=500)
        files[f"{who}_front"] = root / f"{who}_front.png"
        files[f"{who}_lateral"] = root / f"{who}_lateral.jpg"
        cv2.imwrite(str(files[f"{who}_front"]), np.pad(front, ((30, 10), (60, 5))).astype(np.uint8) * 255)
        cv2.imwrite(str(files[f"{who}_lateral"]), np.pad(lateral, 20).astype(np.uint8) * 200)
    # A scan: cm, Z up, facing -X, off-origin, a little noise.
    v = to_canonical(body_space.to_vertices(coeffs[0]), 168.0)
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # canonical axes in the file's axes
    noisy = v + np.random.default_rng(0).normal(0, 0.002, v.shape)
    files["scan"] = root / "scan.obj"
    trimesh.Trimesh(noisy @ rot * 100 + [40.0, 25.0, -3.0], body_space.faces, process=False).export(str(files["scan"]))
    bad = {"black.png": np.zeros((200, 100), np.uint8), "white.png": np.full((200, 100), 255, np.uint8),
           "bar.png": np.pad(np.full((20, 180), 255, np.uint8), 30)}
    for name, img in bad.items():
        files[name] = root / name
        cv2.imwrite(str(files[name]), img)
    body = cv2.imread(str(files["a_front"]), cv2.IMREAD_GRAYSCALE) > 0
    files["dim.png"] = root / "dim.png"  # drawn in a dark grey: under half of the range, a body all the same
    cv2.imwrite(str(files["dim.png"]), body.astype(np.uint8) * 100)
    files["alpha_only.png"] = root / "alpha_only.png"  # black everywhere, the body in alpha only
    cv2.imwrite(str(files["alpha_only.png"]), np.dstack([np.zeros(body.shape + (3,), np.uint8), body * 255]))
    files["inverted.png"] = root / "inverted.png"  # a black body on white
    cv2.imwrite(str(files["inverted.png"]), (~body).astype(np.uint8) * 255)
    files["upside_down.png"] = root / "upside_down.png"
    cv2.imwrite(str(files["upside_down.png"]), body[::-1].astype(np.uint8) * 255)
    files["corrupt.png"] = root / "corrupt.png"
    files["corrupt.png"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    files["corrupt.ply"] = root / "corrupt.ply"
    files["corrupt.ply"].write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    return files


def run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _obj(path) -> trimesh.Trimesh:
    return trimesh.load(str(path), process=False)


# -------------------------------------------------------------- reconstruct
def test_reconstruct_from_two_masks(inputs, tmp_path, capsys):
    out = tmp_path / "body.obj"
    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"],
                           "--out", out, "--height-cm", 182, "--json", "--skeleton", tmp_path / "skel.json",
                           "--masks-dir", tmp_path / "masks", "--heatmap"], capsys)
    assert rc == 0, err
    report = json.loads(stdout)
    assert report["net"] == "joint" and len(report["coeffs"]) == 50
    assert set(report["iou"]) == {"front", "lateral"} and all(0 < x <= 1 for x in report["iou"].values())
    assert {"prepare", "network", "total", "cli_total"} <= set(report["timings_ms"])
    assert set(report["repairs"]) == {"front", "lateral"}
    assert report["measurements_cm"]["stature"] == 182.0 and report["height_cm"] == 182.0
    mesh = _obj(out)
    assert len(mesh.vertices) == N_VERTICES and len(mesh.faces) == 27420
    v = np.asarray(mesh.vertices)
    assert v[:, 2].min() == pytest.approx(0, abs=1e-6) and v[:, 2].max() == pytest.approx(1.82, abs=1e-6)
    np.testing.assert_allclose(v[:, :2].mean(axis=0), 0, atol=1e-6)
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    assert len(np.unique(colours, axis=0)) > 10, "the heatmap is written as vertex colours"
    skel = json.loads((tmp_path / "skel.json").read_text())
    assert len(skel["joints"]) == 21 and skel["units"] == "m"
    pos = np.array([j["position"] for j in skel["joints"]])
    assert np.all(pos[:, 2] > 0) and np.all(pos[:, 2] < 1.82)
    names = sorted(p.name for p in (tmp_path / "masks").iterdir())
    assert names == ["body_front.png", "body_lateral.png", "input_front.png", "input_lateral.png"]
    assert cv2.imread(str(tmp_path / "masks" / "body_front.png"), cv2.IMREAD_GRAYSCALE).shape == (128, 128)


def test_a_mask_drawn_in_dark_grey_gives_the_body_of_the_same_mask_in_white(inputs, tmp_path, capsys):
    """DESIGN: anything non-black is body."""
    bodies = []
    for name in ("dim.png", "a_front"):
        rc, stdout, err = run(["reconstruct", "--front", inputs[name], "--out", tmp_path / "o.obj", "--json"], capsys)
        assert rc == 0, err
        bodies.append(json.loads(stdout)["coeffs"])
    assert bodies[0] == bodies[1]


def test_one_mask_predicts_the_missing_view(inputs, tmp_path, capsys):
    rc, stdout, err = run(["reconstruct", "--front", inputs["b_front"], "--out", tmp_path / "b.obj",
                           "--masks-dir", tmp_path / "m"], capsys)
    assert rc == 0, err
    assert "frontal net" in stdout
    lateral = cv2.imread(str(tmp_path / "m" / "body_lateral.png"), cv2.IMREAD_GRAYSCALE)
    assert lateral.shape == (128, 128) and (lateral > 0).mean() > 0.05
    assert not (tmp_path / "m" / "input_lateral.png").exists()


def test_reconstruct_with_refinement_reports_iou_before_and_after(inputs, tmp_path, capsys):
    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"],
                           "--net", "joint", "--out", tmp_path / "r.obj", "--refine", "--json"], capsys)
    assert rc == 0, err
    report = json.loads(stdout)
    r = report["refine"]
    assert set(r["iou_before"]) == set(r["iou_after"]) == {"front", "lateral"} and r["kept"] in ("refined", "initial")
    assert "refine" in report["timings_ms"] and "refine" not in report["repairs"]


def test_refinement_with_one_mask_says_why_it_keeps_the_body(inputs, tmp_path, capsys):
    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "r.obj", "--refine"],
                          capsys)
    assert rc == 0, err
    assert "not refined: with one mask" in stdout
    header = (tmp_path / "r.obj").read_text().splitlines()[0]
    assert "network's body kept" in header and ", refined" not in header, header


def test_a_scan_no_unit_makes_a_person_is_refused_early(tmp_path, capsys):
    from shapemask_studio.core.body_space import BodySpace
    from shapemask_studio.core.export import to_obj

    space = BodySpace.load()
    v = space.mean - space.mean.min(axis=0)
    path = tmp_path / "doll.obj"  # 40 units tall: 40 m, 0.4 m, 4 cm or 1.02 m in inches, none a person
    path.write_text(to_obj(v * (40.0 / np.ptp(v[:, 2])), space.faces))
    rc, _, err = run(["reconstruct", "--scan", path, "--out", tmp_path / "o.obj"], capsys)
    assert rc == cli.EXIT_BAD_INPUT and "not a person's height" in err and "--unit" in err, err
    assert "--up right" not in err
    rc, _, err = run(["reconstruct", "--scan", path, "--up", "z", "--out", tmp_path / "o.obj"], capsys)
    assert rc == cli.EXIT_BAD_INPUT and "along the given up axis +z" in err and "is --up right?" in err, err
    assert not (tmp_path / "o.obj").exists()
    # masks from it: refused as well (they were written, with a notice, and exit 0)
    rc, _, err = run(["masks", "--scan", path, "--out-dir", tmp_path / "m"], capsys)
    assert rc == cli.EXIT_BAD_INPUT and "not a person's height" in err and "--unit" in err, err
    assert "--height-cm" not in err and not (tmp_path / "m" / "front.png").exists()


def test_masks_dir_never_overwrites_an_input(inputs, tmp_path, capsys):
    folder = tmp_path / "m"
    folder.mkdir()
    src = folder / "input_front.png"  # the name --masks-dir would write the framed frontal input to
    src.write_bytes(Path(inputs["a_front"]).read_bytes())
    before = src.read_bytes()
    rc, _, err = run(["reconstruct", "--front", src, "--out", tmp_path / "o.obj", "--masks-dir", folder], capsys)
    assert rc == cli.EXIT_BAD_INPUT and "would be overwritten" in err, err
    assert src.read_bytes() == before and not (tmp_path / "o.obj").exists()


def test_reconstruct_from_a_scan_overlays_it(inputs, tmp_path, capsys):
    out = tmp_path / "fit.obj"
    rc, stdout, err = run(["reconstruct", "--scan", inputs["scan"], "--out", out, "--json", "--heatmap",
                           "--skeleton", tmp_path / "s.json"], capsys)
    assert rc == 0, err
    report = json.loads(stdout)
    det = report["scan"]["detected"]
    assert (det["unit"], det["up"], det["facing"]) == ("cm", "+z", "-x")
    assert set(report["scan"]["distance_to_scan"]) == {"mean_mm", "p95_mm", "max_mm"}
    assert report["measurements_cm"]["stature"] == pytest.approx(168.0, abs=1.0), "the scan's own height"
    fit = np.asarray(_obj(out).vertices)
    scan = np.asarray(_obj(inputs["scan"]).vertices)
    assert len(fit) == N_VERTICES
    # In the scan's frame and units (cm): within a few cm of the scan everywhere that matters.
    assert np.median(cKDTree(scan).query(fit)[0]) < 4.0
    assert np.ptp(fit[:, 2]) == pytest.approx(np.ptp(scan[:, 2]), rel=0.01)
    skel = json.loads((tmp_path / "s.json").read_text())
    assert skel["units"] == "cm"
    assert skel["height_cm"] == pytest.approx(168.0, abs=1.0)  # (as the masks' skeleton file says its stature)
    # Measured at another stature, the body in the files keeps the scan's size, and the skeleton says so (it
    # said 190 beside positions of a body of 168 cm).
    rc, stdout, err = run(["reconstruct", "--scan", inputs["scan"], "--out", out, "--json", "--height-cm", "190",
                           "--skeleton", tmp_path / "s.json"], capsys)
    assert rc == 0, err
    assert json.loads(stdout)["measurements_cm"]["stature"] == pytest.approx(190.0, abs=0.5)
    skel = json.loads((tmp_path / "s.json").read_text())
    assert skel["height_cm"] == pytest.approx(168.0, abs=1.0)
    assert np.ptp([j["position"][2] for j in skel["joints"]]) < 168.0


def test_a_body_far_from_the_scan_is_warned_about(inputs, tmp_path, capsys, monkeypatch):
    """A body lying far from its scan in places (a scan cut off at the feet made one of 159 cm with no word
    said) is warned about, with the p95 distance the report gives, and without --height-cm saying to pass it;
    on stderr in text. (The threshold is set about the body's own p95, so that it is tested whatever the
    weights: the untrained test weights' body lies some 4 cm from the scan at p95.)"""
    import re

    from shapemask_studio.core import scan_import

    given = ["reconstruct", "--scan", inputs["scan"], "--out", tmp_path / "o.obj", "--up", "z", "--facing", "-x"]
    monkeypatch.setattr(scan_import, "FAR_FROM_SCAN_P95_MM", 1e9)
    rc, stdout, err = run(given + ["--json"], capsys)
    assert rc == 0, err
    report = json.loads(stdout)
    p95 = report["scan"]["distance_to_scan"]["p95_mm"]
    assert not [w for w in report["warnings"] if "lies far from the scan" in w], report["warnings"]
    monkeypatch.setattr(scan_import, "FAR_FROM_SCAN_P95_MM", p95 - 0.5)
    rc, stdout, err = run(given + ["--json"], capsys)
    report = json.loads(stdout)
    far = [w for w in report["warnings"] if w.startswith("the fitted body lies far from the scan in places")]
    assert rc == 0 and len(far) == 1, report["warnings"]
    assert float(re.search(r"\(p95 ([\d.]+) mm\)", far[0]).group(1)) == pytest.approx(p95, abs=0.06)
    assert "cut off" in far[0] and "--height-cm" in far[0]
    rc, stdout, err = run(given + ["--height-cm", "170"], capsys)
    far = [line for line in err.splitlines() if line.startswith("warning: the fitted body lies far from the scan")]
    assert rc == 0 and len(far) == 1 and "--height-cm" not in far[0] and "warning" not in stdout, err


def test_scan_overrides_are_used(inputs, tmp_path, capsys):
    rc, stdout, err = run(["reconstruct", "--scan", inputs["scan"], "--out", tmp_path / "o.obj", "--json",
                           "--unit", "cm", "--up", "z", "--facing", "-x"], capsys)
    assert rc == 0, err
    det = json.loads(stdout)["scan"]["detected"]
    assert det["unit_source"] == det["up_source"] == det["facing_source"] == "given"
    # Any axis, signed (a scan stored upside down, an X-up file), as the detection reports them.
    rc, stdout, err = run(["masks", "--scan", inputs["scan"], "--out-dir", tmp_path / "m", "--json",
                           "--up", "+z", "--facing", "-x"], capsys)
    assert rc == 0 and json.loads(stdout)["detected"]["up"] == "+z", err
    rc, stdout, err = run(["masks", "--scan", inputs["scan"], "--out-dir", tmp_path / "m2", "--up", "-z", "--json"],
                          capsys)
    assert "invalid choice" not in err and (rc == 2 or json.loads(stdout)["detected"]["up"] == "-z"), err


# --------------------------------------------------------------- masks, swap
def test_masks_from_a_scan(inputs, tmp_path, capsys):
    out_dir = tmp_path / "new"
    rc, stdout, err = run(["masks", "--scan", inputs["scan"], "--out-dir", out_dir], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in out_dir.iterdir()) == ["front.png", "lateral.png", "report.json"]
    for name in ("front.png", "lateral.png"):
        img = cv2.imread(str(out_dir / name), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (128, 128) and set(np.unique(img)) <= {0, 255}
    report = json.loads((out_dir / "report.json").read_text())
    assert {"detected", "notices", "repairs", "warnings"} <= set(report)
    assert "unit cm" in stdout
    assert report["lateral_layout"] in ("whole", "paper") and f"lateral.png: the {report['lateral_layout']} layout" \
        in stdout, "the report says which layout lateral.png is in"


def test_a_body_is_written_y_up_for_maya_and_unity_on_request(inputs, tmp_path, capsys):
    base = ["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"], "--height-cm", "180"]
    assert run([*base, "--out", tmp_path / "z.obj"], capsys)[0] == 0
    rc, _, err = run([*base, "--out", tmp_path / "y.obj", "--y-up", "--skeleton", tmp_path / "y.json"], capsys)
    assert rc == 0, err
    z, y = (np.asarray(_obj(tmp_path / f"{k}.obj").vertices) for k in "zy")
    np.testing.assert_allclose(y, np.c_[z[:, 0], z[:, 2], -z[:, 1]], atol=1e-6)
    assert "Y up, facing +Z" in (tmp_path / "y.obj").read_text()[:400]
    skel = json.loads((tmp_path / "y.json").read_text())
    assert skel["frame"].startswith("Y up") and max(j["position"][1] for j in skel["joints"]) < 1.8
    rc, _, err = run(["reconstruct", "--scan", inputs["scan"], "--out", tmp_path / "s.obj", "--y-up"], capsys)
    assert rc == 2 and "scan's own frame" in err


def test_the_measurements_are_written_as_csv(inputs, tmp_path, capsys):
    import csv

    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"], "--json",
                           "--height-cm", "176", "--out", tmp_path / "b.obj", "--measurements", tmp_path / "m.csv"],
                          capsys)
    assert rc == 0, err
    rows = list(csv.reader((tmp_path / "m.csv").open()))
    table = {r[0]: r[1] for r in rows[1:-1]}
    reported = json.loads(stdout)["measurements_cm"]
    assert set(table) == set(reported) and float(table["stature"]) == 176.0
    assert all(float(table[k]) == pytest.approx(v, abs=0.05) for k, v in reported.items() if v is not None)
    assert rows[-1][0] == "source" and "a_front.png" in rows[-1][2]
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "c.obj", "--measurements",
                      tmp_path / "m.txt"], capsys)
    assert rc == 2 and ".csv" in err


def test_swap(inputs, tmp_path, capsys):
    rc, stdout, err = run(["swap", "--a-front", inputs["a_front"], "--a-lateral", inputs["a_lateral"],
                           "--b-front", inputs["b_front"], "--b-lateral", inputs["b_lateral"],
                           "--out-dir", tmp_path / "sw", "--json"], capsys)
    assert rc == 0, err
    names = sorted(p.name for p in (tmp_path / "sw").iterdir())
    assert names == ["a_front_b_lateral.obj", "b_front_a_lateral.obj", "swap.json"]
    report = json.loads(stdout)
    ab = report["bodies"]["a_front_b_lateral"]
    assert ab["front"].endswith("a_front.png") and ab["lateral"].endswith("b_lateral.jpg") and ab["net"] == "joint"
    for name in names[:2]:
        v = np.asarray(_obj(tmp_path / "sw" / name).vertices)
        assert len(v) == N_VERTICES and np.ptp(v[:, 2]) == pytest.approx(1.70, abs=1e-6)
        header = (tmp_path / "sw" / name).read_text().splitlines()[0]
        layout = report["bodies"][name[:-4]]["lateral_layout"]
        assert f"lateral mask read in the {layout} layout" in header, header


def test_each_swapped_body_is_that_pair_of_masks_body(tmp_path, capsys, monkeypatch):
    """(With the shipped weights: the untrained test weights give nearly one body whatever the masks.)"""
    shipped = Path(__file__).resolve().parents[1] / "resources"
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(shipped))
    f = {f"{who}_{view}": shipped / "samples" / f"{view}_{i}.png" for who, i in (("a", 0), ("b", 1))
         for view in ("front", "lateral")}
    rc, _, err = run(["swap", "--a-front", f["a_front"], "--a-lateral", f["a_lateral"], "--b-front", f["b_front"],
                      "--b-lateral", f["b_lateral"], "--out-dir", tmp_path / "sw"], capsys)
    assert rc == 0, err
    for name, front, lateral, own in (("a_front_b_lateral", "a_front", "b_lateral", "a_lateral"),
                                      ("b_front_a_lateral", "b_front", "a_lateral", "b_lateral")):
        bodies = {}
        for key, lat in (("pair", lateral), ("own", own)):
            rc, _, err = run(["reconstruct", "--front", f[front], "--lateral", f[lat],
                              "--out", tmp_path / f"{name}_{key}.obj"], capsys)
            assert rc == 0, err
            bodies[key] = np.asarray(_obj(tmp_path / f"{name}_{key}.obj").vertices)
        swapped = np.asarray(_obj(tmp_path / "sw" / f"{name}.obj").vertices)
        np.testing.assert_allclose(swapped, bodies["pair"], atol=1e-6)
        assert np.abs(swapped - bodies["own"]).mean() > 2e-3, "a subject's own body (m)"


def test_swap_says_what_refinement_did_and_never_writes_over_an_input(inputs, tmp_path, capsys):
    """With --refine, each body's line says whether it was refined or why not, as reconstruct's does; an input
    file named like one of the outputs in --out-dir is refused, not overwritten."""
    out = tmp_path / "sw"
    rc, stdout, err = run(["swap", "--a-front", inputs["a_front"], "--a-lateral", inputs["a_lateral"],
                           "--b-front", inputs["b_front"], "--b-lateral", inputs["b_lateral"], "--out-dir", out,
                           "--refine"], capsys)
    assert rc == 0, err
    for name in ("a_front_b_lateral", "b_front_a_lateral"):
        assert any(line.startswith(f"{name}: refined: ") or line.startswith(f"{name}: not refined: ")
                   for line in stdout.splitlines()), stdout
        assert "refine" in (out / f"{name}.obj").read_text().splitlines()[0]
    inside = out / "swap.json"
    inside.write_bytes(Path(inputs["a_front"]).read_bytes())
    rc, _, err = run(["swap", "--a-front", inside, "--a-lateral", inputs["a_lateral"],
                      "--b-front", inputs["b_front"], "--b-lateral", inputs["b_lateral"], "--out-dir", out], capsys)
    assert rc == 2 and "is one of the inputs" in err
    assert inside.read_bytes() == Path(inputs["a_front"]).read_bytes()


# -------------------------------------------------------------------- errors
def _error_cases(f, tmp):
    return {
        "missing file": (["reconstruct", "--front", tmp / "nope.png", "--out", tmp / "o.obj"], "not found"),
        "empty mask": (["reconstruct", "--front", f["black.png"], "--out", tmp / "o.obj"], "empty"),
        "all white": (["reconstruct", "--lateral", f["white.png"], "--out", tmp / "o.obj"], "white"),
        "not a body": (["reconstruct", "--front", f["bar.png"], "--out", tmp / "o.obj"], "standing body"),
        "corrupt image": (["reconstruct", "--front", f["corrupt.png"], "--out", tmp / "o.obj"], "decode"),
        "no input": (["reconstruct", "--out", tmp / "o.obj"], "give a frontal mask"),
        "both": (["reconstruct", "--front", f["a_front"], "--scan", f["scan"], "--out", tmp / "o.obj"], "not both"),
        "net needs a view": (["reconstruct", "--front", f["a_front"], "--net", "lateral", "--out", tmp / "o.obj"],
                             "lateral mask"),
        "bad height": (["reconstruct", "--front", f["a_front"], "--height-cm", "0", "--out", tmp / "o.obj"],
                       "height"),
        "not obj": (["reconstruct", "--front", f["a_front"], "--out", tmp / "o.ply"], ".obj"),
        "missing folder": (["reconstruct", "--front", f["a_front"], "--out", tmp / "no" / "o.obj"], "folder"),
        "unit without scan": (["reconstruct", "--front", f["a_front"], "--unit", "cm", "--out", tmp / "o.obj"],
                              "--scan only"),
        "corrupt scan": (["reconstruct", "--scan", f["corrupt.ply"], "--out", tmp / "o.obj"], "cannot read"),
        "masks corrupt scan": (["masks", "--scan", f["corrupt.ply"], "--out-dir", tmp / "d"], "cannot read"),
        "swap missing": (["swap", "--a-front", f["a_front"], "--a-lateral", f["a_lateral"],
                          "--b-front", f["b_front"], "--b-lateral", tmp / "nope.png", "--out-dir", tmp / "d"],
                         "not found"),
        "skeleton is a folder": (["reconstruct", "--front", f["a_front"], "--out", tmp / "o.obj",
                                  "--skeleton", tmp / "adir.json"], "folder"),
        "out is a folder": (["reconstruct", "--front", f["a_front"], "--out", tmp / "adir.obj"], "is a folder"),
        "a folder as the mask": (["reconstruct", "--front", tmp / "adir.json", "--out", tmp / "o.obj"], "is a folder"),
        "a folder as the scan": (["reconstruct", "--scan", tmp / "adir.json", "--out", tmp / "o.obj"], "is a folder"),
        "out is the input": (["reconstruct", "--scan", f["scan"], "--out", f["scan"]], "would be overwritten"),
        "masks-dir is a file": (["reconstruct", "--front", f["a_front"], "--out", tmp / "o.obj",
                                 "--masks-dir", f["a_front"]], "--masks-dir"),
        "wrong unit": (["reconstruct", "--scan", f["scan"], "--unit", "m", "--out", tmp / "o.obj"],
                       "cm would make it 1.68 m"),
        "masks wrong unit": (["masks", "--scan", f["scan"], "--unit", "mm", "--out-dir", tmp / "d"], "is the unit right"),
        "swap names the bad input": (["swap", "--a-front", f["a_front"], "--a-lateral", f["a_lateral"],
                                      "--b-front", f["b_front"], "--b-lateral", f["bar.png"], "--out-dir", tmp / "d"],
                                     "--b-lateral: "),
        "an inverted mask": (["reconstruct", "--front", f["inverted.png"], "--out", tmp / "o.obj"], "inverted"),
        "a mask file is named": (["reconstruct", "--front", f["bar.png"], "--out", tmp / "o.obj"], "bar.png: front mask"),
    }


def test_a_body_painted_black_on_a_transparent_layer_is_read(inputs, tmp_path, capsys):
    """Black everywhere, the body only in the alpha channel (a silhouette painted on a transparent layer): the
    opaque part is the body, as the same mask in white on black gives."""
    rc, stdout, err = run(["reconstruct", "--front", inputs["alpha_only.png"], "--out", tmp_path / "a.obj", "--json"],
                          capsys)
    assert rc == 0, err
    rc, plain, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "b.obj", "--json"], capsys)
    assert rc == 0, err
    assert json.loads(stdout)["coeffs"] == pytest.approx(json.loads(plain)["coeffs"], abs=1e-4)


@pytest.mark.parametrize("case", list(_error_cases({k: Path(k) for k in (
    "black.png", "white.png", "bar.png", "corrupt.png", "a_front", "a_lateral", "b_front", "scan", "corrupt.ply",
    "alpha_only.png", "inverted.png")},
    Path("."))))
def test_bad_input_exits_2_and_writes_nothing(inputs, tmp_path, capsys, case):
    (tmp_path / "adir.json").mkdir()
    (tmp_path / "adir.obj").mkdir()
    argv, message = _error_cases(inputs, tmp_path)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    rc, stdout, err = run(argv, capsys)
    assert rc == cli.EXIT_BAD_INPUT
    assert err.startswith("error: ") and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before, "nothing written"
    assert list((tmp_path / "adir.json").iterdir()) == []


def test_bad_input_with_json_prints_the_error_as_json_too(inputs, tmp_path, capsys):
    """A script reading ``--json`` got an empty stdout on bad input: it gets the error there too."""
    rc, stdout, err = run(["reconstruct", "--front", inputs["black.png"], "--out", tmp_path / "o.obj", "--json"],
                          capsys)
    assert rc == cli.EXIT_BAD_INPUT and err.startswith("error: ")
    report = json.loads(stdout)
    assert report["exit_code"] == cli.EXIT_BAD_INPUT and report["error"] in err
    rc, stdout, _ = run(["reconstruct", "--front", inputs["black.png"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == cli.EXIT_BAD_INPUT and stdout == ""


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header says width x height (8-bit grey) and that holds no pixels."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IEND", b""))


@pytest.mark.parametrize("side", [12000, 30000])
def test_a_huge_image_in_a_small_file_is_refused_before_decoding(tmp_path, capsys, side):
    path = tmp_path / "bomb.png"
    path.write_bytes(_png_header(side, side))
    rc, _, err = run(["reconstruct", "--front", path, "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "too large" in err and "megapixels" in err, err


def test_a_poor_fit_is_warned_about(inputs, tmp_path, capsys, monkeypatch):
    from shapemask_studio.core import masks, scan_import

    monkeypatch.setattr(masks, "POOR_FIT_IOU", 1.01)  # the test weights are untrained: every fit is poor
    monkeypatch.setattr(scan_import, "FAR_FROM_SCAN_P95_MM", np.inf)  # (and far from the scan: not this test's)
    rc, stdout, err = run(["reconstruct", "--front", inputs["upside_down.png"], "--out", tmp_path / "o.obj",
                           "--json"], capsys)
    assert rc == 0, err
    report = json.loads(stdout)
    assert len(report["warnings"]) == 1 and "upside down" in report["warnings"][0]
    rc, stdout, err = run(["reconstruct", "--scan", inputs["scan"], "--out", tmp_path / "o.obj", "--json"], capsys)
    assert rc == 0, err
    warnings = json.loads(stdout)["warnings"]  # from a scan: what to pass if its frame was detected wrong
    assert len(warnings) == 1 and "the scan's masks poorly" in warnings[0] and "--up, --facing" in warnings[0]
    rc, stdout, err = run(["masks", "--scan", inputs["scan"], "--out-dir", tmp_path / "m"], capsys)
    # masks alone, too; on stderr, where a batch script watching it sees it
    assert rc == 0 and "warning: the body matches the scan's masks poorly" in err and "warning" not in stdout, err
    assert json.loads((tmp_path / "m" / "report.json").read_text())["warnings"] == warnings
    monkeypatch.setattr(masks, "POOR_FIT_IOU", 0.0)
    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == 0 and "warning" not in stdout + err


def test_weights_with_damaged_bytes_are_refused(inputs, tmp_path, capsys, monkeypatch):
    """A block of zeros inside a tensor of a weights file: torch.load reads it without a word (the bodies come
    out a little wrong); the entries' checksums tell, and the file is refused, named."""
    import shutil
    import zipfile

    res = tmp_path / "res"
    shutil.copytree(resource_path("weights"), res / "weights")
    (res / "body_space.npz").symlink_to(resource_path("body_space.npz"))
    path = res / "weights" / "frontal.pt"
    with zipfile.ZipFile(path) as zf:
        entry = max(zf.infolist(), key=lambda i: i.file_size)
        start = entry.header_offset + 30 + len(entry.filename.encode()) + len(entry.extra)
    data = bytearray(path.read_bytes())
    data[start + 1024:start + 1024 + 4096] = bytes(4096)
    path.write_bytes(bytes(data))
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(res))
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "frontal.pt" in err and "damaged" in err, err
    assert not (tmp_path / "o.obj").exists()


def test_branch_files_swapped_that_do_not_say_which_they_hold_are_refused_at_load(inputs, tmp_path, capsys,
                                                                                   monkeypatch):
    """frontal.pt and lateral.pt swapped, from a time their files did not say which view they hold: refused
    when the weights load, clearly (before, a RuntimeError about tensor sizes at the first prediction)."""
    import shutil

    shipped = Path(__file__).resolve().parents[1] / "resources"  # (resource_path points at untrained weights)
    res = tmp_path / "res"
    shutil.copytree(shipped / "weights", res / "weights")
    (res / "body_space.npz").symlink_to(shipped / "body_space.npz")
    for name, other in (("frontal.pt", "lateral.pt"), ("lateral.pt", "frontal.pt")):
        ck = torch.load(shipped / "weights" / other, weights_only=True)
        ck.pop("view", None)
        torch.save(ck, res / "weights" / name)
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(res))
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "do not fit together" in err and "internal" not in err.lower(), err
    predictor = Predictor.load(shipped / "weights", shipped / "body_space.npz")  # framed inputs of two shapes
    with pytest.raises(ShapeMaskError, match="both alike"):
        predictor.predict_inputs(np.zeros((128, 128), np.float32), np.zeros((2, 128, 128), np.float32))


def test_a_mirrored_lateral_mask_or_swapped_views_are_named(tmp_path, capsys, monkeypatch):
    """A poor fit whose cause can be undone (the lateral mask mirrored, the views swapped, both upside down):
    the warning names it and what the body would match then (it listed five possible causes)."""
    shipped = Path(__file__).resolve().parents[1] / "resources"
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(shipped))
    front = cv2.imread(str(shipped / "samples" / "front_0.png"), cv2.IMREAD_GRAYSCALE)
    lateral = cv2.imread(str(shipped / "samples" / "lateral_0.png"), cv2.IMREAD_GRAYSCALE)
    cases = {"the lateral mask is mirrored": (front, lateral[:, ::-1]),
             "the frontal and lateral masks are swapped": (lateral, front),
             "the masks are upside down": (front[::-1], lateral[::-1])}
    for words, (f, lat) in cases.items():
        cv2.imwrite(str(tmp_path / "f.png"), f)
        cv2.imwrite(str(tmp_path / "l.png"), lat)
        rc, stdout, err = run(["reconstruct", "--front", tmp_path / "f.png", "--lateral", tmp_path / "l.png",
                               "--out", tmp_path / "o.obj"], capsys)
        assert rc == 0 and f"it seems {words}" in err, stdout + err
    rc, stdout, err = run(["reconstruct", "--front", shipped / "samples" / "front_0.png", "--lateral",
                           shipped / "samples" / "lateral_0.png", "--out", tmp_path / "o.obj"], capsys)
    assert rc == 0 and "warning" not in stdout + err


def test_a_body_cut_off_at_the_edge_or_one_view_upside_down_is_warned_about(tmp_path, capsys, monkeypatch):
    """Feet cut off at the image's edge: the body came out 20% stouter with no word (a warning now says why, and
    one poor view is not hidden by the other's good match); the frontal mask alone upside down is named."""
    shipped = Path(__file__).resolve().parents[1] / "resources"
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(shipped))
    front = cv2.imread(str(shipped / "samples" / "front_0.png"), cv2.IMREAD_GRAYSCALE)
    lateral = shipped / "samples" / "lateral_0.png"
    rows = np.flatnonzero(front.any(axis=1))
    cv2.imwrite(str(tmp_path / "no_feet.png"), front[: rows[0] + int(0.85 * (rows[-1] - rows[0]))])
    rc, stdout, err = run(["reconstruct", "--front", tmp_path / "no_feet.png", "--lateral", lateral, "--out",
                           tmp_path / "o.obj", "--json"], capsys)
    assert rc == 0, err
    report = json.loads(stdout)
    assert min(report["iou"].values()) < 0.8 <= np.mean(list(report["iou"].values())), report["iou"]
    cut, poor = report["warnings"]
    assert "bottom edge" in cut and "matches the masks poorly" in poor, report["warnings"]
    cv2.imwrite(str(tmp_path / "upside_down.png"), front[::-1])
    rc, stdout, err = run(["reconstruct", "--front", tmp_path / "upside_down.png", "--lateral", lateral, "--out",
                           tmp_path / "o.obj"], capsys)
    assert rc == 0 and "it seems the frontal mask is upside down" in err, err


def test_measurements_at_the_default_stature_are_warned_about(inputs, tmp_path, capsys):
    """Masks carry no scale: measurements written without --height-cm are at 170 cm, and the user is told."""
    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj",
                           "--measurements", tmp_path / "m.csv", "--json"], capsys)
    assert rc == 0, err
    assert any("default" in w and "--height-cm" in w for w in json.loads(stdout)["warnings"])
    rc, stdout, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj",
                           "--measurements", tmp_path / "m.csv", "--height-cm", "181", "--json"], capsys)
    assert rc == 0 and not any("--height-cm" in w for w in json.loads(stdout)["warnings"])


def test_the_reports_of_every_command_list_warnings_and_outputs_at_the_top(inputs, tmp_path, capsys, monkeypatch):
    """A script reads ``warnings`` and ``outputs`` alike from reconstruct, masks and swap; swap's warnings go to
    stderr as the others' do."""
    from shapemask_studio.core import masks

    monkeypatch.setattr(masks, "POOR_FIT_IOU", 1.01)  # (untrained weights: every fit poor, every body warned of)
    rc, stdout, err = run(["swap", "--a-front", inputs["a_front"], "--a-lateral", inputs["a_lateral"],
                           "--b-front", inputs["b_front"], "--b-lateral", inputs["b_lateral"],
                           "--out-dir", tmp_path / "sw"], capsys)
    assert rc == 0 and "warning (a_front_b_lateral)" in err and "warning" not in stdout, stdout + err
    report = json.loads((tmp_path / "sw" / "swap.json").read_text())
    assert [w.split(":")[0] for w in report["warnings"]] == ["a_front_b_lateral", "b_front_a_lateral"]
    assert sorted(Path(p).name for p in report["outputs"]) == sorted(p.name for p in (tmp_path / "sw").iterdir())
    rc, stdout, err = run(["masks", "--scan", inputs["scan"], "--out-dir", tmp_path / "m", "--json"], capsys)
    assert rc == 0, err
    assert sorted(Path(p).name for p in json.loads(stdout)["outputs"]) == ["front.png", "lateral.png", "report.json"]


def test_huge_image_is_refused(tmp_path, capsys):
    path = tmp_path / "huge.png"
    cv2.imwrite(str(path), np.zeros((9000, 9000), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    rc, _, err = run(["reconstruct", "--front", path, "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "too large" in err


def test_missing_and_mismatched_weights(inputs, tmp_path, capsys, monkeypatch):
    empty = tmp_path / "res"
    empty.mkdir()
    (empty / "body_space.npz").symlink_to(resource_path("body_space.npz"))
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(empty))
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "weights" in err
    _write_weights(empty / "weights", "0" * 64)
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "another body space" in err
    _write_weights(empty / "weights", sha256_of(resource_path("body_space.npz")))
    (empty / "weights" / "joint.pt").write_text("garbage")
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    # Clear, and without torch's advice to load with weights_only=False (unpickling an untrusted file).
    assert rc == 2 and "joint.pt" in err and "corrupt" in err and "weights_only" not in err, err
    # A joint head from another training (other output or descriptor sizes), without a body-space hash:
    # refused at load, not a crash at the first two-mask prediction.
    from shapemask_studio.core.nets import JointArgs

    for args, words in ((JointArgs(n_out=40), "40 coefficients"), (JointArgs(descriptor=256), "256-d")):
        joint = JointMaskNet(args)
        torch.save({"format": WEIGHTS_FORMAT, "kind": "joint", "args": asdict(args),
                    "state_dict": joint.state_dict(), "preset": "cpu"}, empty / "weights" / "joint.pt")
        rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"],
                          "--out", tmp_path / "o.obj"], capsys)
        assert rc == 2 and "joint.pt" in err and words in err, err
    # args that no head can have (outline readings without profiles): refused at load, clearly
    args = {**asdict(JointArgs()), "outline": True}
    torch.save({"format": WEIGHTS_FORMAT, "kind": "joint", "args": args, "state_dict": JointMaskNet().state_dict(),
                "preset": "cpu"}, empty / "weights" / "joint.pt")
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"],
                      "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "joint.pt" in err and "do not match" in err and "outline needs profiles" in err, err
    assert not (tmp_path / "o.obj").exists()
    # the shipped files swapped, copied over each other, or a branch beside another training's joint head
    import shutil

    shipped = Path(__file__).resolve().parents[1] / "resources" / "weights"  # (resource_path now points at `empty`)
    for name, source, words in (("frontal.pt", "lateral.pt", "frontal.pt holds the lateral branch"),
                                ("lateral.pt", "frontal.pt", "lateral.pt holds the frontal branch"), (None, None, None)):
        for n in ("frontal.pt", "lateral.pt", "joint.pt"):
            shutil.copy(shipped / n, empty / "weights" / n)
        if name:
            shutil.copy(shipped / source, empty / "weights" / name)
        else:
            ck = torch.load(shipped / "joint.pt", weights_only=True)
            ck["config"] = {**ck["config"], "features": "runs/another/features.npz"}
            torch.save(ck, empty / "weights" / "joint.pt")
            words = "readout was fitted with another joint head"
        rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
        assert rc == 2 and words in err, err
    assert not (tmp_path / "o.obj").exists()
    # a weights file of the right kind whose tables are not tables; one whose tensors are of another net
    # (one line, not load_state_dict's kilobytes); a plain pickle (no torch warning before the error)
    import pickle

    for name, change, words in (("joint.pt", {"config": "x"}, "'config' is not a table"),
                                ("frontal.pt", {"readout_config": [1]}, "'readout_config' is not a table"),
                                ("frontal.pt", {"args": {**asdict(BranchArgs()), "growth": 8}}, "do not match")):
        for n in ("frontal.pt", "lateral.pt", "joint.pt"):
            shutil.copy(shipped / n, empty / "weights" / n)
        ck = torch.load(shipped / name, weights_only=True)
        torch.save({**ck, **change}, empty / "weights" / name)
        rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
        assert rc == 2 and name in err and words in err and len(err.splitlines()) == 1 and len(err) < 700, err
    with open(empty / "weights" / "frontal.pt", "wb") as fh:
        pickle.dump({"format": WEIGHTS_FORMAT, "kind": "branch", "x": {1, 2}}, fh)
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", tmp_path / "o.obj"], capsys)
    assert rc == 2 and "frontal.pt" in err and "corrupt" in err, err
    assert not [w for w in caught if "pickle" in str(w.message) or "weights_only" in str(w.message)], caught


def test_the_module_runs_as_a_program(inputs, tmp_path, resources):
    env = dict(os.environ, SHAPEMASK_RESOURCES=str(resources))
    bad = subprocess.run([sys.executable, "-m", "shapemask_studio.cli", "reconstruct", "--front",
                          str(inputs["black.png"]), "--out", str(tmp_path / "o.obj")],
                         capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and "empty" in bad.stderr
    usage = subprocess.run([sys.executable, "-m", "shapemask_studio.cli", "reconstruct"],
                           capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert usage.returncode == 2 and "--out" in usage.stderr


def test_a_closed_pipe_and_a_bug_end_in_one_line_not_a_traceback(inputs, tmp_path, resources, capsys, monkeypatch):
    env = dict(os.environ, SHAPEMASK_RESOURCES=str(resources))
    cmd = (f"{sys.executable} -m shapemask_studio.cli reconstruct --front {inputs['a_front']} "
           f"--out {tmp_path / 'o.obj'} --json | head -c 1")
    piped = subprocess.run(cmd, shell=True, capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert piped.stdout == "{" and "Traceback" not in piped.stderr, piped.stderr
    assert (tmp_path / "o.obj").exists()  # the body was written before the report

    def bug(args):
        raise TypeError("unsupported operand")

    monkeypatch.setattr(cli, "cmd_masks", bug)  # (the parser is built at each call, from the module's names)
    rc, _, err = run(["masks", "--scan", tmp_path / "s.obj", "--out-dir", tmp_path / "m"], capsys)
    assert rc == 1 and err.startswith("error: internal error (TypeError: unsupported operand)"), err
    assert "Traceback" not in err and "SHAPEMASK_DEBUG" in err


# ----------------------------------------------------------------------- fuzz
@settings(max_examples=80)
@given(image=st.one_of(
    arrays(np.uint8, st.tuples(st.integers(1, 80), st.integers(1, 80))),
    arrays(np.uint8, st.tuples(st.integers(1, 40), st.integers(1, 40), st.sampled_from([1, 3, 4]))),
    arrays(np.float32, st.tuples(st.integers(1, 40), st.integers(1, 40)),
           elements=st.one_of(st.floats(-2, 300, width=32), st.just(np.float32(np.nan)))),
    arrays(np.bool_, st.tuples(st.integers(1, 80), st.integers(1, 80))),
))
def test_fuzzed_masks_give_an_input_or_a_clear_error(image):
    try:
        framed, repairs, cleaned = Predictor.prepare(image, "front")
    except ShapeMaskError as exc:
        assert str(exc)
        return
    assert framed.shape == (128, 128) and framed.dtype == np.float32
    assert np.all((framed >= 0) & (framed <= 1)) and isinstance(repairs, list)


@settings(max_examples=12, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.one_of(st.binary(max_size=300),
                      arrays(np.uint8, st.tuples(st.integers(1, 60), st.integers(1, 60))).map(
                          lambda a: cv2.imencode(".png", a)[1].tobytes())))
def test_fuzzed_files_through_the_cli(tmp_path, capsys, data):
    path = tmp_path / "fuzz.png"
    path.write_bytes(data)
    out = tmp_path / "fuzz.obj"
    if out.exists():
        out.unlink()
    rc, _, err = run(["reconstruct", "--front", path, "--out", out], capsys)
    assert rc in (0, 2)
    assert out.exists() == (rc == 0)
    if rc == 2:
        assert err.startswith("error: ")


@pytest.mark.parametrize("size", ["1200", "1200xabc", "10x10", "x"])
def test_the_app_refuses_a_bad_window_size_with_a_usage_error(size, capsys):
    """``shapemask-studio --size`` takes WxH in pixels; anything else is argparse's usage error (exit 2), said
    before any window opens, not a traceback."""
    from shapemask_studio.app.__main__ import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["--size", size])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and ("WIDTHxHEIGHT" in err or "100 to 20000" in err), err
    assert parse_args(["--size", "1560X920"]).size == (1560, 920)


def test_the_app_refuses_a_screenshot_path_that_is_one_of_its_inputs(tmp_path, capsys):
    """``shapemask-studio --front mine.png --screenshot mine.png`` would write the window over the mask."""
    from shapemask_studio.app.__main__ import parse_args

    mine = tmp_path / "mine.png"
    mine.write_bytes(b"a mask")
    for flag in ("--front", "--lateral", "--b-front", "--b-lateral", "--scan", "--session"):
        with pytest.raises(SystemExit) as exc:
            parse_args([flag, str(mine), "--screenshot", str(tmp_path / "." / "mine.png")])
        assert exc.value.code == 2 and "would be overwritten" in capsys.readouterr().err
    assert mine.read_bytes() == b"a mask"
    assert parse_args(["--front", str(mine), "--screenshot", str(tmp_path / "shot.png")]).screenshot


@pytest.mark.parametrize("name, said", [("no_folder/shot.png", "no folder"), ("shot", "name a .png"),
                                         ("shot.gif", "name a .png")])
def test_the_app_refuses_a_screenshot_it_could_not_write_before_it_loads_anything(tmp_path, capsys, name, said):
    from shapemask_studio.app.__main__ import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["--screenshot", str(tmp_path / name)])
    assert exc.value.code == 2 and said in capsys.readouterr().err
    assert parse_args(["--screenshot", str(tmp_path / "shot.JPG")]).screenshot


def test_odd_but_legal_file_names_are_written(inputs, tmp_path, capsys):
    """An input whose name is not UTF-8 (quoted in the OBJ's header as its own bytes), and an output name near
    the file system's 255-byte limit (its temporary file beside it gets a shorter name)."""
    import shutil

    odd = os.fsdecode(os.fsencode(str(tmp_path)) + b"/fr\xff.png")
    shutil.copy(inputs["a_front"], odd)
    out = tmp_path / "sw"
    rc, _, err = run(["swap", "--a-front", odd, "--a-lateral", inputs["a_lateral"], "--b-front", inputs["b_front"],
                      "--b-lateral", inputs["b_lateral"], "--out-dir", out], capsys)
    assert rc == 0, err
    assert b"fr\xff.png" in (out / "a_front_b_lateral.obj").read_bytes().split(b"\n")[0]
    long = tmp_path / ("a" * 240 + ".obj")
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--out", long], capsys)
    assert rc == 0 and long.exists(), err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["fr\udcff.png", "sw", long.name])


def _radiance_hdr(path: Path, width: int, height: int) -> None:
    """A run-length encoded Radiance .hdr of one colour: a few MB on disk for tens of megapixels (Pillow cannot
    read its header)."""
    runs = []
    for _ in range(4):  # R, G, B, exponent: runs of up to 127 equal bytes
        left = width
        while left:
            n = min(127, left)
            runs.append(bytes([128 + n, 128]))
            left -= n
    line = b"\x02\x02" + width.to_bytes(2, "big") + b"".join(runs)
    with open(path, "wb") as fh:
        fh.write(f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {height} +X {width}\n".encode())
        fh.write(line * height)


def test_an_image_too_large_for_its_header_to_be_read_is_refused_before_it_is_decoded(tmp_path):
    """A .hdr past 80 megapixels: OpenCV's own cap refuses it from its header (set by the package before cv2
    loads), with the same clear message, where decoding it would take gigabytes first."""
    _radiance_hdr(tmp_path / "huge.hdr", 9000, 9000)
    _radiance_hdr(tmp_path / "small.hdr", 64, 64)
    cmd = [sys.executable, "-m", "shapemask_studio.cli", "reconstruct", "--out", str(tmp_path / "o.obj"), "--front"]
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    import resource

    def tight():  # decoding 81 megapixels of float RGB would need about 1 GB more than this leaves
        resource.setrlimit(resource.RLIMIT_DATA, (1_500_000_000, 1_500_000_000))

    huge = subprocess.run(cmd + [str(tmp_path / "huge.hdr")], capture_output=True, text=True, cwd=REPO, env=env,
                          timeout=300, preexec_fn=tight)
    assert huge.returncode == 2 and "too large" in huge.stderr and "megapixels" in huge.stderr, huge.stderr
    small = subprocess.run(cmd + [str(tmp_path / "small.hdr")], capture_output=True, text=True, cwd=REPO, env=env,
                           timeout=300)
    assert small.returncode == 2 and "all white" in small.stderr, small.stderr  # decoded: one colour, no body


def test_a_lateral_mask_of_the_papers_layout_is_read_so_and_can_be_told(body_space, tmp_path, capsys, monkeypatch):
    """With the shipped weights: a lateral mask drawn as DESIGN.md says (no arms, no right leg) goes to the
    paper layout's weights, and the report and the OBJ say so; ``--lateral-layout`` overrides the reading."""
    from shapemask_studio.core.masks import MaskRenderer

    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(Path(__file__).resolve().parents[1] / "resources"))
    v = body_space.to_vertices(body_space.sample(1, np.random.default_rng(3))[0])
    paper = MaskRenderer(body_space.faces, body_space.parts, lateral_layout="paper")
    files = {}
    for view in ("front", "lateral"):
        files[view] = tmp_path / f"{view}.png"
        cv2.imwrite(str(files[view]), paper.view(v, view).astype(np.uint8) * 255)
    out = tmp_path / "body.obj"
    said = {}
    for layout in ("auto", "whole", "paper"):
        rc, stdout, err = run(["reconstruct", "--front", files["front"], "--lateral", files["lateral"], "--out", out,
                               "--json", "--lateral-layout", layout], capsys)
        assert rc == 0, err
        report = json.loads(stdout)
        said[layout] = report["lateral_layout"], report["iou"]["lateral"]
        header = out.read_text().splitlines()[0]
        assert ("read in the paper layout" in header) == (report["lateral_layout"] == "paper")
    assert said["auto"] == said["paper"] and said["auto"][0] == "paper"
    assert said["whole"][0] == "whole" and said["whole"][1] < said["paper"][1]
    rc, stdout, err = run(["reconstruct", "--front", files["front"], "--out", out, "--json"], capsys)
    assert rc == 0 and json.loads(stdout)["lateral_layout"] is None  # no lateral mask: none read
    swapped = tmp_path / "swap"
    rc, stdout, err = run(["swap", "--a-front", files["front"], "--a-lateral", files["lateral"], "--b-front",
                           files["front"], "--b-lateral", files["lateral"], "--out-dir", swapped, "--json"], capsys)
    assert rc == 0 and {b["lateral_layout"] for b in json.loads(stdout)["bodies"].values()} == {"paper"}
    rc, stdout, err = run(["swap", "--a-front", files["front"], "--a-lateral", files["lateral"], "--b-front",
                           files["front"], "--b-lateral", files["lateral"], "--out-dir", swapped, "--json",
                           "--lateral-layout", "whole"], capsys)
    assert rc == 0 and {b["lateral_layout"] for b in json.loads(stdout)["bodies"].values()} == {"whole"}
    rc, _, err = run(["reconstruct", "--scan", files["front"], "--out", out, "--lateral-layout", "paper"], capsys)
    assert rc == 2 and "--lateral-layout applies to a lateral mask image" in err
    # a scan's masks in either layout: the paper's leaves the arms and the right leg out of lateral.png
    scan = tmp_path / "scan.obj"
    trimesh.Trimesh(to_canonical(v, 170.0), body_space.faces, process=False).export(str(scan))
    area = {}
    for layout in ("whole", "paper"):
        rc, stdout, err = run(["masks", "--scan", scan, "--out-dir", tmp_path / layout, "--json",
                               "--lateral-layout", layout], capsys)
        assert rc == 0 and json.loads(stdout)["lateral_layout"] == layout, err
        area[layout] = (cv2.imread(str(tmp_path / layout / "lateral.png"), cv2.IMREAD_GRAYSCALE) > 0).mean()
    assert area["paper"] < area["whole"]
    with pytest.raises(SystemExit):
        cli.main(["reconstruct", "--front", str(files["front"]), "--out", str(out), "--lateral-layout", "sideways"])


def test_cli_refinement_takes_its_steps_whatever_the_clock(inputs, tmp_path, capsys, monkeypatch):
    """The app's time budget (0.85 s) made the same command give another body on a busier machine."""
    from shapemask_studio.core import refine as refine_module

    seen = []
    real = refine_module.refine
    monkeypatch.setattr(refine_module, "refine", lambda *a, **k: seen.append(k.get("config")) or real(*a, **k))
    rc, _, err = run(["reconstruct", "--front", inputs["a_front"], "--lateral", inputs["a_lateral"], "--refine",
                      "--out", tmp_path / "o.obj"], capsys)
    assert rc == 0, err
    assert len(seen) == 1 and seen[0].max_seconds == 0
