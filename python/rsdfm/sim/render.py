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


@dataclass(frozen=True)
class Weather:
    """A kind of weather: how often it is drawn and the light it makes."""

    probability: float
    brightness: float
    ambient: float  # share of light that is not direct sun
    haze_distance: float  # metres at which haze reaches 1 − 1/e
    tint: tuple[float, float, float]  # white balance
    haze_colour: tuple[float, float, float]


WEATHER = {
    "clear": Weather(0.45, 1.05, 0.45, 900.0, (1.0, 1.0, 1.0), (0.72, 0.80, 0.90)),
    "overcast": Weather(0.25, 0.85, 0.75, 450.0, (0.96, 0.98, 1.02), (0.75, 0.76, 0.78)),
    "hazy": Weather(0.20, 0.95, 0.65, 160.0, (1.0, 0.99, 0.96), (0.80, 0.80, 0.76)),
    "dusk": Weather(0.10, 0.62, 0.55, 500.0, (1.08, 0.92, 0.80), (0.70, 0.55, 0.50)),
}


@dataclass
class Lighting:
    """Per-scene appearance: weather kind, sun, ambient, brightness, haze and sensor noise."""

    kind: str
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
        """Weather drawn from WEATHER, each setting jittered."""
        names = list(WEATHER)
        kind = names[rng.choice(len(names), p=[WEATHER[n].probability for n in names])]
        weather = WEATHER[kind]
        haze_colour = np.array(weather.haze_colour)
        return cls(
            kind=kind,
            sun_direction=sun_direction,
            ambient=weather.ambient,
            brightness=weather.brightness * float(rng.uniform(0.9, 1.1)),
            tint=np.array(weather.tint) * rng.uniform(0.97, 1.03, 3),
            haze_colour=haze_colour,
            haze_distance=weather.haze_distance * float(rng.uniform(0.7, 1.3)),
            noise_sigma=float(rng.uniform(0.004, 0.025)),
            sky_colour=haze_colour * 1.05,
        )

    @property
    def sun_strength(self) -> float:
        return 1.0 - self.ambient


@dataclass
class RenderedView:
    """One camera's render: ``image`` [H, W, 3] uint8, ``depth`` [H, W] float32 (camera z, metres),
    ``instance`` [H, W] int32 (agent id ≥ 1, 0 for the ground, −1 for scenery), and per agent id the number of
    visible pixels and of pixels it would cover without occluders (``unoccluded``)."""

    image: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    visible: dict[int, int]
    unoccluded: dict[int, int]


@dataclass
class FaceBatch:
    """The visible faces of one view (F of them): screen polygons ``polys`` [F, 5, 2] with ``counts``
    [F] real vertices, inverse-depth planes ``inv_depth`` [F, 3] (1/z = A u + B v + C), shaded
    ``colour`` [F, 3], instance value ``object_id`` [F], and for window patterns: ``windowed`` [F],
    the face's first bottom corner ``origin`` [F, 3] (world), its horizontal direction ``along`` [F, 2]
    and the box top ``top`` [F]."""

    polys: np.ndarray
    counts: np.ndarray
    inv_depth: np.ndarray
    colour: np.ndarray
    object_id: np.ndarray
    windowed: np.ndarray
    origin: np.ndarray
    along: np.ndarray
    top: np.ndarray


# Facade pattern: storeys of FLOOR_HEIGHT with a window from WINDOW_ROWS in each, bays of BAY_WIDTH.
FLOOR_HEIGHT, WINDOW_ROWS = 3.2, (1.0, 2.4)
BAY_WIDTH, WINDOW_COLS = 3.0, (0.6, 2.3)
WINDOW_GLASS = np.array([0.42, 0.47, 0.55], dtype=np.float32)  # multiplies the wall colour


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


