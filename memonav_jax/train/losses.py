"""Pure loss pieces: GAE, the clipped PPO objective, behaviour cloning and the auxiliary losses.

Array shapes use T (time) and B (envs); every function is jittable and has no state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from memonav_jax.env.navenv import STOP


def gae(reward, value, done, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over a rollout segment.

    reward, value: (T, B) float32; done: (T, B) bool (the episode ended after step t);
    last_value: (B,) value of the observation after the segment.
    Returns (advantages (T, B), returns (T, B)).
    """
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    not_done = 1.0 - done.astype(jnp.float32)
    delta = reward + gamma * next_value * not_done - value

    def backward(carry, xs):
        d, nd = xs
        carry = d + gamma * lam * nd * carry
        return carry, carry

    _, adv = jax.lax.scan(backward, jnp.zeros_like(last_value), (delta, not_done), reverse=True)
    return adv, adv + value


def normalise(x, eps: float = 1e-5):
    """(x − mean) / (std + eps) over all elements (REFERENCE §10.3)."""
    return (x - x.mean()) / (x.std() + eps)


def categorical_log_prob(logits, action):
    """log π(action) for logits (..., A) and int actions (...)."""
    logp = jax.nn.log_softmax(logits)
    return jnp.take_along_axis(logp, action[..., None], axis=-1)[..., 0]


def categorical_entropy(logits):
    """Entropy (...) of categorical distributions with logits (..., A)."""
    logp = jax.nn.log_softmax(logits)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def auxiliary_losses(have_been_logit, distance_logit, have_been, target_score, weight,
                     distance_loss: str = "mse"):
    """REFERENCE §8: BCE(have_been) and MSE(sigmoid(distance), score), averaged with `weight`;
    distance_loss="bce" puts BCE with the score as a soft label in the MSE's place
    (`AgentConfig.distance_loss`).

    All arrays (T, B); weight (T, B) float32 (1 for steps that count).
    Returns (have_been_loss, distance_loss) scalars.
    """
    if distance_loss not in ("mse", "bce"):
        raise ValueError(f"distance_loss must be 'mse' or 'bce', got {distance_loss!r}")
    bce = optax.sigmoid_binary_cross_entropy(have_been_logit, have_been)
    if distance_loss == "bce":
        distance = optax.sigmoid_binary_cross_entropy(distance_logit, target_score)
    else:
        distance = jnp.square(jax.nn.sigmoid(distance_logit) - target_score)
    denom = jnp.maximum(weight.sum(), 1.0)
    return (bce * weight).sum() / denom, (distance * weight).sum() / denom


def bearing_loss(predicted, offset):
    """Squared error of the bearing head's (cos, sin) predicted (T, B, 2) against the unit vector of
    the path's direction offset (T, B) radians, summed over the two components, mean over (T, B)."""
    target = jnp.stack([jnp.cos(offset), jnp.sin(offset)], axis=-1)
    return jnp.square(predicted - target).sum(-1).mean()


def ppo_losses(logits, value, action, old_log_prob, old_value, advantages, returns, clip: float,
               value_clip: float | None = None):
    """The clipped PPO policy and value losses and the entropy, all (T, B) in, scalars out.

    The value loss is clipped to ±value_clip around the rollout's value as in the reference (§10.3);
    value_clip is in the returns' units (None: the policy's `clip`; 0: no value clipping).
    Returns a dict: policy, value, entropy, approx_kl, clip_fraction.
    """
    value_clip = clip if value_clip is None else value_clip
    log_prob = categorical_log_prob(logits, action)
    ratio = jnp.exp(log_prob - old_log_prob)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * advantages
    value_loss = jnp.square(value - returns)
    if value_clip > 0:
        value_clipped = old_value + jnp.clip(value - old_value, -value_clip, value_clip)
        value_loss = jnp.maximum(value_loss, jnp.square(value_clipped - returns))
    value_loss = 0.5 * value_loss.mean()
    return {
        "policy": -jnp.minimum(unclipped, clipped).mean(),
        "value": value_loss,
        "entropy": categorical_entropy(logits).mean(),
        "approx_kl": ((ratio - 1.0) - (log_prob - old_log_prob)).mean(),
        "clip_fraction": (jnp.abs(ratio - 1.0) > clip).astype(jnp.float32).mean(),
    }


def decayed(coef: float, decay_updates: int, update) -> jnp.ndarray:
    """() coef · max(0, 1 − update / decay_updates); the constant coef when decay_updates is 0."""
    if decay_updates <= 0:
        return jnp.float32(coef)
    return jnp.float32(coef) * jnp.maximum(0.0, 1.0 - jnp.asarray(update, jnp.float32) / decay_updates)


def zero_outside(grads: dict, name: str, when) -> dict:
    """grads (a params dict) with every leaf outside its top-level entry `name` zeroed where
    `when` () bool is True (value-only updates: name = "critic")."""
    zero = lambda g: jnp.where(when, jnp.zeros_like(g), g)
    return {k: v if k == name else jax.tree_util.tree_map(zero, v) for k, v in grads.items()}


def behaviour_cloning_loss(logits, expert_action, weight):
    """Cross-entropy of the policy's logits (T, B, A) against expert actions (T, B), weighted (T, B)."""
    ce = -categorical_log_prob(logits, expert_action)
    return (ce * weight).sum() / jnp.maximum(weight.sum(), 1.0)


def stop_binary_cross_entropy(logits, stop_label, weight):
    """Binary cross-entropy of the policy's P(STOP) (from logits (T, B, A)) against stop_label (T, B)
    bool, weighted (T, B): a term on the STOP decision alone, which leaves the split of the other
    actions' probability free."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32))
    log_stop = logp[..., STOP]
    log_other = jax.nn.logsumexp(jnp.delete(logp, STOP, axis=-1, assume_unique_indices=True), axis=-1)
    bce = -jnp.where(stop_label, log_stop, log_other)
    return (bce * weight).sum() / jnp.maximum(weight.sum(), 1.0)


def stop_adjusted(logits, stop_weight: float):
    """logits (..., A) with log(stop_weight) added at STOP.  A CE that weighs STOP labels by w has
    its optimum at softmax(z) ∝ w·p(STOP), p(others); taken on these logits, its optimum is
    softmax(logits) = p, the unweighted conditional (logit adjustment)."""
    return logits.at[..., STOP].add(jnp.log(jnp.float32(stop_weight)).astype(logits.dtype))
