"""Single-query cross-attention decoders D_cur / D_goal (REFERENCE.md §6).

One post-norm block with no self-attention sub-layer:

    x = LN(q + Drop(MHA(q, K = V = tokens)))
    y = LN(x + Drop(W2 · Drop(ReLU(W1 · x))))

MHA is PyTorch's ``nn.MultiheadAttention`` semantics (input projections with bias, scaled dot
product per head, dropout on the attention weights, output projection), with a key padding mask.
The returned attention is the head average of the softmax weights *before* dropout (PyTorch
returns them after dropout in training; only evaluation-time weights feed forgetting, where the
two agree).  Masked tokens get weight exactly 0 and cannot influence the output; a row with no
valid token attends to nothing (output = LN of the query plus projection biases), never NaN.

With one query the key and value projections need not touch every token (same parameters, same
function up to rounding): q·(W_k t + b_k) = (W_kᵀq)·t + q·b_k and Σ α (W_v t + b_v) =
W_v(Σ α t) + (Σ α) b_v, so the N×D×D projections become one D×D product per head and query.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from memonav_jax.agent.graph import masked_softmax

LAYER_NORM_EPSILON = 1e-5  # PyTorch's default


class Projection(nn.Module):
    """The parameters of an `nn.Dense(features, kernel_init=...)` (same names, shapes and
    initialisation), for callers that apply the kernel in another order than x·W + b."""

    in_features: int
    features: int
    kernel_init: Any = nn.initializers.xavier_uniform()

    @nn.compact
    def __call__(self):
        """-> (kernel (in_features, features), bias (features,)) float32."""
        kernel = self.param("kernel", self.kernel_init, (self.in_features, self.features))
        return kernel, self.param("bias", nn.initializers.zeros, (self.features,))


class AttentionDecoder(nn.Module):
    """One-layer post-norm cross-attention decoder with a single query token."""

    dim: int = 512
    heads: int = 4
    ffn: int = 1024
    dropout: float = 0.1
    dtype: Any = jnp.float32

    def _dense(self, features: int, name: str) -> nn.Dense:
        glorot = nn.initializers.xavier_uniform()
        return nn.Dense(features, kernel_init=glorot, dtype=self.dtype, name=name)

    def _check(self, query, tokens, token_mask):
        if self.dim % self.heads:
            raise ValueError(
                f"AttentionDecoder: dim ({self.dim}) must be divisible by heads ({self.heads})."
            )
        if query.ndim != 2 or query.shape[-1] != self.dim:
            raise ValueError(
                f"AttentionDecoder: query must be (B, dim={self.dim}), got {query.shape}."
            )
        if tokens.ndim != 3 or tokens.shape[0] != query.shape[0]:
            raise ValueError(
                f"AttentionDecoder: tokens must be (B={query.shape[0]}, N, D), got {tokens.shape}."
            )
        if token_mask.shape != tokens.shape[:2] or token_mask.dtype != jnp.bool_:
            raise ValueError(
                f"AttentionDecoder: token_mask must be bool (B, N) = {tokens.shape[:2]}, got "
                f"{token_mask.dtype} {token_mask.shape}."
            )

    @nn.compact
    def __call__(self, query, tokens, token_mask, train: bool = False):
        """query (B, dim), tokens (B, N, D), token_mask (B, N) bool ->
        (out (B, dim) float32, attention (B, N) float32 head-averaged, 0 on masked tokens).

        Dropout (needs a 'dropout' rng) only when ``train``.
        """
        self._check(query, tokens, token_mask)
        batch, head_dim = token_mask.shape[0], self.dim // self.heads
        q = self._dense(self.dim, "query")(query).reshape(batch, self.heads, head_dim)
        weights, attended = self._attend(q, tokens.astype(self.dtype), token_mask, train)
        attended = self._dense(self.dim, "attention_out")(attended)
        x = self._post_norm(query, attended, train, "attention_norm")
        hidden = nn.relu(self._dense(self.ffn, "ffn_in")(x))
        hidden = nn.Dropout(self.dropout)(hidden, deterministic=not train)
        y = self._post_norm(x, self._dense(self.dim, "ffn_out")(hidden), train, "ffn_norm")
        return y.astype(jnp.float32), weights.mean(axis=1)

    def _attend(self, q, tokens, token_mask, train):
        """Per-head softmax weights (B, H, N) over the tokens and the attended values (B, dim)."""
        heads, head_dim, features = self.heads, self.dim // self.heads, tokens.shape[-1]
        k_kernel, k_bias = Projection(features, self.dim, name="key")()
        v_kernel, v_bias = Projection(features, self.dim, name="value")()
        cast = lambda x: x.astype(self.dtype)
        q_keys = jnp.einsum("fhd,bhd->bhf", cast(k_kernel).reshape(features, heads, head_dim), q)
        offset = jnp.einsum("hd,bhd->bh", cast(k_bias).reshape(heads, head_dim), q)
        logits = jnp.einsum("bnf,bhf->bhn", tokens, q_keys) + offset[..., None]
        weights = masked_softmax(logits / jnp.sqrt(jnp.float32(head_dim)), token_mask[:, None, :])
        dropped = nn.Dropout(self.dropout)(weights, deterministic=not train)
        pooled = jnp.einsum("bhn,bnf->bhf", dropped.astype(tokens.dtype), tokens)
        attended = jnp.einsum("bhf,fhd->bhd", pooled, cast(v_kernel).reshape(features, heads, head_dim))
        attended = attended + dropped.sum(-1)[..., None].astype(attended.dtype) * cast(v_bias).reshape(heads, head_dim)
        return weights, attended.reshape(q.shape[0], self.dim)

    def _post_norm(self, residual, update, train, name):
        update = nn.Dropout(self.dropout)(update, deterministic=not train)
        norm = nn.LayerNorm(epsilon=LAYER_NORM_EPSILON, dtype=self.dtype, name=name)
        return norm(residual + update)
