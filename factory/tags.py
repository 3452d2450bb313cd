"""AprilTag images, detection and pose, with one stated frame convention.

Tag frame (the one ``T_tag_obj`` of a fixture refers to, and OpenCV's ``SOLVEPNP_IPPE_SQUARE``
convention): origin at the centre of the black square, on the printed surface; x to the right
and y up along the printed image; z out of the tag face, towards a viewer who reads it.

"Size" is the edge of the black square (what OpenCV's ``markerLength`` and AprilTag's
``tagsize`` mean). The printed sticker is larger: the black square plus a white quiet zone of
``margin_cells`` cells on each side, a cell being ``size / (bits + 2)`` (``bits`` data cells
across plus the one-cell black border on each side). For tag36h11 with the default one-cell
margin: sticker = size * 10 / 8, i.e. 50 mm for a 40 mm tag.

Images are drawn in the official AprilTag orientation (the images the AprilTag library and its
``apriltag-imgs`` set use). OpenCV 5.1's AprilTag dictionaries hold the same codes rotated by
180 degrees, so ``cv2.aruco.generateImageMarker`` draws each tag upside down relative to the
official image and its detector reports corners starting from the official bottom-right.
``tag_bits`` and ``detect_tags`` undo that; everything here uses the official orientation.
"""
from dataclasses import dataclass

import cv2
import numpy as np

from factory.config import require, require_choice

FAMILIES = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}


def _dictionary(family: str) -> cv2.aruco.Dictionary:
    require_choice(family, "tag.family", list(FAMILIES))
    return cv2.aruco.getPredefinedDictionary(FAMILIES[family])


def family_bits(family: str) -> int:
    """Data cells across one side (6 for tag36h11)."""
    return int(_dictionary(family).markerSize)


def family_size(family: str) -> int:
    """Number of ids in the family (587 for tag36h11)."""
    return int(_dictionary(family).bytesList.shape[0])


@dataclass
class TagConfig:
    """Tags of the fixtures: family, black-square edge, quiet zone and the first id handed out."""

    family: str = "tag36h11"
    size_mm: float = 40.0
    margin_cells: int = 1
    first_id: int = 0

    def __post_init__(self):
        require_choice(self.family, "family", list(FAMILIES))
        require(self.size_mm > 0, "size_mm", f"must be positive, got {self.size_mm}")
        require(self.margin_cells >= 1, "margin_cells", f"AprilTag needs a white border of at least 1 cell, got {self.margin_cells}")
        require(0 <= self.first_id < family_size(self.family), "first_id",
                f"{self.first_id} outside the {family_size(self.family)} ids of {self.family}")

    @property
    def size(self) -> float:
        """Black-square edge, metres."""
        return self.size_mm * 1e-3

    @property
    def sticker(self) -> float:
        """Edge of the printed sticker (black square plus quiet zone), metres."""
        return sticker_size(self.family, self.size, self.margin_cells)


def sticker_size(family: str, size: float, margin_cells: int) -> float:
    """Edge of the printed square (black square of edge ``size`` plus the white margin), same unit."""
    black_cells = family_bits(family) + 2
    return size * (black_cells + 2 * margin_cells) / black_cells


def tag_bits(family: str, tag_id: int) -> np.ndarray:
    """(n + 2, n + 2) bool, True = white: the black-bordered square in the official AprilTag
    orientation (row 0 is the top of the printed image)."""
    dictionary = _dictionary(family)
    require(0 <= tag_id < family_size(family), "tag id", f"{tag_id} outside the {family_size(family)} ids of {family}")
    cells = dictionary.markerSize + 2
    image = cv2.aruco.generateImageMarker(dictionary, int(tag_id), cells, borderBits=1)
    return np.rot90(image > 127, 2).copy()


