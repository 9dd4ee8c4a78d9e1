"""VGGT weights in and out, one module per job, bottom to top:

- errors.py: CheckpointError, CorruptCheckpointError, ConfigError.
- config.py: the one reader of VGGT configs (`read_config`: a config.json in either form, a dict, nothing).
- manifest.py: the one reader and writer of a converted checkpoint's manifest (leaf list, checksums).
- keys.py: torch keys -> Linen params by rule (`key_mapping`, `convert_tensors`, `from_torch_state_dict`).
- safetensors_io.py, sources.py: streaming readers of torch files (.safetensors, .pt).
- checkpoint.py: a converted folder saved (`save_pretrained`) and loaded (`load_folder`) with orbax.
- convert.py: torch file -> converted folder (`convert_checkpoint`; `httm-vggt-convert` is convert/cli.py).
- hub.py: names (`parse_name`) and Hugging Face hub downloads (`resolve_hub`).
- cache.py: the cache of converted checkpoints, keyed by source, dtype, config and converter version.
- load.py: `load_pretrained(name)`, the one loader for every name (`httm_jax.load_pretrained`).
"""
