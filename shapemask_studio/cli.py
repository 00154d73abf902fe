"""``shapemask``: reconstruct a body from masks or a scan, extract a scan's masks, swap views.

::

    shapemask reconstruct [--front PNG] [--lateral PNG] [--scan MESH] --out OUT.obj
                          [--height-cm H] [--net auto|frontal|lateral|joint] [--refine] [--json]
                          [--lateral-layout auto|whole|paper] [--unit m|cm|mm|in] [--up [+-]x|y|z] [--facing -y|+y|-x|+x|-z|+z]
                          [--skeleton OUT.json] [--masks-dir DIR] [--heatmap]
    shapemask masks --scan MESH --out-dir DIR [--unit ...] [--up ...] [--facing ...] [--json]
    shapemask swap --a-front PNG --a-lateral PNG --b-front PNG --b-lateral PNG --out-dir DIR
                   [--height-cm H] [--refine] [--json] [--lateral-layout auto|whole|paper]

A lateral mask may show the whole side silhouette or, as DESIGN.md and the paper
draw it, leave the arms and the right leg out: each has its own weights, and
``auto`` (the default) reads from the mask which one it is (``core.layout``).

Bad input prints ``error: <message>`` on stderr and exits with status 2; nothing
is written then, because every output is computed first and all files are
written together at the end (each one atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from shapemask_studio.core.errors import ShapeMaskError

EXIT_BAD_INPUT = 2


# ---------------------------------------------------------------- helpers
def _rounded(d: dict, ndigits: int) -> dict:
    return {k: (round(float(v), ndigits) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}


def _prediction_report(pred, measurements: dict | None = None) -> dict:
    from shapemask_studio.core.refine import REFINE_KEY

    repairs = {k: v for k, v in pred.repairs.items() if k != REFINE_KEY}
    out = {
        "net": pred.net,
        "lateral_layout": pred.lateral_layout,
        "coeffs": [round(float(c), 5) for c in pred.coeffs],
        "iou": _rounded(pred.iou, 4),
        "timings_ms": _rounded(pred.timings_ms, 2),
        "repairs": repairs,
    }
    if REFINE_KEY in pred.repairs:
        out["refine"] = pred.repairs[REFINE_KEY][0]
    if measurements is not None:
        out["measurements_cm"] = _rounded(measurements, 1)
    return out


def _mask_files(out_dir: Path, pred) -> dict[Path, bytes]:
    """PNG files of the network inputs and of the body's own masks (incl. a predicted missing view)."""
    from shapemask_studio.core.masks import mask_to_png_bytes

    files = {out_dir / f"input_{view}.png": mask_to_png_bytes(m) for view, m in pred.inputs.items()}
    files.update({out_dir / f"body_{view}.png": mask_to_png_bytes(m) for view, m in pred.masks.items()})
    return files


def _check_out_file(path: str, suffix: str, flag: str, inputs=()) -> Path:
    p = Path(path)
    if p.suffix.lower() != suffix:
        raise ShapeMaskError(f"{flag} must name a {suffix} file, got {path}")
    if p.is_dir():
        raise ShapeMaskError(f"{flag} {path} is a folder, not a file name")
    if not p.parent.is_dir():
        raise ShapeMaskError(f"folder for {flag} does not exist: {p.parent}")
    _check_not_input(p, flag, inputs)
    return p


def _check_not_input(p: Path, flag: str, inputs=()) -> None:
    """Refuse an output file that is one of the input files (it would be overwritten)."""
    for given in inputs:
        if given is not None and Path(given).exists() and p.exists() and p.samefile(given):
            raise ShapeMaskError(f"{flag}: {p} is one of the inputs: it would be overwritten")


def _check_out_dir(path: str, flag: str = "--out-dir") -> Path:
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ShapeMaskError(f"{flag} {path} exists and is not a folder")
    if not p.exists() and not p.parent.is_dir():
        raise ShapeMaskError(f"cannot create {path} ({flag}): its parent folder does not exist")
    return p


