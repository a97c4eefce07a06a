"""Geodesic distance fields on the occupancy grid, their lookup, and the shortest-path expert.

The graph is the `Scene.free` grid (cell (i, j) centred at ((i + .5) c, (j + .5) c), c =
GRID_CELL = 0.1 m), 8-connected: a step to a side neighbour costs c, a diagonal step √2·c and is
allowed only when both side cells it passes between are free too (no cutting blocked corners,
where the agent's body would touch the obstacle).  Distances are metres; blocked and unreachable
cells hold +inf.

Two implementations that must agree:
  * `distance_fields`: JAX, jittable and vmappable.  A batched min-plus (Bellman–Ford) relaxation
    of all cells at once, iterated in a `lax.while_loop` until nothing changes; the work is a few
    shifted minima per sweep, so thousands of goals run together on a GPU.
  * `distance_fields_reference`: numpy + `scipy.sparse.csgraph.dijkstra`.  The test reference,
    and the faster choice on the host (episode sampling, dataset validation).

Fields are built off the hot path (episode-pool construction); per step the env only calls
`distance_at` on a stored field.  `expert_action` is the shortest-path follower used for
behaviour cloning; its STOP radius is set against the env's success radius (`expert_for`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from memonav_jax.env.scenes.scene import GRID_CELL

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
# The expert stops this much inside the env's success radius: more than the few centimetres a
# bilinear distance lookup or a noisy step can be off, less than one 0.25 m forward step, so only a
# band under a step wide just outside the expert's radius is labelled FORWARD while STOP succeeds.
STOP_MARGIN = 0.2
SQRT2 = math.sqrt(2.0)
SIDE_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1))
DIAGONAL_STEPS = ((1, 1), (1, -1), (-1, 1), (-1, -1))


# -- distance fields (JAX) ----------------------------------------------------------------------
def _shift(a: jnp.ndarray, di: int, dj: int, fill) -> jnp.ndarray:
    """out[..., i, j] = a[..., i + di, j + dj], `fill` outside the grid (last two axes)."""
    pad = [(0, 0)] * (a.ndim - 2) + [(1, 1), (1, 1)]
    padded = jnp.pad(a, pad, constant_values=fill)
    g0, g1 = a.shape[-2:]
    return padded[..., 1 + di:1 + di + g0, 1 + dj:1 + dj + g1]


def _diagonal_allowed(free: jnp.ndarray) -> list[jnp.ndarray]:
    """Per diagonal step (DIAGONAL_STEPS order): (G, G) bool, both side cells passed are free."""
    return [_shift(free, di, 0, False) & _shift(free, 0, dj, False) for di, dj in DIAGONAL_STEPS]


def _relax(dist: jnp.ndarray, free: jnp.ndarray, diagonal_ok: list[jnp.ndarray]) -> jnp.ndarray:
    """One Jacobi sweep of min-plus relaxation; `dist` (n, G, G) in cell units."""
    best = dist
    for di, dj in SIDE_STEPS:
        best = jnp.minimum(best, _shift(dist, di, dj, jnp.inf) + 1.0)
    for (di, dj), ok in zip(DIAGONAL_STEPS, diagonal_ok):
        best = jnp.minimum(best, jnp.where(ok, _shift(dist, di, dj, jnp.inf) + SQRT2, jnp.inf))
    return jnp.where(free, best, jnp.inf)


def _goal_seeds(free: jnp.ndarray, goal_cells: jnp.ndarray) -> jnp.ndarray:
    """(n, G, G) float32: 0 at each free, in-range goal cell, inf elsewhere."""
    g0, g1 = free.shape
    i, j = goal_cells[:, 0], goal_cells[:, 1]
    inside = (i >= 0) & (i < g0) & (j >= 0) & (j < g1)
    valid = inside & free[jnp.clip(i, 0, g0 - 1), jnp.clip(j, 0, g1 - 1)]
    rows = jnp.arange(g0)[None, :, None] == i[:, None, None]
    cols = jnp.arange(g1)[None, None, :] == j[:, None, None]
    return jnp.where(rows & cols & valid[:, None, None], 0.0, jnp.inf).astype(jnp.float32)


def distance_fields(free, goal_cells, sweeps_per_check: int = 4) -> jnp.ndarray:
    """Geodesic distance (metres) from every cell to each goal cell; jittable, vmappable.

    free: (G0, G1) bool navigable cells.  goal_cells: (n, 2) int32 cell indices (i, j).
    Returns (n, G0, G1) float32; +inf on blocked or unreachable cells.  A goal cell that is
    blocked or outside the grid gives an all-inf field.  `sweeps_per_check` relaxation sweeps run
    between convergence tests (the result does not depend on it).
    """
    free = jnp.asarray(free, bool)
    goal_cells = jnp.asarray(goal_cells, jnp.int32)
    if free.ndim != 2:
        raise ValueError(f"free must be a (G, G) bool grid, got shape {free.shape}; vmap for a bank")
    if goal_cells.ndim != 2 or goal_cells.shape[-1] != 2:
        raise ValueError(f"goal_cells must have shape (n, 2), got {goal_cells.shape}; use cells[None] for one goal")
    if sweeps_per_check < 1:
        raise ValueError(f"sweeps_per_check must be at least 1, got {sweeps_per_check}")
    diagonal_ok = _diagonal_allowed(free)

    def sweep(_, dist):
        return _relax(dist, free, diagonal_ok)

    def body(carry):
        dist, _ = carry
        new = jax.lax.fori_loop(0, sweeps_per_check, sweep, dist)
        return new, jnp.any(new != dist)

    dist, _ = jax.lax.while_loop(lambda c: c[1], body, (_goal_seeds(free, goal_cells), jnp.bool_(True)))
    return dist * jnp.float32(GRID_CELL)


# -- distance fields (host reference) -----------------------------------------------------------
def grid_graph(free: np.ndarray) -> csr_matrix:
    """The (G0·G1, G0·G1) sparse 8-connected graph of `free` (G0, G1), edge weights in metres.

    Node of cell (i, j) is i·G1 + j; same connectivity rules as `distance_fields`.
    """
    free = np.asarray(free, bool)
    if free.ndim != 2:
        raise ValueError(f"free must be a (G, G) bool grid, got shape {free.shape}")
    g0, g1 = free.shape
    node = np.arange(g0 * g1).reshape(g0, g1)
    rows, cols, weights = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = (slice(0, g0 - di), slice(max(0, -dj), g1 - max(0, dj)))
        b = (slice(di, g0), slice(max(0, dj), g1 - max(0, -dj)))
        ok = free[a] & free[b]
        if di and dj:
            ok &= free[(slice(di, g0), a[1])] & free[(a[0], b[1])]
        rows.append(node[a][ok])
        cols.append(node[b][ok])
        weights.append(np.full(int(ok.sum()), GRID_CELL * (SQRT2 if di and dj else 1.0)))
    n = g0 * g1
    return csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def distance_fields_reference(free, goal_cells, graph: csr_matrix | None = None,
                              limit: float = np.inf) -> np.ndarray:
    """`distance_fields` by scipy Dijkstra on the host: (n, G0, G1) float32 metres, inf blocked.

    free: (G0, G1) bool.  goal_cells: (n, 2) int cell indices.  graph: `grid_graph(free)` if
    already built (reuse it for many calls on one scene).  limit: distances beyond it are
    reported as inf (Dijkstra stops early).
    """
    free = np.asarray(free, bool)
    cells = np.asarray(goal_cells, np.int64).reshape(-1, 2)
    g0, g1 = free.shape
    graph = grid_graph(free) if graph is None else graph
    out = np.full((len(cells), g0, g1), np.inf, np.float32)
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < g0) & (cells[:, 1] >= 0) & (cells[:, 1] < g1)
    valid = inside.copy()
    valid[inside] = free[cells[inside, 0], cells[inside, 1]]
    if valid.any():
        sources = cells[valid, 0] * g1 + cells[valid, 1]
        dist = dijkstra(graph, directed=False, indices=sources, limit=limit)
        out[valid] = dist.reshape(-1, g0, g1)
    out[:, ~free] = np.inf
    return out


# -- lookup at continuous positions -------------------------------------------------------------
def _nearest_finite_cell(field: jnp.ndarray, xy: jnp.ndarray) -> jnp.ndarray:
    """Value of the finite cell nearest to `xy` among the 5×5 cells around its cell, else inf.

    Two cells each way: the agent's centre can stop about 0.19 m from an obstacle, while free
    cell centres keep `occupancy.NAVIGATION_RADIUS` (0.269 m), so the nearest free centre may be
    two cells away."""
    g0, g1 = field.shape
    base = jnp.floor(xy / GRID_CELL).astype(jnp.int32)
    offsets = jnp.array([(a, b) for a in range(-2, 3) for b in range(-2, 3)], jnp.int32)
    cells = base + offsets
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < g0) & (cells[:, 1] >= 0) & (cells[:, 1] < g1)
    values = field[jnp.clip(cells[:, 0], 0, g0 - 1), jnp.clip(cells[:, 1], 0, g1 - 1)]
    usable = inside & jnp.isfinite(values)
    gap = jnp.sum(((cells + 0.5) * GRID_CELL - xy) ** 2, axis=-1)
    pick = jnp.argmin(jnp.where(usable, gap, jnp.inf))
    return jnp.where(usable[pick], values[pick], jnp.inf)


def distance_at(field, xy) -> jnp.ndarray:
    """Geodesic distance (metres) at a continuous position; jittable, vmappable.

    field: (G0, G1) float (float16 pool fields are fine), inf where blocked.  xy: (2,) metres.
    Bilinear interpolation between the four surrounding cell centres, skipping inf corners and
    renormalising the remaining weights; when no finite corner has weight, the value of the
    nearest finite cell among the 5×5 around xy's cell; inf if there is none (off the grid or deep
    inside an obstacle).  Returns () float32.
    """
    field = jnp.asarray(field).astype(jnp.float32)
    xy = jnp.asarray(xy, jnp.float32)
    g0, g1 = field.shape
    u = xy / GRID_CELL - 0.5
    base = jnp.floor(u).astype(jnp.int32)
    frac = u - base
    offsets = jnp.array([(0, 0), (1, 0), (0, 1), (1, 1)], jnp.int32)
    cells = base + offsets
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < g0) & (cells[:, 1] >= 0) & (cells[:, 1] < g1)
    values = field[jnp.clip(cells[:, 0], 0, g0 - 1), jnp.clip(cells[:, 1], 0, g1 - 1)]
    finite = inside & jnp.isfinite(values)
    weights = jnp.prod(jnp.where(offsets == 1, frac, 1.0 - frac), axis=-1)
    weights = jnp.where(finite, weights, 0.0)
    total = jnp.sum(weights)
    blended = jnp.sum(jnp.where(finite, weights * values, 0.0)) / jnp.maximum(total, 1e-12)
    return jnp.where(total > 0.0, blended, _nearest_finite_cell(field, xy))


# -- the shortest-path expert -------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Settings of the shortest-path follower (`expert_action`).

    stop_radius: STOP when the geodesic distance is below it.  The reference's 0.5 m against a
      1 m success radius labels every state 0.5–1 m from the goal FORWARD although STOP would
      succeed there; `expert_for` sets it to the success radius − STOP_MARGIN.
    forward_step: metres of a forward move (the landing point scored per heading); keep it
      equal to the motion's forward step.
    num_headings: absolute headings scored, evenly spaced over 360°.
    heading_tolerance_deg: forward when the yaw is within this of the best heading.  Slightly
      more than half the 10° turn, so turns of 10–12° (actuation noise) cannot jump over the window.
    path_samples: points checked along each candidate forward move.
    wall_penalty: metres added to a move that passes a point not surrounded by four free cells
      (hugging a wall), so the expert keeps its body off obstacles where it can.
    cone_penalty: metres added to a heading whose neighbours within heading_tolerance are not
      all clear (a gap narrower than the turn step, which the agent may not be able to face).
    forward_slack: also go forward when the move ahead costs at most this much more than the
      best heading (saves turns that would gain almost nothing).
    """

    stop_radius: float = 0.5
    forward_step: float = 0.25
    num_headings: int = 72
    heading_tolerance_deg: float = 6.0
    path_samples: int = 5
    wall_penalty: float = 0.05
    cone_penalty: float = 0.05
    forward_slack: float = 0.01

    def __post_init__(self):
        if self.stop_radius <= 0 or self.forward_step <= 0:
            raise ValueError("expert.stop_radius and expert.forward_step must be positive")
        if self.num_headings < 36:
            raise ValueError(f"expert.num_headings must be at least 36, got {self.num_headings}")
        if not 0 < self.heading_tolerance_deg <= 45:
            raise ValueError(f"expert.heading_tolerance_deg must be in (0, 45] (about 0.6 of the turn step), "
                             f"got {self.heading_tolerance_deg}")
        if self.path_samples < 1:
            raise ValueError(f"expert.path_samples must be at least 1, got {self.path_samples}")
        for name in ("wall_penalty", "cone_penalty", "forward_slack"):
            if getattr(self, name) < 0:
                raise ValueError(f"expert.{name} must be non-negative, got {getattr(self, name)}")


