"""Single-query cross-attention decoder: formula, masks, empty rows, dropout, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent.decoders import AttentionDecoder


def key(seed):
    """A cheap-to-compile PRNG key: threefry initialisers of a ResNet cost ~10 s of CPU compile."""
    return jax.random.key(seed, impl="unsafe_rbg")

B, N, D, HEADS, FFN = 3, 7, 16, 4, 32


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    query = jnp.asarray(rng.normal(size=(B, D)), jnp.float32)
    tokens = jnp.asarray(rng.normal(size=(B, N, D)), jnp.float32)
    mask = jnp.asarray(np.arange(N)[None] < np.array([[4], [7], [0]]))  # env 2: no valid token
    return query, tokens, mask


@pytest.fixture(scope="module")
def decoder(inputs):
    model = AttentionDecoder(dim=D, heads=HEADS, ffn=FFN)
    params = jax.jit(model.init)(key(1), *inputs)
    params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(key(2), p.shape), params)
    return model, params, jax.jit(model.apply)


def layer_norm(x, p):
    mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + 1e-5) * p["scale"] + p["bias"]


def decoder_numpy(params, query, tokens, mask):
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])

    def dense(x, name):
        return x @ p[name]["kernel"] + p[name]["bias"]

    hd = D // HEADS
    q = dense(query, "query").reshape(HEADS, hd)
    k = dense(tokens, "key").reshape(-1, HEADS, hd)
    v = dense(tokens, "value").reshape(-1, HEADS, hd)
    heads, weights = [], np.zeros((HEADS, tokens.shape[0]))
    for h in range(HEADS):
        valid = np.flatnonzero(mask)
        if valid.size:
            e = k[valid, h] @ q[h] / np.sqrt(hd)
            weights[h, valid] = np.exp(e - e.max()) / np.exp(e - e.max()).sum()
        heads.append(weights[h] @ v[:, h])
    x = layer_norm(query + dense(np.concatenate(heads), "attention_out"), p["attention_norm"])
    y = layer_norm(x + dense(np.maximum(dense(x, "ffn_in"), 0), "ffn_out"), p["ffn_norm"])
    return y, weights.mean(0)


def test_decoder_matches_numpy_formula(inputs, decoder):
    model, params, apply = decoder
    out, attention = apply(params, *inputs)
    assert out.shape == (B, D) and attention.shape == (B, N)
    for b in range(B):
        want_out, want_att = decoder_numpy(params, *(np.asarray(t)[b] for t in inputs))
        np.testing.assert_allclose(out[b], want_out, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(attention[b], want_att, rtol=1e-4, atol=1e-6)


def test_attention_is_a_distribution_over_valid_tokens_only(inputs, decoder):
    _, params, apply = decoder
    _, attention = apply(params, *inputs)
    mask = np.asarray(inputs[2])
    assert np.all(np.asarray(attention)[~mask] == 0.0)
    np.testing.assert_allclose(np.asarray(attention).sum(-1), [1.0, 1.0, 0.0], rtol=1e-5)


def test_masked_tokens_have_no_influence(inputs, decoder):
    _, params, apply = decoder
    query, tokens, mask = inputs
    scrambled = jnp.where(mask[..., None], tokens, 1e3 * jax.random.normal(key(3), tokens.shape))
    out, attention = apply(params, query, tokens, mask)
    out2, attention2 = apply(params, query, scrambled, mask)
    np.testing.assert_array_equal(out, out2)
    np.testing.assert_array_equal(attention, attention2)


def test_empty_row_gives_finite_values_and_gradients(inputs, decoder):
    _, params, apply = decoder

    def loss(p, tokens):
        out, attention = apply(p, inputs[0], tokens, inputs[2])
        return jnp.sum(out**2) + jnp.sum(attention)

    value, (g_params, g_tokens) = jax.value_and_grad(loss, argnums=(0, 1))(params, inputs[1])
    assert np.isfinite(value)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(g_params))
    assert np.all(np.asarray(g_tokens)[2] == 0.0) and np.all(np.isfinite(g_tokens))


def test_dropout_only_in_training(inputs, decoder):
    model, params, apply = decoder
    out, _ = apply(params, *inputs)
    train_apply = jax.jit(lambda p, rng: model.apply(p, *inputs, train=True, rngs={"dropout": rng}))
    out_train, att_train = train_apply(params, key(4))
    assert np.all(np.isfinite(out_train)) and not np.allclose(out, out_train)
    np.testing.assert_allclose(np.asarray(att_train)[:2].sum(-1), 1.0, rtol=1e-5)  # pre-dropout weights


def test_decoder_rejects_bad_arguments(inputs, decoder):
    _, params, _ = decoder
    query, tokens, mask = inputs
    with pytest.raises(ValueError, match="divisible"):
        AttentionDecoder(dim=D, heads=3).init(key(0), query, tokens, mask)
    with pytest.raises(ValueError, match="token_mask"):
        AttentionDecoder(dim=D).apply(params, query, tokens, mask.astype(jnp.int32))
    with pytest.raises(ValueError, match="query"):
        AttentionDecoder(dim=D).apply(params, tokens, tokens, mask)
