"""Visual encoders: F_vis (trainable GroupNorm ResNet-18) and F_loc (localisation encoder).

Both take a batch of RGB-D panoramas, NHWC: ``rgb`` uint8 (B, H, W, 3) and ``depth`` float32
(B, H, W, 1) in [0, 1]; the network input is the 4-channel ``[rgb / 255, depth]``.

* `VisualEncoder` (F_vis, REFERENCE.md §4b): `RunningMeanAndVar` input normalisation, a
  habitat-baselines GroupNorm ResNet-18 (base 32 → widths 32/64/128/256, GN groups = base/2 in
  every layer), then a 3×3 "compression" conv to C = round(out_dim / (h·w)) channels +
  GroupNorm(1, C) with no ReLU, flattened.  For a 64×252 panorama the final map is 2×8, so
  C = 32 and the flat vector is exactly 512 (no Linear).  For other input sizes where C·h·w
  differs from ``out_dim`` a Linear maps the flat vector to ``out_dim`` (our addition; the
  reference only ever ran 64×252).  The flatten order is NHWC (h, w, c), not PyTorch's (c, h, w):
  irrelevant unless weights are ported.
* `LocalizationEncoder` (F_loc, REFERENCE.md §4a): torchvision-style ResNet-18 (base 64), global
  average pool, MLP head 8·base → head_hidden → out_dim, L2-normalised output.  The reference
  uses BatchNorm in eval mode with frozen weights, i.e. a fixed per-channel affine.  We default to
  GroupNorm because the same network must first be *pretrained* here (contrastively, no weights
  are available): GroupNorm behaves identically in pretraining and at use, needs no batch
  statistics (no cross-device sync, works at batch 1, no train/eval mismatch), and carries no
  ``batch_stats`` collection.  ``norm="batch"`` is available for porting BatchNorm weights.

Convolutions compute in ``dtype`` (e.g. ``jnp.bfloat16``) with float32 parameters; outputs are
returned in float32.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

NORM_KINDS = ("group", "batch", "none")
NORM_EPSILON = 1e-5  # PyTorch's GroupNorm / BatchNorm default
INPUT_CHANNELS = 4  # RGB + depth


@dataclasses.dataclass(frozen=True)
class ResNetConfig:
    """Settings of a ResNet-18-like backbone.

    base_width: channels of the stem and stage 1; stages have widths w, 2w, 4w, 8w.
    blocks:     BasicBlocks per stage (ResNet-18: (2, 2, 2, 2)); stage strides are 1, 2, 2, 2.
    norm:       "group" (GroupNorm with ``groups`` groups everywhere), "batch" (BatchNorm whose
                running statistics live in ``batch_stats``) or "none".
    groups:     GroupNorm groups; None means base_width // 2 (habitat's rule, 16 for base 32).
    """

    base_width: int = 32
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    norm: str = "group"
    groups: int | None = None

    def __post_init__(self):
        if self.norm not in NORM_KINDS:
            raise ValueError(f"ResNetConfig.norm must be one of {NORM_KINDS}, got {self.norm!r}.")
        if self.base_width < 1 or not self.blocks or min(self.blocks) < 1:
            raise ValueError(
                f"ResNetConfig needs base_width >= 1 and a non-empty blocks tuple of counts >= 1, "
                f"got base_width={self.base_width}, blocks={self.blocks}."
            )
        if self.norm == "group" and self.base_width % self.num_groups:
            raise ValueError(
                f"GroupNorm groups ({self.num_groups}) must divide base_width ({self.base_width}); "
                "use an even base_width or set groups explicitly."
            )

    @property
    def num_groups(self) -> int:
        """GroupNorm groups used in every backbone layer."""
        return self.groups if self.groups is not None else max(1, self.base_width // 2)

    @property
    def widths(self) -> tuple[int, ...]:
        """Output channels of each stage."""
        return tuple(self.base_width * 2**stage for stage in range(len(self.blocks)))


def encoder_input(rgb: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
    """Stack a panorama into the network input.

    rgb (B, H, W, 3) uint8, depth (B, H, W, 1) float in [0, 1] -> (B, H, W, 4) float32
    ``[rgb / 255, depth]``.
    """
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be (B, H, W, 3) uint8, got shape {rgb.shape}.")
    if depth.shape != rgb.shape[:-1] + (1,):
        raise ValueError(
            f"depth must be (B, H, W, 1) matching rgb {rgb.shape}, got {depth.shape}; "
            "add the channel axis with depth[..., None] if it is missing."
        )
    return jnp.concatenate([rgb.astype(jnp.float32) / 255.0, depth.astype(jnp.float32)], axis=-1)


def make_norm(kind: str, groups: int, update_stats: bool, dtype: Any, name: str) -> nn.Module:
    """A normalisation layer of the given kind ("group" | "batch" | "none")."""
    if kind == "group":
        return nn.GroupNorm(num_groups=groups, epsilon=NORM_EPSILON, dtype=dtype, name=name)
    if kind == "batch":
        return nn.BatchNorm(
            use_running_average=not update_stats,
            momentum=0.9,
            epsilon=NORM_EPSILON,
            dtype=dtype,
            name=name,
        )
    return lambda x: x


def make_conv(features: int, kernel: int, stride: int, bias: bool, dtype: Any, name: str):
    """A PyTorch-padded (kernel // 2) NHWC convolution with He-normal init."""
    pad = kernel // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=bias,
        kernel_init=nn.initializers.kaiming_normal(),
        dtype=dtype,
        name=name,
    )