def tag_image(family: str, tag_id: int, *, pixels_per_cell: int = 16, margin_cells: int = 1) -> np.ndarray:
    """(H, H) uint8 grey image of the sticker, H = (n + 2 + 2 * margin_cells) * pixels_per_cell.

    Pixel (row r, column c) covers tag-frame x in [c, c + 1] * cell - sticker / 2 and
    y in [sticker / 2 - (r + 1) * cell, sticker / 2 - r * cell] (cell = size / (n + 2)).
    """
    bits = np.pad(tag_bits(family, tag_id), margin_cells, constant_values=True)
    return np.kron(bits.astype(np.uint8) * 255, np.ones((pixels_per_cell, pixels_per_cell), np.uint8))


def tag_corners(size: float) -> np.ndarray:
    """(4, 3) float64 corners of the black square in the tag frame: top-left, top-right,
    bottom-right, bottom-left of the printed image (``SOLVEPNP_IPPE_SQUARE``'s order)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class TagDetection:
    """A detected tag: its id and the image corners (4, 2) float64 px in ``tag_corners`` order."""

    tag_id: int
    corners: np.ndarray


def detect_tags(gray: np.ndarray, family: str) -> list:
    """Tags of ``family`` in a (H, W) uint8 image, corners in the official orientation.

    cv2.aruco (5.1) reports corners from the top-left of its own, 180-degree-rotated, version
    of each tag; rolling them by two gives the official top-left first.
    """
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(_dictionary(family), params)
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return []
    return [TagDetection(int(i), np.roll(np.asarray(c, np.float64).reshape(4, 2), -2, axis=0))
            for c, i in zip(corners, ids.reshape(-1))]


def tag_pose(corners: np.ndarray, size: float, K: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) float64 ``T_cam_tag`` (metres, OpenCV camera axes) from (4, 2) corners in
    ``tag_corners`` order, with ``SOLVEPNP_IPPE_SQUARE``."""
    ok, rvec, tvec = cv2.solvePnP(tag_corners(size), np.asarray(corners, np.float64).reshape(4, 1, 2),
                                  np.asarray(K, np.float64), None if dist is None else np.asarray(dist, np.float64),
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("solvePnP (IPPE_SQUARE) found no pose for these corners")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T


def project(points: np.ndarray, T_cam_frame: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of (N, 3) points given in a frame at pose ``T_cam_frame``."""
    cam = points @ T_cam_frame[:3, :3].T + T_cam_frame[:3, 3]
    uvw = cam @ np.asarray(K, np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def render_tag_view(family: str, tag_id: int, size: float, T_cam_tag: np.ndarray, K: np.ndarray,
                    image_size: tuple, *, margin_cells: int = 1, background: int = 128,
                    pixels_per_cell: int = 32) -> np.ndarray:
    """(H, W) uint8: a pinhole view of the flat sticker at pose ``T_cam_tag`` (image_size = (W, H)).

    A homography warp of ``tag_image`` (bilinear), so corners land where ``project`` puts
    ``tag_corners``; what the renderer does with a textured quad.
    """
    texture = tag_image(family, tag_id, pixels_per_cell=pixels_per_cell, margin_cells=margin_cells)
    side = texture.shape[0]
    half = sticker_size(family, size, margin_cells) / 2.0
    # outer corners of the texture in OpenCV pixel coordinates (pixel centres at integers)
    src = np.array([[0, 0], [side, 0], [side, side], [0, side]], np.float64) - 0.5
    outer = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    dst = project(outer, T_cam_tag, K)
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    return cv2.warpPerspective(texture, H, tuple(int(v) for v in image_size), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=int(background))


@dataclass(frozen=True)
class SheetTag:
    """One sticker to print: family, id, black-square edge (metres), quiet zone, caption."""

    family: str
    tag_id: int
    size: float
    margin_cells: int = 1
    caption: str = ""


def tag_sheet(tags, *, dpi: int = 600, page_mm: tuple = (210.0, 297.0), margin_mm: float = 12.0,
              gap_mm: float = 12.0) -> list:
    """Pages (each (H, W) uint8 grey) with the stickers at true scale for printing at ``dpi``.

    Each sticker is drawn with its white quiet zone inside a thin grey cut line, a caption
    below it and an arrow above it pointing to the top of the image (the edge that goes to the
    seat's notch). Every page carries a 50 mm scale bar to check the print scale.
    """
    tags = list(tags)
    require(dpi >= 150, "dpi", f"at least 150 for sharp cells, got {dpi}")
    px_per_mm = dpi / 25.4
    width, height = (int(round(v * px_per_mm)) for v in page_mm)

    def px(mm: float) -> int:
        return int(round(mm * px_per_mm))

    pages, page, x, y, row_h = [], None, 0.0, 0.0, 0.0
    for tag in tags:
        sticker_mm = sticker_size(tag.family, tag.size, tag.margin_cells) * 1000.0
        cell_h = sticker_mm + 16.0  # arrow above, caption below
        if sticker_mm + 2 * margin_mm > min(page_mm):
            raise ValueError(f"tag {tag.tag_id}: a {sticker_mm:.1f} mm sticker does not fit a {page_mm} mm page")
        if page is not None and x + sticker_mm > page_mm[0] - margin_mm:
            x, y, row_h = margin_mm, y + row_h + gap_mm, 0.0
        if page is None or y + cell_h > page_mm[1] - margin_mm - 12.0:
            page = np.full((height, width), 255, np.uint8)
            _scale_bar(page, px, page_mm)
            pages.append(page)
            x, y, row_h = margin_mm, margin_mm, 0.0
        top = y + 8.0
        n_cells = family_bits(tag.family) + 2 + 2 * tag.margin_cells
        bits = np.pad(tag_bits(tag.family, tag.tag_id), tag.margin_cells, constant_values=True)
        x0, y0, side = px(x), px(top), px(sticker_mm)
        edges = np.round(np.linspace(0, side, n_cells + 1)).astype(int)
        for r in range(n_cells):
            for c in range(n_cells):
                if not bits[r, c]:
                    page[y0 + edges[r]:y0 + edges[r + 1], x0 + edges[c]:x0 + edges[c + 1]] = 0
        cv2.rectangle(page, (x0 - 1, y0 - 1), (x0 + side, y0 + side), 160, 1)
        cx = x0 + side // 2
        arrow = np.array([[cx, px(y + 1.0)], [cx - px(3.0), px(y + 6.0)], [cx + px(3.0), px(y + 6.0)]], np.int32)
        cv2.fillPoly(page, [arrow], 0)
        caption = tag.caption or f"{tag.family} id {tag.tag_id}"
        caption += f"  black {tag.size * 1000:.1f} mm"
        cv2.putText(page, caption, (x0, px(top + sticker_mm + 5.5)), cv2.FONT_HERSHEY_SIMPLEX,
                    px(2.2) / 22.0, 0, max(1, px(0.2)), cv2.LINE_AA)
        x += sticker_mm + gap_mm
        row_h = max(row_h, cell_h)
    return pages


def _scale_bar(page: np.ndarray, px, page_mm: tuple) -> None:
    """A 50 mm bar with 10 mm ticks at the bottom left, and how to print."""
    x0, y0 = px(12.0), px(page_mm[1] - 10.0)
    cv2.rectangle(page, (x0, y0 - px(1.0)), (x0 + px(50.0), y0), 0, -1)
    for k in range(6):
        cv2.line(page, (x0 + px(10.0 * k), y0 - px(3.0)), (x0 + px(10.0 * k), y0), 0, max(1, px(0.3)))
    cv2.putText(page, "50 mm - print at 100% (actual size), arrow = top of tag = towards the seat's notch",
                (x0 + px(54.0), y0), cv2.FONT_HERSHEY_SIMPLEX, px(2.4) / 22.0, 0, max(1, px(0.2)), cv2.LINE_AA)
