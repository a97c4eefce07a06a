"""RGB-D cylindrical 360° panoramas of box scenes, by ray casting, with two backends.

Layout (REFERENCE.md §1, VGM's 12 × 30° cameras joined into one image): column ``j`` looks at
azimuth ``yaw + radians(165) - (j + 0.5) * 2π / W``, so the image sweeps from the agent's
rear-left through the front (column ≈ 115 of 252) to directly behind; row ``i`` has elevation
``atan((0.5 - (i + 0.5) / H) * 2 tan(vfov / 2))`` (pinhole-like vertical spacing).  The camera
sits at ``(x, y, camera_height)`` of the pose ``(x, y, yaw)``.

Depth is the distance along the ray to the first hit, clipped to ``max_depth`` and divided by
it (no hit → 1.0).  Colour comes from `shade`: the hit box's colour × its surface pattern
(evaluated in the box's own frame) × a light factor of the face normal; both backends call it,
so colours agree wherever hit geom and distance agree.

Backends:
  ``fast``  analytic casting specialised to `Scene` boxes (vertical prisms with yaw).  One 2-D
            slab test per (column, box) gives the horizontal span of the ray inside the box's
            footprint, one 1-D test per (row, box) the span inside its height band; a pixel's
            hit is the nearest box whose two spans overlap.  O(W·B + H·B) set-up and a few
            min/max per (pixel, box), without gathers.
  ``mjx``   vmapped `mjx.ray` over an `mjx.Model` (the reference; also any user MJCF model).

Distances inside the fast caster are *horizontal* (``s``); the 3-D distance is ``s / cos(elev)``.
A camera inside a box is not modelled (the motion keeps the agent out of obstacles): such a box
is hit at distance 0, where `mjx.ray` would return its exit face.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from memonav_jax import configlib
from memonav_jax.env.mjx_import import mjx
from memonav_jax.env.scenes.scene import Scene

Backend = Literal["fast", "mjx"]
FastVariant = Literal["auto", "reduce", "packed", "unrolled", "scan"]
BACKENDS = get_args(Backend)
FAST_VARIANTS = get_args(FastVariant)
AUTO_VARIANT = {"cpu": "scan"}  # by jax.default_backend(); any other platform: "unrolled"
TEMPLATE_AGENT_BODY = 1  # body id of the agent in the `mjx_model` template (0 is the world)
FIRST_COLUMN_AZIMUTH = np.radians(165.0)
PATTERN_CELL = 0.3  # metres: stripe width, check size and dot spacing
DOT_RADIUS = 0.09  # metres
PATTERN_DARK = 0.72  # brightness of the dark part of a pattern
LIGHT_DIRECTION = np.array([0.55, 0.3, 0.78]) / np.linalg.norm([0.55, 0.3, 0.78])
AMBIENT = 0.55  # brightness of a face lit from exactly behind
_TINY = 1e-9


@dataclasses.dataclass(frozen=True)
class PanoramaConfig:
    """Panorama settings.

    height, width: image size in pixels (rows × columns over 360°).
    vfov_deg: vertical field of view in degrees (VGM: about 78.5).
    camera_height: camera height above the floor in metres.
    max_depth: depth clip in metres; depth images are divided by it.
    backend: "fast" (analytic box caster) or "mjx" (vmapped mjx.ray; needs a model).
    fast_variant: how the fast caster takes the nearest box per pixel: "reduce" (exact: one
      fused float min/argmin reduction over boxes); the others pack the box index into the low
      mantissa bits of every span (depth error < 2^-(23 - log2 B) relative, ~1e-5 at 64 boxes)
      so one integer min serves both: "packed" (one min reduction over boxes), "unrolled"
      (running min, one unrolled step per box), "scan" (running min in a `lax.scan`).  "auto"
      picks by platform (AUTO_VARIANT): scan on CPU, unrolled on accelerators.
    """

    height: int = 64
    width: int = 252
    vfov_deg: float = 78.5
    camera_height: float = 0.88
    max_depth: float = 10.0
    backend: Backend = "fast"
    fast_variant: FastVariant = "auto"

    def __post_init__(self):
        if int(self.height) < 1 or int(self.width) < 1:
            raise ValueError(f"panorama height and width must be >= 1, got {self.height}×{self.width}")
        if not 0.0 < self.vfov_deg < 180.0:
            raise ValueError(f"vfov_deg must be in (0, 180), got {self.vfov_deg}")
        if self.max_depth <= 0.0:
            raise ValueError(f"max_depth must be positive (metres), got {self.max_depth}")
        configlib.check_choices(self, "env.panorama")


def default_config() -> PanoramaConfig:
    """The default 64×252 panorama (VGM's layout), fast backend."""
    return PanoramaConfig()


# ----------------------------------------------------------------------------- ray geometry


def column_azimuths(cfg: PanoramaConfig) -> np.ndarray:
    """(W,) float64 azimuth of each column in the agent frame (0 = ahead, + = left), radians."""
    return FIRST_COLUMN_AZIMUTH - (np.arange(cfg.width) + 0.5) * (2.0 * np.pi / cfg.width)


def row_elevations(cfg: PanoramaConfig) -> np.ndarray:
    """(H,) float64 elevation of each row (row 0 at the top, + = up), radians."""
    tan_half = np.tan(np.radians(cfg.vfov_deg) / 2.0)
    return np.arctan((0.5 - (np.arange(cfg.height) + 0.5) / cfg.height) * 2.0 * tan_half)


def ray_directions(cfg: PanoramaConfig) -> np.ndarray:
    """(H, W, 3) float32 unit ray directions in the agent frame (yaw 0 = +x, left = +y, up = +z)."""
    az = column_azimuths(cfg)[None, :]
    el = row_elevations(cfg)[:, None]
    dirs = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)
    return dirs.astype(np.float32)


