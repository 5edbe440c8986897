import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxvh import cameras, carve


def _random_rig(rng, n=3, distort=True):
    K = np.array([[800.0, 0.0, 510.0], [0, 790.0, 380.0], [0, 0, 1]])
    Rs, ts = [], []
    for k in range(n):
        a = 2 * np.pi * k / n
        R, t = cameras.look_at([3 * np.cos(a), 3 * np.sin(a), 2.0], [0.1, 0.0, 1.0])
        Rs.append(R)
        ts.append(t)
    dist = (rng.normal(0, [0.08, 0.03, 0.002, 0.002, 0.01], (n, 5)) if distort
            else np.zeros((n, 5)))
    return cameras.make_rig(np.repeat(K[None], n, 0), np.stack(Rs), np.stack(ts), dist,
                            width=1024, height=768)


def test_projection_matches_cv2_project_points(rng):
    rig = _random_rig(rng)
    pts = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 2.0], (500, 3))
    uv, depth = cameras.project(rig, pts)
    for c in range(rig.n_cameras):
        rvec = cv2.Rodrigues(np.asarray(rig.R[c], np.float64))[0]
        ref, _ = cv2.projectPoints(pts, rvec, np.asarray(rig.t[c], np.float64),
                                   np.asarray(rig.K[c], np.float64),
                                   np.asarray(rig.dist[c], np.float64))
        np.testing.assert_allclose(np.asarray(uv[c]), ref[:, 0], atol=1e-3)
    assert np.all(np.asarray(depth) > 0)


def test_projection_matches_kornia_pinhole(rng):
    torch = pytest.importorskip("torch")
    kgeom = pytest.importorskip("kornia.geometry")
    rig = _random_rig(rng, distort=False)
    pts = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 2.0], (500, 3))
    uv, _ = cameras.project(rig, pts)
    for c in range(rig.n_cameras):
        ext = np.eye(4)
        ext[:3, :3], ext[:3, 3] = np.asarray(rig.R[c]), np.asarray(rig.t[c])
        cam_pts = kgeom.transform_points(torch.tensor(ext)[None], torch.tensor(pts)[None])[0]
        ref = kgeom.camera.project_points(cam_pts, torch.tensor(np.asarray(rig.K[c], np.float64)))
        np.testing.assert_allclose(np.asarray(uv[c]), ref.numpy(), atol=1e-3)


def test_studio_rig_looks_at_target_and_sees_default_grid():
    rig = cameras.studio_rig(8)
    uv, _depth = cameras.project(rig, np.array([[0.0, 0.0, 0.9]]))
    np.testing.assert_allclose(np.asarray(uv[:, 0]), [[511.5, 383.5]] * 8, atol=1e-3)
    corners_uv, corners_z = cameras.project(rig, carve.studio_grid().corners())
    corners_uv = np.asarray(corners_uv)
    assert np.all(np.asarray(corners_z) > 0)
    assert corners_uv[..., 0].min() >= 0 and corners_uv[..., 0].max() <= 1023
    assert corners_uv[..., 1].min() >= 0 and corners_uv[..., 1].max() <= 767
    four = rig.subset(cameras.FOUR_OF_EIGHT)
    np.testing.assert_allclose(np.asarray(four.t), np.asarray(rig.t)[[0, 2, 4, 6]])


@pytest.mark.parametrize("n", [1, 4, 6, 8, 12])
def test_studio_rig_of_any_count_stands_on_the_ring_and_looks_at_the_target(n):
    """Camera centres (-R^T t) at azimuths 22.5 + 360 k / n degrees on the 3.6 m ring
    at 2.6 m, the target (0, 0, 0.9) at the principal point; a count that divides 8 is
    bit for bit the 8-camera rig's evenly spaced subset (so renders equal subsets')."""
    rig = cameras.studio_rig(n)
    assert rig.n_cameras == n
    a = np.deg2rad(22.5 + 360.0 * np.arange(n) / n)
    expected = np.stack([3.6 * np.cos(a), 3.6 * np.sin(a), np.full(n, 2.6)], 1)
    centres = -np.einsum("cji,cj->ci", np.asarray(rig.R), np.asarray(rig.t))
    np.testing.assert_allclose(centres, expected, atol=1e-9)
    uv, _ = cameras.project(rig, np.array([[0.0, 0.0, 0.9]]))
    np.testing.assert_allclose(np.asarray(uv[:, 0]), [[511.5, 383.5]] * n, atol=1e-3)
    if 8 % n == 0:
        sub = cameras.studio_rig(8).subset(cameras.evenly_spaced(8, n))
        for k in ("K", "R", "t", "dist"):
            np.testing.assert_array_equal(np.asarray(getattr(rig, k)), np.asarray(getattr(sub, k)))


