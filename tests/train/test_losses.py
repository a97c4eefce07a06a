"""GAE and the PPO / BC loss pieces against hand computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.env.navenv import STOP
from memonav_jax.train import losses


def gae_by_hand(reward, value, done, last_value, gamma, lam):
    T, B = reward.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            nxt = last_value[b] if t == T - 1 else value[t + 1, b]
            nd = 1.0 - done[t, b]
            delta = reward[t, b] + gamma * nxt * nd - value[t, b]
            running = delta + gamma * lam * nd * running
            adv[t, b] = running
    return adv


def test_gae_matches_a_hand_computation():
    rng = np.random.default_rng(0)
    reward, value = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    done = rng.random((7, 3)) < 0.3
    last = rng.normal(size=3)
    adv, ret = losses.gae(jnp.asarray(reward), jnp.asarray(value), jnp.asarray(done), jnp.asarray(last), 0.99, 0.95)
    want = gae_by_hand(reward, value, done.astype(float), last, 0.99, 0.95)
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, want + value, rtol=1e-5, atol=1e-5)


def test_gae_two_steps_by_arithmetic():
    # r = [1, 2], V = [0.5, 0.25], last V = 4, no done, γ = 0.5, λ = 1:
    # δ1 = 2 + 0.5·4 − 0.25 = 3.75; δ0 = 1 + 0.5·0.25 − 0.5 = 0.625; A0 = 0.625 + 0.5·3.75 = 2.5
    adv, _ = losses.gae(jnp.array([[1.0], [2.0]]), jnp.array([[0.5], [0.25]]), jnp.zeros((2, 1), bool),
                        jnp.array([4.0]), 0.5, 1.0)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [2.5, 3.75], rtol=1e-6)


def test_done_cuts_the_bootstrap():
    adv, _ = losses.gae(jnp.array([[1.0]]), jnp.array([[0.0]]), jnp.array([[True]]), jnp.array([100.0]), 0.99, 0.95)
    assert float(adv[0, 0]) == pytest.approx(1.0)


def test_ppo_losses_at_ratio_one():
    logits = jnp.log(jnp.array([[[0.25, 0.25, 0.25, 0.25]]]))
    action = jnp.array([[1]])
    old_lp = jnp.log(jnp.array([[0.25]]))
    out = losses.ppo_losses(logits, jnp.array([[1.0]]), action, old_lp, jnp.array([[1.0]]),
                            jnp.array([[2.0]]), jnp.array([[3.0]]), 0.2)
    assert float(out["policy"]) == pytest.approx(-2.0)
    assert float(out["value"]) == pytest.approx(0.5 * 4.0)
    assert float(out["entropy"]) == pytest.approx(np.log(4.0), rel=1e-5)
    assert float(out["clip_fraction"]) == 0.0


def test_policy_loss_is_clipped():
    # ratio = 2 with a positive advantage: the objective uses 1 + ε = 1.2
    logits = jnp.log(jnp.array([[[0.5, 0.5]]]))
    out = losses.ppo_losses(logits, jnp.zeros((1, 1)), jnp.array([[0]]), jnp.log(jnp.array([[0.25]])),
                            jnp.zeros((1, 1)), jnp.ones((1, 1)), jnp.zeros((1, 1)), 0.2)
    assert float(out["policy"]) == pytest.approx(-1.2, rel=1e-5)
    assert float(out["clip_fraction"]) == 1.0


def test_behaviour_cloning_loss_weights():
    logits = jnp.array([[[0.0, 0.0], [10.0, -10.0]]])
    ce = losses.behaviour_cloning_loss(logits, jnp.array([[0, 0]]), jnp.array([[1.0, 0.0]]))
    assert float(ce) == pytest.approx(np.log(2.0), rel=1e-5)


def test_auxiliary_losses():
    hb, dist = losses.auxiliary_losses(jnp.zeros((1, 2)), jnp.zeros((1, 2)), jnp.array([[1.0, 0.0]]),
                                       jnp.array([[0.5, 1.0]]), jnp.ones((1, 2)))
    assert float(hb) == pytest.approx(np.log(2.0), rel=1e-5)
    assert float(dist) == pytest.approx((0.0 + 0.25) / 2, rel=1e-5)


def test_the_distance_head_bce_takes_the_score_as_a_soft_label():
    logit, score = jnp.array([[0.0, -3.0]]), jnp.array([[0.5, 0.2]])
    _, dist = losses.auxiliary_losses(jnp.zeros((1, 2)), logit, jnp.zeros((1, 2)), score, jnp.ones((1, 2)), "bce")
    p = jax.nn.sigmoid(logit)
    expected = -(score * jnp.log(p) + (1 - score) * jnp.log(1 - p)).mean()
    assert float(dist) == pytest.approx(float(expected), rel=1e-5)
    # at a far-away prediction (p = 0.047) the soft-label BCE pulls 1 / (2 p (1 - p)) ≈ 11× harder than the MSE
    grad = lambda kind: jax.grad(lambda z: losses.auxiliary_losses(
        jnp.zeros((1, 1)), z, jnp.zeros((1, 1)), jnp.full((1, 1), 0.5), jnp.ones((1, 1)), kind)[1])(
        jnp.full((1, 1), -3.0))
    ratio = float(grad("bce")[0, 0] / grad("mse")[0, 0])
    assert ratio == pytest.approx(1 / (2 * float(p[0, 1] * (1 - p[0, 1]))), rel=1e-4)
    with pytest.raises(ValueError, match="'mse' or 'bce'"):
        losses.auxiliary_losses(logit, logit, score, score, jnp.ones((1, 2)), "l1")


def test_stop_weighted_ce_on_adjusted_logits_learns_the_unweighted_probabilities():
    """Fit one state's logits to labels drawn with probabilities p: a STOP weight w alone learns
    P(STOP) inflated w-fold (then renormalised); on `stop_adjusted` logits it learns p itself."""
    from memonav_jax.env.navenv import STOP
    p = jnp.array([0.05, 0.5, 0.25, 0.2]).at[STOP].set(0.05)
    p = p / p.sum()
    labels = jnp.repeat(jnp.arange(4), jnp.round(p * 400).astype(jnp.int32), total_repeat_length=400)[:, None]
    weight, w = jnp.where(labels == STOP, 5.0, 1.0), 5.0

    def fit(adjust):
        def loss(z):
            logits = jnp.broadcast_to(z, (400, 1, 4))
            seen = losses.stop_adjusted(logits, w) if adjust else logits
            return losses.behaviour_cloning_loss(seen, labels, weight)
        descend = jax.jit(lambda z0: jax.lax.fori_loop(0, 3000, lambda _, z: z - jax.grad(loss)(z), z0))
        return jax.nn.softmax(descend(jnp.zeros(4)))

    empirical = jnp.bincount(labels[:, 0], length=4) / 400
    inflated = empirical.at[STOP].multiply(w)
    np.testing.assert_allclose(fit(adjust=True), empirical, atol=2e-3)
    np.testing.assert_allclose(fit(adjust=False), inflated / inflated.sum(), atol=2e-3)


def test_bearing_loss_is_zero_on_the_path_direction_and_four_opposite_it():
    offset = jnp.array([[0.0, 1.0], [-2.5, 3.0]])
    on_path = jnp.stack([jnp.cos(offset), jnp.sin(offset)], axis=-1)
    assert float(losses.bearing_loss(on_path, offset)) == pytest.approx(0.0, abs=1e-12)
    assert float(losses.bearing_loss(-on_path, offset)) == pytest.approx(4.0, rel=1e-6)
    # the squared chord: a prediction 90° off costs 2 on that step
    quarter = jnp.stack([jnp.cos(offset + jnp.pi / 2), jnp.sin(offset + jnp.pi / 2)], axis=-1)
    assert float(losses.bearing_loss(quarter, offset)) == pytest.approx(2.0, rel=1e-6)


def test_the_stop_cross_entropy_scores_p_stop_alone():
    stop = jnp.array([[True, False]])  # (T, B)
    weight = jnp.ones((1, 2))
    logits = jnp.array([[[0.5, 1.0, 2.0, 3.0], [0.5, 1.0, 2.0, 3.0]]])
    p_stop = float(jax.nn.softmax(logits[0, 0])[STOP])
    by_hand = np.mean([-np.log(p_stop), -np.log(1.0 - p_stop)])
    np.testing.assert_allclose(float(losses.stop_binary_cross_entropy(logits, stop, weight)), by_hand, rtol=1e-5)
    others_reordered = logits.at[..., 1:].set(logits[..., :0:-1])  # the same P(STOP), another split of the rest
    np.testing.assert_allclose(float(losses.stop_binary_cross_entropy(others_reordered, stop, weight)), by_hand,
                               rtol=1e-5)
    only_first = jnp.array([[1.0, 0.0]])
    np.testing.assert_allclose(float(losses.stop_binary_cross_entropy(logits, stop, only_first)), -np.log(p_stop),
                               rtol=1e-5)