def scan_convert(
    polys: np.ndarray, counts: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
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


def _draw_faces(
    faces: FaceBatch,
    width: int,
    height: int,
    centre: np.ndarray,
    rays: tuple[np.ndarray, ...],
    depth: np.ndarray,
    colour: np.ndarray,
    instance: np.ndarray,
) -> tuple[dict[int, int], dict[int, int]]:
    """Z-buffer ``faces`` into the flat ``depth`` [P], ``colour`` [P, 3] and ``instance`` [P] buffers (in
    place) over what is there (the ground). ``rays`` are the x, y, z components [P] of the world pixel
    rays, scaled to unit camera-z component. Returns, per agent id, its visible pixels and the pixels it
    would cover without occluders."""
    face, pixel = scan_convert(faces.polys, faces.counts, width, height)
    if face.size == 0:
        return {}, {}
    plane = faces.inv_depth
    u = (pixel % width).astype(np.float64) + 0.5
    v = (pixel // width).astype(np.float64) + 0.5
    z = 1.0 / (plane[face, 0] * u + plane[face, 1] * v + plane[face, 2])
    # One key per fragment packs quantised depth above the face index: a single minimum resolves both.
    keys = (np.minimum(depth, MAX_DEPTH) * 1024).astype(np.int64) << _FACE_BITS | _GROUND
    np.minimum.at(keys, pixel, (np.clip(z, 0, MAX_DEPTH) * 1024).astype(np.int64) << _FACE_BITS | face)
    winner = keys & _GROUND
    on_box = np.nonzero(winner != _GROUND)[0]
    w_face = winner[on_box]
    u_w, v_w = (on_box % width) + 0.5, (on_box // width) + 0.5
    depth[on_box] = 1.0 / (plane[w_face, 0] * u_w + plane[w_face, 1] * v_w + plane[w_face, 2])
    colour[on_box] = faces.colour[w_face]
    instance[on_box] = faces.object_id[w_face]

    # Facades: glass where the wall point falls in a window of its storey and bay.
    walls = faces.windowed[w_face]
    if walls.any():
        pix, wf = on_box[walls], w_face[walls]
        point = centre + depth[pix, None] * np.stack([r[pix] for r in rays], axis=1)
        rise = point[:, 2] - faces.origin[wf, 2]
        run = np.einsum("pk,pk->p", point[:, :2] - faces.origin[wf, :2], faces.along[wf])
        storey, bay = rise % FLOOR_HEIGHT, run % BAY_WIDTH
        glass = (
            (storey > WINDOW_ROWS[0])
            & (storey < WINDOW_ROWS[1])
            & (bay > WINDOW_COLS[0])
            & (bay < WINDOW_COLS[1])
            & (point[:, 2] < faces.top[wf] - 0.8)
        )
        colour[pix[glass]] *= WINDOW_GLASS

    agent_frag = faces.object_id[face] > 0
    if not agent_frag.any():
        return {}, {}
    n_pix = width * height
    covered = np.unique(faces.object_id[face[agent_frag]].astype(np.int64) * n_pix + pixel[agent_frag])
    ids, counts = np.unique(covered // n_pix, return_counts=True)
    unoccluded = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    ids, counts = np.unique(instance[instance > 0], return_counts=True)
    return dict(zip(ids.tolist(), counts.tolist(), strict=True)), unoccluded


class Renderer:
    """Renders a town with its agents from a camera; one instance per scene holds the ground texture."""

    def __init__(self, ground: np.ndarray, lighting: Lighting) -> None:
        self.texture = GroundTexture.from_raster(ground)
        self.lighting = lighting
        self._noise_field: np.ndarray | None = None

    def _noise(self, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
        """``[H, W, 3]`` sensor noise: a window at a random offset of one Gaussian field drawn per scene
        (drawing fresh normals for every view would cost more than the rest of the shading)."""
        margin = 64
        field = self._noise_field
        if field is None or field.shape[0] < height + margin or field.shape[1] < width + margin:
            field = rng.standard_normal((height + margin, width + margin, 3), dtype=np.float32)
            self._noise_field = field = field * np.float32(self.lighting.noise_sigma)
        oy, ox = rng.integers(0, margin, size=2)
        return field[oy : oy + height, ox : ox + width]

    def render(
        self,
        intrinsics: np.ndarray,
        cam_to_world: np.ndarray,
        width: int,
        height: int,
        meshes: BoxMeshes,
        shadow: np.ndarray,
        rng: np.random.Generator,
    ) -> RenderedView:
        """Render ``meshes`` over the ground; ``shadow`` is the [R, R] uint8 shadow mask (255 = lit)."""
        light = self.lighting
        rotation, centre = cam_to_world[:3, :3], cam_to_world[:3, 3]
        fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
        xn = ((np.arange(width) + 0.5 - cx) / fx).astype(np.float32)
        yn = ((np.arange(height) + 0.5 - cy) / fy).astype(np.float32)
        rot = rotation.astype(np.float32)
        ray = [
            rot[k, 0] * xn[None, :] + rot[k, 1] * yn[:, None] + rot[k, 2] for k in range(3)
        ]  # world dirs [H, W]

        # --- ground ---------------------------------------------------------------------------------
        below = ray[2] < -1e-6
        t = np.where(below, -centre[2] / np.where(below, ray[2], -1.0), MAX_DEPTH).astype(np.float32)
        t = np.minimum(t, MAX_DEPTH)
        gx = centre[0] + t * ray[0]
        gy = centre[1] + t * ray[1]
        # Mip level from the footprint of a pixel at the median ground depth (one level per view).
        footprint = float(np.median(t[below])) / fx if below.any() else RASTER_RESOLUTION
        level = int(
            np.clip(
                math.floor(math.log2(max(footprint / RASTER_RESOLUTION, 1.0))),
                0,
                len(self.texture.levels) - 1,
            )
        )
        texels = self.texture.levels[level]
        res = RASTER_RESOLUTION * 2**level
        n_tex = texels.shape[0]
        col = ((gx + RASTER_HALF_EXTENT) * (1.0 / res)).astype(np.int32)
        row = ((gy + RASTER_HALF_EXTENT) * (1.0 / res)).astype(np.int32)
        inside = below & (col >= 0) & (col < n_tex) & (row >= 0) & (row < n_tex)
        # Far outside the raster: texel (0, 0), the corner material (grass or a plaza).
        flat = np.where(inside, row * n_tex + col, 0).reshape(-1)
        ground_colour = np.take(texels.reshape(-1, 3), flat, axis=0)
        n_shadow = shadow.shape[0]
        s_col = np.clip(
            ((gx + RASTER_HALF_EXTENT) * (1.0 / RASTER_RESOLUTION)).astype(np.int32), 0, n_shadow - 1
        )
        s_row = np.clip(
            ((gy + RASTER_HALF_EXTENT) * (1.0 / RASTER_RESOLUTION)).astype(np.int32), 0, n_shadow - 1
        )
        lit = np.take(shadow.reshape(-1), (s_row * n_shadow + s_col).reshape(-1)).astype(np.float32)
        sun_on_ground = max(light.sun_direction[2], 0.0)
        ground_shade = (
            np.float32(light.ambient) + np.float32(light.sun_strength * sun_on_ground / 255.0) * lit
        )

        depth = t.reshape(-1).copy()
        colour = ground_colour * ground_shade[:, None]
        colour[~below.reshape(-1)] = light.sky_colour
        instance = np.zeros(width * height, np.int32)
        visible: dict[int, int] = {}
        unoccluded: dict[int, int] = {}

        # --- boxes ----------------------------------------------------------------------------------
        faces = self._faces(meshes, intrinsics, cam_to_world, width, height) if len(meshes) else None
        if faces is not None:
            rays = tuple(r.reshape(-1) for r in ray)
            visible, unoccluded = _draw_faces(faces, width, height, centre, rays, depth, colour, instance)

        # --- atmosphere and sensor ------------------------------------------------------------------
        keep = np.exp(depth * np.float32(-1.0 / light.haze_distance))[:, None]  # haze transmittance
        gain = (light.brightness * light.tint).astype(np.float32)
        colour = (colour * keep + light.haze_colour.astype(np.float32) * (1 - keep)) * gain
        colour = colour.reshape(height, width, 3)
        colour += self._noise(width, height, rng)
        image = (np.clip(colour, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
        return RenderedView(
            image=image,
            depth=depth.reshape(height, width).astype(np.float32),
            instance=instance.reshape(height, width),
            visible=visible,
            unoccluded=unoccluded,
        )

    def _faces(
        self, meshes: BoxMeshes, intrinsics: np.ndarray, cam_to_world: np.ndarray, width: int, height: int
    ) -> FaceBatch | None:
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
        all_front = np.asarray((z > NEAR).all(axis=-1))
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
        inv_depth = (
            np.stack(
                [
                    normal_cam[:, 0] / fx,
                    normal_cam[:, 1] / fy,
                    normal_cam[:, 2] - normal_cam[:, 0] * cx / fx - normal_cam[:, 1] * cy / fy,
                ],
                axis=1,
            )
            / d[:, None]
        )
        base = np.where((f_idx == 0)[:, None], meshes.top_colour[b_idx], meshes.side_colour[b_idx])
        lambert = np.clip(normals[b_idx, f_idx] @ light.sun_direction, 0.0, 1.0)
        shade = light.ambient + light.sun_strength * lambert
        face_colour = (base * shade[:, None]).astype(np.float32)
        # Instance buffer value: the agent id, or −1 for static scenery (0 is the ground).
        face_object = np.where(meshes.object_id[b_idx] > 0, meshes.object_id[b_idx], -1).astype(np.int32)
        corners_world = face_corners_world[b_idx, f_idx]  # [F, 4, 3]; side faces start with a bottom edge
        along = corners_world[:, 1, :2] - corners_world[:, 0, :2]
        return FaceBatch(
            polys=polys,
            counts=counts,
            inv_depth=inv_depth,
            colour=face_colour,
            object_id=face_object,
            windowed=meshes.windowed[b_idx] & (f_idx != 0),
            origin=corners_world[:, 0],
            along=along / np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-9),
            top=meshes.z_range[b_idx, 1],
        )
