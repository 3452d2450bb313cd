import itertools

import numpy as np

from factory.objects.model import diameter


def test_diameter_equals_brute_force(rng):
    for n in (2, 5, 40, 300):
        points = rng.normal(size=(n, 3)) * rng.uniform(0.01, 1.0, size=3)
        brute = max(np.linalg.norm(a - b) for a, b in itertools.combinations(points, 2))
        assert np.isclose(diameter(points), brute, rtol=1e-12)


def test_diameter_of_flat_points():
    square = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    assert np.isclose(diameter(square), np.sqrt(2))


def test_info_in_bop_units(household):
    can = household[3]
    info = can.info.to_bop()
    assert np.isclose(info["size_x"], 75.0, rtol=0.01)
    assert np.isclose(info["min_z"], -115.0, rtol=0.01)
    assert np.isclose(info["diameter"], np.hypot(75.0, 230.0), rtol=0.01)


def test_albedo_samples_texture_and_colours(household):
    model = household[0]
    prim = np.arange(10)
    bary = np.full((10, 3), 1 / 3)
    colours = model.albedo_at(prim, bary)
    assert colours.shape == (10, 3) and (colours >= 0).all() and (colours <= 1).all()
