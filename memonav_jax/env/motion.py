"""Discrete actions through MJX physics: STOP, forward, turn left, turn right, optional noise.

A forward move runs the agent through `mjx.step` so it slides along walls and never ends inside
an obstacle; turns only change the yaw (the agent is rotationally symmetric).  The pose
``[x, y, yaw]`` is the whole state: every call builds fresh physics data from it.

How a forward move is made exact in free space and safe at walls (the physics model is a
private, per-call edit of the scene model; the renderer's model is untouched):

* Obstacles become prisms and the agent a disc.  Every box that reaches the agent's height band
  ``(0, AGENT_HEIGHT)`` is extruded vertically far beyond the agent, every other box is parked,
  and the agent's capsule collides as a sphere at its centre.  Physics is then the 2-D problem
  of `penetration` and the occupancy grid.  This also avoids two gaps of MJX's capsule–box
  collider: near a vertical box edge it can prefer a face contact and clip it away, and at the
  corner of a box whose top lies within the capsule's height it can pick a top edge; both
  report no contact and let the agent walk into the box.
* Only the nearest boxes.  The physics holds the `MotionConfig.nearest_boxes` obstacle prisms
  nearest to the agent at the start of the move (a small template of that many box slots), so
  collision cost does not grow with the scene's box count; all of them with None.
* A contact skin at least one substep thick.  MJX's box colliders report contacts only while
  shapes overlap (geom margins are ignored), so the sphere is inflated by `contact_skin`
  (`occupancy.CONTACT_SKIN`, 9.75 cm), at least one substep's displacement plus 5 mm: contacts
  appear before the true disc can touch.  The occupancy grid uses the same inflated radius
  (`occupancy.NAVIGATION_RADIUS`), so a gap the grid calls free is one the sphere fits through;
  a narrower gap would put both sides inside the skin and wedge the agent.
* Velocity-level contacts.  Direct solver parameters make an active contact, within one
  substep, cancel all but `contact_leak` of the approach velocity and push the sphere out of
  the skin by `contact_restoring` of its overlap; the damping is calibrated for MJX's soft
  constraint, so nothing bounces.  All contacts active in a substep are solved together, so the
  agent slides along a wall (contacts are frictionless) and stops in a wedge.  The restoring
  push keeps the soft solve from letting the agent creep into a narrow wedge; the leak makes
  an agent held against a wall rest inside the skin rather than at its edge, where the contact
  would switch on and off.  The commanded velocity is set again at every substep.

So a move is exact while no obstacle comes within the skin; the disc never comes closer than
``contact_skin - substep`` (at least 5 mm) to an obstacle; an agent walking into a wall stops
between that and the skin short of it, and while held there settles ``leak / restoring`` of a
substep inside the skin (about 8 cm from the wall with the defaults).

Actuation noise (``MotionConfig.noise``) is Gaussian: a simplification of the reference's
Gaussian-mixture models (REFERENCE.md §2), with their means and standard deviations.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from memonav_jax.env import mjx_model
from memonav_jax.env.mjx_import import mjx
from memonav_jax.env.scenes.occupancy import AGENT_HEIGHT, AGENT_RADIUS, CONTACT_SKIN
from memonav_jax.env.scenes.scene import FIRST_OBJECT_SLOT, PARKED_Z, Scene

STOP, FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
NUM_ACTIONS = 4
PRISM_HALF_HEIGHT = 2.0  # metres: prism edges stay far above and below the agent
SKIN_SLACK_M = 0.005  # contact skin beyond one substep's displacement
FAR = 1e6  # distance reported for boxes that cannot block the agent


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    """Settings of the discrete actions.

    forward_m / turn_deg: nominal forward step (metres) and turn (degrees), used without noise.
    substeps: physics steps per forward action; each costs one `mjx.step`.  One substep's
      displacement (noise included) plus 5 mm must fit in the fixed contact skin
      (`occupancy.CONTACT_SKIN`), which the occupancy grid also uses.
    contact_impedance: constant solver impedance ``d`` of agent–obstacle contacts, in (0, 1);
      the closer to 1 the less a narrow wedge of two contacts lets the agent creep in, but
      above ~0.999 float32 solves lose accuracy (the contact gets too stiff).
    contact_restoring: fraction of its overlap with the skin by which a contact pushes the
      agent back out per substep; bounds any creep into wedges.
    contact_leak: fraction of the approach velocity a contact lets through per substep.  With
      the restoring push it makes an agent held against a wall rest ``leak / restoring`` of a
      substep inside the skin, away from the skin's edge where the contact would flicker.
    nearest_boxes: how many obstacle boxes, the nearest to the agent at the start of a move,
      the physics holds (collision cost grows with it); None holds all of the model's geoms,
      which a user's MJCF scene with non-box obstacles needs.  Boxes beyond the nearest this
      many are ignored for the move: keep it above the number of boxes that can lie within
      ``forward + skin`` (about 0.35 m) of the agent's disc.
    noise: sample actuation noise.  Then a forward step is ``noise_forward_mean_m`` ±
      ``noise_forward_std_m`` ahead and ``noise_lateral_mean_m`` ± ``noise_lateral_std_m`` to the
      left, and turns are ``noise_left_mean_deg`` ± ``noise_left_std_deg`` (left) and
      ``noise_right_mean_deg`` ± ``noise_right_std_deg`` (right); all Gaussian.
    """

    forward_m: float = 0.25
    turn_deg: float = 10.0
    substeps: int = 3
    contact_impedance: float = 0.999
    contact_restoring: float = 0.05
    contact_leak: float = 0.01
    nearest_boxes: int | None = 8
    noise: bool = False
    noise_forward_mean_m: float = 0.245
    noise_forward_std_m: float = 0.004
    noise_lateral_mean_m: float = 0.002
    noise_lateral_std_m: float = 0.002
    noise_left_mean_deg: float = 11.3
    noise_left_std_deg: float = 0.3
    noise_right_mean_deg: float = 11.1
    noise_right_std_deg: float = 0.5

    def __post_init__(self):
        _require(self.forward_m > 0, f"forward_m must be positive, got {self.forward_m}")
        _require(0 < self.turn_deg < 180, f"turn_deg must be in (0, 180), got {self.turn_deg}")
        _require(isinstance(self.substeps, int) and self.substeps >= 1,
                 f"substeps must be an int >= 1, got {self.substeps!r}")
        _require(0 < self.contact_impedance < 1,
                 f"contact_impedance must be in (0, 1), got {self.contact_impedance}")
        _require(0 <= self.contact_restoring <= 1,
                 f"contact_restoring must be in [0, 1], got {self.contact_restoring}")
        _require(0 <= self.contact_leak < 1, f"contact_leak must be in [0, 1), got {self.contact_leak}")
        _require(self.nearest_boxes is None or (isinstance(self.nearest_boxes, int) and self.nearest_boxes >= 1),
                 f"nearest_boxes must be None (all boxes) or an int >= 1, got {self.nearest_boxes!r}")
        substep = self.largest_step_m() / self.substeps
        _require(substep + SKIN_SLACK_M <= CONTACT_SKIN,
                 f"one substep moves the agent {substep:.3f} m, more than the contact skin "
                 f"({CONTACT_SKIN} m, occupancy.CONTACT_SKIN) less {SKIN_SLACK_M} m allows; raise substeps to at "
                 f"least {math.ceil(self.largest_step_m() / (CONTACT_SKIN - SKIN_SLACK_M))} or shorten the step")
        stds = {k: v for k, v in dataclasses.asdict(self).items() if k.endswith("_std_m") or k.endswith("_std_deg")}
        for name, value in stds.items():
            _require(value >= 0, f"{name} must be >= 0, got {value}")

    def largest_step_m(self) -> float:
        """An upper bound on one forward step's length (metres), noise included (4 std)."""
        if not self.noise:
            return self.forward_m
        ahead = abs(self.noise_forward_mean_m) + 4 * self.noise_forward_std_m
        aside = abs(self.noise_lateral_mean_m) + 4 * self.noise_lateral_std_m
        return math.hypot(ahead, aside)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def default_config() -> MotionConfig:
    """The nominal, noise-free actions of the paper: 0.25 m forward, 10° turns."""
    return MotionConfig()


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Angles (...) in radians wrapped to (−π, π]; angles already in range are returned as is."""
    in_range = (angle > -jnp.pi) & (angle <= jnp.pi)
    return jnp.where(in_range, angle, jnp.pi - jnp.mod(jnp.pi - angle, 2 * jnp.pi))


def action_delta(action: jax.Array, key: jax.Array, cfg: MotionConfig) -> jax.Array:
    """(3,) commanded [ahead m, left m, yaw rad] of one action () int32 in the agent's frame.

    Actions outside 0..NUM_ACTIONS-1 act as STOP.  `key` is used only when ``cfg.noise``.
    """
    if cfg.noise:
        z = jax.random.normal(key, (3,))
        ahead = cfg.noise_forward_mean_m + cfg.noise_forward_std_m * z[0]
        left = cfg.noise_lateral_mean_m + cfg.noise_lateral_std_m * z[1]
        turn_left = jnp.deg2rad(cfg.noise_left_mean_deg + cfg.noise_left_std_deg * z[2])
        turn_right = jnp.deg2rad(cfg.noise_right_mean_deg + cfg.noise_right_std_deg * z[2])
    else:
        ahead, left = jnp.float32(cfg.forward_m), jnp.float32(0.0)
        turn_left = turn_right = jnp.deg2rad(jnp.float32(cfg.turn_deg))
    zero = jnp.zeros_like(ahead)
    table = jnp.stack([
        jnp.stack([zero, zero, zero]),
        jnp.stack([ahead, left, zero]),
        jnp.stack([zero, zero, turn_left]),
        jnp.stack([zero, zero, -turn_right]),
    ]).astype(jnp.float32)
    valid = (action >= 0) & (action < NUM_ACTIONS)
    return table[jnp.where(valid, action, STOP)]


def obstacle_prisms(model: mjx.Model) -> mjx.Model:
    """`model` with its boxes turned into the physics obstacles of `move`.

    A box that reaches the agent's height band (top > 0, bottom < AGENT_HEIGHT) keeps its
    footprint and becomes a prism centred on the band, PRISM_HALF_HEIGHT high on each side;
    every other box (parked slots, boxes above the agent) is moved to PARKED_Z.  Boxes are
    those of the world body that the agent collides with, rotated about z only (as in `Scene`).
    """
    boxes = _box_ids(model)
    pos, size = model.geom_pos[boxes], model.geom_size[boxes]
    blocks = (pos[:, 2] + size[:, 2] > 0.0) & (pos[:, 2] - size[:, 2] < AGENT_HEIGHT)
    prism_pos = pos.at[:, 2].set(jnp.where(blocks, AGENT_HEIGHT / 2, PARKED_Z))
    prism_size = size.at[:, 2].set(jnp.where(blocks, PRISM_HALF_HEIGHT, size[:, 2]))
    return _set_boxes(model, boxes, prism_pos, model.geom_quat[boxes], prism_size)


def nearest_prisms(prisms: mjx.Model, xy: jax.Array, count: int) -> mjx.Model:
    """A small physics model holding the `count` colliding prisms of `prisms` nearest to `xy` (2,).

    `prisms` comes from `obstacle_prisms`.  The small model is `mjx_model`'s template with
    ``count`` box slots (cached per size and solver iterations) and the timestep of `prisms`;
    nearness is the 2-D distance from `xy` to each prism's yawed footprint (parked boxes last).
    """
    boxes = _box_ids(prisms)
    pos, quat, size = prisms.geom_pos[boxes], prisms.geom_quat[boxes], prisms.geom_size[boxes]
    yaw = 2.0 * jnp.arctan2(quat[:, 3], quat[:, 0])
    distance = _footprint_distances(xy, pos[:, :2], size[:, :2], yaw)
    distance = jnp.where(pos[:, 2] > PARKED_Z / 2, distance, FAR)
    nearest = jax.lax.top_k(-distance, count)[1]
    small = _small_template(count, prisms.opt.iterations, prisms.opt.ls_iterations)
    small = small.replace(opt=small.opt.replace(timestep=prisms.opt.timestep))
    return _set_boxes(small, _box_ids(small), pos[nearest], quat[nearest], size[nearest])


def _box_ids(model: mjx.Model) -> np.ndarray:
    """Static indices of the boxes the agent can collide with."""
    colliding = (np.asarray(model.geom_conaffinity) != 0) & (np.asarray(model.geom_bodyid) == 0)
    return np.nonzero(colliding & (np.asarray(model.geom_type) == mujoco.mjtGeom.mjGEOM_BOX))[0]


def _set_boxes(model: mjx.Model, boxes: np.ndarray, pos, quat, size) -> mjx.Model:
    return model.replace(
        geom_pos=model.geom_pos.at[boxes].set(pos),
        geom_quat=model.geom_quat.at[boxes].set(quat),
        geom_size=model.geom_size.at[boxes].set(size),
        geom_rbound=model.geom_rbound.at[boxes].set(jnp.linalg.norm(size, axis=-1)),
        geom_aabb=model.geom_aabb.at[boxes, 3:].set(size),
    )


@functools.lru_cache(maxsize=None)
def _small_template(count: int, iterations: int, ls_iterations: int) -> mjx.Model:
    physics = mjx_model.PhysicsOptions(iterations=iterations, ls_iterations=ls_iterations)
    with jax.ensure_compile_time_eval():  # concrete arrays even when first called under jit
        return mjx_model.put_template(count + FIRST_OBJECT_SLOT, physics)[1]


def sphere_agent(model: mjx.Model, radius: jax.Array) -> mjx.Model:
    """`model` with the agent's capsule colliding as a sphere of `radius` at the capsule centre."""
    geom_type = np.asarray(model.geom_type).copy()
    agent = _agent_geoms(model)
    geom_type[agent] = mujoco.mjtGeom.mjGEOM_SPHERE
    return model.replace(geom_type=geom_type, geom_size=model.geom_size.at[agent, 0].set(radius),
                         geom_rbound=model.geom_rbound.at[agent].set(radius))