def _fit_warnings(pred, scan=None, predictor=None) -> list[str]:
    """Warnings for what the body may not be true to: a repair that changed what the masks show (a figure
    dropped, a body cut off by the image's edge; ``core.masks.repair_warnings``), and a body that matches a
    mask poorly (upside down, cropped, views swapped, ...; from a scan: its up axis or facing detected wrong).
    With the ``predictor``, a mistake that, undone, makes the body match is named
    (:meth:`Predictor.better_reading`)."""
    from shapemask_studio.core import masks

    warnings = masks.repair_warnings(pred.repairs)
    if not masks.poor_fit(pred.iou):
        return warnings
    per_view = ", ".join(f"{k} {v:.2f}" for k, v in pred.iou.items())
    pose = ("does the person stand otherwise than in the body space's pose, the arms down and a little away from "
            "the body (arms raised or in a T-pose are not read)")
    if scan is not None:
        det = scan.detected
        return warnings + [
            f"the body matches the scan's masks poorly (IoU {per_view}): is the up axis ({det['up']}, "
            f"{det['up_source']}) or the facing ({det['facing']}, {det['facing_source']}) wrong (pass --up, "
            f"--facing), is more than one person in the scan, or {pose}?"]
    better = predictor.better_reading(pred) if predictor is not None else None
    if better is not None:
        return warnings + [f"the body matches the masks poorly (IoU {per_view}): it seems {better[0]} (undone, the "
                           f"body matches them at IoU {better[1]:.2f}); fix the mask images and run again"]
    layout = (f" or is the lateral mask not in the {pred.lateral_layout} layout it was read in (--lateral-layout),"
              if pred.lateral_layout else "")
    return warnings + [f"the body matches the masks poorly (IoU {per_view}): is a mask upside down, cropped, "
                       f"mirrored, are the frontal and lateral masks swapped,{layout} is more than one person drawn, "
                       f"or {pose}?"]


def _iou_text(iou: dict) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in iou.items())


def _write(files: dict, dirs: tuple[Path, ...] = ()) -> None:
    from shapemask_studio.core.export import write_all_atomic

    made = []
    for d in dirs:
        try:
            if not d.exists():
                d.mkdir()
                made.append(d)
        except OSError as exc:
            raise ShapeMaskError(f"cannot create folder {d}: {exc.strerror or exc}") from exc
    try:
        write_all_atomic(files)
    except BaseException:  # (a ShapeMaskError, or a bug that the caller reports)
        for d in made:  # nothing half-written: not even an empty folder
            try:
                d.rmdir()
            except OSError:
                pass
        raise


def _load_predictor():
    from shapemask_studio.core.inference import Predictor

    return Predictor.load()


def _refine(predictor, pred):
    """``core.refine.refine`` without its time budget: the app's 0.85 s keeps a stroke's body quick, but here the
    same command gave another body when the machine was busier (the clock stopped it at another step)."""
    import dataclasses

    from shapemask_studio.core.refine import RefineConfig, refine

    return refine(predictor, pred, config=dataclasses.replace(RefineConfig(), max_seconds=0))


def _print(report: dict, as_json: bool, lines: list[str]) -> None:
    """The report as JSON on stdout, or its lines: warnings on stderr, where a batch script watching it sees
    them (in the JSON they are its ``warnings``)."""
    if as_json:
        print(json.dumps(report, indent=1))
        return
    for line in lines:
        print(line, file=sys.stderr if line.startswith("warning") else sys.stdout)