def expert_for(success_distance: float, margin: float = STOP_MARGIN, **overrides) -> ExpertConfig:
    """The expert of an env whose STOP succeeds within `success_distance` metres: it stops once
    the geodesic distance is below success_distance − margin (0.8 m for the default 1 m and 0.2 m)."""
    if success_distance <= margin:
        raise ValueError(f"success_distance must exceed the expert's STOP margin {margin} m, got {success_distance}")
    return ExpertConfig(**{"stop_radius": success_distance - margin, **overrides})


def _cell_finite(field: jnp.ndarray, cells: jnp.ndarray) -> jnp.ndarray:
    """(...,) bool: cells (..., 2) lie on the grid and hold a finite distance."""
    g0, g1 = field.shape
    inside = (cells[..., 0] >= 0) & (cells[..., 0] < g0) & (cells[..., 1] >= 0) & (cells[..., 1] < g1)
    values = field[jnp.clip(cells[..., 0], 0, g0 - 1), jnp.clip(cells[..., 1], 0, g1 - 1)]
    return inside & jnp.isfinite(values)


def _moves(xy: jnp.ndarray, theta: jnp.ndarray, cfg: ExpertConfig) -> jnp.ndarray:
    """(h, s, 2) sample points along forward moves from `xy` (2,) at headings `theta` (h,)."""
    unit = jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)
    t = jnp.arange(1, cfg.path_samples + 1, dtype=jnp.float32) * (cfg.forward_step / cfg.path_samples)
    return xy + unit[:, None, :] * t[None, :, None]