def _agent_geoms(model: mjx.Model) -> np.ndarray:
    """Static indices of the agent's capsule geoms (capsules on a body other than the world)."""
    capsule = np.asarray(model.geom_type) == mujoco.mjtGeom.mjGEOM_CAPSULE
    return np.nonzero(capsule & (np.asarray(model.geom_bodyid) != 0))[0]


def velocity_contacts(model: mjx.Model, impedance: float, restoring: float, leak: float) -> mjx.Model:
    """`model` whose contacts, per timestep ``h``, cancel all but the fraction `leak` of the
    agent's approach velocity and push it out of the skin by the fraction `restoring` of the
    overlap.

    MJX's soft contact achieves the fraction ``d_eff = 1 / (1 + (1 - d) / d * invweight0 *
    mass)`` of what the solver asks for, for the agent body on slide joints (constant impedance
    ``d``, solimp ``(d, d, ...)``).  Direct solref then sets damping ``b = (1 - leak) / (d_eff h)``
    and stiffness ``k = restoring / (d_eff h²)`` (MJX divides solref by ``d`` and ``d²``).
    """
    agent_body = _agent_body(model)
    h = model.opt.timestep
    inverse_mass = model.body_invweight0[agent_body, 0] * model.body_mass[agent_body]
    d_eff = 1.0 / (1.0 + (1.0 - impedance) / impedance * inverse_mass)
    solref = jnp.stack([-impedance**2 * restoring / (d_eff * h * h), -impedance * (1.0 - leak) / (d_eff * h)])
    solimp = jnp.array([impedance, impedance, 0.001, 0.5, 2.0])
    ngeom = model.geom_solref.shape[0]
    return model.replace(
        geom_solref=jnp.broadcast_to(solref, (ngeom, 2)).astype(model.geom_solref.dtype),
        geom_solimp=jnp.broadcast_to(solimp, (ngeom, 5)).astype(model.geom_solimp.dtype),
    )