# ------------------------------------------------------------ reconstruct
def cmd_reconstruct(args) -> dict:
    from shapemask_studio.core import export, measure

    t0 = time.perf_counter()
    from_masks = args.front is not None or args.lateral is not None
    if args.scan and from_masks:
        raise ShapeMaskError("give masks (--front/--lateral) or a --scan, not both")
    if not args.scan and not from_masks:
        raise ShapeMaskError("give a frontal mask (--front), a lateral mask (--lateral), both, or a --scan")
    if not args.scan and any(x is not None for x in (args.unit, args.up, args.facing)):
        raise ShapeMaskError("--unit, --up and --facing apply to --scan only")
    if args.scan and args.y_up:
        raise ShapeMaskError("--y-up applies to a body from masks: a body fitted to a scan is written in the scan's own "
                             "frame and units")
    if args.scan and args.lateral_layout != "auto":
        raise ShapeMaskError("--lateral-layout applies to a lateral mask image: a scan's masks are drawn in the "
                             "weights' own layout")
    inputs = (args.scan, args.front, args.lateral)
    out = _check_out_file(args.out, ".obj", "--out", inputs)
    skel_path = _check_out_file(args.skeleton, ".json", "--skeleton", inputs) if args.skeleton else None
    csv_path = _check_out_file(args.measurements, ".csv", "--measurements", inputs) if args.measurements else None
    masks_dir = _check_out_dir(args.masks_dir, "--masks-dir") if args.masks_dir else None
    if args.height_cm is not None:
        export.check_height_cm(args.height_cm)

    predictor = _load_predictor()
    space = predictor.space
    report: dict = {"input": {}}
    scan = None
    if args.scan:
        from shapemask_studio.core import scan_import

        scan = scan_import.load_scan(args.scan, unit=args.unit, up=args.up, facing=args.facing, predictor=predictor)
        if args.height_cm is None:  # the body takes the scan's height: checked before the work
            _refuse_no_person(scan, " --unit, or --height-cm for the body's stature")
        masks = scan_import.scan_masks(scan, predictor)
        pred = scan_import.predict_from_masks(predictor, masks, args.net)
        report["input"] = {"scan": str(args.scan)}
    else:
        pred = predictor.predict(front=args.front, lateral=args.lateral, net=args.net,
                                 lateral_layout=args.lateral_layout)
        report["input"] = {k: v for k, v in (("front", args.front), ("lateral", args.lateral)) if v}
    if args.refine:
        pred = _refine(predictor, pred)

    header = f"shapemask reconstruct: {pred.net} net" + _how_made(pred, args.refine)
    if scan is not None:
        height_cm = args.height_cm if args.height_cm is not None else scan.height_m * 100.0
        body_m, joints_m = scan_import.place_on_scan(pred, scan)
        distance_mm = scan_import.distance_to_scan(body_m, scan)
        vertices = scan.to_scan_frame(body_m)
        joints_out = scan.to_scan_frame(joints_m)
        colors = None
        if args.heatmap:  # the scale tops out at the 99th percentile, so one outlier does not wash it out
            colors = export.heatmap_colors(distance_mm, vmax=float(np.percentile(distance_mm, 99)))
            report["heatmap"] = "distance to the scan, mm (0 to the 99th percentile)"
        header += "\n" + scan_import.scan_frame_note(scan, Path(args.scan).name)
        report["scan"] = {"detected": masks.detected, "notices": scan.notices,
                          "distance_to_scan": scan_import.distance_stats(distance_mm)}
    else:
        height_cm = args.height_cm if args.height_cm is not None else export.DEFAULT_HEIGHT_CM
        vertices = export.to_export_frame(pred.vertices, height_cm, args.y_up)
        colors = None
        if args.heatmap:
            mean = export.to_export_frame(space.mean, height_cm, args.y_up)
            deviation_mm = np.linalg.norm(vertices - mean, axis=1) * 1000
            colors = export.heatmap_colors(deviation_mm)
            report["heatmap"] = "distance from the mean body, mm"
        header += f"\nstature {height_cm:g} cm, {export.frame_note(args.y_up)}"

    measurements = measure.measure(pred.vertices, space, height_cm)
    report.update(_prediction_report(pred, measurements))
    report["warnings"] = _fit_warnings(pred, scan, predictor)
    if scan is not None:  # (a scan cut off, a pose or a frame read wrong that the masks' fit may not show)
        far = scan_import.distance_warning(distance_mm, stature_given=args.height_cm is not None)
        report["warnings"] += [far] if far else []
    if csv_path is not None and scan is None and args.height_cm is None:
        report["warnings"].append(f"the measurements are at a stature of {height_cm:g} cm, the default: masks carry "
                                  "no scale; pass --height-cm with the person's stature")
    report["height_cm"] = round(float(height_cm), 2)
    files: dict = {out: export.to_obj(vertices, space.faces, colors, header=header)}
    if skel_path is not None:
        if scan is not None:  # (its height_cm is the fitted body's in the file, whatever stature it was measured at)
            files[skel_path] = export.scan_skeleton_json(joints_out, space.joint_names, space.joint_parents, scan,
                                                         Path(args.scan).name)
        else:
            files[skel_path] = export.skeleton_json(pred.joints, pred.vertices, space.joint_names,
                                                    space.joint_parents, height_cm, y_up=args.y_up)
    if csv_path is not None:
        given = ", ".join(f"{k} {Path(v).name}" for k, v in report["input"].items())
        made_from = f"{given}, {pred.net} net, stature {height_cm:g} cm"
        files[csv_path] = export.measurements_csv(measurements, "shapemask reconstruct: " + made_from)
    if masks_dir is not None:
        mask_files = _mask_files(masks_dir, pred)
        for path in mask_files:
            _check_not_input(path, "--masks-dir", inputs)
        files.update(mask_files)
    report["outputs"] = [str(p) for p in files]
    report["timings_ms"]["cli_total"] = round((time.perf_counter() - t0) * 1e3, 1)
    _write(files, (masks_dir,) if masks_dir is not None else ())

    lines = [f"wrote {out} ({pred.net} net, IoU {_iou_text(pred.iou)})"]
    if "refine" in report:
        lines.append(_refine_line(report["refine"]))
    if scan is not None:
        d = report["scan"]["distance_to_scan"]
        det = scan.detected
        lines.append(f"scan: unit {det['unit']} ({det['unit_source']}), up {det['up']} ({det['up_source']}), "
                     f"facing {det['facing']} ({det['facing_source']}), height {det['height_m']} m")
        lines.append(f"distance to the scan: mean {d['mean_mm']} mm, p95 {d['p95_mm']} mm, max {d['max_mm']} mm")
        lines.extend(f"notice: {n}" for n in scan.notices)
    lines.extend(_repair_lines(report["repairs"]))
    lines.extend(f"warning: {w}" for w in report["warnings"])
    _print(report, args.json, lines)
    return report