def _move_is_clear(field: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """(h,) bool: every sample point (h, s, 2) of each move lies in a free (finite) cell."""
    return jnp.all(_cell_finite(field, jnp.floor(points / GRID_CELL).astype(jnp.int32)), axis=-1)


def _move_is_roomy(field: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """(h,) bool: every sample point's four bilinear corner cells are free (body off the walls)."""
    base = jnp.floor(points / GRID_CELL - 0.5).astype(jnp.int32)
    corners = base[..., None, :] + jnp.array([(0, 0), (1, 0), (0, 1), (1, 1)], jnp.int32)
    return jnp.all(_cell_finite(field, corners), axis=(-2, -1))


def _cone_is_clear(clear: jnp.ndarray, cfg: ExpertConfig) -> jnp.ndarray:
    """(h,) bool: the moves within heading_tolerance on both sides of each heading are clear."""
    reach = math.ceil(cfg.heading_tolerance_deg / (360.0 / cfg.num_headings))
    cone = clear
    for k in range(1, reach + 1):
        cone = cone & jnp.roll(clear, k) & jnp.roll(clear, -k)
    return cone


def _wrap(angle):
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _move_costs(field: jnp.ndarray, xy: jnp.ndarray, theta: jnp.ndarray, cfg: ExpertConfig):
    """For forward moves from xy (2,) along headings theta (h,): (h,) cost = `distance_at` the
    landing point + wall_penalty if the move hugs a wall, and (h,) bool the move is clear."""
    points = _moves(xy, theta, cfg)
    landing = jax.vmap(distance_at, in_axes=(None, 0))(field, points[:, -1])
    cost = landing + jnp.where(_move_is_roomy(field, points), 0.0, cfg.wall_penalty)
    return cost, _move_is_clear(field, points)


def heading_scores(field, pose, cfg: ExpertConfig = ExpertConfig()) -> jnp.ndarray:
    """(H,) cost of moving forward along absolute heading 2πk/H (k = 0..H-1) from pose (3,).

    `_move_costs` + cone_penalty where a neighbour heading within the tolerance is blocked;
    inf for blocked moves (unless every move is blocked: then the bare costs); + 1e-4 per radian
    away from the current yaw, so exact ties go to the heading needing less turning.
    """
    field = jnp.asarray(field).astype(jnp.float32)
    pose = jnp.asarray(pose, jnp.float32)
    theta = jnp.arange(cfg.num_headings, dtype=jnp.float32) * jnp.float32(2 * math.pi / cfg.num_headings)
    cost, clear = _move_costs(field, pose[:2], theta, cfg)
    cost = cost + jnp.where(_cone_is_clear(clear, cfg), 0.0, cfg.cone_penalty)
    usable = clear | ~jnp.any(clear)
    return jnp.where(usable, cost, jnp.inf) + 1e-4 * jnp.abs(_wrap(theta - pose[2]))


def best_heading_offset(field, pose, cfg: ExpertConfig = ExpertConfig()) -> jnp.ndarray:
    """() radians in [-π, π): the expert's best heading (argmin of `heading_scores`) minus the yaw
    of pose (3,); positive is to the left.  The direction the shortest path leaves in, relative to
    where the agent faces (the label of the bearing auxiliary task)."""
    pose = jnp.asarray(pose, jnp.float32)
    return _heading_offset(jnp.argmin(heading_scores(field, pose, cfg)), pose[2], cfg)


def _heading_offset(best, yaw, cfg: ExpertConfig):
    """Absolute heading index `best` (of cfg.num_headings) minus `yaw`, wrapped to [-π, π)."""
    return _wrap(best.astype(jnp.float32) * jnp.float32(2 * math.pi / cfg.num_headings) - yaw)


def expert_action(field, pose, cfg: ExpertConfig = ExpertConfig()) -> jnp.ndarray:
    """The shortest-path follower's action: () int32 in {0 STOP, 1 forward, 2 left, 3 right}.

    field: (G0, G1) distance field of the current goal (metres, inf blocked).  pose: (3,)
    [x, y, yaw] (yaw in radians, left turns increase it).  STOP once `distance_at` < stop_radius.
    Otherwise the best heading is the argmin of `heading_scores` (the steepest descent of the
    field one forward step ahead, over absolute headings).  Forward when the move ahead is clear
    and either the yaw is within heading_tolerance of the best heading or the move ahead costs at
    most forward_slack more; else turn toward the best heading the shorter way.  At a fixed
    position the best heading does not depend on the yaw (up to exact ties), so turns converge on
    it instead of oscillating.  Jittable, vmappable.
    """
    pose = jnp.asarray(pose, jnp.float32)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) [x, y, yaw], got {pose.shape}; vmap for a batch")
    field = jnp.asarray(field).astype(jnp.float32)
    score = heading_scores(field, pose, cfg)
    best = jnp.argmin(score)
    offset = _heading_offset(best, pose[2], cfg)
    ahead_cost, ahead_clear = _move_costs(field, pose[:2], pose[2:], cfg)
    aligned = jnp.abs(offset) <= jnp.float32(math.radians(cfg.heading_tolerance_deg))
    cheap = ahead_cost[0] <= score[best] + cfg.forward_slack
    forward = ahead_clear[0] & (aligned | cheap)
    action = jnp.where(forward, FORWARD, jnp.where(offset > 0, LEFT, RIGHT))
    return jnp.where(distance_at(field, pose[:2]) < cfg.stop_radius, STOP, action).astype(jnp.int32)
