"""httm_jax: VGGT in JAX/Flax, accelerated by HTTM head-wise temporal token merging."""

from httm_jax.ops.config import FastVGGTConfig, HTTMConfig

__all__ = ["HTTMConfig", "FastVGGTConfig", "VGGT", "VGGTConfig", "load_pretrained"]
__version__ = "0.1.0"


def __getattr__(name):
    # Lazy imports keep `import httm_jax` light and free of import cycles.
    if name in ("VGGT", "VGGTConfig"):
        from httm_jax.models import vggt

        return getattr(vggt, name)
    if name == "load_pretrained":  # any name: a hub repo id, a converted folder, a torch file (httm_jax.weights.load)
        from httm_jax.weights.load import load_pretrained

        return load_pretrained
    raise AttributeError(f"module 'httm_jax' has no attribute {name!r}")
