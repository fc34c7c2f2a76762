"""A fast numpy renderer for box worlds seen by pinhole cameras (OpenCV convention).

Per view:
1. Ground: every pixel's ray r = R K⁻¹ [u, v, 1]ᵀ meets the plane z = 0 at camera depth
   t = −c_z / r_z (the ray has unit optical-axis component), exactly the depth bound D(u, v) of
   :func:`rsdfm.geometry.depth_upper_bound`. The hit point samples the town's ground raster (a mip level
   matched to the pixel footprint) and its shadow mask.
2. Boxes: the visible faces (back faces culled, bottoms never drawn, faces crossing the near plane
   clipped) are projected and scan-converted row by row into fragments. Inverse depth is affine in
   (u, v) on a plane, so every fragment gets its exact depth; a z-buffer (one ``np.minimum.at`` over
   keys that pack quantised depth with the face index) keeps the nearest face per pixel.
3. Shading: Lambert with the scene's sun plus ambient light, distance haze, brightness and sensor noise.

Pixel (row i, column j) covers u ∈ [j, j + 1), v ∈ [i, i + 1) and is sampled at its centre
(j + ½, i + ½), so scaling an image scales K exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rsdfm.sim.town import RASTER_HALF_EXTENT, RASTER_RESOLUTION, BoxMeshes

NEAR = 0.05  # metres; faces are clipped against z = NEAR in the camera
MAX_DEPTH = 1000.0  # depth stored for pixels whose ray never meets the ground
_FACE_BITS = 22  # face index bits in a z-buffer key; depth is quantised to 1/1024 m above them
_GROUND = (1 << _FACE_BITS) - 1

# Box faces as corner indices (see BoxMeshes.corners: bottom 0–3, top 4–7, CCW from above) with outward
# normals in the box frame. The bottom face is never visible and is left out.
_FACES = np.array([[4, 5, 6, 7], [0, 3, 7, 4], [1, 0, 4, 5], [2, 1, 5, 6], [3, 2, 6, 7]])
_FACE_NORMALS = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]])


@dataclass
class Lighting:
    """Per-scene appearance: sun, ambient, brightness, haze and sensor noise."""

    sun_direction: np.ndarray  # unit vector towards the sun
    ambient: float
    brightness: float
    tint: np.ndarray  # [3] white balance
    haze_colour: np.ndarray  # [3]
    haze_distance: float  # metres at which haze reaches 1 − 1/e
    noise_sigma: float  # sensor noise std in [0, 1] units
    sky_colour: np.ndarray  # [3]

    @classmethod
    def random(cls, rng: np.random.Generator, sun_direction: np.ndarray) -> Lighting:
        """Weather and light drawn per scene: clear, overcast, hazy or dusk."""
        kind = rng.choice(["clear", "overcast", "hazy", "dusk"], p=[0.45, 0.25, 0.2, 0.1])
        brightness = {"clear": 1.05, "overcast": 0.85, "hazy": 0.95, "dusk": 0.62}[kind] * rng.uniform(0.9, 1.1)
        ambient = {"clear": 0.45, "overcast": 0.75, "hazy": 0.65, "dusk": 0.55}[kind]
        haze = {"clear": 900.0, "overcast": 450.0, "hazy": 160.0, "dusk": 500.0}[kind] * rng.uniform(0.7, 1.3)
        tint = {"clear": [1.0, 1.0, 1.0], "overcast": [0.96, 0.98, 1.02], "hazy": [1.0, 0.99, 0.96],
                "dusk": [1.08, 0.92, 0.80]}[kind]  # fmt: skip
        haze_colour = np.array({"clear": [0.72, 0.80, 0.90], "overcast": [0.75, 0.76, 0.78],
                                "hazy": [0.80, 0.80, 0.76], "dusk": [0.70, 0.55, 0.50]}[kind])  # fmt: skip
        return cls(
            sun_direction=sun_direction, ambient=ambient, brightness=float(brightness),
            tint=np.array(tint) * rng.uniform(0.97, 1.03, 3), haze_colour=haze_colour, haze_distance=float(haze),
            noise_sigma=float(rng.uniform(0.004, 0.025)), sky_colour=haze_colour * 1.05,
        )  # fmt: skip

    @property
    def sun_strength(self) -> float:
        return 1.0 - self.ambient


@dataclass
class RenderedView:
    """One camera's render: ``image`` [H, W, 3] uint8, ``depth`` [H, W] float32 (camera z, metres),
    ``instance`` [H, W] int32 (agent id, 0 for ground and scenery), and per agent id the number of
    visible pixels and of pixels it would cover without occluders (``unoccluded``)."""

    image: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    visible: dict[int, int]
    unoccluded: dict[int, int]


@dataclass
class GroundTexture:
    """The ground raster as a mip pyramid: level k has texels of RASTER_RESOLUTION · 2^k metres."""

    levels: list[np.ndarray]  # [R_k, R_k, 3] float32 colour in [0, 1]

    @classmethod
    def from_raster(cls, raster: np.ndarray, depth: int = 4) -> GroundTexture:
        levels = [raster.astype(np.float32) / 255.0]
        for _ in range(depth):
            a = levels[-1]
            n = a.shape[0] // 2 * 2
            a = a[:n, :n]
            levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
        return cls(levels)


def _clip_near(polygon: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-space polygon ``[P, 3]`` against z ≥ NEAR."""
    out = []
    n = len(polygon)
    for k in range(n):
        a, b = polygon[k], polygon[(k + 1) % n]
        a_in, b_in = a[2] >= NEAR, b[2] >= NEAR
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _scan_convert(polys: np.ndarray, counts: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose centres lie inside convex screen polygons.

    Args:
        polys: ``[F, V, 2]`` vertices (u, v), padded by repeating the last real vertex.
        counts: ``[F]`` real vertex counts.

    Returns:
        ``(face [P], pixel [P])``: polygon index and flat pixel index ``row * width + col`` of each fragment.
    """
    n_faces, n_vert = polys.shape[:2]
    v_min = polys[..., 1].min(axis=1)
    v_max = polys[..., 1].max(axis=1)
    row0 = np.clip(np.ceil(v_min - 0.5), 0, height).astype(np.int64)
    row1 = np.clip(np.floor(v_max - 0.5), -1, height - 1).astype(np.int64)
    n_rows = np.maximum(row1 - row0 + 1, 0)
    face_of_row = np.repeat(np.arange(n_faces), n_rows)
    if face_of_row.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    first = np.cumsum(n_rows) - n_rows
    rows = row0[face_of_row] + (np.arange(face_of_row.size) - first[face_of_row])
    vc = rows + 0.5
    # Edges k → k+1 with the closing edge from the last real vertex back to vertex 0.
    idx_next = np.arange(1, n_vert + 1) % n_vert
    a = polys[face_of_row]  # [R, V, 2]
    b = a[:, idx_next]
    last = counts[face_of_row] - 1
    closing = np.arange(n_vert)[None, :] == last[:, None]
    b = np.where(closing[..., None], a[:, :1], b)
    va, vb = a[..., 1], b[..., 1]
    crosses = ((va <= vc[:, None]) & (vc[:, None] < vb)) | ((vb <= vc[:, None]) & (vc[:, None] < va))
    with np.errstate(divide="ignore", invalid="ignore"):
        u = a[..., 0] + (vc[:, None] - va) * (b[..., 0] - a[..., 0]) / (vb - va)
    u_left = np.where(crosses, u, np.inf).min(axis=1)
    u_right = np.where(crosses, u, -np.inf).max(axis=1)
    col0 = np.clip(np.ceil(u_left - 0.5), 0, width).astype(np.int64)
    col1 = np.clip(np.ceil(u_right - 0.5) - 1, -1, width - 1).astype(np.int64)
    n_cols = np.where(np.isfinite(u_left), np.maximum(col1 - col0 + 1, 0), 0)
    span_of_pixel = np.repeat(np.arange(rows.size), n_cols)
    first_col = np.cumsum(n_cols) - n_cols
    cols = col0[span_of_pixel] + (np.arange(span_of_pixel.size) - first_col[span_of_pixel])
    return face_of_row[span_of_pixel], rows[span_of_pixel] * width + cols


class Renderer:
    """Renders a town with its agents from a camera; one instance per scene holds the ground texture."""

    def __init__(self, ground: np.ndarray, lighting: Lighting) -> None:
        self.texture = GroundTexture.from_raster(ground)
        self.lighting = lighting

    def render(
        self, intrinsics: np.ndarray, cam_to_world: np.ndarray, width: int, height: int, meshes: BoxMeshes,
        shadow: np.ndarray, rng: np.random.Generator,
    ) -> RenderedView:  # fmt: skip
        """Render ``meshes`` over the ground; ``shadow`` is the [R, R] uint8 shadow mask (255 = lit)."""
        light = self.lighting
        rotation, centre = cam_to_world[:3, :3], cam_to_world[:3, 3]
        fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
        xn = ((np.arange(width) + 0.5 - cx) / fx).astype(np.float32)
        yn = ((np.arange(height) + 0.5 - cy) / fy).astype(np.float32)
        rot = rotation.astype(np.float32)
        ray = [rot[k, 0] * xn[None, :] + rot[k, 1] * yn[:, None] + rot[k, 2] for k in range(3)]  # world dirs [H, W]

        # --- ground ---------------------------------------------------------------------------------
        below = ray[2] < -1e-6
        t = np.where(below, -centre[2] / np.where(below, ray[2], -1.0), MAX_DEPTH).astype(np.float32)
        t = np.minimum(t, MAX_DEPTH)
        gx = centre[0] + t * ray[0]
        gy = centre[1] + t * ray[1]
        # Mip level from the footprint of a pixel at the median ground depth (one level per view).
        footprint = float(np.median(t[below])) / fx if below.any() else RASTER_RESOLUTION
        level = int(np.clip(math.floor(math.log2(max(footprint / RASTER_RESOLUTION, 1.0))), 0,
                            len(self.texture.levels) - 1))  # fmt: skip
        texels = self.texture.levels[level]
        res = RASTER_RESOLUTION * 2**level
        n_tex = texels.shape[0]
        col = ((gx + RASTER_HALF_EXTENT) / res).astype(np.int64)
        row = ((gy + RASTER_HALF_EXTENT) / res).astype(np.int64)
        inside = below & (col >= 0) & (col < n_tex) & (row >= 0) & (row < n_tex)
        col_c, row_c = np.clip(col, 0, n_tex - 1), np.clip(row, 0, n_tex - 1)
        ground_colour = texels[row_c, col_c]
        ground_colour[~inside] = texels[0, 0]  # far outside the raster: the corner material (grass/plaza)
        s_col = np.clip(((gx + RASTER_HALF_EXTENT) / RASTER_RESOLUTION).astype(np.int64), 0, shadow.shape[1] - 1)
        s_row = np.clip(((gy + RASTER_HALF_EXTENT) / RASTER_RESOLUTION).astype(np.int64), 0, shadow.shape[0] - 1)
        lit = shadow[s_row, s_col].astype(np.float32) / 255.0
        sun_on_ground = max(light.sun_direction[2], 0.0)
        ground_shade = light.ambient + light.sun_strength * sun_on_ground * lit

        depth = t.reshape(-1).copy()
        colour = (ground_colour * ground_shade[..., None]).reshape(-1, 3)
        colour[~below.reshape(-1)] = light.sky_colour
        instance = np.zeros(width * height, np.int32)
        visible: dict[int, int] = {}
        unoccluded: dict[int, int] = {}

        # --- boxes ----------------------------------------------------------------------------------
        if len(meshes):
            face_data = self._faces(meshes, intrinsics, cam_to_world, width, height)
            if face_data is not None:
                polys, counts, inv_depth, face_colour, face_object = face_data
                face, pixel = _scan_convert(polys, counts, width, height)
                if face.size:
                    u = (pixel % width).astype(np.float64) + 0.5
                    v = (pixel // width).astype(np.float64) + 0.5
                    z = 1.0 / (inv_depth[face, 0] * u + inv_depth[face, 1] * v + inv_depth[face, 2])
                    keys = np.full(width * height, 0, np.int64)
                    keys[:] = (np.minimum(depth, MAX_DEPTH) * 1024).astype(np.int64) << _FACE_BITS | _GROUND
                    frag_keys = (np.clip(z, 0, MAX_DEPTH) * 1024).astype(np.int64) << _FACE_BITS | face
                    np.minimum.at(keys, pixel, frag_keys)
                    winner = keys & _GROUND
                    on_box = winner != _GROUND
                    w_face = winner[on_box]
                    w_pix = np.nonzero(on_box)[0]
                    u_w, v_w = (w_pix % width) + 0.5, (w_pix // width) + 0.5
                    depth[on_box] = 1.0 / (inv_depth[w_face, 0] * u_w + inv_depth[w_face, 1] * v_w + inv_depth[w_face, 2])
                    colour[on_box] = face_colour[w_face]
                    instance[on_box] = face_object[w_face]
                    # Visibility bookkeeping for agents (object id > 0).
                    agent_frag = face_object[face] > 0
                    if agent_frag.any():
                        ids = face_object[face[agent_frag]].astype(np.int64)
                        unique = np.unique(ids * (width * height) + pixel[agent_frag])
                        obj, n = np.unique(unique // (width * height), return_counts=True)
                        unoccluded = dict(zip(obj.tolist(), n.tolist(), strict=True))
                        vis_obj, vis_n = np.unique(instance[instance > 0], return_counts=True)
                        visible = dict(zip(vis_obj.tolist(), vis_n.tolist(), strict=True))

        # --- atmosphere and sensor ------------------------------------------------------------------
        haze = 1.0 - np.exp(-depth / light.haze_distance)
        colour = colour * (1 - haze[:, None]) + light.haze_colour[None, :] * haze[:, None]
        colour = colour * (light.brightness * light.tint)[None, :]
        colour = colour.reshape(height, width, 3)
        colour += rng.normal(0.0, light.noise_sigma, size=colour.shape).astype(np.float32)
        image = (np.clip(colour, 0, 1) * 255 + 0.5).astype(np.uint8)
        return RenderedView(
            image=image, depth=depth.reshape(height, width).astype(np.float32),
            instance=instance.reshape(height, width), visible=visible, unoccluded=unoccluded,
        )  # fmt: skip

    def _faces(self, meshes: BoxMeshes, intrinsics: np.ndarray, cam_to_world: np.ndarray, width: int, height: int):
        """Visible faces as screen polygons with inverse-depth planes, shaded colours and object ids."""
        light = self.lighting
        corners = meshes.corners()  # [B, 8, 3]
        centre = cam_to_world[:3, 3]
        world_to_cam = np.linalg.inv(cam_to_world)
        cam = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]  # [B, 8, 3]
        # Outward world normals of the 5 faces of each box: rotate the box-frame normals by yaw.
        c, s = np.cos(meshes.yaw), np.sin(meshes.yaw)
        nx = c[:, None] * _FACE_NORMALS[None, :, 0] - s[:, None] * _FACE_NORMALS[None, :, 1]
        ny = s[:, None] * _FACE_NORMALS[None, :, 0] + c[:, None] * _FACE_NORMALS[None, :, 1]
        nz = np.broadcast_to(_FACE_NORMALS[None, :, 2], nx.shape)
        normals = np.stack([nx, ny, nz], axis=-1)  # [B, 5, 3]
        face_corners_world = corners[:, _FACES]  # [B, 5, 4, 3]
        facing = np.einsum("bfk,bfk->bf", normals, face_corners_world[:, :, 0] - centre) < 0
        face_cam = cam[:, _FACES]  # [B, 5, 4, 3]
        # Cull faces entirely behind the near plane or entirely outside the image.
        z = face_cam[..., 2]
        any_front = (z > NEAR).any(axis=-1)
        keep = facing & any_front
        all_front = (z > NEAR).all(axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intrinsics[0, 0] * face_cam[..., 0] / z + intrinsics[0, 2]
            v = intrinsics[1, 1] * face_cam[..., 1] / z + intrinsics[1, 2]
        off_image = all_front & (
            (u.max(-1) < 0) | (u.min(-1) > width) | (v.max(-1) < 0) | (v.min(-1) > height)
        )
        keep &= ~off_image
        b_idx, f_idx = np.nonzero(keep)
        if b_idx.size == 0:
            return None
        n = b_idx.size
        polys = np.zeros((n, 5, 2))
        counts = np.full(n, 4)
        polys[:, :4, 0] = u[b_idx, f_idx]
        polys[:, :4, 1] = v[b_idx, f_idx]
        polys[:, 4] = polys[:, 3]
        for k in np.nonzero(~all_front[b_idx, f_idx])[0]:  # faces crossing the near plane (rare)
            clipped = _clip_near(face_cam[b_idx[k], f_idx[k]])
            if len(clipped) < 3:
                counts[k] = 0
                continue
            pu = intrinsics[0, 0] * clipped[:, 0] / clipped[:, 2] + intrinsics[0, 2]
            pv = intrinsics[1, 1] * clipped[:, 1] / clipped[:, 2] + intrinsics[1, 2]
            m = len(clipped)
            polys[k, :m, 0], polys[k, :m, 1] = pu, pv
            polys[k, m:] = polys[k, m - 1]
            counts[k] = m
        valid = counts >= 3
        polys, counts, b_idx, f_idx = polys[valid], counts[valid], b_idx[valid], f_idx[valid]
        # Inverse depth plane 1/z = A u + B v + C from the face plane n·X = d in camera coordinates.
        normal_cam = normals[b_idx, f_idx] @ world_to_cam[:3, :3].T
        d = np.einsum("fk,fk->f", normal_cam, face_cam[b_idx, f_idx, 0])
        fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
        inv_depth = np.stack(
            [normal_cam[:, 0] / fx, normal_cam[:, 1] / fy,
             normal_cam[:, 2] - normal_cam[:, 0] * cx / fx - normal_cam[:, 1] * cy / fy], axis=1,
        ) / d[:, None]  # fmt: skip
        base = np.where((f_idx == 0)[:, None], meshes.top_colour[b_idx], meshes.side_colour[b_idx])
        lambert = np.clip(normals[b_idx, f_idx] @ light.sun_direction, 0.0, 1.0)
        shade = light.ambient + light.sun_strength * lambert
        face_colour = (base * shade[:, None]).astype(np.float32)
        face_object = meshes.object_id[b_idx].astype(np.int32)
        return polys, counts, inv_depth, face_colour, face_object
