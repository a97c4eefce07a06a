"""One MJX template model for every box scene, and the per-scene fields swapped into it.

The template holds `num_boxes` static box geoms in the world body (slot k of a `Scene` is geom
k) plus the agent: a body on planar joints (slide x, slide y, hinge yaw) carrying a capsule of
radius 0.18 m whose top is at 0.88 m, where the camera sits.  Only agent–box contacts exist
(boxes: contype 0 / conaffinity 1; agent: contype 1 / conaffinity 0; floor and ceiling collide
with nothing).  Gravity is off; the agent moves in the plane only.

`scene_model(template, scene)` returns the template with that scene's box poses, sizes and
colours; vmapped over a bank (`in_axes=(None, 0)`) it gives a batched model whose every env can
be in another scene.  A material is attached to all geoms because `mjx.ray` in mujoco-mjx 3.17
fails on a model without one.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from memonav_jax.env.mjx_import import mjx
from memonav_jax.env.scenes.occupancy import AGENT_HEIGHT, AGENT_RADIUS
from memonav_jax.env.scenes.scene import CEILING_SLOT, FLOOR_SLOT, PARKED_HALF, PARKED_Z, Scene

AGENT_BODY = "agent"
AGENT_GEOM = "agent_capsule"
CAMERA_HEIGHT = 0.88


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """Solver settings of the template (see docs/PERFORMANCE.md for their cost).

    timestep: seconds per physics substep.
    iterations / ls_iterations: constraint-solver and line-search iterations.  `motion` needs
      4: with 2 the solve of several simultaneous contacts (a wedge) lets the agent in.
    margin: contact detection distance (metres) around the agent capsule.  MJX's capsule- and
      sphere–box colliders ignore it (they report contacts only while shapes overlap), so
      `motion` inflates its collision sphere by a contact skin instead.
    """

    timestep: float = 0.05
    iterations: int = 4
    ls_iterations: int = 4
    margin: float = 0.0


def build_template(num_boxes: int, physics: PhysicsOptions = PhysicsOptions(),
                   agent_radius: float = AGENT_RADIUS, agent_height: float = AGENT_HEIGHT) -> mujoco.MjModel:
    """The CPU `MjModel` template: `num_boxes` parked boxes (geoms 0..num_boxes-1) and the agent."""
    if num_boxes < 3:
        raise ValueError(f"num_boxes must be at least 3 (floor, ceiling, one object), got {num_boxes}")
    spec = mujoco.MjSpec()
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.timestep = physics.timestep
    spec.option.iterations = physics.iterations
    spec.option.ls_iterations = physics.ls_iterations
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    # geom sizes change per scene after compilation, so the compile-time BVH would be stale
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    spec.add_material(name="surface")
    world = spec.worldbody
    for k in range(num_boxes):
        collides = k not in (FLOOR_SLOT, CEILING_SLOT)
        world.add_geom(
            name=f"box{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[PARKED_HALF] * 3,
            pos=[0.0, 0.0, PARKED_Z], rgba=[0.5, 0.5, 0.5, 1.0], material="surface",
            contype=0, conaffinity=1 if collides else 0, condim=1, friction=[0.0, 0.0, 0.0],
        )
    add_agent(world, agent_radius, agent_height, margin=physics.margin, material="surface")
    return spec.compile()


def add_agent(world, agent_radius: float = AGENT_RADIUS, agent_height: float = AGENT_HEIGHT,
              margin: float = 0.0, material: str | None = "surface"):
    """Adds the agent body to a spec's world body (in place) and returns it.

    The body `AGENT_BODY` has planar joints "x", "y" (slide) and "yaw" (hinge) and carries the
    capsule `AGENT_GEOM` of `agent_radius` standing on z = 0 with its top at `agent_height`
    (contype 1 / conaffinity 0: it touches whatever has conaffinity 1).  `material` names an
    existing material of the spec, or None for none.
    """
    agent = world.add_body(name=AGENT_BODY, pos=[0.0, 0.0, 0.0])
    agent.add_joint(name="x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], damping=0.0)
    agent.add_joint(name="y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], damping=0.0)
    agent.add_joint(name="yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], damping=0.0)
    half_length = agent_height / 2 - agent_radius
    geom = agent.add_geom(
        name=AGENT_GEOM, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[agent_radius, half_length, 0.0],
        pos=[0.0, 0.0, agent_height / 2], rgba=[0.9, 0.2, 0.2, 1.0],
        contype=1, conaffinity=0, condim=1, margin=margin, friction=[0.0, 0.0, 0.0], mass=10.0,
    )
    if material is not None:
        geom.material = material
    return agent


def box_quat(yaw):
    """(..., 4) wxyz quaternions for rotations of `yaw` (...) radians about +z."""
    half = 0.5 * yaw
    zeros = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), zeros, zeros, jnp.sin(half)], axis=-1)


def scene_model(template: mjx.Model, scene: Scene) -> mjx.Model:
    """The template with the box geoms of `scene` (one scene; vmap it for a bank).

    Geom pose, size, colour, bounding radius and AABB are replaced for geoms 0..B-1; the agent
    geom keeps its template values.
    """
    b = scene.box_valid.shape[-1]
    rgba = jnp.concatenate([jnp.asarray(scene.box_rgb, jnp.float32), jnp.ones((b, 1), jnp.float32)], axis=-1)
    half = jnp.asarray(scene.box_half, jnp.float32)
    aabb = jnp.concatenate([jnp.zeros_like(half), half], axis=-1)
    return template.replace(
        geom_pos=template.geom_pos.at[:b].set(jnp.asarray(scene.box_center, jnp.float32)),
        geom_quat=template.geom_quat.at[:b].set(box_quat(jnp.asarray(scene.box_yaw, jnp.float32))),
        geom_size=template.geom_size.at[:b].set(half),
        geom_rgba=template.geom_rgba.at[:b].set(rgba),
        geom_rbound=template.geom_rbound.at[:b].set(jnp.linalg.norm(half, axis=-1)),
        geom_aabb=template.geom_aabb.at[:b].set(aabb),
    )


def cpu_scene_model(template: mujoco.MjModel, scene: Scene) -> mujoco.MjModel:
    """A copy of the CPU template with `scene`'s boxes written in (for `mujoco.mj_ray` checks)."""
    m = mujoco.MjModel.from_xml_string("<mujoco/>") if template is None else template.__copy__()
    b = scene.num_boxes
    m.geom_pos[:b] = np.asarray(scene.box_center)
    m.geom_quat[:b] = np.asarray(box_quat(jnp.asarray(scene.box_yaw)))
    m.geom_size[:b] = np.asarray(scene.box_half)
    m.geom_rgba[:b, :3] = np.asarray(scene.box_rgb)
    m.geom_rbound[:b] = np.linalg.norm(np.asarray(scene.box_half), axis=-1)
    m.geom_aabb[:b, 3:] = np.asarray(scene.box_half)
    m.geom_sameframe[:b] = 0  # the template's identity quats made them "same rotation as body": yaw ignored
    return m


def put_template(num_boxes: int, physics: PhysicsOptions = PhysicsOptions()) -> tuple[mujoco.MjModel, mjx.Model]:
    """The CPU template and its `mjx.Model` (JAX implementation) for `num_boxes` box slots."""
    m = build_template(num_boxes, physics)
    return m, mjx.put_model(m, impl="jax")


def agent_body_id(m: mujoco.MjModel) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, AGENT_BODY)


def agent_geom_id(m: mujoco.MjModel) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, AGENT_GEOM)


def batched_scene_model(template: mjx.Model, bank: Scene) -> mjx.Model:
    """`scene_model` vmapped over a bank: every model field that depends on the scene gains axis S."""
    return jax.vmap(scene_model, in_axes=(None, 0))(template, bank)
