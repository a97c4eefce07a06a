"""Graph layers: time encoding, GCN, GATv2 (dense vs neighbour lists, gathers), the LTM node."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent.graph import (
    GCN,
    GATv2,
    gather_rows,
    masked_softmax,
    neighbour_lists,
    normalized_adjacency,
    sinusoidal_time_encoding,
    split_global_node,
    with_global_node,
)


def key(seed):
    """A cheap-to-compile PRNG key: threefry initialisers of a ResNet cost ~10 s of CPU compile."""
    return jax.random.key(seed, impl="unsafe_rbg")

B, N, D = 2, 9, 16
VALID = (7, 9)  # retained nodes per env; env 0 has padded slots 7, 8


def random_graph(seed, batch=B, nodes=N, dim=D, valid=VALID, density=0.45):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(batch, nodes, dim)).astype(np.float32)
    upper = np.triu(rng.random((batch, nodes, nodes)) < density, 1)
    adjacency = upper | upper.transpose(0, 2, 1)
    mask = np.arange(nodes)[None] < np.array(valid)[:, None]
    adjacency &= mask[:, :, None] & mask[:, None, :]
    priority = np.stack([rng.permutation(nodes) for _ in range(batch)]).astype(np.float32)
    return jnp.asarray(x), jnp.asarray(adjacency), jnp.asarray(mask), jnp.asarray(priority)


@pytest.fixture(scope="module")
def graph():
    return random_graph(0)


def make_gat(impl="neighbours", gather="onehot", max_degree=N, layers=3):
    return GATv2(dim=D, layers=layers, max_degree=max_degree, impl=impl, gather=gather)


@pytest.fixture(scope="module")
def gat_params(graph):
    x, adjacency, mask, _ = graph
    return jax.jit(make_gat().init)(key(1), x, adjacency, mask)


@pytest.fixture(scope="module")
def gcn_params(graph):
    x, adjacency, mask, _ = graph
    return jax.jit(GCN(dim=D).init)(key(2), x, adjacency, mask)


def scramble_masked(x, mask, seed=7):
    noise = jax.random.normal(key(seed), x.shape) * 100.0
    return jnp.where(mask[..., None], x, noise)


def permute(perm, x, adjacency, mask, priority):
    return x[:, perm], adjacency[:, perm][:, :, perm], mask[:, perm], priority[:, perm]


# ----------------------------------------------------------------------------- time encoding


def test_time_encoding_matches_formula_and_clips():
    tau = jnp.array([[0, 3, 509], [600, -4, 17]], jnp.int32)
    pe = np.asarray(sinusoidal_time_encoding(tau, 8))
    assert pe.shape == (2, 3, 8)
    t = np.clip(np.asarray(tau), 0, 509).astype(np.float64)[..., None]
    freq = 10000.0 ** (-np.arange(0, 8, 2) / 8)
    np.testing.assert_allclose(pe[..., 0::2], np.sin(t * freq), atol=1e-4)
    np.testing.assert_allclose(pe[..., 1::2], np.cos(t * freq), atol=1e-4)
    np.testing.assert_array_equal(pe[1, 0], pe[0, 2])  # 600 clipped to 509
    np.testing.assert_array_equal(pe[1, 1], pe[0, 0])  # negative clipped to 0


def test_time_encoding_rejects_odd_dim():
    with pytest.raises(ValueError, match="even dim"):
        sinusoidal_time_encoding(jnp.zeros(3, jnp.int32), 7)


# ----------------------------------------------------------------------------- masked softmax


def test_masked_softmax_empty_rows_are_zero_and_gradients_finite():
    logits = jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    mask = jnp.array([[True, False, True], [False, False, False]])
    weights = masked_softmax(logits, mask)
    e1, e3 = np.exp(1.0), np.exp(3.0)
    np.testing.assert_allclose(weights[0], [e1 / (e1 + e3), 0.0, e3 / (e1 + e3)], rtol=1e-6)
    assert float(weights[0, 1]) == 0.0
    assert np.all(np.asarray(weights[1]) == 0.0)
    grad = jax.grad(lambda z: jnp.sum(masked_softmax(z, mask) * jnp.arange(3.0)))(logits)
    assert np.all(np.isfinite(grad)) and np.all(np.asarray(grad)[~np.asarray(mask)] == 0.0)


# ----------------------------------------------------------------------------- GCN


def gcn_numpy(params, x, adjacency, mask):
    a = (adjacency | np.eye(x.shape[1], dtype=bool)) & mask[:, :, None] & mask[:, None, :]
    a = a.astype(np.float64)
    degree = a.sum(-1)
    with np.errstate(divide="ignore"):
        inv = np.where(degree > 0, degree**-0.5, 0.0)
    a_hat = inv[:, :, None] * a * inv[:, None, :]
    h = x.astype(np.float64)
    layers = sorted(params["params"])
    for i, name in enumerate(layers):
        p = params["params"][name]
        h = a_hat @ (h @ np.asarray(p["weight"]["kernel"], np.float64)) + np.asarray(p["bias"])
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return np.where(mask[..., None], h, 0.0)


def test_normalized_adjacency_zeroes_masked_rows_and_columns(graph):
    _, adjacency, mask, _ = graph
    a_hat = np.asarray(normalized_adjacency(adjacency, mask))
    padded = ~np.asarray(mask[0])
    assert np.all(a_hat[0][padded] == 0) and np.all(a_hat[0][:, padded] == 0)
    np.testing.assert_allclose(a_hat, a_hat.transpose(0, 2, 1), atol=1e-7)
    assert np.all(np.diagonal(a_hat[1]) > 0)


def test_gcn_matches_numpy_reference(graph, gcn_params):
    x, adjacency, mask, _ = graph
    params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(key(3), p.shape), gcn_params)
    out = GCN(dim=D).apply(params, x, adjacency, mask)
    assert out.shape == (B, N, D)
    expected = gcn_numpy(jax.tree.map(np.asarray, params), *map(np.asarray, (x, adjacency, mask)))
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-5)


def test_gcn_masked_slots_have_no_influence(graph, gcn_params):
    x, adjacency, mask, _ = graph
    gcn = GCN(dim=D)
    linked = adjacency | ~mask[:, :, None] | ~mask[:, None, :]  # even edges into padded slots
    out = gcn.apply(gcn_params, x, adjacency, mask)
    other = gcn.apply(gcn_params, scramble_masked(x, mask), linked & ~jnp.eye(N, dtype=bool), mask)
    np.testing.assert_array_equal(out, other)
    assert np.all(np.asarray(out)[~np.asarray(mask)] == 0.0)


def test_gcn_permutation_equivariance(graph, gcn_params):
    perm = np.random.default_rng(4).permutation(N)
    gcn = GCN(dim=D)
    out = gcn.apply(gcn_params, *graph[:3])
    out_perm = gcn.apply(gcn_params, *permute(perm, *graph)[:3])
    np.testing.assert_allclose(out_perm, out[:, perm], rtol=1e-5, atol=1e-6)


def test_gcn_dropout_only_in_training(graph, gcn_params):
    gcn = GCN(dim=D, dropout=0.5)
    params = jax.tree.map(lambda p: p + 0.3, gcn_params)
    eval_out = gcn.apply(params, *graph[:3])
    train_out = gcn.apply(params, *graph[:3], train=True, rngs={"dropout": key(5)})
    assert np.all(np.isfinite(train_out)) and not np.allclose(train_out, eval_out)


# ----------------------------------------------------------------------------- neighbour lists


def test_neighbour_lists_cover_adjacency_when_wide_enough(graph):
    _, adjacency, mask, priority = graph
    idx, nb_mask = map(np.asarray, neighbour_lists(adjacency, mask, N + 2, priority))
    assert idx.shape == (B, N, N + 2) and idx.dtype == np.int32
    adjacency, mask = np.asarray(adjacency), np.asarray(mask)
    for b in range(B):
        for i in range(N):
            assert idx[b, i, 0] == i and nb_mask[b, i, 0] == mask[b, i]
            listed = set(idx[b, i, 1:][nb_mask[b, i, 1:]])
            assert listed == set(np.flatnonzero(adjacency[b, i] & mask[b])) - {i}


def test_neighbour_lists_keep_highest_priority_when_truncated():
    adjacency = jnp.zeros((1, 6, 6), bool).at[0, 0, 1:].set(True).at[0, 1:, 0].set(True)
    mask = jnp.array([[True, True, True, True, False, True]])
    priority = jnp.array([[0.0, 5.0, 1.0, 3.0, 9.0, 4.0]])  # slot 4 is padded: never listed
    idx, nb_mask = neighbour_lists(adjacency, mask, 3, priority)
    np.testing.assert_array_equal(idx[0, 0], [0, 1, 5])
    assert bool(nb_mask[0, 0].all())
    idx, _ = neighbour_lists(adjacency, mask, 3)  # no priority: lowest slot indices
    np.testing.assert_array_equal(idx[0, 0], [0, 1, 2])


def test_neighbour_lists_never_list_masked_slots(graph):
    _, adjacency, mask, priority = graph
    full = jnp.broadcast_to(~jnp.eye(N, dtype=bool), adjacency.shape)  # everything linked
    idx, nb_mask = neighbour_lists(full, mask, 4, priority)
    listed_valid = np.take_along_axis(np.asarray(mask)[:, None, :].repeat(N, 1), np.asarray(idx), -1)
    assert np.all(listed_valid[np.asarray(nb_mask)])
    assert not np.any(np.asarray(nb_mask)[~np.asarray(mask)])


# ----------------------------------------------------------------------------- GATv2


def gat_layer_numpy(p, x, adjacency, mask):
    """One GATv2 layer, per node, straight from the formula."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), p)
    src = x @ p["source"]["kernel"] + p["source"]["bias"]
    tgt = x @ p["target"]["kernel"] + p["target"]["bias"]
    out = np.zeros((x.shape[0], p["bias"].shape[0]))
    for i in np.flatnonzero(mask):
        nbrs = [j for j in range(x.shape[0]) if mask[j] and (j == i or adjacency[i, j])]
        z = np.stack([tgt[i] + src[j] for j in nbrs])
        e = np.where(z > 0, z, 0.2 * z) @ p["att"]
        alpha = np.exp(e - e.max()) / np.exp(e - e.max()).sum()
        out[i] = alpha @ src[nbrs] + p["bias"]
    return out