def camera_origin(pose, cfg: PanoramaConfig):
    """(3,) camera position of a pose (3,) = (x, y, yaw)."""
    return jnp.stack([pose[0], pose[1], jnp.asarray(cfg.camera_height, pose.dtype)])


def world_directions(pose, cfg: PanoramaConfig):
    """(H, W, 3) float32 unit ray directions in the world frame for pose (3,) = (x, y, yaw)."""
    d = jnp.asarray(ray_directions(cfg))
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)


# ----------------------------------------------------------------------------- fast backend


def _safe(d):
    """d with |d| >= _TINY (keeps the sign), so 1/d and slab tests stay finite."""
    return jnp.where(jnp.abs(d) < _TINY, jnp.where(d < 0, -_TINY, _TINY), d)


def footprint_spans(scene: Scene, pose, cfg: PanoramaConfig):
    """Horizontal span of every column's ray inside every box footprint.

    Returns (enter, leave), each (W, B) float32 horizontal distances from the camera; enter is
    clamped to >= 0, and a column that misses a box (or an invalid box) has enter = +inf.
    """
    az = jnp.asarray(column_azimuths(cfg), jnp.float32)[:, None] - jnp.asarray(scene.box_yaw)[None, :] + pose[2]
    dx, dy = jnp.cos(az), jnp.sin(az)  # (W, B) ray direction in the box frame
    rel = pose[None, :2] - jnp.asarray(scene.box_center)[:, :2]  # (B, 2)
    c, s = jnp.cos(scene.box_yaw), jnp.sin(scene.box_yaw)
    px, py = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]  # (B,) camera in box frame
    hx, hy = scene.box_half[:, 0], scene.box_half[:, 1]
    ix, iy = 1.0 / _safe(dx), 1.0 / _safe(dy)
    ax, bx = (-hx - px) * ix, (hx - px) * ix
    ay, by = (-hy - py) * iy, (hy - py) * iy
    near = jnp.maximum(jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by)), 0.0)
    far = jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by))
    hit = (near <= far) & jnp.asarray(scene.box_valid)[None, :]
    return jnp.where(hit, near, jnp.inf), far


