"""Graph layers over the padded node memory: time encoding, GCN (VGM), GATv2 (MemoNav), LTM node.

All functions are batched over a leading B; N is the number of node slots, D the feature size.
Graph inputs follow one convention: ``adjacency`` (B, N, N) bool without self-loops (self-loops
are added here), ``node_mask`` (B, N) bool, True for a retained node (False = padded or
forgotten).  Masked slots never influence any other slot, and their outputs are exactly 0.

GATv2 has two implementations with identical parameters:

* ``impl="dense"``: masked N×N softmax (REFERENCE.md §13) — the test reference; cost O(N²·D).
* ``impl="neighbours"``: padded neighbour lists of width K = ``max_degree`` (slot 0 the node
  itself, then up to K−1 graph neighbours; cost O(N·K·D)).  **Truncation rule:** a node with
  more than K−1 retained neighbours keeps the K−1 with the highest ``priority`` (ties: lower
  slot index first; without ``priority`` simply the lowest slot indices).  The policy passes the
  nodes' last-visit step, so the most recently visited neighbours are kept.  With
  K ≥ max degree + 1 both implementations compute the same function.

The neighbour features are gathered by indexing in both methods; they differ in the backward.
``gather="index"`` differentiates the indexing, a scatter-add, measured 8× slower on an H100 than
a one-hot einsum (DESIGN.md); ``gather="onehot"`` (default) sends the gradient back through the
one-hot matmul instead (`gather_rows`), so neither pass pays the other's price (the forward no
longer spends N·K·N·D multiply-adds on a one-hot product), and the attention-weighted sum then
runs through a dense (N, N) weight matrix (`aggregate`).  Same values and gradients.

The LTM (global node) is appended as node N by `with_global_node`, linked to every retained
node and never to padded or forgotten slots.  This departs from the reference (REFERENCE.md
§7.3), whose global node stays linked to forgotten nodes and, in batched training, to padded
slots.  In the neighbour form the global node (degree N) is handled apart: pass
``global_node=True`` and its own attention runs as one dense row over all nodes, while each
map node gets the global node as one extra, always-present neighbour slot — O(N·K) overall.
"""

from __future__ import annotations

import functools
from typing import Any, Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

GATv2Impl = Literal["neighbours", "dense"]
GATv2Gather = Literal["onehot", "index"]
GATV2_IMPLS = get_args(GATv2Impl)
GATHER_METHODS = get_args(GATv2Gather)
LEAKY_SLOPE = 0.2
PRIORITY_LIMIT = 1e30  # priorities are clipped to ±this so they rank above missing neighbours


def sinusoidal_time_encoding(tau: jnp.ndarray, dim: int, table_len: int = 510) -> jnp.ndarray:
    """Transformer sinusoidal encoding of relative time (VGM's PositionEncoding, REFERENCE §5).

    tau (...,) int -> (..., dim) float32; tau is clipped to [0, table_len − 1] (the reference
    indexes a table of 510 rows).  Even features are sin(τ·ω_i), odd ones cos(τ·ω_i), with
    ω_i = 10000^(−2i/dim).
    """
    if dim < 2 or dim % 2:
        raise ValueError(f"sinusoidal_time_encoding needs an even dim >= 2, got {dim}.")
    if table_len < 1:
        raise ValueError(f"table_len must be >= 1, got {table_len}.")
    t = jnp.clip(jnp.asarray(tau), 0, table_len - 1).astype(jnp.float32)
    freq = jnp.exp(jnp.arange(0, dim, 2, dtype=jnp.float32) * (-jnp.log(10000.0) / dim))
    angle = t[..., None] * freq
    return jnp.stack([jnp.sin(angle), jnp.cos(angle)], axis=-1).reshape(*t.shape, dim)


