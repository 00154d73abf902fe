"""Throughput of mask pairs: render both views of a 27k-triangle body and frame them.

Run from the repository root (see README.md beside this file)::

    .venv/bin/python tests/benchmarks/bench_masks.py [--rows 480 240] [--threads 1 2] [--seconds 3] [--vtk]

Prints, for each resolution and thread count, pairs per wall-clock second and
pairs per CPU second of this process (per core, and steady on a loaded machine). A pair is what one training
sample costs: ``MaskRenderer.render`` (front + lateral, unframed) then
``frame_mask`` of each. The numba kernel releases the GIL, so ``--threads 2``
uses a ThreadPoolExecutor in one process. ``--threads 1`` pins the process to one
core (``os.sched_setaffinity``) and OpenCV to one thread, so the figure is per core.
Target (issue 2): >= 100 pairs/s per core at the default resolution.

``--repair`` also times ``clean_mask`` (the repairs every drawn, loaded and training mask goes through
before framing), pinned to one core, in ms of CPU per mask: each view's mask framed into a square of
``--rows`` px as a drawing lies on the app's canvas (256 px) and a training mask in the dataset (256 px).

``--vtk`` also times VTK's OpenGL rendering (pyvista, off screen: a Plotter under
Xvfb or EGL, pinned to one core as well) of the same two views and the same
framing, for comparison, and its IoU against ours.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from shapemask_studio.core.body_space import BodySpace
from shapemask_studio.core.masks import RENDER_BODY_ROWS, MaskRenderer, clean_mask, fill_enclosed, frame_mask, iou

TARGET_PAIRS_PER_S = 100


def make_bodies(space: BodySpace, n: int, seed: int = 0) -> np.ndarray:
    """(n, N, 3) float32 bodies drawn from the space (made before timing)."""
    return space.to_vertices(space.sample(n, np.random.default_rng(seed)))


def one_pair(renderer: MaskRenderer, vertices: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
    front, lateral = renderer.render(vertices, rows)
    return frame_mask(front), frame_mask(lateral)


def time_pairs(renderer, bodies, rows: int, threads: int, seconds: float) -> tuple[float, float, int]:
    """(pairs per wall second, pairs per CPU second, pairs done) over about ``seconds`` of wall time.

    CPU time counts only this process, so the second figure holds up on a loaded
    machine; the first shows what threads buy.
    """
    one_pair(renderer, bodies[0], rows)  # compile / warm caches
    done = 0
    cpu = time.process_time()
    start = time.perf_counter()
    if threads == 1:
        while time.perf_counter() - start < seconds:
            one_pair(renderer, bodies[done % len(bodies)], rows)
            done += 1
    else:
        chunk = 8 * threads
        with ThreadPoolExecutor(threads) as pool:
            while time.perf_counter() - start < seconds:
                batch = [bodies[(done + i) % len(bodies)] for i in range(chunk)]
                list(pool.map(lambda v: one_pair(renderer, v, rows), batch))
                done += chunk
    elapsed = time.perf_counter() - start
    return done / elapsed, done / (time.process_time() - cpu), done


def time_repair(renderer, bodies, rows: int, seconds: float) -> dict[str, float]:
    """CPU ms per ``clean_mask`` call on each view's mask framed into a (rows, rows) square, as the app's
    canvas and the dataset hold them (made before timing)."""
    masks = [[frame_mask(m, rows) >= 0.5 for m in renderer.render(v, rows)] for v in bodies]
    out = {}
    for i, view in enumerate(("front", "lateral")):
        clean_mask(masks[0][i], view=view)  # warm caches
        done, cpu, start = 0, time.process_time(), time.perf_counter()
        while time.perf_counter() - start < seconds / 2:
            clean_mask(masks[done % len(masks)][i], view=view)
            done += 1
        out[view] = (time.process_time() - cpu) / done * 1e3
    return out


class VtkMasks:
    """The same two orthographic views drawn by VTK (pyvista) off screen, white on black."""

    def __init__(self, space: BodySpace, renderer: MaskRenderer, shapes: dict[str, tuple[int, int]]):
        import pyvista as pv

        self.pv = pv
        self.plotters, self.meshes = {}, {}
        self.used = {"front": renderer.used_front, "lateral": renderer.used_lateral}
        for view, faces in (("front", renderer.faces), ("lateral", renderer.lateral)):
            h, w = shapes[view]
            cells = np.hstack([np.full((len(faces), 1), 3), faces]).ravel()
            mesh = pv.PolyData(space.mean.astype(np.float64), cells)
            plotter = pv.Plotter(off_screen=True, window_size=(w, h))
            plotter.set_background("black")
            plotter.add_mesh(mesh, color="white", lighting=False)
            plotter.enable_parallel_projection()
            self.plotters[view], self.meshes[view] = plotter, mesh
        self.shapes = shapes

    def render(self, vertices: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for view in ("front", "lateral"):
            plotter, mesh = self.plotters[view], self.meshes[view]
            mesh.points = vertices
            used = vertices[self.used[view]]
            lo, hi = used.min(axis=0), used.max(axis=0)
            centre = (lo + hi) / 2  # the middle of the drawn triangles' box
            z0, z1 = lo[2], hi[2]
            h, _ = self.shapes[view]
            eye = centre + (np.array([0, -5.0, 0]) if view == "front" else np.array([5.0, 0, 0]))
            plotter.camera_position = [tuple(eye), tuple(centre), (0, 0, 1)]
            plotter.camera.parallel_scale = (z1 - z0) / 2 * h / rows
            img = plotter.screenshot(return_img=True)[..., 0] > 127
            out.append(fill_enclosed(img) if view == "lateral" else img)
        return out[0], out[1]

    def close(self):
        for p in self.plotters.values():
            p.close()


def time_vtk(space, renderer, bodies, rows: int, seconds: float) -> str:
    try:
        front, lateral = renderer.render(bodies[0], rows)
        vtk = VtkMasks(space, renderer, {"front": front.shape, "lateral": lateral.shape})
        vf, vl = vtk.render(bodies[0], rows)
    except Exception as exc:  # no OpenGL context here: say so, don't fail the benchmark
        return f"skipped ({type(exc).__name__}: {exc})"
    agree = (iou(frame_mask(vf), frame_mask(front)), iou(frame_mask(vl), frame_mask(lateral)))
    done = 0
    cpu = time.process_time()
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        f, l = vtk.render(bodies[done % len(bodies)], rows)
        frame_mask(f), frame_mask(l)
        done += 1
    rate = done / (time.perf_counter() - start)
    cpu_rate = done / (time.process_time() - cpu)  # the X server's work is not counted
    window = type(vtk.plotters["front"].ren_win).__name__
    vtk.close()
    return (f"{rate:8.1f} pairs/s  {cpu_rate:8.1f} pairs/cpu-s  ({done} pairs, {window}; "
            f"framed IoU vs ours front {agree[0]:.3f}, lateral {agree[1]:.3f})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, nargs="+", default=[RENDER_BODY_ROWS, 240], help="body rows before framing")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per measurement")
    parser.add_argument("--bodies", type=int, default=64, help="distinct bodies cycled through")
    parser.add_argument("--vtk", action="store_true", help="also time VTK off-screen rendering (pyvista)")
    parser.add_argument("--repair", action="store_true", help="also time clean_mask on each view's mask")
    args = parser.parse_args(argv)

    space = BodySpace.load()
    renderer = MaskRenderer(space.faces, space.parts, space.part_names)
    bodies = make_bodies(space, args.bodies)
    all_cpus = os.sched_getaffinity(0)
    print(f"{len(space.faces)} triangles ({len(renderer.lateral)} in the lateral view), "
          f"{len(bodies)} bodies, {args.seconds:g} s each, cpus {sorted(all_cpus)}, "
          f"load average {os.getloadavg()[0]:.2f}")
    cv2.setNumThreads(1)  # parallelism comes from our threads, not from inside OpenCV
    failed = False
    for rows in args.rows:
        for threads in args.threads:
            if threads == 1:
                os.sched_setaffinity(0, {min(all_cpus)})
            else:
                os.sched_setaffinity(0, all_cpus)
            rate, cpu_rate, done = time_pairs(renderer, bodies, rows, threads, args.seconds)
            flag = ""
            if rows == RENDER_BODY_ROWS and threads == 1 and cpu_rate < TARGET_PAIRS_PER_S:
                flag, failed = f"  BELOW TARGET {TARGET_PAIRS_PER_S}", True
            print(f"rows {rows:4d}  threads {threads}  {rate:8.1f} pairs/s  {cpu_rate:8.1f} pairs/cpu-s  ({done} pairs){flag}")
        if args.repair:
            os.sched_setaffinity(0, {min(all_cpus)})
            ms = time_repair(renderer, bodies, rows, args.seconds)
            print(f"rows {rows:4d}  clean_mask  front {ms['front']:.3f} ms  lateral {ms['lateral']:.3f} ms per mask (CPU)")
        if args.vtk:
            # One core too: Mesa's llvmpipe threads inherit the affinity when the context is made.
            os.sched_setaffinity(0, {min(all_cpus)})
            print(f"rows {rows:4d}  vtk     1  {time_vtk(space, renderer, bodies, rows, args.seconds)}")
        os.sched_setaffinity(0, all_cpus)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