def _repair_lines(repairs: dict) -> list[str]:
    """One line per repair step of each view's mask, with its note where it has one."""
    return [f"repair ({view}): {s['step']}" + (f" {s['changed_px']} px" if s["changed_px"] else "")
            + (f" ({s['note']})" if s.get("note") and not s.get("warn") else "")  # (a warning says it)
            for view, steps in repairs.items() for s in steps]


def _refuse_no_person(scan, what_to_pass: str) -> None:
    """A scan whose height is no person's is refused (a wrong unit, or up axis), saying what to pass."""
    from shapemask_studio.core import scan_import

    problem = scan_import.height_problem(scan)
    if problem:
        raise ShapeMaskError(f"{problem}: " + ("is --up right? Else pass" if scan.detected["up_source"] == "given"
                                               else "pass") + what_to_pass)


# ------------------------------------------------------------------ masks
def cmd_masks(args) -> dict:
    from shapemask_studio.core import scan_import
    from shapemask_studio.core.masks import LATERAL_LAYOUTS, mask_to_png_bytes

    out_dir = _check_out_dir(args.out_dir)
    predictor = _load_predictor()
    layout = args.lateral_layout or predictor.lateral_layout
    drawn_by = predictor.for_layout(layout)  # (that layout's weights: they check the masks below)
    scan = scan_import.load_scan(args.scan, unit=args.unit, up=args.up, facing=args.facing, predictor=predictor)
    _refuse_no_person(scan, " --unit")  # (a scan of no person's height: its unit or up axis read wrong)
    masks = scan_import.scan_masks(scan, drawn_by)
    # The body these masks give, only to check them: one that matches them poorly points at a wrong frame.
    warnings = _fit_warnings(scan_import.predict_from_masks(drawn_by, masks), scan)
    report = {"scan": str(args.scan), "detected": masks.detected, "notices": scan.notices, "repairs": masks.repairs,
              "mask_px": list(masks.front.shape), "lateral_layout": layout, "warnings": warnings}
    files = {out_dir / "front.png": mask_to_png_bytes(masks.front),
             out_dir / "lateral.png": mask_to_png_bytes(masks.lateral)}
    report["outputs"] = [str(out_dir / name) for name in ("front.png", "lateral.png", "report.json")]
    files[out_dir / "report.json"] = json.dumps(report, indent=1) + "\n"
    _write(files, (out_dir,))
    det = scan.detected
    _print(report, args.json, [
        f"wrote {out_dir / 'front.png'}, {out_dir / 'lateral.png'}, {out_dir / 'report.json'}",
        f"lateral.png: the {layout} layout ({LATERAL_LAYOUTS[layout]})",
        f"scan: unit {det['unit']} ({det['unit_source']}), up {det['up']} ({det['up_source']}), "
        f"facing {det['facing']} ({det['facing_source']}), height {det['height_m']} m",
        *(f"notice: {n}" for n in scan.notices),
        *_repair_lines(masks.repairs),
        *(f"warning: {w}" for w in warnings),
    ])
    return report


