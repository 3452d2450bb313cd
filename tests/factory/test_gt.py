import numpy as np

from factory.gt import EMPTY_BBOX, bbox_from_mask, ray_lengths, visib_fraction, visible_pixels


def test_bbox_has_no_plus_one_and_empty_is_minus_one():
    mask = np.zeros((10, 12), bool)
    mask[2:5, 3:9] = True
    assert bbox_from_mask(mask) == (3, 2, 5, 2)
    assert bbox_from_mask(np.zeros((4, 4), bool)) == EMPTY_BBOX


def test_visibility_uses_distance_not_z():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    ys, xs = np.array([50, 50]), np.array([50, 100])
    vis = visible_pixels(ys, xs, np.full(2, 1.0045), np.full(2, 1.0), K, delta=0.005)  # 4.5 mm behind in z
    assert vis[0]  # on axis: distance difference 4.5 mm
    assert not vis[1]  # 26.6 deg off axis: distance difference 5.03 mm
    assert np.isclose(ray_lengths(K, np.array([50]), np.array([100]))[0], np.sqrt(1.25))


def test_missing_scene_depth_counts_as_visible():
    K = np.eye(3)
    vis = visible_pixels(np.array([0, 1]), np.array([1, 0]), np.full(2, 2.0), np.zeros(2), K, delta=0.005)
    assert vis.all()


def test_visib_fraction_of_nothing_is_zero():
    assert visib_fraction(0, 0) == 0.0 and visib_fraction(5, 10) == 0.5
