"""Image → mesh mapping 𝓜 (solver/mapping.py, thesis §5.3)."""
import numpy as np
import pytest

from solver.facemodel import generic_face
from solver.mapping import MappingError, build_mapping, information, map_motion


class _Projection:
    """The contract's orthographic placement (team brief): translation + s R_img(roll) [x, −y]."""

    def __init__(self, vertices, scale=1.6, roll_deg=3.0, translation=(250.0, 200.0), size=(500, 440)):
        self.vertices, self.scale, self.roll_deg = vertices, scale, roll_deg
        self.translation, self.image_size = np.asarray(translation), size

    def project(self, v):
        t = np.deg2rad(self.roll_deg)
        R = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
        return self.translation + self.scale * (np.stack([v[:, 0], -v[:, 1]], 1) @ R.T)


@pytest.fixture(scope="module")
def face():
    model = generic_face()
    return model, build_mapping(model, _Projection(model.vertices))


def test_rasterization_is_exact_and_z_buffered(face):
    model, m = face
    # Barycentric weights reproduce each pixel's own position from the projected vertices.
    assert np.allclose(m.B @ m.vertex_px, m.pixels, atol=1e-6)
    assert np.allclose(np.asarray(m.B.sum(1)).ravel(), 1.0)
    # Each pixel appears once; the mask has the face's area (≈ projected front area).
    pid = m.pixels[:, 1] * m.image_size[0] + m.pixels[:, 0]
    assert len(np.unique(pid)) == len(pid)
    assert m.mask().sum() == len(pid)
    V = model.vertices
    area_mm2 = (V[:, 0].max() - V[:, 0].min()) * (V[:, 1].max() - V[:, 1].min())
    assert 0.4 < len(pid) / (area_mm2 * 1.6 ** 2) < 1.0
    # Every region has a window.
    assert (m.region_pixels > 0).sum() >= 75


def test_uniform_flow_maps_to_uniform_vertex_motion(face):
    _, m = face
    p = len(m.pixels)
    flow = np.tile([1.25, -0.5], (p, 1))
    rng = np.random.default_rng(0)
    cov = np.stack([rng.uniform(0.01, 0.5, p), np.zeros(p), rng.uniform(0.01, 0.5, p)], 1)
    out = map_motion(m, flow, cov)
    seen = m.support > 0.5
    assert np.allclose(out.vertex_flow[seen], [1.25, -0.5], atol=1e-9)
    assert np.allclose(out.region_flow[m.region_pixels > 0], [1.25, -0.5], atol=1e-9)
    assert out.vertex_info.shape == (m.n_vertices, 3) and out.region_info.shape == (80, 3)


def test_affine_flow_is_reproduced_at_the_vertices(face):
    _, m = face
    A = np.array([[0.02, -0.01], [0.015, 0.03]])
    flow_at = lambda xy: (xy - 250.0) @ A.T + [0.3, -0.2]
    cov = np.tile([0.05, 0.0, 0.05], (len(m.pixels), 1))
    out = map_motion(m, flow_at(m.pixels.astype(float)), cov)
    seen = m.support > 2.0
    err = out.vertex_flow[seen] - flow_at(m.vertex_px[seen])
    # Linear fields are reproduced up to the one-sided windows at the mesh boundary.
    assert np.sqrt((err ** 2).mean()) < 0.05
    assert np.abs(err).max() < 0.5


def test_covariance_mapping_scales_and_keeps_anisotropy(face):
    _, m = face
    p = len(m.pixels)
    flow = np.zeros((p, 2))
    cov1 = np.tile([0.04, 0.0, 0.36], (p, 1))        # u 3x better measured than v
    o1 = map_motion(m, flow, cov1)
    o4 = map_motion(m, flow, 4 * cov1)
    seen = m.support > 1.0
    assert np.allclose(o4.vertex_info[seen], o1.vertex_info[seen] / 4, rtol=1e-9)
    ratio = o1.vertex_info[seen, 0] / o1.vertex_info[seen, 2]
    assert np.allclose(ratio, 9.0, rtol=1e-6)
    # Λm = 𝓜 Λv: a vertex seen by N pixel-equivalents gets N/corr_area × the pixel information.
    expect = (m.support[seen] + 0) / m.correlation_area / 0.04
    assert np.all(o1.vertex_info[seen, 0] >= 0.99 * expect)
    # information() inverts 2x2 covariances.
    W = information(np.array([[2.0, 0.5, 1.0]]))
    assert np.allclose(np.array([[W[0, 0], W[0, 1]], [W[0, 1], W[0, 2]]]) @ [[2.0, 0.5], [0.5, 1.0]], np.eye(2))


def test_flow_outside_the_face_is_ignored_and_bad_shapes_raise(face):
    _, m = face
    assert m.mask()[0, 0] == False  # noqa: E712 — the corner is background
    with pytest.raises(MappingError):
        map_motion(m, np.zeros((3, 2)), np.ones((3, 3)))
    x0, y0, x1, y1 = m.padded_box(0.1)
    assert x0 <= m.box[0] and y0 <= m.box[1] and x1 >= m.box[2] and y1 >= m.box[3]


def test_subsampled_mapping_keeps_the_information_per_area(face):
    _, m = face
    m2 = m.subsampled(2, origin=(1, 0))
    assert len(m2.pixels) < 0.3 * len(m.pixels)
    assert np.all((m2.pixels[:, 0] - 1) % 2 == 0) and np.all(m2.pixels[:, 1] % 2 == 0)
    p, p2 = len(m.pixels), len(m2.pixels)
    cov = np.tile([0.05, 0.01, 0.08], (p, 1))
    full = map_motion(m, np.tile([0.7, -0.3], (p, 1)), cov)
    half = map_motion(m2, np.tile([0.7, -0.3], (p2, 1)), cov[:p2])
    seen = m.support > 4.0
    assert np.allclose(half.vertex_flow[seen], [0.7, -0.3], atol=1e-9)
    # Each sample stands for 4 pixels: Λm⁻¹ per vertex is the full-resolution one, not a quarter.
    ratio = half.vertex_info[seen, 0] / full.vertex_info[seen, 0]
    assert 0.8 < np.median(ratio) < 1.25
    # A linear field is still reproduced at the vertices.
    A = np.array([[0.02, -0.01], [0.015, 0.03]])
    flow_at = lambda xy: (xy - 250.0) @ A.T + [0.3, -0.2]
    out = map_motion(m2, flow_at(m2.pixels.astype(float)), cov[:p2])
    err = out.vertex_flow[m.support > 8.0] - flow_at(m.vertex_px[m.support > 8.0])
    assert np.sqrt((err ** 2).mean()) < 0.05
    assert m.subsampled(1) is m