def height_spans(scene: Scene, cfg: PanoramaConfig):
    """Horizontal span of every row's ray inside every box's height band [z_bottom, z_top].

    Returns (enter, leave), each (H, B) float32 horizontal distances (±inf allowed).
    """
    tan_el = np.tan(row_elevations(cfg)).astype(np.float32)[:, None]  # (H, 1)
    flat = np.abs(tan_el) < 1e-7
    inv = jnp.asarray(1.0 / np.where(flat, 1.0, tan_el))
    below = scene.box_center[:, 2] - scene.box_half[:, 2] - cfg.camera_height  # (B,) relative to camera
    above = scene.box_center[:, 2] + scene.box_half[:, 2] - cfg.camera_height
    a, b = below[None, :] * inv, above[None, :] * inv
    inside = (below <= 0.0) & (above >= 0.0)  # a level ray stays inside the band
    enter = jnp.where(flat, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(a, b))
    leave = jnp.where(flat, jnp.inf, jnp.maximum(a, b))
    return enter, leave


def _candidates(col_in, col_out, row_in, row_out):
    """(H, W, B) horizontal hit distance per pixel and box (+inf = miss), from the spans."""
    enter = jnp.maximum(col_in[None, :, :], row_in[:, None, :])
    leave = jnp.minimum(col_out[None, :, :], row_out[:, None, :])
    return jnp.where(enter <= leave, enter, jnp.inf)


def _nearest_reduce(col_in, col_out, row_in, row_out):
    """(H, W) nearest distance and box index by one variadic min reduction over boxes."""
    cand = _candidates(col_in, col_out, row_in, row_out)
    index = lax.broadcasted_iota(jnp.int32, cand.shape, 2)

    def closer(a, b):
        take_b = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
        return jnp.where(take_b, b[0], a[0]), jnp.where(take_b, b[1], a[1])

    init = (jnp.array(jnp.inf, jnp.float32), jnp.array(np.iinfo(np.int32).max, jnp.int32))
    return lax.reduce((cand, index), init, closer, (2,))


def _pack(values, bits: int):
    """Non-negative float32 spans (..., B) (inf allowed) → int32 with the box index in the low `bits`.

    For non-negative floats the int32 bit patterns order like the floats, so integer min/max
    of packed spans pick the same box as float min/max (to 2^-(23-bits) relative).
    """
    ints = lax.bitcast_convert_type(jnp.abs(values), jnp.int32)  # abs: -0.0 → +0.0
    index = lax.broadcasted_iota(jnp.int32, values.shape, values.ndim - 1)
    return (ints & ~jnp.int32((1 << bits) - 1)) | index


def _packed_spans(col_in, col_out, row_in, row_out):
    """The four spans clamped to >= 0 and packed (`_pack`); returns (ci, co, ri, ro, bits)."""
    bits = max(1, int(np.ceil(np.log2(col_in.shape[-1]))))
    behind = row_out < 0.0  # the box's height band lies behind the camera along this row
    row_in = jnp.where(behind, jnp.inf, jnp.maximum(row_in, 0.0))
    return (_pack(col_in, bits), _pack(jnp.maximum(col_out, 0.0), bits), _pack(row_in, bits),
            _pack(jnp.maximum(row_out, 0.0), bits), bits)


def _packed_candidates(ci, co, ri, ro):
    """(H, W, b) packed hit distance per pixel and box (int32 max = miss), from (W, b) and (H, b) spans."""
    enter = jnp.maximum(ci[None, :, :], ri[:, None, :])
    leave = jnp.minimum(co[None, :, :], ro[:, None, :])
    return jnp.where(enter <= leave, enter, jnp.iinfo(jnp.int32).max)


def _unpack(best, bits: int):
    """(H, W) packed minimum → (horizontal distance (inf = none), box index)."""
    low = jnp.int32((1 << bits) - 1)
    missed = best >= jnp.int32(0x7F800000)
    return jnp.where(missed, jnp.inf, lax.bitcast_convert_type(best & ~low, jnp.float32)), best & low


def _nearest_packed(col_in, col_out, row_in, row_out):
    """(H, W) nearest distance and box index: one integer min reduction over packed candidates."""
    ci, co, ri, ro, bits = _packed_spans(col_in, col_out, row_in, row_out)
    return _unpack(jnp.min(_packed_candidates(ci, co, ri, ro), axis=2), bits)