@pytest.mark.parametrize("impl", ["dense", "neighbours"])
def test_gatv2_stack_matches_per_node_formula(graph, gat_params, impl):
    """Three layers of the formula with no activation between them."""
    x, adjacency, mask, _ = graph
    params = jax.tree.map(lambda a: a + 0.2 * jax.random.normal(key(13), a.shape), gat_params)
    out = make_gat(impl).apply(params, x, adjacency, mask)
    for b in range(B):
        h, a_b, m_b = (np.asarray(t)[b] for t in (x, adjacency, mask))
        for layer in ("layer0", "layer1", "layer2"):
            h = gat_layer_numpy(params["params"][layer], h, a_b, m_b)
        np.testing.assert_allclose(out[b], h, rtol=1e-4, atol=1e-5)


def gat_loss(params, x, adjacency, mask, model, global_node=False):
    out = model.apply(params, x, adjacency, mask, global_node=global_node)
    return jnp.sum(jnp.sin(out) * jnp.arange(out.size).reshape(out.shape) / out.size), out


gat_outputs_and_grads = jax.jit(
    jax.grad(gat_loss, argnums=(0, 1), has_aux=True), static_argnums=(4, 5)
)


@pytest.mark.slow
@pytest.mark.parametrize("global_node", [False, True])
def test_dense_equals_neighbours_values_and_grads(graph, gat_params, global_node):
    x, adjacency, mask, _ = graph
    if global_node:
        x, adjacency, mask = with_global_node(x, adjacency, mask, x[:, 0] * 0.5)
    max_deg = N + 1 if global_node else int(np.asarray(adjacency).sum(-1).max()) + 1
    ref_grads, ref_out = gat_outputs_and_grads(gat_params, x, adjacency, mask, make_gat("dense"), global_node)
    for method in ("onehot", "index"):
        model = make_gat("neighbours", method, max_degree=max_deg)
        grads, out = gat_outputs_and_grads(gat_params, x, adjacency, mask, model, global_node)
        np.testing.assert_allclose(out, ref_out, rtol=1e-5, atol=1e-6)
        for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads)):
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_gather_rows_equals_indexing_in_value_and_gradient_without_a_scatter(dtype):
    rng = np.random.default_rng(5)
    values = jnp.asarray(rng.normal(size=(2, 6, 4)), dtype)
    idx = jnp.asarray(rng.integers(0, 6, size=(2, 6, 3)), jnp.int32)
    weights = jnp.asarray(rng.normal(size=(2, 6, 3, 4)), dtype)
    indexing = lambda v: jax.vmap(lambda a, i: a[i])(v, idx)
    np.testing.assert_array_equal(gather_rows(values, idx), indexing(values))
    loss = lambda gather: lambda v: (gather(v).astype(jnp.float32) * weights).sum()
    got = jax.grad(loss(lambda v: gather_rows(v, idx)))(values)
    assert got.dtype == dtype
    np.testing.assert_allclose(np.float32(got), np.float32(jax.grad(loss(indexing))(values)), **({"rtol": 3e-2, "atol": 1e-2} if dtype == jnp.bfloat16 else {"rtol": 1e-6}))
    backward = str(jax.make_jaxpr(jax.grad(loss(lambda v: gather_rows(v, idx))))(values))
    assert "scatter" not in backward and "dot_general" in backward