def masked_softmax(logits: jnp.ndarray, mask: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """Softmax over ``axis`` restricted to ``mask``; exactly 0 where masked, 0 for empty rows.

    logits (...) float, mask broadcastable to logits (bool) -> (...) float32.  No NaN in values
    or gradients, whatever the masked logits hold.
    """
    logits = jnp.where(mask, logits.astype(jnp.float32), -jnp.inf)
    peak = jax.lax.stop_gradient(jnp.max(logits, axis=axis, keepdims=True))
    peak = jnp.where(jnp.isfinite(peak), peak, 0.0)
    weights = jnp.where(mask, jnp.exp(logits - peak), 0.0)
    total = jnp.sum(weights, axis=axis, keepdims=True)
    return weights / jnp.where(total > 0, total, 1.0)


def check_graph_inputs(x, adjacency, node_mask, where: str) -> None:
    """Raise a ValueError unless x (B,N,D), adjacency (B,N,N) bool, node_mask (B,N) bool."""
    if x.ndim != 3:
        raise ValueError(f"{where}: x must be (B, N, D), got shape {x.shape}.")
    batch, nodes = x.shape[:2]
    if adjacency.shape != (batch, nodes, nodes) or adjacency.dtype != jnp.bool_:
        raise ValueError(
            f"{where}: adjacency must be bool (B, N, N) = {(batch, nodes, nodes)}, got "
            f"{adjacency.dtype} {adjacency.shape}; convert with adjacency.astype(bool)."
        )
    if node_mask.shape != (batch, nodes) or node_mask.dtype != jnp.bool_:
        raise ValueError(
            f"{where}: node_mask must be bool (B, N) = {(batch, nodes)}, got "
            f"{node_mask.dtype} {node_mask.shape}."
        )


def attention_mask(adjacency: jnp.ndarray, node_mask: jnp.ndarray) -> jnp.ndarray:
    """Who attends to whom: (adjacency ∨ I) restricted to retained pairs.

    adjacency (B, N, N) bool, node_mask (B, N) bool -> (B, N, N) bool; row i = receivers' view.
    """
    eye = jnp.eye(adjacency.shape[-1], dtype=bool)
    return (adjacency | eye) & node_mask[:, :, None] & node_mask[:, None, :]


def normalized_adjacency(adjacency: jnp.ndarray, node_mask: jnp.ndarray) -> jnp.ndarray:
    """Kipf's Â = D^{-1/2}(A + I)D^{-1/2} over retained nodes, with 1/0 → 0.

    adjacency (B, N, N) bool, node_mask (B, N) bool -> (B, N, N) float32.  Rows and columns of
    masked slots are all zero (the reference gives padded slots a self-loop; harmless there,
    removed here).
    """
    a_plus_i = attention_mask(adjacency, node_mask).astype(jnp.float32)
    degree = a_plus_i.sum(axis=-1)
    inv_sqrt = jnp.where(degree > 0, jax.lax.rsqrt(jnp.maximum(degree, 1.0)), 0.0)
    return inv_sqrt[:, :, None] * a_plus_i * inv_sqrt[:, None, :]


class GraphConvolution(nn.Module):
    """One Kipf layer: Â·(X·W) + b; Xavier-normal W (gain 0.02, VGM), zero b."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, a_hat: jnp.ndarray) -> jnp.ndarray:
        """x (B, N, D_in), a_hat (B, N, N) -> (B, N, features)."""
        support = nn.Dense(
            self.features,
            use_bias=False,
            kernel_init=nn.initializers.variance_scaling(0.02**2, "fan_avg", "normal"),
            dtype=self.dtype,
            name="weight",
        )(x)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        return jnp.einsum("bij,bjd->bid", a_hat.astype(support.dtype), support) + bias


class GCN(nn.Module):
    """VGM's graph encoder: ``layers`` GraphConvolutions, ReLU + dropout between them."""

    dim: int = 512
    layers: int = 3
    dropout: float = 0.1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, adjacency, node_mask, train: bool = False) -> jnp.ndarray:
        """x (B, N, D_in), adjacency (B, N, N) bool, node_mask (B, N) bool -> (B, N, dim).

        Masked slots neither send nor receive messages and output exactly 0.  Dropout (needs a
        'dropout' rng) only when ``train``.
        """
        check_graph_inputs(x, adjacency, node_mask, "GCN")
        if self.layers < 1:
            raise ValueError(f"GCN.layers must be >= 1, got {self.layers}.")
        a_hat = normalized_adjacency(adjacency, node_mask)
        h = x
        for layer in range(self.layers):
            h = GraphConvolution(self.dim, self.dtype, name=f"layer{layer}")(h, a_hat)
            if layer < self.layers - 1:
                h = nn.Dropout(self.dropout)(nn.relu(h), deterministic=not train)
        return jnp.where(node_mask[..., None], h, 0.0).astype(jnp.float32)


@struct.dataclass
class Neighbourhood:
    """Padded neighbour lists of the map nodes, built once and shared by all GATv2 layers.

    Fields (M = map nodes, K = list width):
      idx:         (B, M, K) int32, slot 0 the node itself; unused entries point at the node.
      mask:        (B, M, K) bool.
      onehot_backward: static; True: gradients flow back through a one-hot product (`gather_rows`).
      global_link: (B, M) bool, map node i also attends to the global node; None without one.
      global_row:  (B, M + 1) bool, whom the global node attends to (itself last); or None.
    """

    idx: jnp.ndarray
    mask: jnp.ndarray
    onehot_backward: bool = struct.field(pytree_node=False, default=True)
    global_link: jnp.ndarray | None = None
    global_row: jnp.ndarray | None = None


