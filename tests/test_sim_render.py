"""Renderer geometry: depth buffer against the ground-plane bound, box projections against drawn pixels."""

from __future__ import annotations

import numpy as np
import pytest

from rsdfm.geometry import depth_upper_bound
from rsdfm.sim.render import MAX_DEPTH, scan_convert
from rsdfm.sim.simulate import Scene, SimConfig, agent_box
from rsdfm.sim.town import BoxMeshes, convex_hull


@pytest.fixture(scope="module")
def frame():
    """The first keyframe of a small scene (seed 3, 320×180)."""
    scene = Scene(SimConfig(scenes=1, frames=1, seed=3, image_size=(320, 180)), 0)
    return scene, next(scene.frames())


def _pixel_centres(width: int, height: int) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width]
    return np.stack([u + 0.5, v + 0.5], axis=-1).reshape(-1, 2).astype(np.float64)


def test_ground_depth_equals_depth_upper_bound_and_objects_are_nearer(frame) -> None:
    scene, f = frame
    width, height = scene.config.image_size
    for view, cam in zip(f.views, f.cameras, strict=True):
        bound = depth_upper_bound(_pixel_centres(width, height), scene.intrinsics, cam, MAX_DEPTH).reshape(
            height, width
        )
        ground = view.instance == 0
        objects = view.instance != 0
        assert ground.mean() > 0.2 and objects.mean() > 0.01
        np.testing.assert_allclose(view.depth[ground], bound[ground], rtol=1e-4, atol=1e-3)
        assert np.all(view.depth[objects] < bound[objects])


def test_projected_box_corners_cover_the_pixels_drawn_for_each_agent(frame) -> None:
    scene, f = frame
    checked = 0
    for view, cam in zip(f.views, f.cameras, strict=True):
        world_to_cam = np.linalg.inv(cam)
        for agent in f.agents:
            pixels = np.argwhere(view.instance == agent.agent_id)[:, ::-1] + 0.5  # (u, v) centres
            if len(pixels) == 0:
                continue
            box = agent_box(agent)
            meshes = BoxMeshes(
                centre_xy=box[None, :2],
                z_range=np.array([[0.0, box[5]]]),
                size_lw=box[None, [4, 3]],
                yaw=box[None, 6],
                top_colour=np.zeros((1, 3)),
                side_colour=np.zeros((1, 3)),
                object_id=np.ones(1, np.int64),
                windowed=np.zeros(1, bool),
            )
            corners = meshes.corners()[0] @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
            uv = corners[:, :2] / corners[:, 2:] @ scene.intrinsics[:2, :2].T + scene.intrinsics[:2, 2]
            hull = convex_hull(uv)
            edges = np.roll(hull, -1, axis=0) - hull
            normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1)[:, None]
            # Signed distance of each drawn pixel centre inside every hull edge (CCW hull: inside ≤ 0).
            outside = np.einsum("pek,ek->pe", pixels[:, None, :] - hull[None], normals)
            assert outside.max() <= 1e-6, f"agent {agent.agent_id} drawn outside its projected box"
            checked += 1
    assert checked > 10


def test_visibility_counts_match_the_instance_buffer(frame) -> None:
    _, f = frame
    for view in f.views:
        ids, counts = np.unique(view.instance[view.instance > 0], return_counts=True)
        assert dict(zip(ids.tolist(), counts.tolist(), strict=True)) == view.visible
        for agent_id, shown in view.visible.items():
            assert view.unoccluded[agent_id] >= shown


def test_rendering_is_deterministic_for_a_seed() -> None:
    config = SimConfig(scenes=1, frames=2, seed=11, image_size=(96, 54))
    a = [fr.views[0].image for fr in Scene(config, 0).frames()]
    b = [fr.views[0].image for fr in Scene(config, 0).frames()]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    other = (
        next(Scene(SimConfig(scenes=1, frames=1, seed=12, image_size=(96, 54)), 0).frames()).views[0].image
    )
    assert not np.array_equal(a[0], other)


def test_scan_conversion_fills_exactly_the_pixel_centres_inside_each_polygon() -> None:
    rng = np.random.default_rng(4)
    width, height = 40, 30
    polys, counts = [], []
    for n in (3, 4, 5, 4):
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        centre, radius = rng.uniform([0, 0], [width, height]), rng.uniform(3, 25)
        pts = centre + radius * np.stack(
            [np.cos(angles), np.sin(angles)], axis=1
        )  # convex, may leave the image
        polys.append(np.concatenate([pts, np.repeat(pts[-1:], 5 - n, axis=0)]))
        counts.append(n)
    face, pixel = scan_convert(np.array(polys), np.array(counts), width, height)
    centres = _pixel_centres(width, height)
    for f, (poly, n) in enumerate(zip(polys, counts, strict=True)):
        hull = convex_hull(poly[:n])
        edges = np.roll(hull, -1, axis=0) - hull
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        inside = (np.einsum("pek,ek->pe", centres[:, None, :] - hull[None], normals) < 0).all(axis=1)
        drawn = np.zeros(width * height, bool)
        drawn[pixel[face == f]] = True
        assert np.count_nonzero(drawn != inside) <= 2  # pixel centres exactly on an edge may go either way
        assert np.count_nonzero(face == f) == np.count_nonzero(drawn)  # no pixel twice


def test_faces_crossing_the_near_plane_are_clipped_not_dropped() -> None:
    # A tall wall right in front of and beside a low camera: some faces cross the camera plane.
    from rsdfm.geometry import camera_rotation, rigid_transform
    from rsdfm.sim.render import Lighting, Renderer
    from rsdfm.sim.uavs import intrinsics_for

    rng = np.random.default_rng(0)
    wall = BoxMeshes(
        centre_xy=np.array([[2.0, 0.0]]),
        z_range=np.array([[0.0, 40.0]]),
        size_lw=np.array([[2.0, 60.0]]),
        yaw=np.zeros(1),
        top_colour=np.ones((1, 3)),
        side_colour=np.ones((1, 3)),
        object_id=np.ones(1, np.int64),
        windowed=np.zeros(1, bool),
    )
    renderer = Renderer(np.full((64, 64, 3), 90, np.uint8), Lighting.random(rng, np.array([0.0, 0.6, 0.8])))
    cam = rigid_transform(camera_rotation(0.3, 0.4), [0.0, -1.0, 10.0])
    intrinsics = intrinsics_for(64, 36)
    view = renderer.render(intrinsics, cam, 64, 36, wall, np.full((64, 64), 255, np.uint8), rng)
    assert (view.instance == 1).mean() > 0.5
    bound = depth_upper_bound(_pixel_centres(64, 36), intrinsics, cam, MAX_DEPTH).reshape(36, 64)
    assert np.all(view.depth[view.instance == 1] < bound[view.instance == 1])