def test_truncated_neighbours_differ_from_dense(graph, gat_params):
    x, adjacency, mask, priority = graph
    dense = make_gat("dense").apply(gat_params, x, adjacency, mask)
    narrow = make_gat("neighbours", max_degree=2).apply(gat_params, x, adjacency, mask, priority=priority)
    assert not np.allclose(dense, narrow, atol=1e-4)


GAT_VARIANTS = [("dense", "onehot", N), ("neighbours", "onehot", 3), ("neighbours", "index", 3)]


@pytest.mark.parametrize("impl, gather, max_degree", GAT_VARIANTS)
def test_gatv2_masked_slots_have_no_influence(graph, gat_params, impl, gather, max_degree):
    x, adjacency, mask, priority = graph
    model = make_gat(impl, gather, max_degree)
    linked = (adjacency | ~mask[:, :, None] | ~mask[:, None, :]) & ~jnp.eye(N, dtype=bool)
    out = model.apply(gat_params, x, adjacency, mask, priority=priority)
    other = model.apply(gat_params, scramble_masked(x, mask), linked, mask, priority=priority)
    np.testing.assert_array_equal(out, other)
    assert np.all(np.asarray(out)[~np.asarray(mask)] == 0.0)


@pytest.mark.parametrize("impl, gather, max_degree", GAT_VARIANTS)
def test_gatv2_permutation_equivariance(graph, gat_params, impl, gather, max_degree):
    perm = np.random.default_rng(14).permutation(N)
    model = make_gat(impl, gather, max_degree)
    x, adjacency, mask, priority = graph
    out = model.apply(gat_params, x, adjacency, mask, priority=priority)
    xp, ap, mp, pp = permute(perm, *graph)
    out_perm = model.apply(gat_params, xp, ap, mp, priority=pp)
    np.testing.assert_allclose(out_perm, out[:, perm], rtol=1e-5, atol=1e-6)