def neighbour_lists(adjacency, node_mask, max_degree: int, priority=None):
    """Padded neighbour lists: self first, then up to K − 1 = max_degree − 1 neighbours.

    adjacency (B, N, N) bool, node_mask (B, N) bool, priority (B, N) float or None ->
    (idx (B, N, K) int32, mask (B, N, K) bool).  Only retained neighbours of retained nodes are
    listed.  Neighbours with the highest ``priority`` are kept (ties and priority=None: lower
    slot index first), listed in that order.  Unused entries point at the node itself, masked.
    """
    if max_degree < 1:
        raise ValueError(
            f"max_degree (the list width K, self included) must be >= 1, got {max_degree}."
        )
    batch, nodes = node_mask.shape
    if priority is None:
        priority = jnp.zeros((batch, nodes), jnp.float32)
    if priority.shape != (batch, nodes):
        raise ValueError(f"priority must be (B, N) = {(batch, nodes)}, got {priority.shape}.")
    self_idx = jnp.broadcast_to(jnp.arange(nodes, dtype=jnp.int32)[:, None], (batch, nodes, 1))
    candidate = attention_mask(adjacency, node_mask) & ~jnp.eye(nodes, dtype=bool)
    kept = min(max_degree - 1, nodes - 1)
    idx, mask = [self_idx], [node_mask[:, :, None]]
    if kept > 0:
        ranked = jnp.clip(priority.astype(jnp.float32), -PRIORITY_LIMIT, PRIORITY_LIMIT)
        score = jnp.where(candidate, ranked[:, None, :], -jnp.inf)
        top_idx = jax.lax.top_k(score, kept)[1].astype(jnp.int32)
        top_ok = jnp.take_along_axis(candidate, top_idx, axis=-1)
        idx.append(jnp.where(top_ok, top_idx, self_idx))
        mask.append(top_ok)
    padding = max_degree - 1 - kept
    if padding:
        idx.append(jnp.broadcast_to(self_idx, (batch, nodes, padding)))
        mask.append(jnp.zeros((batch, nodes, padding), bool))
    return jnp.concatenate(idx, axis=-1), jnp.concatenate(mask, axis=-1)


def build_neighbourhood(adjacency, node_mask, max_degree, priority, gather, global_node):
    """The `Neighbourhood` of a graph whose last node is a global node when ``global_node``.

    adjacency (B, N, N) bool, node_mask (B, N) bool, priority (B, N) / (B, N − 1) or None.
    """
    if not global_node:
        idx, mask = neighbour_lists(adjacency, node_mask, max_degree, priority)
        return Neighbourhood(idx, mask, gather == "onehot")
    maps = node_mask.shape[1] - 1
    if priority is not None and priority.shape[1] == maps + 1:
        priority = priority[:, :maps]
    allowed = attention_mask(adjacency, node_mask)
    idx, mask = neighbour_lists(
        adjacency[:, :maps, :maps], node_mask[:, :maps], max_degree, priority
    )
    return Neighbourhood(
        idx,
        mask,
        gather == "onehot",
        global_link=allowed[:, :maps, maps],
        global_row=allowed[:, maps],
    )