def _nearest_unrolled(col_in, col_out, row_in, row_out):
    """(H, W) nearest distance and box index: packed running min, one unrolled step per box."""
    ci, co, ri, ro, bits = _packed_spans(col_in, col_out, row_in, row_out)
    best = jnp.full((ri.shape[0], ci.shape[0]), jnp.iinfo(jnp.int32).max, jnp.int32)
    for b in range(ci.shape[1]):
        box = slice(b, b + 1)
        best = jnp.minimum(best, _packed_candidates(ci[:, box], co[:, box], ri[:, box], ro[:, box])[..., 0])
    return _unpack(best, bits)


def _nearest_scan(col_in, col_out, row_in, row_out):
    """(H, W) nearest distance and box index: packed running min in a `lax.scan` over boxes."""
    ci, co, ri, ro, bits = _packed_spans(col_in, col_out, row_in, row_out)

    def step(best, box):
        return jnp.minimum(best, _packed_candidates(*(x[:, None] for x in box))[..., 0]), None

    init = jnp.full((ri.shape[0], ci.shape[0]), jnp.iinfo(jnp.int32).max, jnp.int32)
    return _unpack(lax.scan(step, init, (ci.T, co.T, ri.T, ro.T))[0], bits)


_NEAREST = {"reduce": _nearest_reduce, "packed": _nearest_packed, "unrolled": _nearest_unrolled,
            "scan": _nearest_scan}


def resolve_variant(cfg: PanoramaConfig) -> str:
    """The fast-caster variant `cfg` asks for, with "auto" resolved for the default JAX platform."""
    if cfg.fast_variant != "auto":
        return cfg.fast_variant
    return AUTO_VARIANT.get(jax.default_backend(), "unrolled")


def hit_fast(scene: Scene, pose, cfg: PanoramaConfig):
    """First hit of every panorama ray among the scene's boxes (analytic, gather-free).

    Args: scene (one `Scene`, B box slots), pose (3,) = (x, y, yaw).  vmap both for a batch.
    Returns: dist (H, W) float32 metres along the ray (inf if none), geom (H, W) int32 box slot
      (-1 if none).
    """
    pose = jnp.asarray(pose, jnp.float32)
    col_in, col_out = footprint_spans(scene, pose, cfg)
    row_in, row_out = height_spans(scene, cfg)
    flat_dist, geom = _NEAREST[resolve_variant(cfg)](col_in, col_out, row_in, row_out)
    missed = ~jnp.isfinite(flat_dist)
    sec_el = jnp.asarray(1.0 / np.cos(row_elevations(cfg)), jnp.float32)[:, None]
    return jnp.where(missed, jnp.inf, flat_dist * sec_el), jnp.where(missed, -1, geom)


# ----------------------------------------------------------------------------- mjx backend


def agent_data(model: mjx.Model, pose):
    """`mjx.Data` of the `mjx_model` template with the agent's joints (x, y, yaw) at `pose` (3,)."""
    data = mjx.make_data(model)
    data = data.replace(qpos=data.qpos.at[:3].set(jnp.asarray(pose, data.qpos.dtype)))
    return mjx.kinematics(model, data)


def cast_mjx(model: mjx.Model, data: mjx.Data, pose, cfg: PanoramaConfig, body_exclude: int = TEMPLATE_AGENT_BODY):
    """Vmapped `mjx.ray` over the panorama rays of camera pose (3,) in posed `data`.

    Returns: dist (H, W) float32 metres (inf if none), geom (H, W) int32 geom id (-1 if none).
    """
    origin = camera_origin(jnp.asarray(pose, jnp.float32), cfg)
    dirs = world_directions(jnp.asarray(pose, jnp.float32), cfg).reshape(-1, 3)
    ray = jax.vmap(lambda v: mjx.ray(model, data, origin, v, bodyexclude=body_exclude))
    dist, geom = ray(dirs)
    missed = geom < 0
    shape = (cfg.height, cfg.width)
    return jnp.where(missed, jnp.inf, dist).reshape(shape), jnp.where(missed, -1, geom).astype(jnp.int32).reshape(shape)


