import numpy as np
import pytest

from nassd.data.synthetic.lighting import AreaLight, irradiance, light_power
from nassd.data.synthetic.scene import Box

UP, DOWN = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])


def _light(height=3.0, size=0.01, ambient=0.1, reach=3.0):
    return AreaLight(np.array([0.0, 0.0, height]), size, light_power(reach, ambient))


def test_a_surface_facing_the_light_at_reach_gets_one():
    E = irradiance([_light()], 0.1, [], np.zeros((1, 3)), UP[None])
    assert E[0] == pytest.approx(1.0, rel=1e-4)


def test_surfaces_facing_away_get_only_the_ambient_term():
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    E = irradiance([_light()], 0.1, [], points, np.stack([DOWN, DOWN]))
    np.testing.assert_allclose(E, 0.1)
    # a point above the ceiling light is not lit by a light that emits downwards
    assert irradiance([_light()], 0.1, [], np.array([[0.0, 0.0, 4.0]]), DOWN[None])[0] == 0.1


def test_inverse_square_falloff_and_lambert_cosine():
    light = _light(height=4.0, reach=4.0, ambient=0.0)
    E = irradiance([light], 0.0, [], np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]]),
                   np.stack([UP, UP]))
    assert E[1] / E[0] == pytest.approx(4.0, rel=1e-3)
    tilted = np.array([[np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)]])
    assert irradiance([light], 0.0, [], np.zeros((1, 3)), tilted)[0] == \
        pytest.approx(0.5 * E[0], rel=1e-3)


def test_an_object_between_point_and_light_casts_a_shadow_and_a_large_light_a_soft_one():
    blocker = Box(np.array([0.0, 0.0, 1.5]), np.eye(3), np.array([0.3, 0.3, 0.05]), [])
    points = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0]])
    E = irradiance([_light()], 0.1, [blocker], points, np.stack([UP, UP]))
    assert E[0] == pytest.approx(0.1) and E[1] > 0.3
    # a 2 m light, sampled 4x4, is partly hidden: penumbra between ambient and unshadowed
    wide = AreaLight(np.array([0.0, 0.0, 3.0]), 2.0, light_power(3.0, 0.1), grid=4)
    shadowed = irradiance([wide], 0.1, [blocker], points[:1], UP[None])[0]
    free = irradiance([wide], 0.1, [], points[:1], UP[None])[0]
    assert 0.1 < shadowed < free
    # the blocker's own top face, facing the light, is not shadowed by itself
    top = irradiance([_light()], 0.1, [blocker], np.array([[0.0, 0.0, 1.55]]), UP[None])[0]
    assert top > 1.0
