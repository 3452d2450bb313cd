import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory.config import ConfigError
from factory.tags import (FAMILIES, SheetTag, TagConfig, detect_tags, project, render_tag_view, sticker_size, tag_bits,
                          tag_corners, tag_image, tag_pose, tag_sheet)

# tag36h11 id 0 from the AprilTag library (tag36h11.c): its code and bit positions, for the official image
APRILTAG_36H11_ID0 = 0x0000000D7E00984B
BIT_X = [1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2, 5, 4, 3, 4, 1, 1, 1, 1, 1, 2, 2, 2, 3]
BIT_Y = [1, 1, 1, 1, 1, 2, 2, 2, 3, 1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2, 5, 4, 3, 4]
K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])


def test_tag_bits_are_the_official_apriltag_image():
    expected = np.zeros((8, 8), bool)
    for i in range(36):
        if APRILTAG_36H11_ID0 >> (35 - i) & 1:
            expected[BIT_Y[i], BIT_X[i]] = True
    assert np.array_equal(tag_bits("tag36h11", 0), expected)


def test_sticker_is_black_square_plus_quiet_zone():
    assert sticker_size("tag36h11", 0.040, 1) == pytest.approx(0.050)
    assert sticker_size("tag16h5", 0.030, 2) == pytest.approx(0.030 * 10 / 6)
    image = tag_image("tag36h11", 3, pixels_per_cell=4, margin_cells=1)
    assert image.shape == (40, 40) and (image[:4] == 255).all() and (image[4:8, 4:36] == 0).all()


def tag_pose_looking_at(distance, tilt_deg, yaw_deg):
    """T_cam_tag with the tag facing the camera (its z towards the camera), tilted and turned."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [180 + tilt_deg, 10.0, yaw_deg], degrees=True).as_matrix()
    T[:3, 3] = [0.01, -0.005, distance]
    return T


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_rendered_tag_is_detected_with_its_id_and_corners(family):
    T = tag_pose_looking_at(0.25, 25.0, 35.0)
    image = render_tag_view(family, 5, 0.04, T, K, (640, 480))
    found = detect_tags(image, family)
    assert [d.tag_id for d in found] == [5]
    assert np.abs(found[0].corners - project(tag_corners(0.04), T, K)).max() < 0.5


def test_detection_and_ippe_square_recover_the_pose():
    for tilt, yaw in [(0.0, 0.0), (30.0, 120.0), (-20.0, 250.0)]:
        T = tag_pose_looking_at(0.3, tilt, yaw)
        found = detect_tags(render_tag_view("tag36h11", 17, 0.04, T, K, (640, 480)), "tag36h11")
        assert [d.tag_id for d in found] == [17]
        T_est = tag_pose(found[0].corners, 0.04, K)
        delta = np.linalg.inv(T) @ T_est
        assert np.linalg.norm(delta[:3, 3]) < 1e-3
        assert np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude()) < 1.0


def test_tag_config_names_bad_keys():
    with pytest.raises(ConfigError) as err:
        TagConfig(family="tag99h1")
    assert err.value.key == "family"
    with pytest.raises(ConfigError) as err:
        TagConfig(size_mm=0)
    assert err.value.key == "size_mm"
    with pytest.raises(ConfigError) as err:
        TagConfig(first_id=587)
    assert err.value.key == "first_id"


def test_tag_sheet_is_true_scale_and_detectable():
    dpi = 300
    pages = tag_sheet([SheetTag("tag36h11", i, 0.04) for i in range(4)], dpi=dpi)
    assert len(pages) == 1 and pages[0].shape == (round(297 / 25.4 * dpi), round(210 / 25.4 * dpi))
    found = sorted(detect_tags(pages[0], "tag36h11"), key=lambda d: d.tag_id)
    assert [d.tag_id for d in found] == [0, 1, 2, 3]
    for d in found:
        edges = np.linalg.norm(d.corners - np.roll(d.corners, -1, axis=0), axis=1)
        assert np.allclose(edges, 40.0 / 25.4 * dpi, atol=2.0)  # 40 mm black square, within 0.17 mm
        assert d.corners[0, 1] < d.corners[3, 1]  # top-left above bottom-left: upright on the sheet
