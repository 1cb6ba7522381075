"""Framing the cloud into a photograph's sky (core/framing.py): no Blender needed."""
from __future__ import annotations

import numpy as np

from cloud_inverse.core import framing
from cloud_inverse.core.io import procedural


def _scene(W=160, H=120):
    return procedural.default_scene(shape=(40, 26, 40), width=W, height=H, seed=0)


def test_sky_windows_are_the_maximal_rectangles():
    region = np.zeros((12, 16), bool)
    region[:6] = True                 # the upper half is sky
    region[:, 12:] = False            # a building on the right
    region[6:9, 2:6] = True           # and a notch of sky below, on the left
    wins = set(framing.sky_windows(region, grid_width=16))
    assert (0.0, 0.0, 0.75, 0.5) in wins                  # the wide window above
    assert (2 / 16, 0.0, 6 / 16, 0.75) in wins            # the tall one through the notch
    for x0, y0, x1, y1 in wins:                           # every window lies in the sky
        assert region[round(y0 * 12):round(y1 * 12), round(x0 * 16):round(x1 * 16)].all()


def test_the_cloud_is_moved_above_the_horizon_and_keeps_its_view():
    sc = _scene()
    region = np.zeros((240, 320), bool)
    region[:120] = True                                   # horizon at half the height
    out, fr = framing.frame_into_sky(sc, region)
    pts = framing.cloud_points(out)
    x0, y0, x1, y1 = framing.silhouette_box(out, pts)
    assert y1 <= 60 and y0 >= 0 and x0 >= 0 and x1 <= 160  # in the sky half of the 120-px frame
    b0 = fr.box_before
    assert b0[3] > 60                                     # it was not before
    # the view direction (and so the light on the cloud) is unchanged: a dolly and a lens shift
    assert np.allclose(out.camera.camera_to_world[:3, :3], sc.camera.camera_to_world[:3, :3])
    assert 0.25 <= fr.scale <= 1.0 and out.volume is sc.volume


def test_a_sky_too_small_leaves_the_scene_as_it_was():
    sc = _scene()
    region = np.zeros((120, 160), bool)
    region[:4, :8] = True
    out, fr = framing.frame_into_sky(sc, region)
    assert out is sc and fr.note and fr.scale == 1.0


def test_hidden_share_counts_the_cloud_behind_the_ground():
    region = np.zeros((240, 320), bool)
    region[:120] = True                                   # the sky: the upper half
    W, H = 160, 120
    rows = np.arange(H)[:, None] * W + np.arange(40, 80)[None]   # a 40-px-wide column, all rows
    assert framing.hidden_share(rows.ravel(), region, W, H) == 0.5
    assert framing.hidden_share(rows[:60].ravel(), region, W, H) == 0.0
    assert framing.hidden_warning(0.5) and not framing.hidden_warning(0.1)
    assert framing.hidden_share(np.zeros(0, int), region, W, H) == 0.0
