"""The space stage keeps the shipped body space when a rebuild on another CPU gives the same one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from shapemask_studio.core.body_space import BodySpace
from training.space import SAME_SPACE_ATOL, same_body_space, same_quads


def _resplit(faces: np.ndarray, row: int) -> np.ndarray:
    """``faces`` with the quad of rows ``row, row + 1`` split along its other diagonal."""
    out = faces.copy()
    (a, b, c), (d, e, f) = faces[row], faces[row + 1]
    shared = {a, b, c} & {d, e, f}
    assert len(shared) == 2, "rows row and row + 1 are not one quad's triangles"
    # the quad's boundary, walked in the first triangle's direction
    loop = [a, b, c]
    (far,) = {d, e, f} - shared
    for i in range(3):  # insert the second triangle's far corner between the diagonal's two ends
        if {loop[i], loop[(i + 1) % 3]} == shared:
            loop.insert(i + 1, far)
            break
    p, q, r, s = loop
    out[row], out[row + 1] = (q, r, s), (s, p, q)
    return out


@pytest.fixture(scope="module")
def space():
    return BodySpace.load()


def _quad_row(faces: np.ndarray) -> int:
    for r in range(0, len(faces) - 1, 2):
        if len(set(faces[r]) & set(faces[r + 1])) == 2:
            return r
    raise AssertionError("no quad pair in the faces")


def test_another_split_of_a_quad_is_the_same_mesh_and_anything_else_is_not(space):
    faces = space.faces
    r = _quad_row(faces)
    other = _resplit(faces, r)
    assert not np.array_equal(other, faces) and same_quads(faces, other) and same_quads(faces, faces)
    flipped = other.copy()
    flipped[r] = flipped[r][[1, 0, 2]]  # one triangle facing the other way
    half = faces.copy()
    half[r] = other[r]  # one triangle of the new split, one of the old: not a mesh of the quad
    moved = faces.copy()
    moved[r, 0] = (faces[r, 0] + 1) % space.n_vertices
    for bad in (flipped, half, moved, faces[:-2]):
        assert not same_quads(faces, bad)


def test_the_shipped_file_is_kept_for_the_same_space_rebuilt_elsewhere(space, tmp_path):
    path = tmp_path / "body_space.npz"
    assert not same_body_space(path, space)  # nothing there: written
    np.savez_compressed(path, **space.to_arrays())
    noise = np.float32(SAME_SPACE_ATOL / 4)
    rebuilt = dataclasses.replace(space, basis=space.basis + noise, faces=_resplit(space.faces, _quad_row(space.faces)))
    assert same_body_space(path, rebuilt)
    for other in (dataclasses.replace(space, sigma=space.sigma * 1.001),  # another build: written anew
                  dataclasses.replace(space, basis=space.basis + np.float32(10 * SAME_SPACE_ATOL)),
                  dataclasses.replace(space, parts=np.roll(space.parts, 1))):
        assert not same_body_space(path, other)
    path.write_bytes(b"not a body space")
    assert not same_body_space(path, space)