def test_gatv2_jit_batch_matches_single_env_vmap(graph, gat_params):
    model = make_gat("neighbours", max_degree=4)
    x, adjacency, mask, priority = graph
    batched = jax.jit(model.apply)(gat_params, x, adjacency, mask, priority=priority)
    single = jax.jit(jax.vmap(lambda x1, a1, m1, p1: model.apply(gat_params, x1[None], a1[None], m1[None], priority=p1[None])[0]))
    np.testing.assert_allclose(single(x, adjacency, mask, priority), batched, rtol=1e-5, atol=1e-6)


def test_gatv2_attention_dropout_in_training(graph, gat_params):
    model = GATv2(dim=D, attn_dropout=0.5, max_degree=N)
    eval_out = model.apply(gat_params, *graph[:3])
    train_out = model.apply(gat_params, *graph[:3], train=True, rngs={"dropout": key(6)})
    assert np.all(np.isfinite(train_out)) and not np.allclose(train_out, eval_out)


def test_gatv2_rejects_bad_arguments(graph, gat_params):
    x, adjacency, mask, _ = graph
    with pytest.raises(ValueError, match="impl"):
        make_gat("sparse").apply(gat_params, x, adjacency, mask)
    with pytest.raises(ValueError, match="adjacency must be bool"):
        make_gat().apply(gat_params, x, adjacency.astype(jnp.float32), mask)
    with pytest.raises(ValueError, match="priority"):
        make_gat().apply(gat_params, x, adjacency, mask, priority=jnp.zeros((B, N + 3)))