def _agent_body(model: mjx.Model) -> int:
    """Index of the one body that carries joints (the agent)."""
    bodies = np.unique(np.asarray(model.jnt_bodyid))
    if len(bodies) != 1:
        raise ValueError(f"move needs exactly one jointed body (the agent); the model has joints on bodies {bodies}")
    return int(bodies[0])


def contact_skin(cfg: MotionConfig) -> float:
    """Metres by which the agent's collision sphere is inflated: `occupancy.CONTACT_SKIN`, the
    clearance the occupancy grid adds to the agent's radius (`cfg` is validated to fit in it)."""
    del cfg
    return CONTACT_SKIN


def physics_model(model: mjx.Model, pose: jax.Array, cfg: MotionConfig) -> mjx.Model:
    """The model `translate` steps from `pose` (3,): obstacle prisms (only the
    ``cfg.nearest_boxes`` nearest, if set), the inflated sphere agent, velocity contacts."""
    agent = _agent_geoms(model)
    if agent.size != 1:
        raise ValueError(f"move needs exactly one agent capsule (mjx_model.add_agent); the model has {agent.size}")
    radius = model.geom_size[agent[0], 0] + contact_skin(cfg)
    physics = obstacle_prisms(model)
    if cfg.nearest_boxes is not None and cfg.nearest_boxes < _box_ids(physics).size:
        physics = nearest_prisms(physics, pose[:2], cfg.nearest_boxes)
    physics = sphere_agent(physics, radius)
    return velocity_contacts(physics, cfg.contact_impedance, cfg.contact_restoring, cfg.contact_leak)


