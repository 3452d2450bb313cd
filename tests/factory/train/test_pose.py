import numpy as np
import pytest

from factory.config import ConfigError
from factory.train.augment import rotate_crop
from factory.train.crops import CropConfig
from factory.train.dataset import CropDataset, index_crops
from factory.train.metrics import rotation_error_deg, translation_error_mm
from factory.train.pose import PnPConfig, pose_from_prediction


@pytest.fixture(scope="module")
def crops(source):
    config = CropConfig(size=64)
    dataset = CropDataset(source, index_crops(source, config), config, seed=0)
    return [dataset.plain_crop(i) for i in range(len(dataset))]


def estimate(crop, entry, xyz=None, **kw):
    return pose_from_prediction(crop.xyz if xyz is None else xyz, crop.mask, crop.crop_to_image, crop.K,
                                entry.bbox_min, entry.bbox_size, **kw)


def test_pnp_from_ground_truth_coordinates_recovers_the_pose(source, crops):
    assert len(crops) >= 12
    for crop in crops:
        est = estimate(crop, source.objects[crop.obj_id])
        assert est.ok, est.reason
        assert translation_error_mm(est.T_m2c, crop.T_m2c) < 1.0
        assert rotation_error_deg(est.T_m2c, crop.T_m2c) < 0.1
        assert est.n_inliers >= 0.95 * est.n_points


def test_pnp_through_a_rotated_crop(source, crops):
    for crop in crops[:4]:
        rotated = rotate_crop(crop, 33.0)
        est = estimate(rotated, source.objects[crop.obj_id])
        assert translation_error_mm(est.T_m2c, crop.T_m2c) < 1.0
        assert rotation_error_deg(est.T_m2c, crop.T_m2c) < 0.1


def test_ransac_survives_30_percent_outliers(source, crops):
    rng = np.random.default_rng(7)
    for k, crop in enumerate(crops):
        entry = source.objects[crop.obj_id]
        xyz = crop.xyz.copy()
        rows, cols = np.nonzero(crop.mask)
        bad = rng.permutation(len(rows))[: int(0.3 * len(rows))]
        xyz[rows[bad], cols[bad]] = rng.uniform(0, 1, size=(len(bad), 3))
        plain = estimate(crop, entry, xyz=xyz, config=PnPConfig(), seed=k)
        assert plain.ok, plain.reason
        assert translation_error_mm(plain.T_m2c, crop.T_m2c) < 1.0
        assert rotation_error_deg(plain.T_m2c, crop.T_m2c) < 0.1
        assert plain.n_inliers < 0.8 * plain.n_points


def test_outliers_do_hurt_a_plain_least_squares_fit(source, crops):
    """The control of the RANSAC test: the corrupted correspondences are bad enough to matter."""
    import cv2
    from factory.train.pose import correspondences
    crop = crops[0]
    entry = source.objects[crop.obj_id]
    rng = np.random.default_rng(7)
    xyz = crop.xyz.copy()
    rows, cols = np.nonzero(crop.mask)
    bad = rng.permutation(len(rows))[: int(0.3 * len(rows))]
    xyz[rows[bad], cols[bad]] = rng.uniform(0, 1, size=(len(bad), 3))
    obj, img, _ = correspondences(xyz, crop.mask, crop.crop_to_image, entry.bbox_min, entry.bbox_size)
    _, rvec, tvec = cv2.solvePnP(obj, img, crop.K, None, flags=cv2.SOLVEPNP_EPNP)
    assert np.linalg.norm(tvec.ravel() - crop.T_m2c[:3, 3]) * 1000 > 5.0


def test_confidence_selects_pixels_and_failures_say_why(source, crops):
    crop = crops[0]
    entry = source.objects[crop.obj_id]
    error = np.where(crop.mask, 0.01, 0.5)
    assert estimate(crop, entry, error=error).ok
    empty = estimate(crop, entry, xyz=crop.xyz, error=None, config=PnPConfig(mask_threshold=0.5), seed=0)
    assert empty.ok
    nothing = pose_from_prediction(crop.xyz, np.zeros_like(crop.mask, float), crop.crop_to_image, crop.K,
                                   entry.bbox_min, entry.bbox_size)
    assert not nothing.ok and nothing.T_m2c is None and "too few" in nothing.reason


def test_pnp_is_seeded_explicitly(source, crops):
    crop = crops[1]
    entry = source.objects[crop.obj_id]
    rng = np.random.default_rng(1)
    xyz = np.where(rng.random(crop.xyz.shape[:2])[..., None] < 0.4, rng.random(crop.xyz.shape), crop.xyz)
    a = estimate(crop, entry, xyz=xyz.astype(np.float32), seed=5, config=PnPConfig(refine=False, iterations=20))
    b = estimate(crop, entry, xyz=xyz.astype(np.float32), seed=5, config=PnPConfig(refine=False, iterations=20))
    assert a.n_inliers == b.n_inliers and np.array_equal(a.T_m2c, b.T_m2c)


def test_pnp_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="min_points"):
        PnPConfig(min_points=3)
