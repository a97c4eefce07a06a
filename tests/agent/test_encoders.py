"""Visual encoders: F_vis shapes and running statistics, F_loc unit norm, options, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent.encoders import (
    LocalizationEncoder,
    ResNetConfig,
    RunningMeanAndVar,
    VisualEncoder,
    encoder_input,
)


def key(seed):
    """A cheap-to-compile PRNG key: threefry initialisers of a ResNet cost ~10 s of CPU compile."""
    return jax.random.key(seed, impl="unsafe_rbg")

SMALL_H, SMALL_W = 16, 48  # final map 1×2 after the /32 trunk
SMALL = dict(base_width=4, blocks=(1, 1, 1, 1))  # one block a stage keeps compiles cheap


def panoramas(seed, batch, height=SMALL_H, width=SMALL_W):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(batch, height, width, 3), dtype=np.uint8)
    depth = rng.random((batch, height, width, 1), dtype=np.float32)
    return jnp.asarray(rgb), jnp.asarray(depth)


@pytest.fixture(scope="module")
def small_batch():
    return panoramas(0, 2)


@pytest.fixture(scope="module")
def small_visual(small_batch):
    model = VisualEncoder(**SMALL, out_dim=16)
    return model, jax.jit(model.init)(key(0), *small_batch), jax.jit(model.apply)


@pytest.fixture(scope="module")
def trained_stats_visual(small_visual, small_batch):
    """The small F_vis with input statistics updated once on ``small_batch``."""
    model, variables, _ = small_visual
    update = jax.jit(lambda v, r, d: model.apply(v, r, d, update_stats=True, mutable=["batch_stats"]))
    out, changed = update(variables, *small_batch)
    return out, {**variables, **changed}


def test_visual_full_size_is_512_without_linear():
    model = VisualEncoder()  # base 32, out_dim 512
    rgb, depth = panoramas(1, 1, 64, 252)
    out, variables = jax.jit(model.init_with_output)(key(1), rgb, depth)
    assert out.shape == (1, 512) and out.dtype == jnp.float32
    assert np.all(np.isfinite(out))
    params = variables["params"]
    assert "to_out_dim" not in params
    assert params["compress_conv"]["kernel"].shape == (3, 3, 256, 32)
    assert params["backbone"]["stem_conv"]["kernel"].shape == (7, 7, 4, 32)
    assert params["backbone"]["stem_norm"]["scale"].shape == (32,)


def test_visual_small_sizes_and_linear_fallback(small_visual, small_batch):
    _, variables, _ = small_visual
    assert "to_out_dim" not in variables["params"]  # 1×2 map × 8 channels = 16
    out, shapes = jax.eval_shape(VisualEncoder(**SMALL, out_dim=15).init_with_output, key(0), *small_batch)
    assert out.shape == (2, 15)
    assert shapes["params"]["to_out_dim"]["kernel"].shape == (16, 15)  # round(15 / 2) = 8 channels


def test_visual_batch_rows_are_independent_under_jit(small_visual, small_batch):
    _, variables, apply = small_visual
    both = apply(variables, *small_batch)
    assert both.shape == (2, 16) and both.dtype == jnp.float32
    second = apply(variables, small_batch[0][1:], small_batch[1][1:])
    np.testing.assert_allclose(second[0], both[1], rtol=1e-4, atol=1e-5)
    assert not np.allclose(both[0], both[1])


def test_running_stats_change_only_when_asked(small_visual, small_batch, trained_stats_visual):
    model, variables, _ = small_visual
    frozen = jax.jit(lambda v: model.apply(v, *small_batch, mutable=["batch_stats"]))
    _, unchanged = frozen(variables)
    for got, want in zip(jax.tree.leaves(unchanged), jax.tree.leaves(variables["batch_stats"])):
        np.testing.assert_array_equal(got, want)
    stats = trained_stats_visual[1]["batch_stats"]["input_norm"]
    x = np.asarray(encoder_input(*small_batch)).reshape(-1, 4)
    np.testing.assert_allclose(stats["mean"], x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["var"], x.var(0), rtol=1e-4)
    assert float(stats["count"]) == x.shape[0]
    with pytest.raises(ValueError, match="mutable"):
        model.apply(variables, *small_batch, update_stats=True)


def test_updated_stats_change_the_output(small_visual, small_batch, trained_stats_visual):
    _, variables, apply = small_visual
    updated_out, updated = trained_stats_visual
    before = apply(variables, *small_batch)
    np.testing.assert_allclose(apply(updated, *small_batch), updated_out, rtol=1e-4, atol=1e-5)
    assert not np.allclose(before, updated_out)


def test_running_mean_and_var_merges_batches_and_floors_variance():
    norm = RunningMeanAndVar()
    rng = np.random.default_rng(3)
    first = rng.normal(2.0, 3.0, size=(2, 3, 4, 2)).astype(np.float32)
    second = rng.normal(-1.0, 0.5, size=(3, 3, 4, 2)).astype(np.float32)
    first[..., 1] = 0.25  # constant channel: variance 0, floored at 1e-2
    second[..., 1] = 0.25
    variables = norm.init(key(0), first)
    for batch in (first, second):
        out, changed = norm.apply(variables, batch, update_stats=True, mutable=["batch_stats"])
        variables = changed
    both = np.concatenate([first.reshape(-1, 2), second.reshape(-1, 2)])
    stats = variables["batch_stats"]
    np.testing.assert_allclose(stats["mean"], both.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["var"], both.var(0), rtol=1e-4, atol=1e-7)
    expected = (second - both.mean(0)) / np.sqrt(np.maximum(both.var(0), 1e-2))
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_localization_encoder_unit_norm_and_batch_norm_option(small_batch):
    model = LocalizationEncoder(**SMALL, out_dim=8)
    out, variables = jax.jit(model.init_with_output)(key(4), *small_batch)
    assert out.shape == (2, 8) and "batch_stats" not in variables
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, rtol=1e-5)
    assert variables["params"]["head_hidden"]["kernel"].shape == (32, 32)  # 8·base → 8·base
    # BatchNorm option (a 2-stage trunk keeps it cheap): statistics move only in update mode.

    bn_model = LocalizationEncoder(base_width=4, out_dim=8, blocks=(1, 1), norm="batch")
    bn_vars = jax.jit(bn_model.init)(key(4), *small_batch)
    update = jax.jit(lambda v: bn_model.apply(v, *small_batch, update_stats=True, mutable=["batch_stats"]))
    bn_out, changed = update(bn_vars)
    np.testing.assert_allclose(np.linalg.norm(bn_out, axis=-1), 1.0, rtol=1e-5)
    old, new = bn_vars["batch_stats"]["backbone"]["stem_norm"], changed["batch_stats"]["backbone"]["stem_norm"]
    assert not np.allclose(old["mean"], new["mean"])


def test_bfloat16_compute_keeps_float32_params(small_visual, small_batch):
    _, variables, apply = small_visual
    bf16 = VisualEncoder(**SMALL, out_dim=16, dtype=jnp.bfloat16)
    out = jax.jit(bf16.apply)(variables, *small_batch)
    ref = apply(variables, *small_batch)
    assert out.dtype == jnp.float32 and np.all(np.isfinite(out))
    assert np.corrcoef(np.ravel(out), np.ravel(ref))[0, 1] > 0.98
    shapes = jax.eval_shape(bf16.init, key(0), *small_batch)
    assert {leaf.dtype for leaf in jax.tree.leaves(shapes["params"])} == {jnp.dtype(jnp.float32)}


def test_encoders_reject_bad_arguments(small_batch):
    rgb, depth = small_batch
    with pytest.raises(ValueError, match="depth must be"):
        encoder_input(rgb, depth[..., 0])
    with pytest.raises(ValueError, match="norm"):
        ResNetConfig(norm="layer")
    with pytest.raises(ValueError, match="divide"):
        ResNetConfig(base_width=6, groups=4)
    with pytest.raises(ValueError, match="norm"):
        jax.eval_shape(VisualEncoder(base_width=4, norm="instance").init, key(0), rgb, depth)