def translate(model: mjx.Model, pose: jax.Array, displacement: jax.Array, cfg: MotionConfig) -> jax.Array:
    """(2,) agent position after trying to move by `displacement` (2,) from `pose` (3,).

    Runs ``cfg.substeps`` steps of `physics_model` at the velocity that covers the displacement.
    """
    physics = physics_model(model, pose, cfg)
    h = physics.opt.timestep
    velocity = jnp.concatenate([displacement / (cfg.substeps * h), jnp.zeros((1,), displacement.dtype)])

    def substep(data, _):
        return mjx.step(physics, data.replace(qvel=velocity)), None

    data = mjx.make_data(physics).replace(qpos=pose)
    data, _ = jax.lax.scan(substep, data, None, length=cfg.substeps)
    return data.qpos[:2]


def move(model: mjx.Model, pose: jax.Array, action: jax.Array, key: jax.Array,
         cfg: MotionConfig = MotionConfig()) -> jax.Array:
    """(3,) pose [x, y, yaw] after one discrete action.

    model: the scene's `mjx.Model` (from `mjx_model.scene_model`; agent on slide x, slide y,
      hinge yaw).  pose: (3,) float32 [x m, y m, yaw rad].  action: () int32, STOP (0),
      FORWARD (1), TURN_LEFT (2, +yaw), TURN_RIGHT (3); others act as STOP.  key: PRNG key,
      used only with ``cfg.noise``.  Yaw is returned wrapped to (−π, π].  Jittable with ``cfg``
      static (``jax.jit(move, static_argnames="cfg")``) and vmappable, also over a batched
      model (see `move_batch`).
    """
    pose = jnp.asarray(pose, jnp.float32)
    _check_inputs(model, pose)
    delta = action_delta(action, key, cfg)
    cos, sin = jnp.cos(pose[2]), jnp.sin(pose[2])
    displacement = jnp.stack([cos * delta[0] - sin * delta[1], sin * delta[0] + cos * delta[1]])
    moved = translate(model, pose, displacement, cfg)
    # a non-finite solve (never seen on CPU) leaves the agent where it was rather than poisoning the run
    moved = jnp.where(jnp.all(jnp.isfinite(moved)), moved, pose[:2])
    xy = jnp.where(action == FORWARD, moved, pose[:2])
    yaw = wrap_angle(pose[2] + delta[2])
    return jnp.concatenate([xy, yaw[None]])


