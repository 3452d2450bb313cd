import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory.train.dataset import ObjectEntry, normalised_symmetries
from factory.train.metrics import (add_error, adds_error, coordinate_error_255, pose_record, rotation_error_deg,
                                   summarize, translation_error_mm)


def pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def rot_z(angle: float) -> np.ndarray:
    return pose([0, 0, angle], [0, 0, 0])


def box_points(rng, size=(0.1, 0.06, 0.2)) -> np.ndarray:
    return (rng.uniform(-0.5, 0.5, (500, 3)) * size)


def test_translation_and_rotation_errors_of_known_offsets():
    T = pose([0.2, -0.4, 0.3], [0.01, 0.02, 0.5])
    moved = T @ pose([0, 0, np.radians(30)], [0, 0, 0])
    moved[:3, 3] += [0.003, 0.0, -0.004]
    assert translation_error_mm(moved, T) == pytest.approx(5.0)
    assert rotation_error_deg(moved, T) == pytest.approx(30.0)
    assert rotation_error_deg(T, T) == pytest.approx(0.0, abs=1e-6)


def test_rotation_error_of_a_symmetric_object_under_its_symmetry_is_zero(rng):
    T = pose(rng.normal(size=3), [0.0, 0.0, 0.6])
    half_turn = rot_z(np.pi)
    assert rotation_error_deg(T @ half_turn, T) == pytest.approx(180.0)
    assert rotation_error_deg(T @ half_turn, T, symmetries_discrete=half_turn[None]) == pytest.approx(0.0, abs=1e-6)
    # discrete symmetry does not hide other rotations: 90 deg stays 90 deg
    assert rotation_error_deg(T @ rot_z(np.pi / 2), T, symmetries_discrete=half_turn[None]) == pytest.approx(90.0)
    axis = [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    for angle in (0.3, 1.7, 3.0, -2.2):
        assert rotation_error_deg(T @ rot_z(angle), T, symmetries_continuous=axis) == pytest.approx(0.0, abs=1e-5)
    # a tilt off the axis is still an error, whatever the spin about it
    tilt = pose([np.radians(20), 0, 0], [0, 0, 0])
    assert rotation_error_deg(T @ rot_z(1.1) @ tilt, T, symmetries_continuous=axis) == pytest.approx(20.0, abs=1e-4)


def test_add_and_adds(rng):
    points = box_points(rng)
    T = pose([0.1, 0.2, 0.3], [0, 0, 0.7])
    shifted = T.copy()
    shifted[:3, 3] += [0.002, 0, 0]
    assert add_error(shifted, T, points) == pytest.approx(0.002)
    flipped = T @ rot_z(np.pi)
    symmetric_points = np.concatenate([points, points * [-1, -1, 1]])
    assert add_error(flipped, T, symmetric_points) > 0.02
    assert adds_error(flipped, T, symmetric_points) == pytest.approx(0.0, abs=1e-9)


def test_pose_record_uses_adds_for_symmetric_objects(rng):
    points = box_points(rng)
    points = np.concatenate([points, points * [-1, -1, 1]])
    entry = ObjectEntry(1, np.array([-0.05, -0.03, -0.1]), np.array([0.1, 0.06, 0.2]), 0.24, points,
                        symmetries_discrete=rot_z(np.pi)[None])
    T = pose([0.3, 0.1, -0.2], [0, 0, 0.6])
    rec = pose_record(T @ rot_z(np.pi), T, entry)
    assert rec["add_kind"] == "ADD-S" and rec["add_ok"] and rec["re_deg"] == pytest.approx(0, abs=1e-4)
    missing = pose_record(None, T, entry)
    assert not missing["found"] and not missing["add_ok"] and np.isnan(missing["te_mm"])


def test_coordinate_error_per_channel_in_255_units_and_symmetry_aware():
    gt = np.zeros((4, 4, 3))
    gt[..., 0], gt[..., 1], gt[..., 2] = 0.2, 0.5, 0.8
    mask = np.zeros((4, 4), bool)
    mask[1:3, 1:3] = True
    pred = gt + [0.1, 0.0, -0.2]
    pred[~mask] = 0.9  # outside the mask does not count
    assert np.allclose(coordinate_error_255(pred, gt, mask), [25.5, 0.0, 51.0])
    entry = ObjectEntry(1, np.array([-1.0, -1.0, 0.0]), np.array([2.0, 2.0, 1.0]), 3.0, np.zeros((1, 3)),
                        symmetries_discrete=rot_z(np.pi)[None])
    A, b = normalised_symmetries(entry)
    mirrored = gt.copy()
    mirrored[..., 0], mirrored[..., 1] = 0.8, 0.5  # x -> -x in metres is x_n -> 1 - x_n
    assert np.allclose(coordinate_error_255(mirrored, gt, mask, A, b), 0.0, atol=1e-5)
    assert coordinate_error_255(mirrored, gt, mask)[0] == pytest.approx(0.6 * 255)


def test_summarize_medians_per_object_and_failures():
    records = []
    for k, te in enumerate([10.0, 20.0, 30.0, 40.0]):
        records.append({"obj_id": 1, "found": True, "te_mm": te, "re_deg": 2 * te, "add_mm": te, "add_ok": te < 25,
                        "coord_err": [te, te, te]})
    records.append({"obj_id": 2, "found": False, "te_mm": float("nan"), "re_deg": float("nan"),
                    "add_mm": float("nan"), "add_ok": False, "coord_err": [100.0, 100.0, 100.0]})
    s = summarize(records, names={1: "can"})
    assert s["median_te_mm"] == pytest.approx(25.0) and s["median_re_deg"] == pytest.approx(50.0)
    assert s["add_recall"] == pytest.approx(2 / 5) and s["pose_found"] == pytest.approx(4 / 5)
    assert s["per_object"]["1"]["name"] == "can" and s["per_object"]["1"]["add_recall"] == pytest.approx(0.5)
    assert s["per_object"]["2"]["te_mm"]["median"] is None
    assert s["overall"]["coord_err_255"]["R"]["median"] == pytest.approx(30.0)