# ----------------------------------------------------------------------------- LTM global node


def test_global_node_links_only_retained_nodes(graph):
    x, adjacency, mask, _ = graph
    ltm = jnp.ones((B, D))
    x2, adj2, mask2 = with_global_node(x, adjacency, mask, ltm)
    assert x2.shape == (B, N + 1, D) and adj2.shape == (B, N + 1, N + 1) and mask2.shape == (B, N + 1)
    np.testing.assert_array_equal(adj2[:, N, :N], mask)
    np.testing.assert_array_equal(adj2[:, :N, N], mask)
    np.testing.assert_array_equal(adj2[:, :N, :N], adjacency)
    assert bool(mask2[:, N].all()) and not bool(adj2[:, N, N].any())
    nodes, ltm_back = split_global_node(x2)
    np.testing.assert_array_equal(nodes, x)
    np.testing.assert_array_equal(ltm_back, ltm)


@pytest.mark.parametrize("impl, gather, max_degree", GAT_VARIANTS)
def test_ltm_output_ignores_padded_and_forgotten_slots(graph, gat_params, impl, gather, max_degree):
    x, adjacency, mask, priority = graph
    forgotten = mask.at[1, 2].set(False)  # env 1 forgets node 2
    model = make_gat(impl, gather, max_degree)
    ltm = jnp.linspace(-1.0, 1.0, B * D).reshape(B, D)

    def run(features):
        graph2 = with_global_node(features, adjacency, forgotten, ltm)
        return split_global_node(model.apply(gat_params, *graph2, priority=priority, global_node=True))

    nodes, ltm_out = run(x)
    nodes2, ltm_out2 = run(scramble_masked(x, forgotten))
    np.testing.assert_array_equal(ltm_out, ltm_out2)
    np.testing.assert_array_equal(nodes, nodes2)
    assert nodes.shape == (B, N, D) and ltm_out.shape == (B, D)
    nodes3, ltm_out3 = run(x.at[1, 3].add(1.0))  # a retained node does reach the LTM
    assert not np.allclose(ltm_out3[1], ltm_out[1])


def test_gatv2_bfloat16_compute_is_close_to_float32(graph, gat_params):
    x, adjacency, mask, priority = graph
    bf16 = GATv2(dim=D, max_degree=4, dtype=jnp.bfloat16)
    out = jax.jit(bf16.apply)(gat_params, x, adjacency, mask, priority=priority)
    ref = jax.jit(make_gat(max_degree=4).apply)(gat_params, x, adjacency, mask, priority=priority)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, ref, atol=0.05 * float(np.abs(ref).max()))
