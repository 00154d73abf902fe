"""Session files of the app: the drawn masks of each subject, settings, the pinned reference.

A session file is a zip archive (``.smsession``)::

    session.json          the header (below)
    masks/A_front.png     one 8-bit PNG per mask, white body on black
    masks/A_lateral.png
    ...

Header keys: ``format`` (``"shapemask-session"``), ``version`` (int,
:data:`SESSION_VERSION`), ``saved_utc``, ``mask_shape`` ``[H, W]`` (every mask
has it), ``active`` (the subject shown), ``settings`` (JSON object the app
owns), ``subjects`` (list of ``{"name", "label", "front", "lateral"}`` with
the members' names), ``reference_coeffs`` (list of floats or null).

>>> data = save_session(state)          # bytes; the caller writes them
>>> state = load_session(data)          # ShapeMaskError for anything that is not a valid session

Anything that is not a session of a known version (another file type, a
truncated or corrupt archive, masks of the wrong size, a file from a newer
app) raises :class:`ShapeMaskError` with a message a user can act on; nothing
in the archive is extracted to disk.
"""

from __future__ import annotations

import io
import json
import lzma
import math
import struct
import zipfile
import zlib
from dataclasses import dataclass, field
from datetime import datetime, timezone

import cv2
import numpy as np

from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.masks import mask_to_png_bytes

SESSION_FORMAT = "shapemask-session"
SESSION_VERSION = 1
SESSION_SUFFIX = ".smsession"
HEADER_NAME = "session.json"
MIN_MASK_PX = 64  #: smallest mask side a session may hold
MAX_MASK_PX = 4096  #: largest mask side a session may hold
MAX_SUBJECTS = 8
_MAX_MEMBER_BYTES = 32 << 20  #: uncompressed size limit per member (a zip bomb is refused)
MAX_SESSION_BYTES = 64 << 20  #: largest session file (8 subjects' 4096 px masks as PNG take a few MB)
_MAX_HEADER_BYTES = 1 << 20
#: a session holds its header and two masks a subject; an archive of many more files is no session (and
#: reading the list of a million takes seconds: it is counted first)
_MAX_MEMBERS = 256
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
VIEWS = ("front", "lateral")


@dataclass
class SubjectState:
    """One subject's drawing.

    Attributes
    ----------
    front, lateral : (H, W) bool masks, row 0 at the top (all empty when nothing is drawn)
    label : free text shown in the app
    """

    front: np.ndarray
    lateral: np.ndarray
    label: str = ""


@dataclass
class SessionState:
    """Everything a session file holds.

    Attributes
    ----------
    subjects : name -> :class:`SubjectState`, in display order (e.g. "A", "B")
    active : name of the subject shown
    settings : JSON-serialisable app settings (brush, statures, toggles); the app validates them
    reference_coeffs : (k,) float32 body-space coefficients of the pinned reference body, or None
    """

    subjects: dict[str, SubjectState]
    active: str = "A"
    settings: dict = field(default_factory=dict)
    reference_coeffs: np.ndarray | None = None

    @property
    def mask_shape(self) -> tuple[int, int]:
        first = next(iter(self.subjects.values()))
        return tuple(int(s) for s in first.front.shape)

    def is_empty(self) -> bool:
        """True when no subject has any pixel drawn."""
        return not any(np.any(s.front) or np.any(s.lateral) for s in self.subjects.values())


# --------------------------------------------------------------------- save
def save_session(state: SessionState) -> bytes:
    """Encode a session as the bytes of a session file.

    Raises :class:`ShapeMaskError` if the state cannot be written (no
    subjects, masks of different or unsupported sizes, settings that are not
    JSON).
    """
    if not state.subjects:
        raise ShapeMaskError("a session needs at least one subject")
    if len(state.subjects) > MAX_SUBJECTS:
        raise ShapeMaskError(f"a session holds at most {MAX_SUBJECTS} subjects")
    shape = state.mask_shape
    _check_shape(shape, "masks")
    if state.active not in state.subjects:
        raise ShapeMaskError(f"active subject {state.active!r} is not one of {list(state.subjects)}")
    subjects = []
    members: dict[str, bytes] = {}
    for name, subj in state.subjects.items():
        _check_name(name)
        entry = {"name": name, "label": str(subj.label)}
        for view in VIEWS:
            m = np.asarray(getattr(subj, view))
            if m.shape != shape:
                raise ShapeMaskError(f"subject {name} {view} mask is {m.shape}, the others {shape}")
            member = f"masks/{name}_{view}.png"
            members[member] = mask_to_png_bytes(m.astype(bool))
            entry[view] = member
        subjects.append(entry)
    ref = state.reference_coeffs
    header = {
        "format": SESSION_FORMAT,
        "version": SESSION_VERSION,
        "saved_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "mask_shape": list(shape),
        "active": state.active,
        "settings": state.settings,
        "subjects": subjects,
        "reference_coeffs": None if ref is None else [float(x) for x in np.asarray(ref, np.float32).ravel()],
    }
    try:
        header_bytes = json.dumps(header, indent=1, allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise ShapeMaskError(f"session settings are not JSON-serialisable: {exc}") from exc
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(HEADER_NAME, header_bytes)
        for name, data in members.items():
            # PNGs are compressed already.
            zf.writestr(zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), data, compress_type=zipfile.ZIP_STORED)
    return buf.getvalue()