# ------------------------------------------------------------------- swap
def _how_made(pred, refine_asked: bool) -> str:
    """What an OBJ header says of how its body was made: the layout its lateral mask was read in, and what
    refinement did where it was asked for (it may have kept the network's body)."""
    from shapemask_studio.core.masks import LATERAL_LAYOUTS
    from shapemask_studio.core.refine import REFINE_KEY

    text = ""
    if pred.lateral_layout:
        text += f", lateral mask read in the {pred.lateral_layout} layout ({LATERAL_LAYOUTS[pred.lateral_layout]})"
    if refine_asked:
        refined = pred.repairs.get(REFINE_KEY, [{}])[0].get("kept") == "refined"
        text += ", refined to the silhouettes" if refined else ", refinement asked for, the network's body kept"
    return text


def _refine_line(r: dict) -> str:
    """The line that says what refinement did, from its report."""
    from shapemask_studio.core.refine import NOT_REFINED, kept_initial_reason, not_refined_reason

    if r.get("stopped_early") in NOT_REFINED:
        return f"not refined: {not_refined_reason(r)}"
    why = kept_initial_reason(r)
    return (f"refined: IoU {_iou_text(r['iou_before'])} -> {_iou_text(r['iou_after'])}, kept the {r['kept']} body"
            + (f" ({why})" if why else ""))


