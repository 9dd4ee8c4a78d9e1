"""Utilities: image preprocessing, camera encodings, geometry, metrics, export.

Import the submodules directly (`from httm_jax.utils.pose_enc import ...`); the names below are re-exported
lazily so that `import httm_jax.utils` stays light.
"""

_EXPORTS = {
    "load_and_preprocess_images": "preprocess",
    "extri_intri_to_pose_encoding": "pose_enc",
    "pose_encoding_to_extri_intri": "pose_enc",
    "quat_to_mat": "rotation",
    "mat_to_quat": "rotation",
    "unproject_depth_map_to_point_map": "geometry",
    "closed_form_inverse_se3": "geometry",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"httm_jax.utils.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'httm_jax.utils' has no attribute {name!r}")
