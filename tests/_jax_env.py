"""The JAX set-up of every test process: CPU only, fp32 with the highest matmul precision, the persistent compile
cache (default: .jax_cache at the repository root). conftest.py applies it to the pytest process; the worker
processes that a test starts by running its own file as a script (test_sharding.py, test_distributed.py) apply
it with a number of fake CPU devices. Their script folder (tests/) is on their path, hence a module of its own.

It must run before jax is first imported: XLA reads the device count and the platform when jax starts.
"""
import os
import pathlib

CACHE_DIR = pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"


def configure_jax(num_devices=None):
    """Set up jax for a test process and return the jax module.

    num_devices: fake CPU devices for a worker (appended to XLA_FLAGS as
    --xla_force_host_platform_device_count); None keeps jax's one CPU device.
    """
    if num_devices is not None:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={num_devices}")
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(CACHE_DIR))
    import jax

    jax.config.update("jax_platforms", "cpu")
    jax.config.update("jax_default_matmul_precision", "highest")
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return jax
