"""3D scans in: load, find the frame, extract the two masks, align a body, measure the distance.

Scans arrive in metres, centimetres or millimetres, Y-up or Z-up, facing any of
the four horizontal directions, off-origin, noisy, with holes, remeshed or in
another topology entirely. :func:`load_scan` brings a scan into the canonical
frame (metres, Z up, facing -Y, +X the body's left, feet at z = 0, centred on
x = y = 0) and says what it detected:

- **up axis**: the longest extent; the head end is the one whose shoulder band
  (20-30 % of the height from that end: shoulders and arms) is wider than the
  other end's (the shins);
- **units**: the one that makes the height a person's (1.2-2.2 m);
- **facing**: the left-right axis is the wider horizontal direction of the
  shoulder band; the front is where the feet stick out (toes forward of the
  ankles). With a predictor, the four facings are also tried and the one whose
  silhouettes the networks fit best (mean IoU) wins, which is more robust.

Overrides (``unit``, ``up``, ``facing``) replace any detection. The scan's frame
is kept (:meth:`Scan.to_scan_frame`) so that a body can be written back over it.

:func:`scan_masks` renders the frontal mask from the whole scan; for the lateral
it fits a body to the frontal mask (FrontalNet), aligns it to the scan, gives each
scan triangle the part label of the nearest body vertex and renders only the
head, torso and left leg, closing the profile. Both masks are repaired with
:func:`core.masks.clean_mask`, which reports each repair.
"""

from __future__ import annotations

import io
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from shapemask_studio.core.arrays import unique_rows
from shapemask_studio.core.errors import Cancelled, ShapeMaskError
from shapemask_studio.core.masks import OTHER_FIGURE_FRACTION, RENDER_BODY_ROWS, clean_mask, frame_mask, render_view

SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}  #: metres per file unit
PERSON_HEIGHT_M = (1.2, 2.2)  #: heights that identify the unit
UP_TIE_RATIO = 0.8  #: a second axis this long against the longest: the up axis is told by the spread along them
PLAUSIBLE_HEIGHT_M = (0.5, 3.0)  #: heights a given --unit may make (else it is refused as a wrong unit)
#: loading takes up to about this many times a file's size in memory (a 54 MB binary PLY of 2.6 M faces peaked
#: at 1.5 GB, a 133 MB one of 7 M faces at 3.1 GB): a file needing more than the machine has is refused
LOAD_BYTES_PER_FILE_BYTE = 30
#: larger files are refused before reading, whatever the machine has: a 2 GiB one would need some 60 GB
MAX_FILE_BYTES = 512 << 20
MIN_EXTENT, MAX_EXTENT = 1e-6, 1e9  #: a scan's largest extent in its own units (a body in km is 1.8e-3, in microns 1.8e6)
MAX_FACES = 2_000_000  #: larger meshes are decimated
DECIMATE_TO_FACES = 500_000
MIN_FACES = 100
PROBE_FACES = 60_000  #: the facing is scored on a copy decimated to this
SPECK_AREA_FRACTION = 0.002  #: connected pieces smaller than this share of the area are dropped
APART_AREA_FRACTION = 0.05  #: pieces under this share of the area are dropped where they lie apart from the body
APART_DISTANCE = 0.05  #: ... further than this share of the body's extent from its larger pieces
#: a piece thinner than this share of its width is flat (a turntable 2 cm thick and 80 cm wide: 0.05) ...
FLAT_RATIO = 0.08
FLAT_MIN_SIZE = 0.15  #: ... and dropped (a floor, a wall) where its width is this share of the body's length
#: a piece as thick as this share of its width may enclose the scene (a sphere round it: 1; a room's box 6 x 5 x 2.5
#: m: 0.44; a body some 0.2) ...
ROUND_RATIO = 0.3
ROUND_MIN_SIZE = 2.0  #: ... and dropped (it encloses the scene) where it is this many times as long as the rest
#: ... and what it holds lies this share of its size inside it, the median of their vertices (a sky dome's body:
#: some 0.3 of the dome's box's diagonal; a room's person 0.1; a body's eyes, pieces of their own in some meshes,
#: and specks near its skin, 0.01)
ENCLOSED_DEPTH = 0.05
N_SAMPLES = 40_000  #: area-weighted surface samples for detection and alignment
N_DISTANCE_SAMPLES = 300_000  #: denser samples for distances
FACINGS = ("-y", "+y", "-x", "+x", "-z", "+z")
#: a triangle with an edge this many times the median edge is long (a body scan's longest reach some 11 times it,
#: an artefact joining the surface to a stray point 47 to 217 times) ...
SPIKE_EDGE_RATIO = 30.0
#: ... and a spike, dropped, where it reaches out of the box of the other triangles' vertices by more than this
#: share of that box's largest extent (a long one inside it, filling a hole in a sole or a crown, stays)
SPIKE_REACH_FRACTION = 0.02
#: a fitted body whose vertices' 95th-percentile distance to the scan is past this is warned about (with the
#: trained weights, a whole standing scan's was 4 to 9 mm; the feet cropped off, 104 mm)
FAR_FROM_SCAN_P95_MM = 30.0
#: the glTF extensions that compress a mesh, which the reader cannot decode: the name each is told by
_GLTF_COMPRESSION = {"KHR_draco_mesh_compression": "Draco", "EXT_meshopt_compression": "meshopt",
                     "KHR_meshopt_compression": "meshopt"}
#: A body turned by less than this about its up axis from the file's axes is read along them: a body's own build
#: and pose turn the line of its shoulders by up to 1.1 deg (50 population bodies standing along the axes,
#: scripts/probes/scan_straighten.py). Past it, the scan is turned square to its shoulders (a phone scan comes at
#: any turn).
STRAIGHTEN_MIN_DEG = 6.0
#: A body leaning from its up axis by less than this is read along it (a body's own build tilts its principal axis
#: by up to 3.6 deg); past it, it is stood upright along that axis ...
LEAN_MIN_DEG = 6.0
#: ... where its legs lean too, by this much at least (one arm raised sideways moves the whole body's axis, not the
#: legs': 6 to 12 deg at 45 deg, 9 to 24 at 90, the legs' 2 to 3) ...
LEGS_LEAN_MIN_DEG = 4.0
#: ... and the same way, within this (a body's build sets the two up to 5.4 deg apart; one arm raised 90 deg, 7).
#: What the shape says is then checked by the networks' fit, where there are networks: the file's own axes are
#: fitted too, and the better kept.
LEAN_AGREE_DEG = 12.0
STRAIGHTEN_MAX_DEG = 35.0  #: a lean past this is not stood upright (no standing person's: the up axis stands)
#: the principal axis is a body's long one only where it holds this much more of the spread than the next (a T
#: pose's arms span as much as its height)
STRAIGHTEN_MIN_SPREAD_RATIO = 2.0


# ------------------------------------------------------------------ data
@dataclass
class Scan:
    """A scan in the canonical frame.

    Attributes
    ----------
    vertices : (V, 3) float64, canonical frame, metres
    faces : (F, 3) int64
    m_per_unit : metres per unit of the file
    rotation : (3, 3) float64, rows are the canonical X, Y, Z axes in the file's axes
    origin : (3,) float64, file point (file units) that maps to the canonical origin
    detected : what was detected or given: unit, up, facing, height_m, and how each was decided
    notices : what was changed on the way (decimation, dropped pieces, ...), for the user
    path : the file it came from
    """

    vertices: np.ndarray
    faces: np.ndarray
    m_per_unit: float
    rotation: np.ndarray
    origin: np.ndarray
    detected: dict = field(default_factory=dict)
    notices: list[str] = field(default_factory=list)
    path: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def height_m(self) -> float:
        return float(self.vertices[:, 2].max() - self.vertices[:, 2].min())

    def to_scan_frame(self, points_canonical_m: np.ndarray) -> np.ndarray:
        """Canonical points (metres) -> the file's frame and units, (..., 3) float64."""
        p = np.asarray(points_canonical_m, np.float64)
        return p @ self.rotation / self.m_per_unit + self.origin

    def from_scan_frame(self, points_file: np.ndarray) -> np.ndarray:
        """File points (file units) -> canonical metres, (..., 3) float64."""
        p = np.asarray(points_file, np.float64)
        return (p - self.origin) * self.m_per_unit @ self.rotation.T

    def samples(self, n: int = N_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) area-weighted surface samples (canonical metres) and their (n,) faces; cached."""
        key = ("samples", n)
        if key not in self._cache:
            self._cache[key] = sample_surface(self.vertices, self.faces, n, seed=0)
        return self._cache[key]


@dataclass
class ScanMasks:
    """The two masks of a scan.

    Attributes
    ----------
    front, lateral : (128, 128) float32 coverage, framed, repaired: the network inputs
    front_raw, lateral_raw : bool, unframed, as rendered from the scan (before repair)
    front_clean, lateral_clean : bool, unframed, after repair
    repairs : {"front": [...], "lateral": [...]}, the steps of :func:`core.masks.clean_mask`
    detected : the scan's ``detected`` plus how the lateral mask was made
    fit : the FrontalNet body used to label the scan (normalized :class:`Prediction`)
    """

    front: np.ndarray
    lateral: np.ndarray
    front_raw: np.ndarray
    lateral_raw: np.ndarray
    front_clean: np.ndarray
    lateral_clean: np.ndarray
    repairs: dict[str, list]
    detected: dict
    fit: object = None


# -------------------------------------------------------------- geometry
def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted random points on a triangle mesh.

    Returns
    -------
    points : (n, 3) float64
    face : (n,) int64, the triangle of each point
    """
    areas = face_areas(vertices, faces)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ShapeMaskError("scan has no surface area (all triangles are degenerate)")
    rng = np.random.default_rng(seed)
    face = np.searchsorted(np.cumsum(areas), rng.random(n) * total).clip(0, len(faces) - 1)
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = (vertices[faces[face, i]] for i in range(3))
    return a + u[:, None] * (b - a) + v[:, None] * (c - a), face


