"""`httm-vggt-convert` (convert.cli): torch VGGT checkpoints -> httm_jax checkpoint folders. The conversion itself
is httm_jax.weights.convert; this package holds only the command."""