def hit_mjx(model: mjx.Model, pose, cfg: PanoramaConfig, body_exclude: int = TEMPLATE_AGENT_BODY):
    """First hit of every panorama ray by `mjx.ray` (the reference backend).

    Args: model: a `mjx_model.scene_model(...)` model (the agent's qpos is set to pose);
      pose (3,) = (x, y, yaw); body_exclude: body whose geoms rays ignore (the agent).
    Returns: dist (H, W) float32 metres (inf if none), geom (H, W) int32 geom id (-1 if none).
    """
    return cast_mjx(model, agent_data(model, pose), pose, cfg, body_exclude)


# ----------------------------------------------------------------------------- shading


def light_factor(normal):
    """(...) brightness in [AMBIENT, 1] of faces with unit world normals (..., 3).

    Wrapped diffuse light (0.5 + 0.5 n·l), so faces turned away from the light still differ.
    """
    wrapped = 0.5 + 0.5 * (normal @ jnp.asarray(LIGHT_DIRECTION, jnp.float32))
    return AMBIENT + (1.0 - AMBIENT) * wrapped


def pattern_factor(pattern, u, v):
    """(...) brightness in [PATTERN_DARK, 1] of surface pattern ids (...) at face coordinates u, v (...), metres.

    0 plain, 1 stripes (along u), 2 checks, 3 dots on a square lattice.
    """
    cu, cv = jnp.floor(u / PATTERN_CELL), jnp.floor(v / PATTERN_CELL)
    stripes = jnp.mod(cu, 2.0) < 1.0
    checks = jnp.mod(cu + cv, 2.0) < 1.0
    du, dv = u / PATTERN_CELL - cu - 0.5, v / PATTERN_CELL - cv - 0.5
    dots = du * du + dv * dv < (DOT_RADIUS / PATTERN_CELL) ** 2
    dark = jnp.select([pattern == 1, pattern == 2, pattern == 3], [stripes, checks, dots], False)
    return jnp.where(dark, PATTERN_DARK, 1.0)


def _box_table(scene: Scene):
    """(B, 17) float32 per-box shading table: centre (3), 1/half (3), cos/sin yaw (2), rgb (3),
    pattern id (1), light factor of the faces +x, -x, +y, -y (local), top (5)."""
    yaw = jnp.asarray(scene.box_yaw, jnp.float32)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    normals = jnp.stack([jnp.stack([c, s, zero], -1), jnp.stack([-c, -s, zero], -1), jnp.stack([-s, c, zero], -1),
                         jnp.stack([s, -c, zero], -1), jnp.stack([zero, zero, one], -1)], axis=1)  # (B, 5, 3)
    inv_half = 1.0 / jnp.maximum(jnp.asarray(scene.box_half, jnp.float32), _TINY)
    return jnp.concatenate([jnp.asarray(scene.box_center, jnp.float32), inv_half, c[:, None], s[:, None],
                            jnp.asarray(scene.box_rgb, jnp.float32),
                            jnp.asarray(scene.box_pattern, jnp.float32)[:, None], light_factor(normals)], axis=1)


def _bottom_light() -> float:
    """Light factor of a downward face (box bottoms, the ceiling)."""
    return float(AMBIENT + (1.0 - AMBIENT) * (0.5 - 0.5 * LIGHT_DIRECTION[2]))