class RunningMeanAndVar(nn.Module):
    """Per-channel input normalisation with running statistics (habitat-baselines').

    Statistics ``mean`` (C,), ``var`` (C,), ``count`` () live in the ``batch_stats`` collection,
    start at 0 and are updated (parallel-variance merge of the batch's mean/var over B·H·W) only
    when called with ``update_stats=True`` and ``mutable=['batch_stats']``.  The output is
    ``(x - mean) / sqrt(max(var, var_floor))`` using the (possibly just updated) statistics.
    """

    var_floor: float = 1e-2

    @nn.compact
    def __call__(self, x: jnp.ndarray, update_stats: bool = False) -> jnp.ndarray:
        """x (B, H, W, C) float32 -> (B, H, W, C) float32."""
        channels = x.shape[-1]
        mean = self.variable("batch_stats", "mean", jnp.zeros, (channels,), jnp.float32)
        var = self.variable("batch_stats", "var", jnp.zeros, (channels,), jnp.float32)
        count = self.variable("batch_stats", "count", jnp.zeros, (), jnp.float32)
        if update_stats and not self.is_initializing():
            if not self.is_mutable_collection("batch_stats"):
                raise ValueError("update_stats=True needs apply(..., mutable=['batch_stats']).")
            self._merge_batch(x, mean, var, count)
        scale = jnp.sqrt(jnp.maximum(var.value, self.var_floor))
        return (x - mean.value) / scale

    @staticmethod
    def _merge_batch(x, mean, var, count):
        batch_count = jnp.float32(math.prod(x.shape[:-1]))
        batch_mean = x.mean(axis=(0, 1, 2))
        batch_var = jnp.square(x - batch_mean).mean(axis=(0, 1, 2))
        total = count.value + batch_count
        delta = batch_mean - mean.value
        sum_sq = (
            var.value * count.value
            + batch_var * batch_count
            + jnp.square(delta) * count.value * batch_count / total
        )
        mean.value = mean.value + delta * batch_count / total
        var.value = sum_sq / total
        count.value = total


class BasicBlock(nn.Module):
    """ResNet BasicBlock: conv3×3(stride)-norm-ReLU-conv3×3-norm + shortcut, then ReLU."""

    features: int
    stride: int
    config: ResNetConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, update_stats: bool = False) -> jnp.ndarray:
        """x (B, H, W, C_in) -> (B, ⌈H/stride⌉, ⌈W/stride⌉, features)."""
        cfg, bias = self.config, self.config.norm == "none"

        def norm(name):
            return make_norm(cfg.norm, cfg.num_groups, update_stats, self.dtype, name)

        out = make_conv(self.features, 3, self.stride, bias, self.dtype, "conv1")(x)
        out = nn.relu(norm("norm1")(out))
        out = norm("norm2")(make_conv(self.features, 3, 1, bias, self.dtype, "conv2")(out))
        shortcut = x
        if self.stride != 1 or x.shape[-1] != self.features:
            shortcut = make_conv(self.features, 1, self.stride, bias, self.dtype, "down_conv")(x)
            shortcut = norm("down_norm")(shortcut)
        return nn.relu(out + shortcut)


