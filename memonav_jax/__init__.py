"""memonav_jax: MemoNav image-goal navigation as pure JAX functions over MJX scenes."""

__version__ = "0.1.0"