def vertex_components(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(V,) int label of the connected piece of each vertex."""
    from scipy.sparse.csgraph import connected_components

    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = sparse.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    return connected_components(graph, directed=False)[1]


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation: merge the vertices in each cell of a grid.

    The cell size is chosen from the surface area so that about ``target_faces``
    triangles remain. Robust on any input (no manifold assumptions).
    """
    total = face_areas(vertices, faces).sum()
    cell = np.sqrt(2.0 * total / max(target_faces, 1))
    for _ in range(4):
        key = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
        _, inverse = unique_rows(key, return_inverse=True)
        n = inverse.max() + 1
        counts = np.bincount(inverse, minlength=n)[:, None]
        merged = np.stack([np.bincount(inverse, vertices[:, i], minlength=n) for i in range(3)], axis=1) / counts
        f = inverse[faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        f = unique_rows(np.sort(f, axis=1)) if len(f) else f
        if len(f) <= 1.3 * target_faces:
            break
        cell *= np.sqrt(len(f) / target_faces)
    return _compact(merged, f)


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices the faces use, in their order, and the faces renumbered to them: as ``np.unique(faces,
    return_inverse=True)`` gives, in O(n) without its sort (half a second of the GIL on a 7 M-face scan, the app's
    brush and 3D view frozen meanwhile)."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    used = np.zeros(len(vertices), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[f]


# --------------------------------------------------------------- loading
def _cut_off_reason(path) -> str | None:
    """Why a mesh file looks cut off, as a file cut off in a copy does, or None: a text one (OBJ, OFF, PLY)
    stops in the middle of a line, or a text OFF or PLY holds fewer lines than its header counts; a binary PLY
    holds fewer bytes than its header counts; a text STL has no ``endsolid`` line (in any case); a binary STL
    holds fewer triangles than its header counts. Whitespace and NULs that pad a file's end are not looked at."""
    path = Path(os.fspath(path))
    suffix = path.suffix.lower()
    size = path.stat().st_size
    if suffix == ".stl":
        with open(path, "rb") as fh:
            if _text_stl(path):
                tail, _ = _tail(fh, size, 512)
                return None if b"endsolid" in tail.lower() else "it has no endsolid line at its end"
            head = fh.read(84)
        if len(head) < 84 or size >= 84 + 50 * int.from_bytes(head[80:84], "little"):
            return None
        return "it holds fewer triangles than its header counts"
    if suffix not in (".obj", ".off", ".ply"):
        return None
    with open(path, "rb") as fh:
        head = fh.read(4096)
        tail, line_broken = _tail(fh, size, 4096)
    if suffix == ".ply" and b"format binary" in head:
        least = _binary_ply_bytes(head)
        return "it holds fewer bytes than its header counts" if least is not None and size < least else None
    if suffix in (".off", ".ply"):
        counted = _counted_records(head, suffix)
        if counted is None:  # (a header this does not read)
            return None
        with open(path, "rb") as fh:  # (line by line: a large file is not held whole)
            lines = sum(1 for line in fh if line.strip() and not line.lstrip().startswith(b"#"))
        if lines < counted:
            return "it holds fewer lines than its header counts"
    if line_broken or suffix == ".ply":
        return None
    # No final line break: many exporters leave it off. Cut off is what the last line does not complete.
    last = tail.splitlines()[-1].decode("latin-1") if tail.strip() else ""
    return None if _complete_record(last, suffix) else "its last line is incomplete"


_PADDING = b" \t\r\n\x00"
_BOM = b"\xef\xbb\xbf"  # (UTF-8's byte order mark, which some Windows programs begin a text file with)


def _tail(fh, size: int, n: int) -> tuple[bytes, bool]:
    """The last ``n`` bytes of an open file of ``size`` bytes before the whitespace and NULs that may pad its end
    (blank lines an exporter leaves, a copy's zeros), and whether that padding holds a line break."""
    end, line_broken = size, False
    while end > 0:  # (backwards a block at a time: padding of any length, a large file not read whole)
        start = max(0, end - (1 << 16))
        fh.seek(start)
        block = fh.read(end - start)
        kept = block.rstrip(_PADDING)
        line_broken = line_broken or any(c in block[len(kept):] for c in (b"\n", b"\r"))
        end = start + len(kept)
        if kept:
            break
    fh.seek(max(0, end - n))
    return fh.read(end - max(0, end - n)), line_broken


_PLY_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _binary_ply_bytes(head: bytes) -> int | None:
    """The fewest bytes a binary PLY file whose header is in ``head`` can hold: the header, every element's
    fixed properties, and each list's count with, for the faces' corners, three (None for a header this does
    not read)."""
    end = head.find(b"end_header")
    if end < 0:
        return None
    header_bytes = head.index(b"\n", end) + 1 if b"\n" in head[end:] else None
    if header_bytes is None:
        return None
    total, count, per, name = header_bytes, 0, 0, ""
    for line in head[:end].decode("latin-1").splitlines():
        words = line.split()
        if words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            total += count * per
            name, count, per = words[1], int(words[2]), 0
        elif words[:1] == ["property"] and len(words) >= 3:
            if words[1] == "list" and len(words) == 5:
                if words[2] not in _PLY_BYTES or words[3] not in _PLY_BYTES:
                    return None
                corners = name == "face" and words[4] in ("vertex_indices", "vertex_index")  # (other lists: maybe empty)
                per += _PLY_BYTES[words[2]] + (3 * _PLY_BYTES[words[3]] if corners else 0)
            elif words[1] in _PLY_BYTES:
                per += _PLY_BYTES[words[1]]
            else:
                return None
    return total + count * per


def _counted_records(head: bytes, suffix: str) -> int | None:
    """How many non-empty lines a text OFF or PLY file's header says the file holds, itself included (None
    for a binary PLY, or a header not read)."""
    text = head.decode("latin-1").removeprefix(_BOM.decode("latin-1"))
    if suffix == ".off":
        lines = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
        if not lines or lines[0][0] != "OFF":  # (COFF, NOFF and the others: not read here)
            return None
        header = 1 if len(lines[0]) > 1 else 2  # the counts on the OFF line, or on the next
        counts = (lines[0][1:] if header == 1 else lines[1] if len(lines) > 1 else [])[:2]
        if len(counts) < 2 or not all(t.isdigit() for t in counts):
            return None
        return header + int(counts[0]) + int(counts[1])  # and a line per vertex and face
    if "format ascii" not in text.lower() or "end_header" not in text:  # (the reader takes the format in any case)
        return None
    header = text[:text.index("end_header")].splitlines()
    elements = [int(line.split()[2]) for line in header
                if line.startswith("element ") and len(line.split()) == 3 and line.split()[2].isdigit()]
    return len([line for line in header if line.strip()]) + 1 + sum(elements)


_OBJ_INDEX = re.compile(r"-?\d+(/(-?\d+)?(/-?\d+)?)?")
_OBJ_KEYWORDS = {"o", "g", "s", "usemtl", "mtllib", "vp", "cstype", "deg", "curv", "surf", "parm", "end", "mg"}


def _complete_record(line: str, suffix: str) -> bool:
    """Whether a text mesh file's last line is a whole record (a cut inside a number cannot be told from a
    shorter number: that is not what this catches, but a vertex with too few coordinates or a face with too few
    corners is)."""
    tokens = line.split()
    if not tokens or tokens[0].startswith("#"):
        return True

    def numbers(items) -> bool:
        try:
            [float(t) for t in items]
        except ValueError:
            return False
        return True

    if suffix == ".off":
        if not numbers(tokens):
            return tokens == ["OFF"]
        first = float(tokens[0])
        return len(tokens) == 3 or (first.is_integer() and len(tokens) >= int(first) + 1 >= 4)
    key, args = tokens[0], tokens[1:]
    if key in ("v", "vn"):
        return len(args) >= 3 and numbers(args)
    if key == "vt":
        return len(args) >= 1 and numbers(args)
    if key in ("f", "l", "p"):
        return len(args) >= {"f": 3, "l": 2, "p": 1}[key] and all(_OBJ_INDEX.fullmatch(t) for t in args)
    return key in _OBJ_KEYWORDS


def _text_stl(path: Path) -> bool:
    """Whether an STL file is a text one, as the reader takes it: not the exact size of a binary one of the
    count in its header, and beginning with ``solid`` (after a UTF-8 byte order mark, in any case) with a
    ``facet`` soon after."""
    size = Path(path).stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
        if len(head) == 84 and size == 84 + 50 * int.from_bytes(head[80:84], "little"):
            return False  # (a binary one whose header begins "solid", as SolidWorks writes)
        return (head.removeprefix(_BOM).lstrip().lower().startswith(b"solid")
                and b"facet" in (head + fh.read(1024)).lower())


class _Renamed(io.BufferedReader):
    """A binary file whose ``name`` is what it is given (trimesh names the mesh after its file's name, and
    cannot hash a name that is not UTF-8)."""

    name = ""


def _gltf_json(path: Path) -> dict | None:
    """A glTF's JSON: a .gltf file's whole, a .glb's first chunk (after its 12-byte header and the chunk's
    length and type). None for a .glb without a readable one (the reader says what is wrong with it); a .gltf
    that is not JSON is refused."""
    import json
    import struct

    if path.suffix.lower() == ".gltf":
        try:
            doc = json.loads(path.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise ShapeMaskError(f"cannot read scan {path.name}: not a glTF JSON file ({type(exc).__name__}: "
                                 f"{exc})") from None
        return doc if isinstance(doc, dict) else None
    try:
        with open(path, "rb") as fh:
            head = fh.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                return None
            length, kind = struct.unpack("<II", head[12:20])
            if kind != 0x4E4F534A or length > path.stat().st_size - 20:  # (the chunk type "JSON")
                return None
            doc = json.loads(fh.read(length))
    except (OSError, ValueError, RecursionError):
        return None
    return doc if isinstance(doc, dict) else None


def _gltf_compression(doc: dict | None) -> str | None:
    """The mesh compression a glTF's JSON requires to be read ("Draco", "meshopt"), or None."""
    required = doc.get("extensionsRequired") if doc is not None else None
    names = [_GLTF_COMPRESSION[e] for e in required if e in _GLTF_COMPRESSION] if isinstance(required, list) else []
    return names[0] if names else None


def _glb_image_bytes(doc: dict) -> int:
    """The bytes of the images a .glb (its JSON ``doc``) holds in its binary chunk (its textures, never read):
    each buffer view an image names once, none that an accessor (the mesh) reads too, at most the buffers' size."""
    def listed(key: str) -> list:
        items = doc.get(key)
        return [x for x in items if isinstance(x, dict)] if isinstance(items, list) else []

    def index(x) -> int | None:
        return x if isinstance(x, int) and not isinstance(x, bool) else None

    views = doc.get("bufferViews") if isinstance(doc.get("bufferViews"), list) else []
    meshes = {index(a.get("bufferView")) for a in listed("accessors")}
    named = {index(im.get("bufferView")) for im in listed("images")} - meshes - {None}
    total = 0
    for i in named:
        if 0 <= i < len(views) and isinstance(views[i], dict):
            n = views[i].get("byteLength")
            total += n if isinstance(n, int) and not isinstance(n, bool) and n > 0 else 0
    buffers = sum(b.get("byteLength") for b in listed("buffers")
                  if isinstance(b.get("byteLength"), int) and b.get("byteLength") > 0)
    return min(total, buffers)


def _gltf_external_bytes(path: Path, doc: dict) -> int:
    """The bytes of the buffer files a .gltf (its JSON ``doc``) refers to (beside it; embedded data: URIs count
    in the .gltf itself), so that a small .gltf cannot load a huge buffer past the size limit; a buffer file it
    names that is not there is said as such. Its images (textures) are never read, and do not count."""
    from urllib.parse import unquote

    total = 0
    for item in doc.get("buffers", []):
        uri = item.get("uri") if isinstance(item, dict) else None
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        ref = path.parent / unquote(uri)
        if not ref.is_file():
            raise ShapeMaskError(f"cannot read scan {path.name}: the file {uri} it refers to is not beside it "
                                 f"in {path.parent}")
        total += ref.stat().st_size
    return total


def available_memory_bytes(meminfo: str = "/proc/meminfo") -> int | None:
    """The memory the machine can give without swapping (Linux's MemAvailable), in bytes; None where that
    cannot be read (another system)."""
    try:
        with open(meminfo, "rb") as fh:
            for line in fh:
                if line.startswith(b"MemAvailable:"):
                    return int(line.split()[1]) * 1024  # (in kB)
    except (OSError, ValueError, IndexError):
        pass
    return None


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a mesh file (OBJ, PLY, STL, OFF, GLB/glTF) -> (vertices (V, 3) float64, faces (F, 3) int64).

    Scenes (glTF) are flattened with their node transforms. Any failure is a
    :class:`ShapeMaskError` that names the file.
    """
    import trimesh

    path = Path(os.fspath(path))
    if path.is_dir():
        raise ShapeMaskError(f"{path} is a folder, not a scan file")
    if not path.is_file():
        raise ShapeMaskError(f"scan not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ShapeMaskError(f"unsupported scan format {suffix or '(none)'}: use one of {', '.join(SUFFIXES)}")
    size = path.stat().st_size
    if size == 0:
        raise ShapeMaskError(f"scan is an empty file: {path}")
    gltf = _gltf_json(path) if suffix in (".glb", ".gltf") else None
    if suffix == ".gltf" and gltf is not None:  # (its buffers are files beside it: they count, and must be there)
        size += _gltf_external_bytes(path, gltf)
    if suffix == ".glb" and gltf is not None:  # (textures are not read: a phone scan's 16k one is no mesh to load)
        size -= min(_glb_image_bytes(gltf), size - 1)
    if size > MAX_FILE_BYTES:
        raise ShapeMaskError(f"scan {path.name} is {size / 2**30:.1f} GiB, too large to load: "
                             f"decimate it below {MAX_FILE_BYTES >> 20} MiB first (loading takes some "
                             f"{LOAD_BYTES_PER_FILE_BYTE} times a file's size in memory)")
    available = available_memory_bytes()
    if available is not None and LOAD_BYTES_PER_FILE_BYTE * size > available:
        raise ShapeMaskError(f"scan {path.name} is {size / 2**20:.0f} MiB: loading it takes some "
                             f"{LOAD_BYTES_PER_FILE_BYTE * size / 2**30:.1f} GiB of memory (about "
                             f"{LOAD_BYTES_PER_FILE_BYTE} times its size), more than the {available / 2**30:.1f} GiB "
                             f"available: decimate it below {available // LOAD_BYTES_PER_FILE_BYTE >> 20} MiB first "
                             "(or close other programs)")
    compression = _gltf_compression(gltf)
    if compression:  # (the reader would fill the mesh with zeros: it would be called empty or corrupt)
        raise ShapeMaskError(f"cannot read scan {path.name}: its meshes are {compression}-compressed, which this "
                             "reader cannot decode: export it uncompressed (in Blender's glTF export, Compression "
                             "unticked; gltfpack without -c or -cc)")

    try:
        cut = _cut_off_reason(path)
    except OSError as exc:  # no permission, a device error
        raise ShapeMaskError(f"cannot read scan {path}: {exc.strerror or exc}") from exc
    if cut:  # (refused before it is read: what would load is part of the scan, a body made from it wrong)
        raise ShapeMaskError(f"cannot read scan {path.name}: it looks cut off ({cut}): copy or export it again")

    # (materials skipped: a texture is never used, and an 8192 x 8192 one took 1.9 s and 1 GB to decode)
    def load(**kw):
        try:
            str(path).encode("utf-8")
        except UnicodeEncodeError:  # a name that is not UTF-8 (trimesh fails on it): the open file, renamed
            with _Renamed(io.FileIO(path, "r")) as fh:
                fh.name = "scan" + suffix
                # (a glTF's buffers and textures are files beside it: found in its folder, not the open file's)
                return trimesh.load(fh, file_type=suffix[1:], process=False, skip_materials=True,
                                    resolver=trimesh.resolvers.FilePathResolver(str(path.parent) + os.sep), **kw)
        return trimesh.load(str(path), file_type=suffix[1:], process=False, skip_materials=True, **kw)

    bad_faces = 0
    try:
        try:
            mesh = load(force="mesh")
        except IndexError:  # (trimesh's OBJ reader fails whole on a face naming a vertex the file lacks)
            if suffix != ".obj":
                raise
            text, bad_faces = _obj_without_bad_faces(path)
            if not bad_faces:
                raise
            mesh = trimesh.load(io.BytesIO(text), file_type="obj", process=False, force="mesh", skip_materials=True)
    except Exception as exc:  # trimesh raises many kinds on corrupt input
        detail = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise ShapeMaskError(f"cannot read scan {path.name} (corrupt, or not a valid {suffix[1:].upper()} mesh; "
                             f"the reader said: {detail})") from exc
    faces = getattr(mesh, "faces", None)
    vertices = getattr(mesh, "vertices", None)
    if vertices is None or len(vertices) == 0:
        try:  # force="mesh" empties a point cloud: say what it is (a glTF's comes in a scene)
            whole = load()
            parts = whole.geometry.values() if isinstance(whole, trimesh.Scene) else [whole]
            is_cloud = any(isinstance(g, trimesh.PointCloud) for g in parts)
        except Exception:
            is_cloud = False
        if is_cloud:
            raise ShapeMaskError(f"scan {path.name} is a point cloud (no faces): export it as a triangle mesh")
        raise ShapeMaskError(f"scan {path.name} has no vertices")
    if faces is None or len(faces) == 0:
        raise ShapeMaskError(f"scan {path.name} has no faces (a point cloud?): export it as a triangle mesh")
    faces = np.asarray(faces, np.int64)
    if bad_faces:  # (left for clean_mesh to drop and count, as it does a PLY's bad indices)
        faces = np.concatenate([faces, np.full((bad_faces, 3), -1, np.int64)])
    return np.asarray(vertices, np.float64), faces


def _obj_without_bad_faces(path: Path) -> tuple[bytes, int]:
    """An OBJ file's text without the faces that name a vertex it does not have, and how many triangles those
    faces make (a polygon of n corners makes n - 2). Indices count from 1; negative ones back from the last
    vertex read so far."""
    with open(path, "rb") as fh:
        lines = fh.read().splitlines(keepends=True)
    n_vertices = sum(1 for line in lines if line.startswith(b"v ") or line.startswith(b"v\t"))
    kept, dropped, seen = [], 0, 0
    for line in lines:
        if line.startswith((b"v ", b"v\t")):
            seen += 1
        elif line.startswith((b"f ", b"f\t")):
            corners = line.split()[1:]
            try:
                index = [int(c.split(b"/")[0]) for c in corners]
            except ValueError:
                index = [0]
            if not all(1 <= i <= n_vertices or -seen <= i <= -1 for i in index):
                dropped += max(1, len(corners) - 2)
                continue
        kept.append(line)
    return b"".join(kept), dropped


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "scan") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Drop what cannot be used: bad indices, non-finite vertices, degenerate triangles, specks;
    decimate meshes past :data:`MAX_FACES`. Returns (vertices, faces, notices)."""
    notices = []
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ShapeMaskError(f"{name} is not a triangle mesh (vertices {v.shape}, faces {f.shape})")
    ok = np.all((f >= 0) & (f < len(v)), axis=1)
    if not ok.all():
        n = int((~ok).sum())
        notices.append(f"dropped {n} face{'s' if n > 1 else ''} naming a vertex the file does not have")
        f = f[ok]
    finite = np.all(np.isfinite(v), axis=1)
    if not finite.all():
        bad = ~finite[f].all(axis=1)
        n = int(bad.sum())
        notices.append(f"dropped {n} face{'s' if n > 1 else ''} with non-finite (NaN or infinite) coordinates")
        f = f[~bad]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    if len(f) < MIN_FACES:
        raise ShapeMaskError(f"{name} has only {len(f)} usable faces (a body scan has thousands; at least "
                             f"{MIN_FACES} are needed): is it a body, and not empty, corrupt or not finite?")
    v, f = _compact(v, f)
    # Files that store each triangle's corners apart (STL) would fall into one piece per triangle.
    v, inverse = unique_rows(v, return_inverse=True)
    f = inverse[f]
    spikes, reach, size = _spikes(v, f)
    if spikes.any():  # (joined to the body, no piece of their own: they would set its height, unit and up axis)
        n = int(spikes.sum())
        notices.append(f"dropped {n} spike triangle{'s' if n > 1 else ''} (an edge over {SPIKE_EDGE_RATIO:g} times "
                       f"the scan's median) reaching {reach:.3g} file units out of the rest of the scan "
                       f"({reach / size:.0%} of its size)")
        v, f = _compact(v, f[~spikes])
    extent = float(np.ptp(v, axis=0).max())
    if extent <= 0:
        raise ShapeMaskError(f"{name} has no extent (all vertices at one point)")
    if not MIN_EXTENT <= extent <= MAX_EXTENT:  # (past these its areas overflow or vanish in floating point)
        raise ShapeMaskError(f"{name} spans {extent:.3g} units: in no unit of length is that a body (about 1.8 m, "
                             "1800 mm or 71 in tall); check the file's scale")
    if len(f) > MAX_FACES:
        n0 = len(f)
        v, f = cluster_decimate(v, f, DECIMATE_TO_FACES)
        notices.append(f"decimated from {n0} to {len(f)} faces (vertex clustering) to fit in memory")
    labels, face_piece, piece_area = _pieces(v, f)
    flat, enclosing = _flat_pieces(v, labels, piece_area)
    drop = flat | enclosing
    if drop.any() and not drop.all():
        for dropped, what in ((flat, "flat piece{s} (a floor, a wall"), (enclosing, "piece{s} round the whole scene "
                                                                          "(a sky dome, a room's box")):
            if dropped.any():
                n = int(dropped.sum())
                notices.append(f"dropped {n} large {what.format(s='s' if n > 1 else '')}: "
                               f"{int(dropped[face_piece].sum())} faces)")
        v, f = _compact(v, f[~drop[face_piece]])
        labels, face_piece, piece_area = _pieces(v, f)
    big = piece_area >= APART_AREA_FRACTION * piece_area.sum()
    if not big.any():
        big = piece_area == piece_area.max()
    figure = _figures(v, labels, big)
    figure_area = np.bincount(figure[big], piece_area[big])
    main = int(np.argmax(figure_area))
    # Another person beside the body (or a figure-sized thing) is not part of it: keep the largest figure, as
    # clean_mask does with a drawing, and say so (the two would make one wide body and its side view a blur).
    other = big & (figure != main) & (figure_area[np.maximum(figure, 0)] >= OTHER_FIGURE_FRACTION * figure_area[main])
    if other.any():
        n_figures = 1 + len(np.unique(figure[other]))
        notices.append(f"the scan holds {n_figures} separate figures: kept the largest "
                       f"({figure_area[main] / piece_area.sum():.0%} of the area) and dropped the other"
                       f"{'s' if n_figures > 2 else ''} ({int(other[face_piece].sum())} faces); "
                       "crop the scan to one person to choose another")
    # Specks are a share of what is left of the scan without the other figures (a second person's area would
    # make a small part of the body's own a speck).
    small = piece_area < SPECK_AREA_FRACTION * (piece_area.sum() - piece_area[other].sum())
    # The body is the main figure's large pieces and what lies near them, piece to piece (a hand that a hole cut
    # off at the wrist lies near the forearm, which a hole cut off at the elbow). A large piece of no figure's
    # size apart from it (the scanning rig over the head, a pole or a stool beside the body) is not body.
    apart = _apart_from_the_body(v, labels, big & (figure == main)) & ~small & ~other
    drop = small | apart | other
    if drop.any() and not drop.all():
        for dropped, where in ((small, ""), (apart, " apart from the body")):
            if dropped.any():
                n = int(dropped.sum())
                notices.append(f"dropped {n} loose piece{'s' if n > 1 else ''}{where} "
                               f"({int(dropped[face_piece].sum())} faces, "
                               f"{piece_area[dropped].sum() / piece_area.sum():.2%} of the area)")
        v, f = _compact(v, f[~drop[face_piece]])
    return v, f, notices


def _spikes(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, float, float]:
    """A scan's spikes: triangles with an edge over SPIKE_EDGE_RATIO times the median edge, joined to the other
    triangles by a corner, with a corner out of the box of the other triangles' corners by more than
    SPIKE_REACH_FRACTION of that box's largest extent (a scanner's artefact joining the surface to a stray point
    far over the head or under the feet). A long triangle within the box (a hole filled in a sole or a crown)
    is kept, and so are long ones of a piece of their own (a coarse turntable: the pieces' rules judge it).

    Returns
    -------
    spikes : (F,) bool
    reach : how far the furthest reaches out of the box, in the mesh's units (0 without spikes)
    size : the box's largest extent
    """
    none = np.zeros(len(f), bool), 0.0, 0.0
    sample = f[::max(1, len(f) // 100_000)]  # (the median of a large scan's edges from a sample of its triangles)
    # (squared lengths, an edge at a time: no (F, 3, 3) array of a 7 M-face scan; coordinates near the float
    # limit overflow here, to be refused by the extent check after)
    with np.errstate(over="ignore", invalid="ignore"):
        longest = np.zeros(len(f))
        for i in range(3):
            edge = v[f[:, i]] - v[f[:, (i + 1) % 3]]
            np.maximum(longest, np.einsum("ij,ij->i", edge, edge), out=longest)
        median = float(np.median(np.square(v[sample] - v[np.roll(sample, 1, axis=1)]).sum(axis=2)))
        long = longest > SPIKE_EDGE_RATIO ** 2 * median
        if not long.any() or long.all():
            return none
        rest = np.zeros(len(v), bool)
        rest[f[~long].ravel()] = True
        lo, hi = v[rest].min(axis=0), v[rest].max(axis=0)
        size = float((hi - lo).max())
        out = np.maximum(lo - v, v - hi).max(axis=1)  # (V,) how far each vertex lies out of the box
        spikes = long & rest[f].any(axis=1) & (out[f].max(axis=1) > SPIKE_REACH_FRACTION * size)
    if not spikes.any() or not size > 0:
        return none
    return spikes, float(out[f[spikes]].max()), size


def _pieces(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mesh's connected pieces: each vertex's piece, each face's piece, and each piece's area."""
    labels = vertex_components(len(v), f)
    face_piece = labels[f[:, 0]]
    return labels, face_piece, np.bincount(face_piece, face_areas(v, f), minlength=labels.max() + 1)


def _flat_pieces(v: np.ndarray, labels: np.ndarray, area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per connected piece (of ``area`` each): whether it is a large one, flat (thinner than FLAT_RATIO of its
    width) and at least FLAT_MIN_SIZE as wide as the largest of the others is long: the floor a person stands
    on in a photogrammetry scan, a turntable, a wall behind them. No part of a body is flat (a patch of skin
    that holes cut out is curved, and small). Also a large piece that encloses the others: thick (ROUND_RATIO),
    ROUND_MIN_SIZE times as long as every other, its box round theirs, the rest far inside it (ENCLOSED_DEPTH):
    a sphere or a room's box round the scene (a glTF's sky dome), which no body part is (returned apart:
    ``flat, enclosing``). Large is a share of the area that the flat pieces found leave (a floor of many times
    the body's area would leave no piece of the body large beside it)."""
    spread: dict[int, np.ndarray] = {}  # a piece's spread along its principal axes, widest first

    def spread_of(i: int) -> np.ndarray:
        if i not in spread:
            pts = v[labels == i]
            spread[i] = (np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False) / np.sqrt(len(pts))
                         if len(pts) >= 4 else np.zeros(3))
        return spread[i]

    # Every piece's box, in one pass (a noisy scan has thousands of specks).
    n = len(area)
    lo, hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    np.minimum.at(lo, labels, v)
    np.maximum.at(hi, labels, v)
    length = np.linalg.norm(hi - lo, axis=1)  # (the box's diagonal)
    flat = np.zeros(n, bool)
    enclosing = np.zeros(n, bool)
    while True:
        kept = ~flat & ~enclosing
        large = kept & (area >= APART_AREA_FRACTION * area[kept].sum())
        thin = [i for i in np.flatnonzero(large) if spread_of(i)[2] < FLAT_RATIO * spread_of(i)[0]]
        # (a sphere or a room's box round the scene: thick, far longer than all else, its box round the others';
        # it may leave no piece of the body large beside it, as a floor may)
        round_ = []
        for i in np.flatnonzero(large):
            others = kept.copy()
            others[i] = False
            if (others.any() and length[i] >= ROUND_MIN_SIZE * length[others].max()
                    and np.all(lo[others] >= lo[i]) and np.all(hi[others] <= hi[i])
                    and spread_of(i)[2] >= ROUND_RATIO * spread_of(i)[0]):
                # ... and hollow round them: what it holds lies far inside (a body holds its eyes a cm in, specks
                # lie near its skin)
                depth = np.median(cKDTree(v[labels == i]).query(v[others[labels]])[0])
                if depth >= ENCLOSED_DEPTH * length[i]:
                    round_.append(i)
        if not thin and not round_:
            break
        flat[thin] = True
        enclosing[round_] = True
    if not (flat | enclosing).any() or not large.any():
        return np.zeros(len(area), bool), np.zeros(len(area), bool)
    body_length = max(spread_of(i)[0] for i in np.flatnonzero(large))
    return flat & np.array([spread_of(i)[1] >= FLAT_MIN_SIZE * body_length for i in range(len(area))]), enclosing


def _figures(v: np.ndarray, labels: np.ndarray, big: np.ndarray) -> np.ndarray:
    """Per connected piece: which figure it belongs to, for the large pieces (``big``; -1 for the others). Large
    pieces within APART_DISTANCE of the largest one's extent of each other are one figure (a body that holes in
    the scan cut apart); a second person standing apart is another."""
    figure = np.full(len(big), -1)
    pieces = np.flatnonzero(big)
    figure[pieces] = np.arange(len(pieces))
    if len(pieces) > 1:
        points = [v[labels == p] for p in pieces]
        reach = APART_DISTANCE * max(float(np.ptp(x, axis=0).max()) for x in points)
        near = np.zeros((len(pieces), len(pieces)), bool)
        for i in range(len(pieces)):
            tree = cKDTree(points[i])
            for j in range(i + 1, len(pieces)):
                near[i, j] = np.isfinite(tree.query(points[j], k=1, distance_upper_bound=reach)[0]).any()
        from scipy.sparse.csgraph import connected_components

        figure[pieces] = connected_components(sparse.csr_matrix(near), directed=False)[1]
    return figure


def _apart_from_the_body(v: np.ndarray, labels: np.ndarray, body_pieces: np.ndarray) -> np.ndarray:
    """Per connected piece: whether it lies further than APART_DISTANCE of the body's extent from the body: its
    pieces (``body_pieces``, the larger ones) and, piece to piece, every piece within that reach of one of the
    body's. Apart are a bit of the scanning rig over the head, a stand beside the body, which would otherwise
    set the scan's height and its framing. A hand or a foot that a hole in the scan cut off lies near the body
    (or near a forearm that another hole cut off) and stays."""
    near = body_pieces.copy()
    if near.all():
        return np.zeros(len(near), bool)
    reach = APART_DISTANCE * float(np.ptp(v[near[labels]], axis=0).max())
    added = near.copy()
    while added.any() and not near.all():
        off = ~near[labels]
        gap = np.full(len(near), np.inf)
        d, _ = cKDTree(v[added[labels]]).query(v[off], k=1, distance_upper_bound=reach)
        np.minimum.at(gap, labels[off], d)
        added = (gap <= reach) & ~near
        near |= added
    return ~near


def _parse_axis(text: str, what: str) -> np.ndarray:
    t = str(text).strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    t = t.lstrip("+-")
    if t not in ("x", "y", "z"):
        raise ShapeMaskError(f"{what} must be one of x, y, z (optionally signed, e.g. -y), got {text!r}")
    out = np.zeros(3)
    out["xyz".index(t)] = sign
    return out


def _axis_name(vec: np.ndarray) -> str:
    i = int(np.argmax(np.abs(vec)))
    return ("+" if vec[i] > 0 else "-") + "xyz"[i]


def _band(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (t >= lo) & (t <= hi)


def _spread(points: np.ndarray) -> np.ndarray:
    """Robust extent of points along each column (2nd to 98th percentile)."""
    if len(points) < 10:
        return np.zeros(points.shape[1])
    lo, hi = np.percentile(points, [2, 98], axis=0)
    return hi - lo


def _along(values: np.ndarray) -> np.ndarray:
    """Each of ``values`` as a fraction of the way from their lowest (0) to their highest (1)."""
    return (values - values.min()) / max(float(np.ptp(values)), 1e-12)


def _gathered_in_the_middle(values: np.ndarray) -> float:
    """The share of ``values`` in the middle 40 % of their range."""
    return float(np.mean(np.abs(_along(values) - 0.5) < 0.2))


def detect_up(samples: np.ndarray) -> tuple[np.ndarray, dict]:
    """Up direction of a standing person from surface samples (file frame): (3,) unit vector, info.

    The up axis is the longest one, unless another is nearly as long (a T pose's arms, whose span can
    pass the stature): then it is the one of the two along which the surface is spread out (legs,
    torso, head: about half of it in the middle 40 % of the height) rather than gathered in the middle
    (a torso and legs between two thin arms: about 80 %)."""
    extent = np.ptp(samples, axis=0)
    order = [int(i) for i in np.argsort(extent)[::-1]]
    axis = order[0]
    by = "extent"
    if extent[order[1]] >= UP_TIE_RATIO * extent[order[0]]:
        axis = min(order[:2], key=lambda i: _gathered_in_the_middle(samples[:, i]))
        by = "spread"
    t = _along(samples[:, axis])
    horiz = [i for i in range(3) if i != axis]
    eps = 1e-9 * extent[axis]
    # The shoulder band (with the arms) is wider than the shins...
    wide_hi = _spread(samples[_band(t, 0.70, 0.82)][:, horiz]).max() + eps
    wide_lo = _spread(samples[_band(t, 0.18, 0.30)][:, horiz]).max() + eps
    # ... and the crown of the head covers less ground than the two feet.
    end_hi = np.prod(_spread(samples[_band(t, 0.97, 1.0)][:, horiz])) + eps ** 2
    end_lo = np.prod(_spread(samples[_band(t, 0.0, 0.03)][:, horiz])) + eps ** 2
    score = np.log(wide_hi / wide_lo) + 0.5 * np.log(end_lo / end_hi)  # > 0: +axis is up
    up = np.zeros(3)
    up[axis] = 1.0 if score >= 0 else -1.0
    others = max(extent[i] for i in range(3) if i != axis)
    return up, {"up_axis_extent_ratio": round(float(extent[axis] / others), 3), "up_by": by,
                "head_end_score": round(float(abs(score)), 3)}


def _principal_axis(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points' principal axis, signed along ``up``, and their spread's eigenvalues (ascending)."""
    w, vecs = np.linalg.eigh(np.cov((points - points.mean(axis=0)).T))
    return vecs[:, 2] * (1.0 if vecs[:, 2] @ up >= 0 else -1.0), w


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def straighten_up(samples: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float]:
    """The up direction along the body's principal axis where the body leans from ``up`` (an axis) by
    :data:`LEAN_MIN_DEG` to :data:`STRAIGHTEN_MAX_DEG` and its legs lean too (:data:`LEGS_LEAN_MIN_DEG`), the same
    way (:data:`LEAN_AGREE_DEG`: a raised arm moves the whole body's axis, not the legs'), else ``up``; and the
    whole body's lean, degrees."""
    axis, w = _principal_axis(samples, up)
    lean = _angle_deg(axis, up)
    legs = samples[_along(samples @ axis) < 0.45]  # (cut across that axis: cut across the file's, a body leaning
    # sideways has more of one leg in the band than of the other)
    if w[2] < STRAIGHTEN_MIN_SPREAD_RATIO * w[1] or not LEAN_MIN_DEG <= lean <= STRAIGHTEN_MAX_DEG or len(legs) < 10:
        return up, lean
    legs_axis = _principal_axis(legs, axis)[0]
    legs_lean = _angle_deg(legs_axis, up)
    if (legs_lean < LEGS_LEAN_MIN_DEG or _angle_deg(legs_axis, axis) > LEAN_AGREE_DEG
            or _angle_deg(legs_axis, axis) >= legs_lean):  # (nearer the whole body's axis than the file's: the same way)
        return up, lean
    return axis / np.linalg.norm(axis), lean


def horizontal_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors across ``up`` and across each other: the file's two other axes where ``up`` is one (the
    first made perpendicular to it where it leans, the second across both), in the file's axis order."""
    j1, j2 = (k for k in range(3) if k != int(np.argmax(np.abs(up))))
    e1 = np.eye(3)[j1] - up[j1] * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return e1, e2 * (1.0 if e2[j2] >= 0 else -1.0)


def square_axes(samples: np.ndarray, up: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray], float]:
    """The horizontal axes turned about ``up`` to the line of the shoulders (the widest spread of the shoulder
    band, seen from above) where it lies :data:`STRAIGHTEN_MIN_DEG` or more from the file's axes;
    else the file's (:func:`horizontal_axes`). Returns the two axes and the turn, degrees."""
    e1, e2 = horizontal_axes(up)
    band = samples[_band(_along(samples @ up), 0.72, 0.82)]  # (the shoulders: steadier than with the arms)
    if len(band) < 10:
        return (e1, e2), 0.0
    flat = np.stack([band @ e1, band @ e2], axis=1)
    w, vecs = np.linalg.eigh(np.cov((flat - flat.mean(axis=0)).T))
    angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))  # the line's angle from e1
    turn = (angle + 45.0) % 90.0 - 45.0  # from the nearest of the file's axes
    if abs(turn) < STRAIGHTEN_MIN_DEG:
        return (e1, e2), turn
    c, s_ = np.cos(np.radians(turn)), np.sin(np.radians(turn))
    return (c * e1 + s_ * e2, -s_ * e1 + c * e2), turn


def _four_facings(axes: tuple[np.ndarray, np.ndarray]) -> list[np.ndarray]:
    """The four horizontal directions a person may face, along and against each of two horizontal ``axes``."""
    return [sign * a for a in axes for sign in (1.0, -1.0)]


def detect_facing(samples: np.ndarray, up: np.ndarray, axes: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, dict]:
    """The direction the person faces (file frame, horizontal): (3,) unit vector, info.

    The left-right axis is the wider of the two horizontal ``axes`` (default: the file's) across the shoulder
    band; the front is where the feet stick out past the shins (toes forward).
    """
    axes = horizontal_axes(up) if axes is None else axes
    h = samples @ up
    t = _along(h)
    shoulders = samples[_band(t, 0.72, 0.82)]
    width = _spread(np.stack([shoulders @ a for a in axes], axis=1)) if len(shoulders) else np.zeros(2)
    fwd = axes[int(np.argmin(width))]
    feet = samples[_band(t, 0.0, 0.04)] @ fwd
    shins = samples[_band(t, 0.07, 0.14)] @ fwd
    if len(feet) < 10 or len(shins) < 10:
        score = 0.0
    else:
        f_lo, f_hi = np.percentile(feet, [2, 98])
        s_lo, s_hi = np.percentile(shins, [2, 98])
        score = (f_hi - s_hi) - (s_lo - f_lo)  # > 0: the feet reach further towards +axis
    facing = fwd * (1.0 if score >= 0 else -1.0)
    return facing, {"shoulder_width_depth_ratio": round(float(width.max() / max(width.min(), 1e-12)), 3),
                    "toe_offset_ratio": round(float(score / max(np.ptp(h), 1e-12)), 4)}


def _rotation(up: np.ndarray, facing: np.ndarray) -> np.ndarray:
    z = up / np.linalg.norm(up)
    y = -(facing - (facing @ z) * z)  # (across the up axis, where that leans)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def _canonical_scan(v_file: np.ndarray, faces: np.ndarray, m_per_unit: float, rotation: np.ndarray,
                    samples_file: np.ndarray, **kw) -> Scan:
    rotated = v_file @ rotation.T * m_per_unit
    samples = samples_file @ rotation.T * m_per_unit
    shift = np.array([samples[:, 0].mean(), samples[:, 1].mean(), rotated[:, 2].min()])
    origin = shift @ rotation / m_per_unit  # file point of the canonical origin
    return Scan(vertices=rotated - shift, faces=faces, m_per_unit=m_per_unit, rotation=rotation, origin=origin, **kw)


def load_scan(path, unit: str | None = None, up: str | None = None, facing: str | None = None,
              predictor=None, should_stop=None) -> Scan:
    """Load a scan file into the canonical frame, detecting its unit, up axis and facing.

    Parameters
    ----------
    path : OBJ, PLY, STL, OFF, GLB or glTF file
    unit : "m", "cm" or "mm" (default: detected from the height)
    up : "y" or "z" (or "x", or signed, e.g. "-y"; default: detected)
    facing : the direction the person faces in the file's axes: "-y", "+y", "-x",
        "+x" (and "-z", "+z" for Y-up files); default: detected
    predictor : optional :class:`~shapemask_studio.core.inference.Predictor`; with
        it, an undetermined facing is chosen by how well the networks fit each of
        the four (see the module docstring)
    should_stop : optional callable, asked between the stages (a large scan takes seconds); when it
        returns true, :class:`~shapemask_studio.core.errors.Cancelled` is raised

    Returns
    -------
    :class:`Scan`; ``detected`` says what was found and how, ``notices`` what was changed.
    """
    def check() -> None:
        if should_stop is not None and should_stop():
            raise Cancelled(f"loading {Path(path).name} was stopped")

    t0 = time.perf_counter()
    v_file, faces = read_mesh(path)
    check()
    v_file, faces, notices = clean_mesh(v_file, faces, name=f"scan {Path(path).name}")
    check()
    samples_file, _ = sample_surface(v_file, faces, N_SAMPLES, seed=0)
    detected: dict = {}

    if up is None:
        up_vec, info = detect_up(samples_file)
        detected.update(info, up_source="detected")
    else:
        up_vec = _parse_axis(up, "--up")
        detected["up_source"] = "given"
    detected["up"] = _axis_name(up_vec)
    axis_up = up_vec
    if up is None:  # (an up axis given is taken as it is, and so is a facing given)
        up_vec, lean = straighten_up(samples_file, axis_up)
    if up_vec is not axis_up:
        detected["upright_deg"] = round(lean, 1)
        notices.append(f"stood upright: the body leaned {lean:.0f} deg from the file's {detected['up']} axis")
    axes, turn = square_axes(samples_file, up_vec) if facing is None else (horizontal_axes(up_vec), 0.0)
    if abs(turn) >= STRAIGHTEN_MIN_DEG:
        detected["turn_deg"] = round(turn, 1)
        notices.append(f"turned {abs(turn):.0f} deg about the up axis, square to the shoulders (the body was "
                       "turned from the file's axes)")
    facings = _four_facings(axes)

    height_units = float(np.ptp(v_file @ up_vec))
    if unit is None:
        candidates = {u: height_units * m for u, m in UNITS_M.items()}
        fitting = [u for u, h in candidates.items() if PERSON_HEIGHT_M[0] <= h <= PERSON_HEIGHT_M[1]]
        # (inches only where they make a person: a file of 40 units is a doll in cm, not a child in inches)
        chosen = fitting[0] if fitting else min((u for u in candidates if u != "in"),
                                                key=lambda u: abs(np.log(candidates[u] / 1.7)))
        if not fitting:
            notices.append(f"no unit makes the height ({height_units:g} file units) a person's "
                           f"{PERSON_HEIGHT_M[0]}-{PERSON_HEIGHT_M[1]} m; assumed {chosen}: if wrong, give the "
                           "unit (--unit; in the app, the Scan panel's Unit)")
        detected.update(unit=chosen, unit_source="detected")
    else:
        if unit not in UNITS_M:
            raise ShapeMaskError(f"--unit must be one of {', '.join(UNITS_M)}, got {unit!r}")
        detected.update(unit=unit, unit_source="given")
    m_per_unit = UNITS_M[detected["unit"]]
    detected["height_m"] = round(height_units * m_per_unit, 4)
    if unit is not None and not PLAUSIBLE_HEIGHT_M[0] <= detected["height_m"] <= PLAUSIBLE_HEIGHT_M[1]:
        fits = [u for u, m in UNITS_M.items() if PERSON_HEIGHT_M[0] <= height_units * m <= PERSON_HEIGHT_M[1]]
        raise ShapeMaskError(f"in the unit given ({unit}) the scan is {detected['height_m']:g} m tall, not a person's "
                             f"{PLAUSIBLE_HEIGHT_M[0]}-{PLAUSIBLE_HEIGHT_M[1]} m: is the unit right?"
                             + (f" ({fits[0]} would make it {height_units * UNITS_M[fits[0]]:.2f} m)" if fits else ""))

    if facing is None:
        facing_vec, info = detect_facing(samples_file, up_vec, axes)
        detected.update(info, facing_source="detected (feet)")
    else:
        given = _parse_axis(facing, "--facing")
        if abs(given @ axis_up) > 0.5:
            raise ShapeMaskError(f"facing {facing} is along the up axis: give a horizontal direction")
        facing_vec = max(facings, key=lambda c: float(c @ given))  # (the file's axis, across a lean)
        detected["facing_source"] = "given"
    detected["facing"] = _axis_name(facing_vec)

    def build(fv: np.ndarray, v: np.ndarray = v_file, f: np.ndarray = faces, along=None) -> Scan:
        return _canonical_scan(v, f, m_per_unit, _rotation(up_vec if along is None else along, fv), samples_file,
                               detected=dict(detected, facing=_axis_name(fv)), notices=list(notices),
                               path=str(path))

    if facing is None and predictor is not None:
        # Score the four facings on a light copy; big scans cost the same as small ones here.
        light = (v_file, faces) if len(faces) <= PROBE_FACES else cluster_decimate(v_file, faces, PROBE_FACES)
        check()
        best, info = _facing_by_fit(lambda fv: build(fv, *light), facings, facing_vec, predictor, check)
        if up_vec is not axis_up or "turn_deg" in detected:
            # A raised arm turns the line of the shoulders and tilts the principal axis: the file's own axes are
            # fitted too, and the better fit is kept.
            file_axes = horizontal_axes(axis_up)
            plain, plain_info = _facing_by_fit(
                lambda fv: build(fv, *light, along=axis_up), _four_facings(file_axes),
                detect_facing(samples_file, axis_up, file_axes)[0], predictor, check)
            fits = (max(info["facing_fit_iou"].values()), max(plain_info["facing_fit_iou"].values()))
            detected["frame_fit_iou"] = {"stood up or turned": fits[0], "along the file's axes": fits[1]}
            if fits[1] > fits[0]:
                up_vec, best, info = axis_up, plain, plain_info
                for key in ("upright_deg", "turn_deg"):
                    detected.pop(key, None)
                notices[:] = [n for n in notices if not n.startswith(("stood upright", "turned "))]
                notices.append("read along the file's axes: the lean or turn that the body's shape suggested fitted "
                               "worse (an arm raised, a step?)")
                detected["height_m"] = round(float(np.ptp(v_file @ up_vec)) * m_per_unit, 4)
        detected.update(info)
        facing_vec = best
    scan = build(facing_vec)
    scan.detected["load_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
    return scan


def height_problem(scan: Scan) -> str | None:
    """What is wrong with a scan's height, where it is no person's stature (a unit or an up axis read wrong
    makes a giant or a doll, and a body would take its size), in words; else None."""
    from shapemask_studio.core.export import check_height_cm

    try:
        check_height_cm(scan.height_m * 100.0)
    except ShapeMaskError:
        d = scan.detected
        given = d["up_source"] == "given"
        return (f"the scan is {scan.height_m:g} m tall in {d['unit']} ({d['unit_source']}) along "
                f"{'the given' if given else 'its'} up axis {d['up']}, not a person's height")
    return None


def _facing_by_fit(build, facings, geometric: np.ndarray, predictor, check=lambda: None
                   ) -> tuple[np.ndarray, dict]:
    """Try the four horizontal facings (``facings``); return the one whose masks the networks fit best, and
    the scores, by the nearest axis's name (``check`` is called before each: it may raise to stop)."""
    scores, vectors = {}, {}
    for k, fv in enumerate(facings):
        check()
        try:
            masks = scan_masks(build(fv), predictor, render_rows=RENDER_BODY_ROWS // 2)
            score = float(np.mean(list(predict_from_masks(predictor, masks).iou.values())))
        except ShapeMaskError:
            score = 0.0  # e.g. a sideways view that does not look like a body
        name = _axis_name(fv)
        name = name if name not in scores else f"{name} ({k})"  # (turned by 45 deg, two are as near one axis)
        scores[name] = round(score, 4)
        vectors[name] = fv
    best = max(scores, key=scores.get)
    source = "detected (network fit)"
    if not np.allclose(vectors[best], geometric):
        source += f"; the feet said {_axis_name(geometric)}"
    return vectors[best], {"facing_fit_iou": scores, "facing_source": source}


# ------------------------------------------------------------------ masks
def fit_transform(prediction, scan: Scan) -> tuple[float, np.ndarray]:
    """How :func:`fit_to_scan` places a body: ``canonical_m = normalized * scale + shift``.

    Uniform scale from the scan's height; translation from the bounding boxes,
    then a few robust nearest-point steps (median offsets, the feet kept on the floor).

    Returns
    -------
    scale : float, metres per normalized unit
    shift : (3,) float64, metres
    """
    v = np.asarray(prediction.vertices, np.float64)
    z = v[:, 2]
    scale = scan.height_m / (z.max() - z.min())
    shift = np.array([0.0, 0.0, -z.min() * scale])
    body = v * scale + shift
    sv = scan.vertices
    for axis in (0, 1):
        d = (sv[:, axis].min() + sv[:, axis].max() - body[:, axis].min() - body[:, axis].max()) / 2
        body[:, axis] += d
        shift[axis] += d
    samples, _ = scan.samples()
    if "samples_tree" not in scan._cache:
        scan._cache["samples_tree"] = cKDTree(samples)
    tree = scan._cache["samples_tree"]
    probe = slice(None, None, 4)  # every 4th vertex is plenty for a translation
    for _ in range(5):
        _, idx = tree.query(body[probe], k=1)
        step = np.median(samples[idx] - body[probe], axis=0)
        step[2] = 0.0  # feet stay on the floor
        body += step
        shift += step
        if np.linalg.norm(step) < 1e-4:
            break
    return float(scale), shift


def fit_to_scan(prediction, scan: Scan) -> np.ndarray:
    """A predicted body scaled and moved onto the scan.

    Parameters
    ----------
    prediction : :class:`Prediction` (normalized vertices)
    scan : the :class:`Scan` it was predicted from

    Returns
    -------
    (N, 3) float64, canonical metres, overlaying ``scan.vertices`` (see :func:`fit_transform`).
    """
    scale, shift = fit_transform(prediction, scan)
    return np.asarray(prediction.vertices, np.float64) * scale + shift


def place_on_scan(prediction, scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    """The body and its skeleton's joints as :func:`fit_to_scan` places them: ((N, 3), (J, 3)) float64,
    canonical metres. What the app's 3D view shows over the scan; ``scan.to_scan_frame`` of them is what an
    export writes (the scan's own frame and units)."""
    scale, shift = fit_transform(prediction, scan)
    return tuple(np.asarray(p, np.float64).reshape(-1, 3) * scale + shift
                 for p in (prediction.vertices, prediction.joints))


def scan_frame_note(scan: Scan, name: str) -> str:
    """The line that says, in a file's header, that its points are in a scan's frame and units."""
    d = scan.detected
    return f"in the scan's frame and units ({d['unit']}, up {d['up']}, facing {d['facing']}) of {name}"


def _clean_scan_view(scan: Scan, raw: np.ndarray, view: str):
    """:func:`clean_mask` of a scan's rendered view, with errors that speak of the scan, not of a drawing."""
    try:
        return clean_mask(raw, view=view, keep_parts=True,
                          hint="check the up axis and facing (--up and --facing; in the app, the Scan panel's Up "
                          "and Facing), that the scan is one whole standing person, "
                          "and that no floor or wall is joined to it (crop it off: only a floor apart from the body "
                          "is dropped)")
    except ShapeMaskError as exc:
        raise ShapeMaskError(f"scan {Path(scan.path).name or '(in memory)'}: its {exc}") from exc


def scan_masks(scan: Scan, predictor, render_rows: int = RENDER_BODY_ROWS) -> ScanMasks:
    """The frontal and lateral masks of a scan (see the module docstring).

    Parameters
    ----------
    scan : from :func:`load_scan`
    predictor : :class:`Predictor` (its FrontalNet labels the scan's parts)
    render_rows : rows the scan's height spans before framing

    Returns
    -------
    :class:`ScanMasks`
    """
    space = predictor.space
    front_raw, _ = render_view(scan.vertices, scan.faces, "front", render_rows, close_profile=False)
    front_clean, rep_front = _clean_scan_view(scan, front_raw, "front")
    front = frame_mask(front_clean)

    coeffs, _ = predictor.predict_inputs(front, None, "frontal")
    fit = predictor.from_coeffs(coeffs, "frontal", render=False, inputs={"front": front})
    if predictor.lateral_layout == "whole":  # the whole side silhouette: every face
        lateral_faces = scan.faces
    else:  # the paper's layout: the faces nearest the fitted body's head, torso and left leg
        body = fit_to_scan(fit, scan)
        centroids = scan.vertices[scan.faces].mean(axis=1)
        _, nearest = cKDTree(body).query(centroids, k=1)
        keep_parts = [space.part_names.index(n) for n in ("head", "torso", "leg_l")]
        lateral_faces = scan.faces[np.isin(space.parts[nearest], keep_parts)]
    if len(lateral_faces) < MIN_FACES:
        raise ShapeMaskError("could not find the scan's head, torso and left leg for the lateral mask; "
                             "check the up axis and facing (--up and --facing; in the app, the Scan panel's Up and "
                             "Facing)")
    lateral_raw, _ = render_view(scan.vertices, lateral_faces, "lateral", render_rows, close_profile=False)
    lateral_clean, rep_lat = _clean_scan_view(scan, lateral_raw, "lateral")
    lateral = frame_mask(lateral_clean)
    detected = dict(scan.detected, lateral_faces=int(len(lateral_faces)), lateral_removed_faces=int(
        len(scan.faces) - len(lateral_faces)))
    return ScanMasks(front=front, lateral=lateral, front_raw=front_raw, lateral_raw=lateral_raw,
                     front_clean=front_clean, lateral_clean=lateral_clean,
                     repairs={"front": rep_front.steps, "lateral": rep_lat.steps}, detected=detected, fit=fit)


def predict_from_masks(predictor, masks: ScanMasks, net: str = "auto"):
    """A :class:`Prediction` from a scan's masks (already framed: no second repair pass)."""
    t0 = time.perf_counter()
    views = {"frontal": ("front",), "lateral": ("lateral",)}.get(net, ("front", "lateral"))
    inputs = {v: getattr(masks, v) for v in views}
    coeffs, net = predictor.predict_inputs(inputs.get("front"), inputs.get("lateral"), net)
    t1 = time.perf_counter()
    pred = predictor.from_coeffs(coeffs, net, inputs=inputs)
    pred.repairs = {k: list(v) for k, v in masks.repairs.items()}
    pred.timings_ms["network"] = (t1 - t0) * 1e3
    pred.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
    return pred


# -------------------------------------------------------------- distance
def distance_to_scan(points_m: np.ndarray, scan: Scan, candidates: int = 6) -> np.ndarray:
    """Distance from each point to the scan's surface, in mm.

    The triangles near each point are found through a KD-tree on dense
    area-weighted surface samples; the distance to each candidate triangle is
    exact.

    Parameters
    ----------
    points_m : (N, 3) float, canonical metres (e.g. :func:`fit_to_scan`'s output)
    scan : the :class:`Scan`
    candidates : nearest samples whose triangles are tried per point

    Returns
    -------
    (N,) float64 mm
    """
    from trimesh.triangles import closest_point

    p = np.asarray(points_m, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ShapeMaskError(f"points must be a finite (N, 3) array, got shape {p.shape}")
    key = "distance_tree"
    if key not in scan._cache:
        samples, face = scan.samples(N_DISTANCE_SAMPLES)
        scan._cache[key] = (cKDTree(samples), face)
    tree, face = scan._cache[key]
    _, idx = tree.query(p, k=candidates)
    faces = face[idx]  # (N, k)
    tri = scan.vertices[scan.faces[faces.ravel()]]
    closest = closest_point(tri, np.repeat(p, candidates, axis=0))
    d = np.linalg.norm(closest - np.repeat(p, candidates, axis=0), axis=1).reshape(len(p), candidates)
    return d.min(axis=1) * 1000.0


def distance_warning(distances_mm: np.ndarray, stature_given: bool = False) -> str | None:
    """The warning for a body fitted far from its scan in places, or None: where the 95th percentile of its
    vertices' distances (mm, :func:`distance_to_scan`) is past :data:`FAR_FROM_SCAN_P95_MM`. A scan cut off
    (no feet) is as tall as what is left of it, and the body takes that height: with ``stature_given`` false,
    the warning says to give the person's stature."""
    p95 = float(np.percentile(np.asarray(distances_mm, np.float64), 95))
    if not p95 > FAR_FROM_SCAN_P95_MM:
        return None
    return (f"the fitted body lies far from the scan in places (p95 {p95:.1f} mm): is the scan cut off (the feet, "
            "the head), does the person stand far from upright, or were its up axis or facing read wrong (--up, "
            "--facing; in the app, the Scan panel's Up and Facing)?"
            + ("" if stature_given else " Where the scan is cut off, its height is not the person's stature, nor "
               "are the measurements: give the stature (--height-cm; in the app, the Export panel's Stature)"))


def distance_stats(distances_mm: np.ndarray) -> dict[str, float]:
    """Mean, 95th percentile and max of per-vertex distances (mm)."""
    d = np.asarray(distances_mm, np.float64)
    return {"mean_mm": round(float(d.mean()), 2), "p95_mm": round(float(np.percentile(d, 95)), 2),
            "max_mm": round(float(d.max()), 2)}