class ResNetBackbone(nn.Module):
    """ResNet-18-like trunk: stem 7×7/2-norm-ReLU-maxpool 3×3/2, then stages (strides 1,2,2,2).

    For a 64×252 input the output map is 2×8 (252 → 126 → 63 → 32 → 16 → 8).
    """

    config: ResNetConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, update_stats: bool = False) -> jnp.ndarray:
        """x (B, H, W, C) -> (B, h, w, 8·base_width) for 4 stages (h ≈ H/32, w ≈ W/32)."""
        cfg = self.config
        x = make_conv(cfg.base_width, 7, 2, cfg.norm == "none", self.dtype, "stem_conv")(x)
        x = make_norm(cfg.norm, cfg.num_groups, update_stats, self.dtype, "stem_norm")(x)
        x = nn.max_pool(nn.relu(x), (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for stage, (width, count) in enumerate(zip(cfg.widths, cfg.blocks)):
            for block in range(count):
                stride = 2 if stage > 0 and block == 0 else 1
                x = BasicBlock(width, stride, cfg, self.dtype, name=f"stage{stage}_block{block}")(
                    x, update_stats
                )
        return x


class VisualEncoder(nn.Module):
    """F_vis: trainable GroupNorm ResNet-18 + compression to a flat ``out_dim`` vector.

    Variables: ``params`` and ``batch_stats`` (the input `RunningMeanAndVar`, plus BatchNorm
    statistics when norm="batch").  Call ``apply(v, rgb, depth, update_stats=True,
    mutable=['batch_stats'])`` in training to update the statistics.
    """

    base_width: int = 32
    out_dim: int = 512
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    norm: str = "group"
    dtype: Any = jnp.float32

    def resnet_config(self) -> ResNetConfig:
        """The (validated) backbone settings."""
        return ResNetConfig(base_width=self.base_width, blocks=tuple(self.blocks), norm=self.norm)

    @nn.compact
    def __call__(self, rgb: jnp.ndarray, depth: jnp.ndarray, update_stats: bool = False):
        """rgb (B, H, W, 3) uint8, depth (B, H, W, 1) f32 -> (B, out_dim) float32."""
        cfg = self.resnet_config()
        x = RunningMeanAndVar(name="input_norm")(encoder_input(rgb, depth), update_stats)
        x = ResNetBackbone(cfg, self.dtype, name="backbone")(x.astype(self.dtype), update_stats)
        channels = compression_channels(self.out_dim, x.shape[1], x.shape[2])
        x = make_conv(channels, 3, 1, cfg.norm == "none", self.dtype, "compress_conv")(x)
        x = make_norm(cfg.norm, 1, update_stats, self.dtype, "compress_norm")(x)
        flat = x.reshape(x.shape[0], -1)
        if flat.shape[-1] != self.out_dim:
            flat = nn.Dense(self.out_dim, dtype=self.dtype, name="to_out_dim")(flat)
        return flat.astype(jnp.float32)


def compression_channels(out_dim: int, height: int, width: int) -> int:
    """C = round(out_dim / (height·width)), at least 1 (habitat's compression rule)."""
    if out_dim < 1:
        raise ValueError(f"out_dim must be >= 1, got {out_dim}.")
    return max(1, int(round(out_dim / (height * width))))


class LocalizationEncoder(nn.Module):
    """F_loc: ResNet-18-like trunk, global average pool, MLP head, unit-norm output.

    head_hidden: hidden width of the head; None means 8·base_width (512 at base 64).
    """

    base_width: int = 64
    out_dim: int = 512
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    norm: str = "group"
    head_hidden: int | None = None
    dtype: Any = jnp.float32

    def resnet_config(self) -> ResNetConfig:
        """The (validated) backbone settings."""
        return ResNetConfig(base_width=self.base_width, blocks=tuple(self.blocks), norm=self.norm)

    @nn.compact
    def __call__(self, rgb: jnp.ndarray, depth: jnp.ndarray, update_stats: bool = False):
        """rgb (B, H, W, 3) uint8, depth (B, H, W, 1) f32 -> (B, out_dim) float32, unit L2 norm."""
        cfg = self.resnet_config()
        x = encoder_input(rgb, depth).astype(self.dtype)
        x = ResNetBackbone(cfg, self.dtype, name="backbone")(x, update_stats)
        pooled = x.mean(axis=(1, 2))
        hidden = self.head_hidden or cfg.widths[-1]
        h = nn.relu(nn.Dense(hidden, dtype=self.dtype, name="head_hidden")(pooled))
        h = nn.Dense(self.out_dim, dtype=self.dtype, name="head_out")(h).astype(jnp.float32)
        norm = jnp.linalg.norm(h, axis=-1, keepdims=True)
        return h / jnp.maximum(norm, 1e-12)