@pytest.mark.parametrize("n", [0, -2, 2.5])
def test_studio_rig_refuses_a_count_that_is_not_a_positive_whole_number(n):
    with pytest.raises(ValueError, match="positive whole number of cameras"):
        cameras.studio_rig(n)


def test_evenly_spaced_subsets_and_their_refusal():
    assert cameras.FOUR_OF_EIGHT == cameras.evenly_spaced(8, 4) == (0, 2, 4, 6)
    assert cameras.evenly_spaced(12, 3) == (0, 4, 8)
    assert cameras.evenly_spaced(6, 6) == tuple(range(6))
    for n in (3, 0, 16):
        with pytest.raises(ValueError, match="must divide 8"):
            cameras.evenly_spaced(8, n)


def test_rig_json_roundtrip(tmp_path, rng):
    rig = _random_rig(rng)
    cameras.save_json(rig, tmp_path / "rig.json")
    back = cameras.load_json(tmp_path / "rig.json")
    for k in ("K", "R", "t", "dist"):
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(rig, k)))
    assert (back.width, back.height) == (rig.width, rig.height)


def test_rig_reads_opencv_filestorage_yaml_with_rodrigues(tmp_path, rng):
    rig = _random_rig(rng)
    path = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("n_cameras", rig.n_cameras)
    fs.write("image_width", 1024)
    fs.write("image_height", 768)
    for c in range(rig.n_cameras):
        fs.write(f"camera_matrix_{c}", np.asarray(rig.K[c], np.float64))
        fs.write(f"distortion_coefficients_{c}", np.asarray(rig.dist[c], np.float64)[None, :4])
        fs.write(f"R_{c}", cv2.Rodrigues(np.asarray(rig.R[c], np.float64))[0])
        fs.write(f"T_{c}", np.asarray(rig.t[c], np.float64)[:, None])
    fs.release()
    back = cameras.load_opencv_yaml(path)
    np.testing.assert_allclose(np.asarray(back.R), np.asarray(rig.R), atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.dist)[:, :4], np.asarray(rig.dist)[:, :4])
    assert np.all(np.asarray(back.dist)[:, 4] == 0)
    cameras.save_opencv_yaml(rig, tmp_path / "again.yaml")
    again = cameras.load_opencv_yaml(tmp_path / "again.yaml")
    np.testing.assert_allclose(np.asarray(again.K), np.asarray(rig.K))


@pytest.mark.parametrize("change, message", [
    (lambda K, R, t: (K.__setitem__((1, 0, 2), np.nan), K, R, t)[1:], "camera 1 has non-finite values in K"),
    (lambda K, R, t: (K.__setitem__((0, 0, 0), 0.0), K, R, t)[1:], "camera 0 has a singular"),
    (lambda K, R, t: (R.__setitem__((2, 0, 0), 2.0), K, R, t)[1:], "camera 2: R is not a rotation"),
    (lambda K, R, t: (K, R, t[:2]), "rig t has shape"),
])
def test_bad_cameras_are_rejected(change, message, rng):
    rig = _random_rig(rng)
    K, R, t = (np.array(getattr(rig, k), np.float64) for k in ("K", "R", "t"))
    K, R, t = change(K, R, t)
    with pytest.raises(ValueError, match=message):
        cameras.make_rig(K, R, t, width=1024, height=768)


def test_foreign_rig_file_is_rejected(tmp_path):
    (tmp_path / "x.json").write_text('{"hello": 1}')
    with pytest.raises(ValueError, match="not a jaxvh rig file"):
        cameras.load_json(tmp_path / "x.json")


@settings(max_examples=25, deadline=None)
@given(dist=hnp.arrays(np.float64, 5, elements=st.floats(-0.05, 0.05)),
       seed=st.integers(0, 2 ** 31 - 1))
def test_projection_matches_cv2_for_any_mild_distortion(dist, seed):
    rng = np.random.default_rng(seed)
    R, t = cameras.look_at(rng.uniform(2, 4, 3) * rng.choice([-1, 1], 3), [0, 0, 0.9])
    K = np.array([[700.0, 0, 512], [0, 720.0, 384], [0, 0, 1]])
    rig = cameras.make_rig(K[None], R[None], t[None], dist[None], width=1024, height=768)
    pts = rng.uniform([-0.5, -0.5, 0.4], [0.5, 0.5, 1.4], (64, 3))
    uv, _ = cameras.project(rig, pts)
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(R)[0], t, K, dist)
    np.testing.assert_allclose(np.asarray(uv[0]), ref[:, 0], atol=1e-3)