def cmd_swap(args) -> dict:
    from shapemask_studio.core import export, measure

    out_dir = _check_out_dir(args.out_dir)
    height_cm = export.check_height_cm(args.height_cm)
    predictor = _load_predictor()
    space = predictor.space
    pairs = {"a_front_b_lateral": (args.a_front, args.b_lateral), "b_front_a_lateral": (args.b_front, args.a_lateral)}
    report: dict = {"height_cm": height_cm, "bodies": {}}
    files: dict = {}
    flags = {"a_front_b_lateral": ("--a-front", "--b-lateral"), "b_front_a_lateral": ("--b-front", "--a-lateral")}
    for name, (front, lateral) in pairs.items():
        try:
            pred = predictor.predict(front=front, lateral=lateral, net="joint", lateral_layout=args.lateral_layout)
        except ShapeMaskError as exc:  # say which of the four inputs is bad (each is read once when all are good)
            for flag, given, view in zip(flags[name], (front, lateral), ("front", "lateral")):
                try:
                    predictor.prepare(given, view)
                except ShapeMaskError as bad:
                    raise ShapeMaskError(f"{flag}: {bad}") from exc
            raise
        if args.refine:
            pred = _refine(predictor, pred)
        path = out_dir / f"{name}.obj"
        header = (f"shapemask swap: front {Path(front).name} + lateral {Path(lateral).name}"
                  + _how_made(pred, args.refine)
                  + f"\nstature {height_cm:g} cm, {export.frame_note(args.y_up)}")
        files[path] = export.to_obj(export.to_export_frame(pred.vertices, height_cm, args.y_up), space.faces,
                                    header=header)
        entry = {"front": str(front), "lateral": str(lateral), "obj": str(path)}
        entry.update(_prediction_report(pred, measure.measure(pred.vertices, space, height_cm)))
        entry["warnings"] = _fit_warnings(pred, predictor=predictor)
        report["bodies"][name] = entry
    # (as the other commands' reports: every warning, and the files written, at the top)
    report["warnings"] = [f"{name}: {w}" for name, entry in report["bodies"].items() for w in entry["warnings"]]
    report["outputs"] = [str(p) for p in files] + [str(out_dir / "swap.json")]
    files[out_dir / "swap.json"] = json.dumps(report, indent=1) + "\n"
    inputs = (args.a_front, args.a_lateral, args.b_front, args.b_lateral)
    for path in files:
        _check_not_input(path, "--out-dir", inputs)
    _write(files, (out_dir,))
    _print(report, args.json, [f"wrote {p}" for p in files] + [
        f"{name}: {_refine_line(entry['refine'])}" for name, entry in report["bodies"].items() if "refine" in entry] + [
        f"warning ({name}): {w}" for name, entry in report["bodies"].items() for w in entry["warnings"]])
    return report