# --------------------------------------------------------------------- load
def load_session(data: bytes) -> SessionState:
    """Decode the bytes of a session file.

    Raises
    ------
    ShapeMaskError
        Not a session file, corrupt or truncated, a newer version, or masks
        that are missing, undecodable or of the wrong size.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ShapeMaskError("a session must be given as bytes")
    data = bytes(data)
    if not data:
        raise ShapeMaskError("the session file is empty")
    check_session_size(len(data))
    members = _member_count(data)
    if members is not None and members > _MAX_MEMBERS:
        raise ShapeMaskError(f"not a ShapeMask session file: the archive holds more than {_MAX_MEMBERS} files "
                             f"(a session holds {1 + 2 * MAX_SUBJECTS} at most)")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, UnicodeDecodeError, ValueError, EOFError, OSError) as exc:
        raise ShapeMaskError("not a ShapeMask session file (not a zip archive, or it is truncated)") from exc
    with zf:
        header = _read_header(zf)
        shape = _header_shape(header)
        subjects_meta = header.get("subjects")
        if not isinstance(subjects_meta, list) or not subjects_meta:
            raise ShapeMaskError("session file lists no subjects")
        if len(subjects_meta) > MAX_SUBJECTS:
            raise ShapeMaskError(f"session file lists {len(subjects_meta)} subjects (at most {MAX_SUBJECTS})")
        subjects: dict[str, SubjectState] = {}
        for entry in subjects_meta:
            if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
                raise ShapeMaskError("session file has a malformed subject entry")
            name = entry["name"]
            _check_name(name)
            if name in subjects:
                raise ShapeMaskError(f"session file lists subject {name!r} twice")
            masks = {}
            for view in VIEWS:
                member = entry.get(view)
                if not isinstance(member, str):
                    raise ShapeMaskError(f"session file gives no {view} mask for subject {name}")
                masks[view] = _read_mask(zf, member, shape, f"subject {name} {view} mask")
            subjects[name] = SubjectState(masks["front"], masks["lateral"], str(entry.get("label", "")))
    active = header.get("active")
    if not isinstance(active, str) or active not in subjects:
        active = next(iter(subjects))
    settings = _plain_settings(header.get("settings"))
    ref = header.get("reference_coeffs")
    reference = None
    if ref is not None:
        # a list of numbers (not flags or strings, which numpy would take for 1.0 or parse)
        if (not isinstance(ref, list) or not 0 < len(ref) <= 1024
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in ref)):
            raise ShapeMaskError("session file has malformed reference coefficients (not a list of numbers)")
        with np.errstate(over="ignore"):  # (past a float32's range: not finite, refused below)
            reference = np.asarray([float(x) for x in ref if abs(x) < 1e300], np.float32)
        if reference.size != len(ref) or not np.all(np.isfinite(reference)):
            raise ShapeMaskError("session file has malformed reference coefficients (not finite)")
    return SessionState(subjects=subjects, active=active, settings=settings, reference_coeffs=reference)


def check_session_size(n_bytes: int) -> None:
    """Raise :class:`ShapeMaskError` for a file of ``n_bytes`` too large to be a session (a reader asks before
    reading it: read in part, it would be called truncated)."""
    if n_bytes > MAX_SESSION_BYTES:
        raise ShapeMaskError(f"the file is {n_bytes / 2 ** 20:.0f} MB: too large for a session file (at most "
                             f"{MAX_SESSION_BYTES >> 20} MB)")


def _member_count(data: bytes) -> int | None:
    """How many files a zip archive's end record says it holds, read from its last bytes before the list
    itself is (None where no end record is found: the zip reader then says what is wrong). A zip64 archive's
    record says 0xFFFF, which is more than any session holds too."""
    end = data.rfind(b"PK\x05\x06", max(0, len(data) - 22 - 0xFFFF))
    if end < 0 or end + 22 > len(data):
        return None
    return int.from_bytes(data[end + 10:end + 12], "little")


def _plain_settings(settings) -> dict:
    """A header's settings, less what no setting of this app can be: a value that is not a string, a flag, a
    finite number, null or a table of those by name (each subject's stature), nor a table with such a value
    (a list, a table in a table, an integer past a float's range, from another program or a file edited by
    hand). The app then checks each setting it knows."""
    if not isinstance(settings, dict):
        return {}

    def plain(v) -> bool:
        if v is None or isinstance(v, bool):
            return True
        if isinstance(v, str):
            return len(v) <= 4096
        if isinstance(v, int):
            return abs(v) <= 2 ** 53
        return isinstance(v, float) and math.isfinite(v)

    def table(v) -> bool:
        return isinstance(v, dict) and len(v) <= 64 and all(isinstance(k, str) and plain(x) for k, x in v.items())

    return {k: v for k, v in settings.items() if isinstance(k, str) and (plain(v) or table(v))}


def _read_header(zf: zipfile.ZipFile) -> dict:
    try:
        info = zf.getinfo(HEADER_NAME)
    except KeyError:
        raise ShapeMaskError(f"not a ShapeMask session file (no {HEADER_NAME} inside)") from None
    if info.file_size > _MAX_HEADER_BYTES:
        raise ShapeMaskError("session header is too large: not a ShapeMask session file")
    raw = _read_member(zf, info)
    try:
        header = json.loads(raw.decode("utf-8"))
    # (ValueError: also an integer of more digits than Python converts; RecursionError: nested past the limit)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ShapeMaskError(f"session header is not valid JSON (corrupt file): {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != SESSION_FORMAT:
        raise ShapeMaskError(f"not a ShapeMask session file (format is not {SESSION_FORMAT!r})")
    version = header.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ShapeMaskError("session file has no valid version number")
    if version > SESSION_VERSION:
        raise ShapeMaskError(
            f"session file is version {version}, newer than this app reads ({SESSION_VERSION}): update ShapeMask Studio"
        )
    if version < 1:
        raise ShapeMaskError(f"session file has an unknown version {version}")
    return header


def _header_shape(header: dict) -> tuple[int, int]:
    shape = header.get("mask_shape")
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in shape)):
        raise ShapeMaskError("session file has no valid mask_shape [height, width]")
    shape = (shape[0], shape[1])
    _check_shape(shape, "session masks")
    return shape


def _check_name(name) -> None:
    """Subject names are 1-16 letters or digits (they name the archive's members), on save and on load."""
    if not isinstance(name, str) or not name.isalnum() or len(name) > 16:
        raise ShapeMaskError(f"subject name {name!r} must be 1-16 letters or digits")


def _check_shape(shape: tuple[int, ...], what: str) -> None:
    if len(shape) != 2 or not all(MIN_MASK_PX <= s <= MAX_MASK_PX for s in shape):
        raise ShapeMaskError(
            f"{what} are {'x'.join(map(str, shape))} px: sessions hold 2D masks of "
            f"{MIN_MASK_PX} to {MAX_MASK_PX} px a side"
        )


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    if info.file_size > _MAX_MEMBER_BYTES:
        raise ShapeMaskError(f"session member {info.filename} is too large ({info.file_size} bytes)")
    try:
        with zf.open(info) as fh:
            data = fh.read(_MAX_MEMBER_BYTES + 1)
    except (zipfile.BadZipFile, zlib.error, lzma.LZMAError, OSError, EOFError, ValueError, NotImplementedError,
            RuntimeError) as exc:  # (a damaged compressed stream raises zlib's or lzma's own error)
        raise ShapeMaskError(f"session file is corrupt ({info.filename}: {exc})") from exc
    if len(data) > _MAX_MEMBER_BYTES:
        raise ShapeMaskError(f"session member {info.filename} is too large")
    return data


def _read_mask(zf: zipfile.ZipFile, member: str, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        info = zf.getinfo(member)
    except KeyError:
        raise ShapeMaskError(f"session file lacks the {what} ({member})") from None
    data = _read_member(zf, info)
    # Check the PNG's size from its header before decoding it, so that a
    # small file cannot claim a huge image.
    if len(data) < 24 or data[:8] != _PNG_MAGIC or data[12:16] != b"IHDR":
        raise ShapeMaskError(f"the {what} in the session file is not a PNG image")
    width, height = struct.unpack(">II", data[16:24])
    if (height, width) != shape:
        raise ShapeMaskError(
            f"the {what} is {width}x{height} px, but the session says {shape[1]}x{shape[0]}: the file is corrupt"
        )
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != shape:
        raise ShapeMaskError(f"the {what} in the session file cannot be decoded (corrupt PNG)")
    return img > 127
