"""A user's own MJCF scene: load it, add our agent, and compute its navigable grid.

The scene must stand on the floor z = 0 and lie within ``[0, 16] × [0, 16]`` metres (the grid
of `scene.GRID_SIZE` cells of `scene.GRID_CELL` m; cell (i, j) has its centre at
``((i + 0.5) * GRID_CELL, (j + 0.5) * GRID_CELL)``).  `load_mjcf_scene` adds the agent of
`mjx_model` (capsule of radius 0.18 m, top at 0.88 m, planar joints "x", "y", "yaw") and, if the
model has no material, one material (`mjx.ray` in mujoco-mjx 3.17 fails without one).

Occupancy is found by collision checks on the CPU model: the agent is put at each cell centre
and a cell is blocked when any contact of the agent has ``dist < 0``.  For these checks the
capsule is lifted by `FLOOR_CLEARANCE`, so resting on the floor (a plane or a box whose top is
z = 0) is not a contact.  The navigable region is the largest 4-connected unblocked component
that does not touch the grid border (the inside of the user's walls); if every component
touches the border (an open scene), the largest of all.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from scipy import ndimage

from memonav_jax.env import mjx_model
from memonav_jax.env.scenes.occupancy import AGENT_HEIGHT, AGENT_RADIUS, navigable_region
from memonav_jax.env.scenes.scene import GRID_SIZE, cell_centers

FLOOR_CLEARANCE = 0.02  # metres the capsule is lifted during occupancy checks
AGENT_MATERIAL = "memonav_surface"
_AGENT_NAMES = (("body", mjx_model.AGENT_BODY), ("geom", mjx_model.AGENT_GEOM),
                ("joint", "x"), ("joint", "y"), ("joint", "yaw"))


def _read_spec(path: Path) -> mujoco.MjSpec:
    if not path.is_file():
        raise FileNotFoundError(f"MJCF scene file not found: {path}")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except (ValueError, mujoco.FatalError) as err:
        raise ValueError(f"could not parse the MJCF scene {path}: {err}") from err


def _check_free_names(spec: mujoco.MjSpec, path: Path) -> None:
    """The agent's names must not already be taken in the user's model."""
    for kind, name in _AGENT_NAMES:
        if getattr(spec, kind)(name) is not None:
            raise ValueError(f"the MJCF scene {path} already has a {kind} named {name!r}, which the agent needs; "
                             "rename it in the file")


def add_agent_to_spec(spec: mujoco.MjSpec, agent_radius: float = AGENT_RADIUS,
                      agent_height: float = AGENT_HEIGHT) -> None:
    """Adds the agent (and a material when the spec has none) to a user's spec, in place."""
    material = None
    if len(spec.materials) == 0:
        spec.add_material(name=AGENT_MATERIAL)
        material = AGENT_MATERIAL
    mjx_model.add_agent(spec.worldbody, agent_radius, agent_height, margin=0.0, material=material)


def load_mjcf_scene(path, agent_radius: float = AGENT_RADIUS, agent_height: float = AGENT_HEIGHT,
                    grid_size: int = GRID_SIZE) -> tuple[mujoco.MjModel, np.ndarray]:
    """The user's MJCF scene with our agent, and its navigable grid.

    Returns: (model: `mujoco.MjModel` with the agent body `mjx_model.AGENT_BODY`,
      free: (grid_size, grid_size) bool agent-centre cells, one connected region).
    Raises FileNotFoundError for a missing file, ValueError for one MuJoCo cannot load or that
    already uses the agent's names.
    """
    path = Path(path).expanduser()
    if agent_radius <= 0 or agent_height < 2 * agent_radius:
        raise ValueError(f"need agent_radius > 0 and agent_height >= 2 * agent_radius, "
                         f"got {agent_radius}, {agent_height}")
    spec = _read_spec(path)
    _check_free_names(spec, path)
    add_agent_to_spec(spec, agent_radius, agent_height)
    try:
        model = spec.compile()
    except ValueError as err:
        raise ValueError(f"could not compile the MJCF scene {path} with the agent added: {err}") from err
    return model, mjcf_free_grid(model, grid_size)


def blocked_by_collision(model: mujoco.MjModel, grid_size: int = GRID_SIZE) -> np.ndarray:
    """(G, G) bool: cells where the agent (lifted by FLOOR_CLEARANCE) penetrates any geom.

    `model` must hold the agent of `mjx_model.add_agent`; it is not modified.
    """
    m = model.__copy__()
    body = mjx_model.agent_body_id(m)
    geom = mjx_model.agent_geom_id(m)
    m.body_pos[body, 2] += FLOOR_CLEARANCE
    d = mujoco.MjData(m)
    qx = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "x")]
    qy = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "y")]
    xs = cell_centers(grid_size)
    blocked = np.zeros((grid_size, grid_size), bool)
    for i, x in enumerate(xs):  # a host-side, once-per-scene scan: MuJoCo's CPU collision is per pose
        for j, y in enumerate(xs):
            d.qpos[qx], d.qpos[qy] = x, y
            mujoco.mj_fwdPosition(m, d)
            blocked[i, j] = _penetrates(d, geom)
    return blocked


def _penetrates(d: mujoco.MjData, geom: int) -> bool:
    if d.ncon == 0:
        return False
    con = d.contact  # the d.ncon active contacts
    involved = (con.geom[:, 0] == geom) | (con.geom[:, 1] == geom)
    return bool(np.any(involved & (con.dist < 0.0)))


def enclosed_region(blocked: np.ndarray) -> np.ndarray:
    """(G, G) bool: the largest unblocked 4-connected component not touching the grid border,
    or the largest of all when every one touches it."""
    labels, count = ndimage.label(~blocked)
    if count == 0:
        return np.zeros_like(blocked)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    sizes[0] = 0
    inner = sizes.copy()
    inner[border] = 0
    if inner.max() == 0:
        return navigable_region(blocked)
    return labels == int(np.argmax(inner))


def mjcf_free_grid(model: mujoco.MjModel, grid_size: int = GRID_SIZE) -> np.ndarray:
    """(G, G) bool navigable agent-centre cells of a model holding our agent (see module doc)."""
    return enclosed_region(blocked_by_collision(model, grid_size))