# ----------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    from shapemask_studio.core.inference import NETS
    from shapemask_studio.core.masks import LAYOUT_CHOICES

    parser = argparse.ArgumentParser(prog="shapemask", description="Reconstruct 3D human bodies from masks or scans.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def scan_frame_options(p):
        p.add_argument("--unit", choices=("m", "cm", "mm", "in"), help="the scan's unit (default: from its height)")
        p.add_argument("--up", choices=("y", "z", "x", "+y", "+z", "+x", "-y", "-z", "-x"),
                       help="the scan's up axis; signed for a scan upside down (-y) (default: detected)")
        p.add_argument("--facing", choices=("-y", "+y", "-x", "+x", "-z", "+z"),
                       help="the direction the person faces, in the scan's axes (default: detected)")

    def json_option(p):
        p.add_argument("--json", action="store_true", help="print a JSON report on stdout")

    def y_up_option(p):
        p.add_argument("--y-up", action="store_true",
                       help="write the body (and skeleton) with Y up and the body facing +Z, as Maya, Unity and "
                            "three.js expect (default: DESIGN.md's canonical frame, Z up, facing -Y); not with --scan")

    def layout_option(p):
        p.add_argument("--lateral-layout", choices=LAYOUT_CHOICES, default="auto",
                       help="what a lateral mask shows: the whole side silhouette, or the paper's layout (the arms "
                            "and the right leg left out); each has its own weights (default: read from the mask)")

    r = sub.add_parser("reconstruct", help="masks or a scan in, a body (OBJ) out")
    r.add_argument("--front", metavar="PNG", help="frontal mask: any size and framing; a light body on black "
                                                  "(anything not black is body: a 0/255 mask, a label image, "
                                                  "a grey drawing)")
    r.add_argument("--lateral", metavar="PNG", help="lateral mask (seen from the body's left, facing image-left)")
    r.add_argument("--scan", metavar="MESH", help="a scan (OBJ, PLY, STL, OFF, GLB, glTF) instead of masks")
    r.add_argument("--out", required=True, metavar="OUT.obj", help="the body; from a scan, in the scan's frame")
    r.add_argument("--height-cm", type=float, metavar="H",
                   help="stature of the body (default 170 cm); with a scan, the stature for the "
                        "measurements only (default: the scan's height), the body keeps the scan's size")
    r.add_argument("--net", choices=NETS, default="auto", help="network (default: joint with two masks)")
    r.add_argument("--refine", action="store_true",
                   help="refine the body against the masks' silhouettes (needs both masks; a body whose "
                        "silhouette IoU is under the gate is kept as the network made it)")
    r.add_argument("--skeleton", metavar="OUT.json", help="also write the skeleton (joints, parents, positions)")
    r.add_argument("--measurements", metavar="OUT.csv",
                   help="also write the body's measurements (cm, at --height-cm) as CSV for a spreadsheet")
    r.add_argument("--masks-dir", metavar="DIR",
                   help="also write the network inputs and the body's own masks (both views) as PNG")
    r.add_argument("--heatmap", action="store_true",
                   help="vertex colours: distance to the scan, or from the mean body for masks")
    y_up_option(r)
    layout_option(r)
    scan_frame_options(r)
    json_option(r)
    r.set_defaults(func=cmd_reconstruct)

    m = sub.add_parser("masks", help="a scan's frontal and lateral masks (PNG) and a report")
    m.add_argument("--scan", required=True, metavar="MESH", help="the scan (OBJ, PLY, STL, OFF, GLB, glTF)")
    m.add_argument("--out-dir", required=True, metavar="DIR",
                   help="where front.png, lateral.png and report.json are written")
    m.add_argument("--lateral-layout", choices=LAYOUT_CHOICES[1:], default=None,
                   help="the layout lateral.png is drawn in: whole (the whole side silhouette) or paper (DESIGN.md's: "
                        "the arms and the right leg left out); default: the shipped networks' own")
    scan_frame_options(m)
    json_option(m)
    m.set_defaults(func=cmd_masks)

    s = sub.add_parser("swap", help="A's front with B's lateral, and B's front with A's lateral")
    for who in ("a", "b"):
        for view in ("front", "lateral"):
            s.add_argument(f"--{who}-{view}", required=True, metavar="PNG")
    s.add_argument("--out-dir", required=True, metavar="DIR",
                   help="where a_front_b_lateral.obj, b_front_a_lateral.obj and swap.json are written")
    s.add_argument("--height-cm", type=float, default=170.0, metavar="H", help="stature of both bodies")
    s.add_argument("--refine", action="store_true", help="refine each body as reconstruct --refine does")
    y_up_option(s)
    layout_option(s)
    json_option(s)
    s.set_defaults(func=cmd_swap)
    return parser


def _join_signed_values(argv: list[str]) -> list[str]:
    """``--facing -x`` -> ``--facing=-x``: argparse would take ``-x`` for an option."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] in ("--facing", "--up") and i + 1 < len(argv) and argv[i + 1] in ("-x", "-y", "-z"):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0, or 2 for bad input)."""
    import torch

    # One thread: the networks are small, and extra threads stall when the cores are busy.
    torch.set_num_threads(1)
    args = build_parser().parse_args(_join_signed_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        args.func(args)
    except ShapeMaskError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if getattr(args, "json", False):  # (a script reading the report reads why there is none, too)
            print(json.dumps({"error": str(exc), "exit_code": EXIT_BAD_INPUT}, indent=1))
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (`... --json | head`): nothing more to say
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # (Python flushes stdout at exit and would complain again)
        return 1
    except Exception as exc:  # a bug, not bad input: one clear line, the traceback where asked for
        if os.environ.get("SHAPEMASK_DEBUG"):
            raise
        print(f"error: internal error ({type(exc).__name__}: {exc}); this is a bug in ShapeMask Studio: "
              "run with SHAPEMASK_DEBUG=1 for the traceback and report it", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