def move_batch(model: mjx.Model, poses: jax.Array, actions: jax.Array, keys: jax.Array,
               cfg: MotionConfig = MotionConfig()) -> jax.Array:
    """(N, 3) poses after one action per env: `move` vmapped over N envs.

    model: a batched model from `mjx_model.batched_scene_model` (every array field with a
    leading N) or a single scene's model (shared by all envs).  poses (N, 3), actions (N,) int32,
    keys (N, 2) or (N,) typed PRNG keys.
    """
    axes = 0 if model.geom_pos.ndim == 3 else None
    return jax.vmap(move, in_axes=(axes, 0, 0, 0, None))(model, poses, actions, keys, cfg)


def _check_inputs(model: mjx.Model, pose: jax.Array) -> None:
    if model.nq != 3:
        raise ValueError(f"move needs the agent's planar joints (nq == 3: slide x, slide y, hinge yaw); the model has "
                         f"nq == {model.nq}. Build it with mjx_model.build_template / scene_model.")
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) [x, y, yaw], got {pose.shape}; vmap move (or use move_batch) "
                         f"for batches")


def box_footprint_distances(scene: Scene, xy: jax.Array) -> jax.Array:
    """(B,) signed 2-D distance (metres) from point `xy` (2,) to each box's yawed footprint.

    Negative inside a footprint.  Boxes that cannot block the agent (invalid, floor and ceiling
    slots, or not reaching the height band (0, AGENT_HEIGHT)) get FAR.
    """
    center = jnp.asarray(scene.box_center, jnp.float32)
    half = jnp.asarray(scene.box_half, jnp.float32)
    distance = _footprint_distances(xy, center[:, :2], half[:, :2], jnp.asarray(scene.box_yaw, jnp.float32))
    in_band = (center[:, 2] + half[:, 2] > 0.0) & (center[:, 2] - half[:, 2] < AGENT_HEIGHT)
    obstacle = jnp.asarray(scene.box_valid) & in_band & (jnp.arange(center.shape[0]) >= FIRST_OBJECT_SLOT)
    return jnp.where(obstacle, distance, FAR)


def _footprint_distances(xy, center, half, yaw):
    """(B,) signed distance from `xy` (2,) to rectangles of `center` (B, 2), `half` (B, 2), `yaw` (B,)."""
    dx, dy = xy[0] - center[:, 0], xy[1] - center[:, 1]
    local_x = jnp.cos(yaw) * dx + jnp.sin(yaw) * dy
    local_y = -jnp.sin(yaw) * dx + jnp.cos(yaw) * dy
    qx, qy = jnp.abs(local_x) - half[:, 0], jnp.abs(local_y) - half[:, 1]
    outside = jnp.hypot(jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0))
    return outside + jnp.minimum(jnp.maximum(qx, qy), 0.0)


def penetration(scene: Scene, pose: jax.Array) -> jax.Array:
    """() float32 signed distance from the agent's capsule at `pose` (3,) to the nearest obstacle.

    The capsule is a vertical cylinder of AGENT_RADIUS in 2-D; negative means inside an
    obstacle.  Obstacles are as in `box_footprint_distances` (the same rule as the occupancy
    grid).  Vmap it for batches.
    """
    pose = jnp.asarray(pose, jnp.float32)
    return jnp.min(box_footprint_distances(scene, pose[:2])) - AGENT_RADIUS
