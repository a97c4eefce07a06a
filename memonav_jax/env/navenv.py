"""The image-goal navigation environment as pure `reset` / `step` functions over a state pytree.

Brax/gymnax style: `NavEnv` holds only static settings (the config and the MJX template); every
array that describes the problem — the scene bank, the episode pool and the pre-rendered goal
panoramas — lives in `EnvParams`, passed explicitly so it can be swapped between updates (pool
refresh) or sharded.  Functions act on ONE env; `jax.vmap` them over a batch.

One `step` = MJX motion → reward and done rules at the new pose → auto-reset (gather the next
episode's start from the pool, never built inside `step`) → render one panorama at the final pose.
The panorama is rendered once per step whatever happened, so a vmapped batch never pays for a
reset branch it did not take.

Rewards (REFERENCE.md §9): −0.001 per step + 0.2 · max(0, d_{t−1} − d_t) + 10 · SPL on reaching a
goal.  Multi-goal departure from the reference (which gives 0 for intermediate goals and a flat 10
at the end): each reached goal pays 10 × that leg's SPL, so the reward means the same thing on
every leg.  Timeouts are treated as terminal (no bootstrap), as in the reference PPO.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from memonav_jax.env import geodesic, metrics, motion, render
from memonav_jax.env.episodes import EpisodePool
from memonav_jax.env.mjx_import import mjx
from memonav_jax.env.mjx_model import put_template, scene_model
from memonav_jax.env.scenes.scene import Scene, scene_at

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
NUM_ACTIONS = 4


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Task settings (defaults from REFERENCE.md §2 and §9).

    max_steps: episode step limit.  success_distance: STOP within this geodesic distance of the
    current goal reaches it.  stuck_steps / stuck_tolerance: an episode ends after more than
    `stuck_steps` consecutive steps whose |Δ geodesic| < `stuck_tolerance` metres.
    expert_forward_slack: the in-env expert (`expert_action`) goes forward whenever the move ahead
    costs at most this many metres more than the best heading's (`geodesic.ExpertConfig`); the
    default saves only turns that gain almost nothing, larger values (below the forward step) give
    an expert that turns only once its heading is far off the path, e.g. 0.1 m: about 50°.
    expert_stop_margin: the expert calls STOP once the geodesic distance is below
    success_distance − this margin (`geodesic.expert_for`; 0.8 m by default); a larger margin
    labels STOP only deeper inside the success radius.
    """

    panorama: render.PanoramaConfig = render.PanoramaConfig()
    motion: motion.MotionConfig = motion.MotionConfig()
    max_steps: int = 500
    success_distance: float = 1.0
    stuck_steps: int = 100
    stuck_tolerance: float = 0.01
    slack_reward: float = -0.001
    progress_reward: float = 0.2
    success_reward: float = 10.0
    have_been_radius: float = 1.0
    have_been_recent: int = 10
    expert_forward_slack: float = 0.01
    expert_stop_margin: float = geodesic.STOP_MARGIN

    def __post_init__(self):
        for name in ("max_steps", "stuck_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"env.{name} must be positive, got {getattr(self, name)}")
        if self.success_distance <= 0:
            raise ValueError(f"env.success_distance must be positive, got {self.success_distance}")
        if not 0.0 <= self.expert_forward_slack < self.motion.forward_m:
            raise ValueError(f"env.expert_forward_slack must lie in [0, env.motion.forward_m = {self.motion.forward_m}) "
                             f"(a forward move must still bring the expert nearer), got {self.expert_forward_slack}")
        if not 0.0 <= self.expert_stop_margin < self.success_distance:
            raise ValueError(f"env.expert_stop_margin must lie in [0, env.success_distance = {self.success_distance}) "
                             f"(the expert must still stop inside the success radius), got {self.expert_stop_margin}")


@struct.dataclass
class EnvParams:
    """The problem instances an env draws from (P episodes, K goals each, S scenes).

    bank: `Scene` with leading axis S.  pool: `EpisodePool` (P episodes).
    goal_rgb: (P, K, H, W, 3) uint8 and goal_depth: (P, K, H, W, 1) float16, the goal panoramas,
    rendered once when the params are built.
    """

    bank: Scene
    pool: EpisodePool
    goal_rgb: jnp.ndarray
    goal_depth: jnp.ndarray

    @property
    def num_episodes(self) -> int:
        return int(self.pool.num_goals.shape[0])


@struct.dataclass
class EpisodeState:
    """Bookkeeping of one env's current episode (all scalars unless noted).

    history: (max_steps + 1, 2) float32 positions visited this episode (for the have-been label).
    """

    episode: jnp.ndarray
    pose: jnp.ndarray
    goal_index: jnp.ndarray
    step: jnp.ndarray
    distance: jnp.ndarray
    path_length: jnp.ndarray
    leg_path_length: jnp.ndarray
    stuck: jnp.ndarray
    spl_sum: jnp.ndarray
    history: jnp.ndarray
    key: jnp.ndarray


@struct.dataclass
class NavState:
    """What `reset` and `step` return: the episode state, the observation, reward, done and info.

    obs: {'rgb': (H,W,3) uint8, 'depth': (H,W,1) f32, 'goal_rgb': (H,W,3) uint8,
          'goal_depth': (H,W,1) f32, 'step': () int32}.
    info: per-step labels and flags (see `NavEnv.info`), and on `done` the finished episode's
          measures under 'episode/...' (valid only where done is True).
    """

    episode: EpisodeState
    obs: dict
    reward: jnp.ndarray
    done: jnp.ndarray
    info: dict


class NavEnv:
    """Multi-goal ImageNav over a scene bank; `reset`/`step` are pure single-env functions."""

    def __init__(self, config: EnvConfig, num_boxes: int):
        self.config = config
        self.num_boxes = num_boxes
        self.cpu_template, self.template = put_template(num_boxes)

    # -- pieces -------------------------------------------------------------------------------
    def model_for(self, params: EnvParams, scene_index) -> mjx.Model:
        """The MJX model of scene `scene_index` (traced index allowed)."""
        return self.model_for_bank(params.bank, scene_index)

    def model_for_bank(self, bank: Scene, scene_index) -> mjx.Model:
        return scene_model(self.template, scene_at(bank, scene_index))

    def distance(self, params: EnvParams, episode, goal_index, xy) -> jnp.ndarray:
        """Geodesic distance (metres) from `xy` (2,) to goal `goal_index` of `episode`; () float32.

        Physics can slide the agent into a pocket that the occupancy grid (inflated by the
        navigation radius) calls blocked or cut off from the goal, where the field is inf.  There
        the straight-line distance to the goal stands in, so the distance is always finite.
        """
        field = params.pool.fields[episode, goal_index].astype(jnp.float32)
        geodesic_m = geodesic.distance_at(field, xy)
        straight_m = jnp.linalg.norm(xy - params.pool.goals[episode, goal_index, :2])
        return jnp.where(jnp.isfinite(geodesic_m), geodesic_m, straight_m)

    def distance_after_move(self, params: EnvParams, ep: EpisodeState, xy) -> jnp.ndarray:
        """The distance at `xy` (2,) after a move from `ep`; () float32.

        Where the grid has no geodesic distance (a pocket it calls blocked), the distance before
        the move is kept: the move pays no progress, and staying there counts as stuck.
        """
        field = params.pool.fields[ep.episode, ep.goal_index].astype(jnp.float32)
        geodesic_m = geodesic.distance_at(field, xy)
        return jnp.where(jnp.isfinite(geodesic_m), geodesic_m, ep.distance)

    def observe(self, params: EnvParams, ep: EpisodeState) -> dict:
        """The observation of the episode state `ep` (renders one panorama; pure)."""
        return self.observation_at(params, ep.episode, ep.goal_index, ep.pose, ep.step)

    def observation_at(self, params: EnvParams, episode, goal_index, pose, step) -> dict:
        """The observation of `episode` with the agent at `pose` (3,) chasing goal `goal_index`.

        Training replays re-render observations from stored poses with this function.
        """
        scene_index = params.pool.scene_index[episode]
        model = self.model_for(params, scene_index) if self.config.panorama.backend == "mjx" else None
        rgb, depth = render.render_panorama(scene_at(params.bank, scene_index), pose, self.config.panorama, model=model)
        return {
            "rgb": rgb,
            "depth": depth,
            "goal_rgb": params.goal_rgb[episode, goal_index],
            "goal_depth": params.goal_depth[episode, goal_index].astype(jnp.float32),
            "step": step,
        }

    def new_episode(self, params: EnvParams, key) -> EpisodeState:
        key, pick = jax.random.split(key)
        episode = jax.random.randint(pick, (), 0, params.num_episodes)
        return self.start_episode(params, episode, key)

    def start_episode(self, params: EnvParams, episode, key) -> EpisodeState:
        """The state at the start of pool episode `episode` (int32 scalar)."""
        pose = params.pool.start[episode].astype(jnp.float32)
        history = jnp.zeros((self.config.max_steps + 1, 2), jnp.float32).at[0].set(pose[:2])
        zero = jnp.float32(0.0)
        return EpisodeState(
            episode=jnp.int32(episode), pose=pose, goal_index=jnp.int32(0), step=jnp.int32(0),
            distance=self.distance(params, episode, 0, pose[:2]), path_length=zero,
            leg_path_length=zero, stuck=jnp.int32(0), spl_sum=zero, history=history, key=key,
        )

    def have_been(self, ep: EpisodeState) -> jnp.ndarray:
        """REFERENCE §8 label: the agent left (> radius) a place it had visited and came back."""
        cfg = self.config
        t = jnp.arange(ep.history.shape[0])
        near = jnp.linalg.norm(ep.history - ep.pose[:2], axis=-1) < cfg.have_been_radius
        past = t < ep.step - cfg.have_been_recent
        away = (~near) & (t <= ep.step)
        last_away = jnp.max(jnp.where(away, t, -1))
        came_back = jnp.any(near & past & (t < last_away))
        return (ep.step >= cfg.have_been_recent) & came_back

    def info(self, ep: EpisodeState, goal_changed, episode_start) -> dict:
        return {
            "distance": ep.distance,
            "goal_index": ep.goal_index,
            "pose": ep.pose,
            "have_been": self.have_been(ep).astype(jnp.float32),
            "target_distance_score": jnp.maximum(1.0 - ep.distance / 2.0, 0.0),
            "goal_changed": goal_changed,
            "episode_start": episode_start,
            "episode_id": ep.episode,
        }

    # -- the API ------------------------------------------------------------------------------
    def reset(self, params: EnvParams, key) -> NavState:
        """A fresh env on a random pool episode."""
        ep = self.new_episode(params, key)
        return self.first_state(params, ep)

    def reset_to(self, params: EnvParams, episode, key) -> NavState:
        """A fresh env on pool episode `episode` (evaluation replays datasets this way)."""
        return self.first_state(params, self.start_episode(params, episode, key))

    def first_state(self, params: EnvParams, ep: EpisodeState) -> NavState:
        false = jnp.bool_(False)
        info = self.info(ep, false, jnp.bool_(True))
        info.update(self.episode_measures(params, ep, jnp.int32(0), false))
        return NavState(episode=ep, obs=self.observe(params, ep), reward=jnp.float32(0.0), done=false, info=info)

    def step(self, params: EnvParams, state: NavState, action, auto_reset: bool = True,
             render: bool = True) -> NavState:
        """Applies `action` (int32: 0 STOP, 1 forward, 2 left, 3 right); auto-resets on done.

        render (static): False advances the state, reward and info without rendering; the
        returned obs is then {} (render it with `observe(params, state.episode)` where it is read).
        """
        cfg = self.config
        ep = state.episode
        key, move_key, reset_key = jax.random.split(ep.key, 3)
        model = self.model_for(params, params.pool.scene_index[ep.episode])
        pose = motion.move(model, ep.pose, action, move_key, cfg.motion)
        walked = jnp.linalg.norm(pose[:2] - ep.pose[:2])
        distance = self.distance_after_move(params, ep, pose[:2])
        progress = jnp.maximum(ep.distance - distance, 0.0)
        stuck = jnp.where(jnp.abs(ep.distance - distance) < cfg.stuck_tolerance, ep.stuck + 1, 0)

        stop = action == STOP
        reached = stop & (distance < cfg.success_distance)
        leg_length = params.pool.leg_geodesic[ep.episode, ep.goal_index]
        leg_walked = ep.leg_path_length + walked
        leg_spl = leg_length / jnp.maximum(jnp.maximum(leg_walked, leg_length), 1e-6)
        num_goals = params.pool.num_goals[ep.episode]
        finished_all = reached & (ep.goal_index + 1 >= num_goals)
        goal_changed = reached & ~finished_all
        step_count = ep.step + 1
        done = (stop & ~goal_changed) | (step_count >= cfg.max_steps) | (stuck > cfg.stuck_steps)

        reward = cfg.slack_reward + cfg.progress_reward * progress + jnp.where(reached, cfg.success_reward * leg_spl, 0.0)
        goal_index = jnp.where(goal_changed, ep.goal_index + 1, ep.goal_index)
        new_distance = jnp.where(goal_changed, self.distance(params, ep.episode, goal_index, pose[:2]), distance)
        moved = EpisodeState(
            episode=ep.episode, pose=pose, goal_index=goal_index, step=step_count, distance=new_distance,
            path_length=ep.path_length + walked, leg_path_length=jnp.where(goal_changed, 0.0, leg_walked),
            stuck=jnp.where(goal_changed, 0, stuck), spl_sum=ep.spl_sum + jnp.where(reached, leg_spl, 0.0),
            history=ep.history.at[jnp.minimum(step_count, cfg.max_steps)].set(pose[:2]), key=key,
        )
        goals_reached = ep.goal_index + reached.astype(jnp.int32)
        measures = self.episode_measures(params, moved, goals_reached, finished_all)
        if auto_reset:
            fresh = self.new_episode(params, reset_key)
            next_ep = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, moved)
        else:
            next_ep = moved
        info = self.info(next_ep, goal_changed & ~done, done if auto_reset else jnp.bool_(False))
        info.update(measures)
        obs = self.observe(params, next_ep) if render else {}
        return NavState(episode=next_ep, obs=obs, reward=reward, done=done, info=info)

    def episode_measures(self, params: EnvParams, ep: EpisodeState, goals_reached, finished_all) -> dict:
        """Measures of the episode as it stands (read them where `done`): the paper's SR/SPL/PR/PPL
        (`metrics.episode_metrics`); `finished_all` (bool) equals goals_reached == num_goals."""
        del finished_all
        batch = metrics.EpisodeBatch(
            num_goals=params.pool.num_goals[ep.episode], goals_reached=jnp.asarray(goals_reached, jnp.int32),
            path_length=ep.path_length, leg_lengths=params.pool.leg_geodesic[ep.episode].astype(jnp.float32),
            steps=ep.step)
        scores = metrics.episode_metrics(batch)
        return {
            "episode/success": scores["sr"].astype(jnp.float32),
            "episode/spl": scores["spl"].astype(jnp.float32),
            "episode/progress": scores["pr"].astype(jnp.float32),
            "episode/ppl": scores["ppl"].astype(jnp.float32),
            "episode/reference_ppl": scores["reference_ppl"].astype(jnp.float32),
            "episode/goals_reached": batch.goals_reached,
            "episode/path_length": ep.path_length,
            "episode/steps": ep.step,
        }

    def expert_action(self, params: EnvParams, state: NavState, expert_cfg=None) -> jnp.ndarray:
        """The shortest-path follower's action at the current state (for behaviour cloning)."""
        ep = state.episode
        field = params.pool.fields[ep.episode, ep.goal_index].astype(jnp.float32)
        return geodesic.expert_action(field, ep.pose, self.expert_config() if expert_cfg is None else expert_cfg)

    def expert_config(self) -> geodesic.ExpertConfig:
        """The in-env expert's settings: STOP by the success radius less expert_stop_margin, forward
        by expert_forward_slack."""
        return geodesic.expert_for(self.config.success_distance, margin=self.config.expert_stop_margin,
                                   forward_slack=self.config.expert_forward_slack)