def shade(scene: Scene, geom, dist, pose, cfg: PanoramaConfig):
    """RGB of the hit points of one panorama, from the hit box's colour, pattern and face.

    The hit point is taken into the box's frame; the face is the axis where it lies closest to
    the box surface (relative to the half size).  Vertical faces use (horizontal along the face,
    height) as pattern coordinates, top and bottom faces the box's local (x, y).
    Args: scene (one `Scene`), geom (H, W) int32 hit slot (-1 = none; ids >= B are shaded as
      no hit), dist (H, W) float32 metres, pose (3,), cfg.
    Returns: (H, W, 3) uint8 (black where nothing was hit).
    """
    pose = jnp.asarray(pose, jnp.float32)
    num_boxes = scene.box_valid.shape[-1]
    hit = (geom >= 0) & (geom < num_boxes) & jnp.isfinite(dist)
    box = _box_table(scene).at[jnp.clip(geom, 0, num_boxes - 1)].get(mode="promise_in_bounds")  # (H, W, 17)
    rel = camera_origin(pose, cfg) + jnp.where(hit, dist, 0.0)[..., None] * world_directions(pose, cfg) - box[..., :3]
    c, s = box[..., 6], box[..., 7]
    lx, ly, lz = c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]
    rx, ry, rz = jnp.abs(lx) * box[..., 3], jnp.abs(ly) * box[..., 4], jnp.abs(lz) * box[..., 5]
    on_x, on_z = (rx >= ry) & (rx >= rz), (rz > rx) & (rz >= ry)
    light = jnp.where(on_z, jnp.where(lz >= 0, box[..., 16], _bottom_light()),
                      jnp.where(on_x, jnp.where(lx >= 0, box[..., 12], box[..., 13]),
                                jnp.where(ly >= 0, box[..., 14], box[..., 15])))
    u = jnp.where(on_x, ly, lx)
    v = jnp.where(on_z, ly, lz)
    brightness = light * pattern_factor(box[..., 11], u, v)
    return to_uint8(jnp.where(hit[..., None], box[..., 8:11] * brightness[..., None], 0.0))


def to_uint8(rgb):
    """(..., 3) float colours in [0, 1] → uint8 (rounded, clipped)."""
    return jnp.clip(jnp.round(rgb * 255.0), 0.0, 255.0).astype(jnp.uint8)


def to_depth(dist, cfg: PanoramaConfig):
    """(H, W) metres (inf = no hit) → (H, W, 1) float32 depth in [0, 1] (clipped at max_depth)."""
    return (jnp.minimum(dist, cfg.max_depth) / cfg.max_depth).astype(jnp.float32)[..., None]


# ----------------------------------------------------------------------------- entry points


def render_panorama(scene: Scene, pose, cfg: PanoramaConfig = PanoramaConfig(), model: mjx.Model | None = None,
                    body_exclude: int = TEMPLATE_AGENT_BODY):
    """One RGB-D panorama of a box scene at pose (3,) = (x, y, yaw), by `cfg.backend`.

    `model` (the scene's `mjx_model.scene_model`) is required by the "mjx" backend.
    Returns: rgb (H, W, 3) uint8, depth (H, W, 1) float32 in [0, 1].
    """
    if cfg.backend == "mjx":
        if model is None:
            raise ValueError("backend 'mjx' needs model=mjx_model.scene_model(template, scene); "
                             "pass it, or use backend='fast'")
        dist, geom = hit_mjx(model, pose, cfg, body_exclude)
    else:
        dist, geom = hit_fast(scene, pose, cfg)
    return shade(scene, geom, dist, pose, cfg), to_depth(dist, cfg)


def render_mjx_model(model: mjx.Model, data: mjx.Data, pose, cfg: PanoramaConfig = PanoramaConfig(),
                     body_exclude: int | tuple = -1, geom_rgb=None):
    """One RGB-D panorama of any `mjx.Model` (e.g. a user's MJCF scene) with plain shading.

    Args: model, data (posed, after `mjx.kinematics`), pose (3,) camera (x, y, yaw) at
      cfg.camera_height, body_exclude: body id(s) rays ignore, geom_rgb: (G, 3) colours in
      [0, 1] per geom (default: model.geom_rgba[:, :3]).
    Returns: rgb (H, W, 3) uint8 (the hit geom's colour, black if none), depth (H, W, 1) float32.
    """
    colours = model.geom_rgba[:, :3] if geom_rgb is None else jnp.asarray(geom_rgb, jnp.float32)
    if colours.shape != (model.ngeom, 3):
        raise ValueError(f"geom_rgb must have shape (ngeom, 3) = ({model.ngeom}, 3), got {colours.shape}")
    dist, geom = cast_mjx(model, data, pose, cfg, body_exclude)
    rgb = jnp.where((geom >= 0)[..., None], jnp.asarray(colours, jnp.float32)[jnp.maximum(geom, 0)], 0.0)
    return to_uint8(rgb), to_depth(dist, cfg)
