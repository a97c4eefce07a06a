"""The stages' optimiser: clipped Adam, and F_vis's learning-rate share (vis_lr_scale)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from memonav_jax.config import load_config
from memonav_jax.configlib import ConfigError
from memonav_jax.train import bc, dagger, ppo
from memonav_jax.train.state import clipped_adam

PARAMS = {"visual_encoder": {"w": jnp.ones((3,))}, "policy_head": {"w": jnp.ones((2,))}}
GRADS = {"visual_encoder": {"w": jnp.array([1e3, -2e3, 5e2])}, "policy_head": {"w": jnp.array([0.1, -0.2])}}


def one_step(optimizer, grads=GRADS):
    updates, _ = optimizer.update(grads, optimizer.init(PARAMS), PARAMS)
    return optax.apply_updates(PARAMS, updates)


def test_a_zero_share_freezes_f_vis_and_leaves_its_gradient_out_of_the_clip_norm():
    frozen = one_step(clipped_adam(0.5, 0.1, vis_lr_scale=0.0))
    np.testing.assert_array_equal(frozen["visual_encoder"]["w"], PARAMS["visual_encoder"]["w"])
    alone = one_step(clipped_adam(0.5, 0.1), {**GRADS, "visual_encoder": {"w": jnp.zeros((3,))}})
    np.testing.assert_allclose(frozen["policy_head"]["w"], alone["policy_head"]["w"], rtol=1e-6)


def test_a_partial_share_scales_f_vis_updates_only():
    full, half = one_step(clipped_adam(10.0, 0.1)), one_step(clipped_adam(10.0, 0.1, vis_lr_scale=0.5))
    delta = lambda p, name: p[name]["w"] - PARAMS[name]["w"]
    np.testing.assert_allclose(delta(half, "visual_encoder"), 0.5 * delta(full, "visual_encoder"), rtol=1e-5)
    np.testing.assert_allclose(delta(half, "policy_head"), delta(full, "policy_head"), rtol=1e-5)
    assert np.all(delta(full, "visual_encoder") != 0)


@pytest.mark.parametrize("section, make", [("bc", bc.bc_optimizer), ("dagger", dagger.dagger_optimizer),
                                           ("ppo", ppo.ppo_optimizer)])
def test_every_stage_reads_its_share_from_the_config(section, make):
    cfg = load_config(None, [f"{section}.vis_lr_scale=0"])
    params = jax.tree_util.tree_map(jnp.asarray, PARAMS)
    frozen = one_step(make(getattr(cfg, section)))
    np.testing.assert_array_equal(frozen["visual_encoder"]["w"], params["visual_encoder"]["w"])
    assert not np.allclose(frozen["policy_head"]["w"], params["policy_head"]["w"])


@pytest.mark.parametrize("section", ["bc", "dagger", "ppo"])
def test_a_negative_share_is_refused_with_its_key(section):
    with pytest.raises(ConfigError, match=rf"{section}\.vis_lr_scale"):
        load_config(None, [f"{section}.vis_lr_scale=-1"])