def build_params(env: NavEnv, bank: Scene, pool: EpisodePool, chunk: int = 256) -> EnvParams:
    """Renders every goal panorama of `pool` (at the goal's recorded heading) and bundles the params.

    Rendering is vmapped in chunks of `chunk` goals to bound memory.
    """
    cfg = env.config.panorama
    bank = jax.tree_util.tree_map(jnp.asarray, bank)  # a numpy bank cannot be indexed by a traced scene index
    num_episodes, max_goals = pool.goals.shape[:2]
    flat_goals = jnp.asarray(pool.goals, jnp.float32).reshape(-1, 3)
    flat_scene = jnp.repeat(jnp.asarray(pool.scene_index), max_goals)

    @jax.jit
    def render_chunk(scene_index, pose):
        def one(i, p):
            scene = scene_at(bank, i)
            model = env.model_for_bank(bank, i) if cfg.backend == "mjx" else None
            return render.render_panorama(scene, p, cfg, model=model)
        return jax.vmap(one)(scene_index, pose)

    rgbs, depths = [], []
    for lo in range(0, flat_goals.shape[0], chunk):
        rgb, depth = render_chunk(flat_scene[lo:lo + chunk], flat_goals[lo:lo + chunk])
        rgbs.append(rgb)
        depths.append(depth.astype(jnp.float16))
    shape = (num_episodes, max_goals, cfg.height, cfg.width)
    return EnvParams(
        bank=bank, pool=pool,
        goal_rgb=jnp.concatenate(rgbs).reshape(*shape, 3),
        goal_depth=jnp.concatenate(depths).reshape(*shape, 1),
    )
