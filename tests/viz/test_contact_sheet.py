"""Contact sheets (hgrasp_torch.viz.contact_sheet) and the review renderer
(hgrasp_torch.sim.render): exact tile placement, caption colours, a real PyBullet render."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from hgrasp_torch.exceptions import InputError
from hgrasp_torch.viz.contact_sheet import SheetTile, write_contact_sheet

TILE = (64, 48)


def _image(seed: int) -> np.ndarray:
    """A non-uniform picture: a colour gradient particular to ``seed``."""
    rng = np.random.default_rng(seed)
    a, b = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    t = np.linspace(0, 1, TILE[0])[None, :, None]
    row = (1 - t) * a + t * b
    return np.repeat(row, TILE[1], axis=0).round().astype(np.uint8)


def _colour_pixels(region: np.ndarray, rgb) -> int:
    """Pixels of ``region`` (float RGB in [0, 1]) close to the colour ``rgb``."""
    return int(np.count_nonzero(np.abs(region[..., :3] - np.asarray(rgb)).max(-1) < 0.12))


def test_sheet_of_a_2_by_3_grid_places_every_tile_and_colours_captions(tmp_path):
    from hgrasp_torch.viz.contact_sheet import FAILURE_COLOR, SUCCESS_COLOR

    tiles = [[SheetTile(_image(3 * r + c), f"obj{r}  pose {c + 1}\nprecision: "
                        + ("success" if (r + c) % 2 == 0 else "slipped"), (r + c) % 2 == 0)
              for c in range(3)] for r in range(2)]
    layout = write_contact_sheet(tiles, tmp_path / "sub" / "sheet.png", title="a sheet",
                                 tile_size=TILE, caption_height=30, gutter=5)
    img = mpimg.imread(layout.path)
    h, w = img.shape[:2]
    assert (w, h) == layout.size
    assert w == 3 * TILE[0] + 2 * 5
    assert h == layout.title_height + 2 * (TILE[1] + 30) and layout.title_height > 0
    for r in range(2):
        for c in range(3):
            top, bottom, left, right = layout.tile_box(r, c)
            tile = img[top:bottom, left:right, :3]
            assert tile.std() > 0.05  # not blank
            np.testing.assert_allclose(tile * 255, tiles[r][c].image, atol=1.0)
            cap = img[slice(*layout.caption_box(r, c)[:2]),
                      slice(*layout.caption_box(r, c)[2:]), :3]
            green, red = _colour_pixels(cap, SUCCESS_COLOR), _colour_pixels(cap, FAILURE_COLOR)
            if tiles[r][c].success:
                assert green > 20 and red == 0, (r, c, green, red)
            else:
                assert red > 20 and green == 0, (r, c, green, red)
            if c < 2:  # the gutter to the next column is white
                assert img[top:bottom, right:right + 5, :3].min() > 0.99


def test_missing_images_are_grey_and_other_sizes_are_scaled(tmp_path):
    big = np.zeros((96, 128, 3), np.uint8)
    big[:, 64:] = 255  # left half black, right half white
    layout = write_contact_sheet([[SheetTile(None, "none"), SheetTile(big, "big", True)]],
                                 tmp_path / "s.png", tile_size=TILE)
    img = mpimg.imread(layout.path)[..., :3]
    t, b, lft, rgt = layout.tile_box(0, 0)
    assert np.allclose(img[t:b, lft:rgt], img[t, lft]) and 0.5 < img[t, lft, 0] < 0.95
    t, b, lft, rgt = layout.tile_box(0, 1)
    tile = img[t:b, lft:rgt]
    assert tile[:, : TILE[0] // 2].max() < 0.01 and tile[:, TILE[0] // 2:].min() > 0.99


def test_bad_tiles_are_input_errors(tmp_path):
    with pytest.raises(InputError):
        write_contact_sheet([], tmp_path / "x.png")
    with pytest.raises(InputError):
        write_contact_sheet([[SheetTile(np.zeros((4, 4)), "flat")]], tmp_path / "x.png")
    with pytest.raises(InputError):
        write_contact_sheet([[SheetTile(None, "x")]], tmp_path / "x.png", tile_size=(8, 8))


# ---------------------------------------------------------------------------- render


@pytest.fixture
def box_scene():
    p = pytest.importorskip("pybullet")
    c = p.connect(p.DIRECT)
    ground = p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=[1, 1, 0.01],
                                                         physicsClientId=c),
                               p.createVisualShape(p.GEOM_BOX, halfExtents=[1, 1, 0.01],
                                                   rgbaColor=[0.7, 0.7, 0.7, 1],
                                                   physicsClientId=c),
                               [0, 0, -0.01], physicsClientId=c)
    box = p.createMultiBody(0.1, p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03] * 3,
                                                        physicsClientId=c),
                            p.createVisualShape(p.GEOM_BOX, halfExtents=[0.03] * 3,
                                                rgbaColor=[0.9, 0.1, 0.1, 1], physicsClientId=c),
                            [0, 0, 0.03], physicsClientId=c)
    yield p, c, ground, box
    p.disconnect(c)


def test_render_of_a_box_on_a_plane_sees_the_box_move(box_scene):
    from hgrasp_torch.sim.render import render_rgb

    p, c, _, box = box_scene
    img = render_rgb(c, (0, 0, 0.03), 0.5, yaw=30, pitch=30, width=80, height=60)
    assert img.shape == (60, 80, 3) and img.dtype == np.uint8
    assert img.reshape(-1, 3).std(0).max() > 10  # not uniform
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 30  # the red box is in view, near the middle
    rows, cols = np.nonzero(red)
    assert abs(rows.mean() - 30) < 15 and abs(cols.mean() - 40) < 15
    p.resetBasePositionAndOrientation(box, [0.12, 0.0, 0.03], [0, 0, 0, 1], physicsClientId=c)
    moved = render_rgb(c, (0, 0, 0.03), 0.5, yaw=30, pitch=30, width=80, height=60)
    changed = np.abs(moved.astype(int) - img.astype(int)).max(-1) > 30
    assert changed.sum() > 30
    red2 = (moved[..., 0] > 150) & (moved[..., 1] < 80) & (moved[..., 2] < 80)
    assert red2.sum() > 30 and abs(np.nonzero(red2)[1].mean() - cols.mean()) > 5


def test_projected_points_land_on_the_rendered_box(box_scene):
    from hgrasp_torch.sim.render import project_points, render_rgb

    p, c, _, box = box_scene
    cam = dict(yaw=-50, pitch=40, width=120, height=90)
    for centre in ([0.0, 0.0, 0.03], [0.1, -0.06, 0.03]):
        p.resetBasePositionAndOrientation(box, centre, [0, 0, 0, 1], physicsClientId=c)
        img = render_rgb(c, (0.02, 0.0, 0.03), 0.6, **cam)
        red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
        rows, cols = np.nonzero(red)
        corners = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03)
                            for z in (-0.03, 0.03)]) + centre
        px, front = project_points(corners, (0.02, 0.0, 0.03), 0.6, **cam)
        assert front.all()
        # the box's pixels fill the projection of its corners (to a pixel)
        lo, hi = px.min(axis=0), px.max(axis=0)
        assert abs(cols.min() - lo[0]) < 1.5 and abs(cols.max() + 1 - hi[0]) < 1.5
        assert abs(rows.min() - lo[1]) < 1.5 and abs(rows.max() + 1 - hi[1]) < 1.5
    behind = project_points(np.array([[5.0, 5.0, 5.0]]), (0, 0, 0), 0.5, yaw=45, pitch=35)[1]
    assert not behind[0]  # the point behind the camera is flagged


def test_render_grasp_rings_an_object_too_small_to_find():
    pytest.importorskip("pybullet")
    from hgrasp_torch.sim import GraspSimulator
    from hgrasp_torch.sim.render import MARK_COLOR, render_grasp

    with GraspSimulator(objects=["U_lego", "U_jar"], seed=0) as sim:
        def magenta(img):
            return int(np.count_nonzero(np.all(img == np.asarray(MARK_COLOR), axis=-1)))

        sim.reset("U_lego", seed=1)  # the hand at home, far from the small brick
        small = render_grasp(sim, 160, 120, yaw=35.0, hand_radius=0.5)
        plain = render_grasp(sim, 160, 120, yaw=35.0, hand_radius=0.5, mark_below=0)
        assert magenta(small) > 20 and magenta(plain) == 0
        changed = np.any(small != plain, axis=-1)
        assert np.all(np.all(small[changed] == np.asarray(MARK_COLOR), axis=-1))
        sim.reset("U_jar", seed=1)  # a large object: no ring
        assert magenta(render_grasp(sim, 160, 120, yaw=35.0, hand_radius=0.0)) == 0


def test_render_rejects_bad_input(box_scene):
    from hgrasp_torch.exceptions import SimulationError
    from hgrasp_torch.sim.render import render_grasp, render_rgb

    p, c, _, _ = box_scene
    with pytest.raises(InputError):
        render_rgb(c, (0, 0, np.nan), 0.5)
    with pytest.raises(InputError):
        render_rgb(c, (0, 0, 0), 0.0)
    with pytest.raises(InputError):
        render_rgb(c, (0, 0, 0), 0.5, width=4)
    with pytest.raises(InputError):
        render_grasp(object())
    with pytest.raises(SimulationError):
        render_rgb(c + 1000, (0, 0, 0), 0.5)