def gather_rows(values: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """values (B, M, D), idx (B, N, K) int in [0, M) -> (B, N, K, D) = values[b, idx[b, i, k]].

    The forward indexes; the backward is the one-hot product onehot(idx)ᵀ · g, not a scatter-add.
    """
    return _gather_rows(values, idx, values.shape[1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _gather_rows(values, idx, rows: int):
    return jax.vmap(lambda v, i: v[i])(values, idx)


def _gather_rows_fwd(values, idx, rows):
    return _gather_rows(values, idx, rows), (idx, jnp.zeros((0,), values.dtype))


def _gather_rows_bwd(rows, residual, grad):
    idx, like = residual
    onehot = jax.nn.one_hot(idx, rows, dtype=grad.dtype)
    values_grad = jnp.einsum("bikm,bikd->bmd", onehot, grad).astype(like.dtype)
    return values_grad, np.zeros(idx.shape, jax.dtypes.float0)


_gather_rows.defvjp(_gather_rows_fwd, _gather_rows_bwd)


def gather_neighbours(values: jnp.ndarray, hood: Neighbourhood) -> jnp.ndarray:
    """values (B, M, D) -> (B, M, K, D): row k of node i is values[idx[i, k]]."""
    if hood.onehot_backward:
        return gather_rows(values, hood.idx)
    return jax.vmap(lambda v, i: v[i])(values, hood.idx)


def aggregate(alpha: jnp.ndarray, near: jnp.ndarray, values: jnp.ndarray, hood: Neighbourhood) -> jnp.ndarray:
    """Σ_k alpha[b, i, k] · values[b, idx[b, i, k]]: alpha (B, M, K), near (B, M, K, D) the
    gathered values, values (B, M, D) -> (B, M, D).

    With `onehot_backward` the weights are first scattered into a dense (B, M, M) matrix and
    multiplied with values: no pass over the K-times larger `near`, in either direction.
    """
    if not hood.onehot_backward:
        return jnp.einsum("bik,bikd->bid", alpha, near)
    onehot = jax.nn.one_hot(hood.idx, values.shape[1], dtype=alpha.dtype)
    return jnp.einsum("bim,bmd->bid", jnp.einsum("bik,bikm->bim", alpha, onehot), values)


class GATv2Layer(nn.Module):
    """One single-head GATv2 layer (PyG GATv2Conv semantics, REFERENCE.md §7.2).

    e_ij = aᵀ LeakyReLU_0.2(W_r x_i + W_l x_j), α_i· = softmax over i's neighbours (self
    included), out_i = Σ_j α_ij W_l x_j + b.  W_l and W_r are separate affine maps (bias on, as
    in PyG), Glorot init; attention dropout on α in training.
    """

    dim: int
    attn_dropout: float = 0.1
    dtype: Any = jnp.float32

    def setup(self):
        glorot = nn.initializers.glorot_uniform()
        self.source = nn.Dense(self.dim, kernel_init=glorot, dtype=self.dtype)  # W_l
        self.target = nn.Dense(self.dim, kernel_init=glorot, dtype=self.dtype)  # W_r
        self.att = self.param("att", lambda k, s: glorot(k, (s[0], 1))[:, 0], (self.dim,))
        self.bias = self.param("bias", nn.initializers.zeros, (self.dim,))
        self.dropout = nn.Dropout(self.attn_dropout)

    def _logits(self, target, source):
        return jnp.einsum("...d,d->...", nn.leaky_relu(target + source, LEAKY_SLOPE), self.att)

    def _weights(self, logits, mask, train):
        return self.dropout(masked_softmax(logits, mask), deterministic=not train)

    def dense(self, x: jnp.ndarray, allowed: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        """x (B, N, D_in), allowed (B, N, N) bool (`attention_mask`) -> (B, N, dim)."""
        source, target = self.source(x), self.target(x)
        alpha = self._weights(self._logits(target[:, :, None], source[:, None]), allowed, train)
        return jnp.einsum("bij,bjd->bid", alpha.astype(source.dtype), source) + self.bias

    def neighbours(self, x: jnp.ndarray, hood: Neighbourhood, train: bool = False) -> jnp.ndarray:
        """x (B, N, D_in) (global node last if hood has one), hood -> (B, N, dim)."""
        source, target = self.source(x), self.target(x)
        maps = hood.idx.shape[1]
        near = gather_neighbours(source[:, :maps], hood)
        logits = self._logits(target[:, :maps, None], near)
        if hood.global_link is not None:
            return self._with_global(source, target, near, logits, hood, train)
        alpha = self._weights(logits, hood.mask, train).astype(near.dtype)
        return aggregate(alpha, near, source[:, :maps], hood) + self.bias

    def _with_global(self, source, target, near, logits, hood, train):
        """Map nodes: K list slots + the global node as one extra slot; global node: a dense row."""
        maps = near.shape[1]
        glob_src, glob_tgt = source[:, maps], target[:, maps]
        to_glob = self._logits(target[:, :maps], glob_src[:, None])
        mask = jnp.concatenate([hood.mask, hood.global_link[..., None]], axis=-1)
        alpha = self._weights(jnp.concatenate([logits, to_glob[..., None]], -1), mask, train)
        alpha = alpha.astype(near.dtype)
        out_maps = aggregate(alpha[..., :-1], near, source[:, :maps], hood)
        out_maps = out_maps + alpha[..., -1:] * glob_src[:, None]
        glob_alpha = self._weights(self._logits(glob_tgt[:, None], source), hood.global_row, train)
        out_glob = jnp.einsum("bj,bjd->bd", glob_alpha.astype(source.dtype), source)
        return jnp.concatenate([out_maps, out_glob[:, None]], axis=1) + self.bias


class GATv2(nn.Module):
    """MemoNav's graph encoder: ``layers`` GATv2 layers, no activation between them.

    impl: "neighbours" (padded lists, width ``max_degree`` incl. self; see the module docstring
    for the truncation rule) or "dense" (masked N×N, the reference).  gather: "onehot" | "index"
    (neighbours only).  Both impls share one parameter tree.
    """

    dim: int = 512
    layers: int = 3
    attn_dropout: float = 0.1
    max_degree: int = 8
    impl: str = "neighbours"
    gather: str = "onehot"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self, x, adjacency, node_mask, train: bool = False, priority=None, global_node: bool = False
    ):
        """x (B, N, D_in), adjacency (B, N, N) bool, node_mask (B, N) bool -> (B, N, dim).

        priority (B, N) f32, optional: ranks neighbours for truncation (higher kept first).
        global_node: the last node is the LTM made by `with_global_node` (the neighbours impl
        then treats it apart; the dense impl needs no flag).  Masked slots output exactly 0.
        Attention dropout (needs a 'dropout' rng) only when ``train``.
        """
        self._check(x, adjacency, node_mask, priority, global_node)
        layers = [
            GATv2Layer(self.dim, self.attn_dropout, self.dtype, name=f"layer{i}")
            for i in range(self.layers)
        ]
        h = x
        if self.impl == "dense":
            allowed = attention_mask(adjacency, node_mask)
            for layer in layers:
                h = layer.dense(h, allowed, train)
        else:
            hood = build_neighbourhood(
                adjacency, node_mask, self.max_degree, priority, self.gather, global_node
            )
            for layer in layers:
                h = layer.neighbours(h, hood, train)
        return jnp.where(node_mask[..., None], h, 0.0).astype(jnp.float32)

    def _check(self, x, adjacency, node_mask, priority, global_node):
        check_graph_inputs(x, adjacency, node_mask, "GATv2")
        if self.impl not in GATV2_IMPLS:
            raise ValueError(f"GATv2.impl must be one of {GATV2_IMPLS}, got {self.impl!r}.")
        if self.gather not in GATHER_METHODS:
            raise ValueError(f"GATv2.gather must be one of {GATHER_METHODS}, got {self.gather!r}.")
        if self.layers < 1 or self.max_degree < 1:
            raise ValueError(
                f"GATv2 needs layers >= 1 and max_degree >= 1, got layers={self.layers}, "
                f"max_degree={self.max_degree}."
            )
        batch, nodes = node_mask.shape
        shapes = [(batch, nodes)] + ([(batch, nodes - 1)] if global_node else [])
        if priority is not None and priority.shape not in shapes:
            raise ValueError(f"GATv2: priority must have shape in {shapes}, got {priority.shape}.")
        if global_node and nodes < 2:
            raise ValueError("GATv2: global_node=True needs N >= 2 (map nodes + the global node).")


def with_global_node(x, adjacency, node_mask, ltm):
    """Append the LTM as node N, linked to every retained node (never padded/forgotten slots).

    x (B, N, D), adjacency (B, N, N) bool, node_mask (B, N) bool, ltm (B, D) ->
    (x' (B, N+1, D), adjacency' (B, N+1, N+1) bool, mask' (B, N+1) bool).  The global node is
    always retained.  Run `GATv2` on the result with ``global_node=True``, then split the output
    with `split_global_node`.
    """
    check_graph_inputs(x, adjacency, node_mask, "with_global_node")
    if ltm.shape != (x.shape[0], x.shape[2]):
        expected = (x.shape[0], x.shape[2])
        raise ValueError(f"with_global_node: ltm must be (B, D) = {expected}, got {ltm.shape}.")
    batch, nodes = node_mask.shape
    x_out = jnp.concatenate([x, ltm[:, None].astype(x.dtype)], axis=1)
    adj = jnp.zeros((batch, nodes + 1, nodes + 1), bool).at[:, :nodes, :nodes].set(adjacency)
    adj = adj.at[:, :nodes, nodes].set(node_mask).at[:, nodes, :nodes].set(node_mask)
    mask = jnp.concatenate([node_mask, jnp.ones((batch, 1), bool)], axis=1)
    return x_out, adj, mask


def split_global_node(out: jnp.ndarray):
    """out (B, N+1, D) -> (nodes (B, N, D), ltm_out (B, D)): undo `with_global_node`."""
    if out.ndim != 3 or out.shape[1] < 2:
        raise ValueError(f"split_global_node: expected (B, N+1, D) with N >= 1, got {out.shape}.")
    return out[:, :-1], out[:, -1]
