"""The jax phase: the state its items share (the loaded weights, the model config, the timer) and the items
about the run itself (environment, weights file). The measurements are in jax_checks (correctness) and
jax_timings (latency rows, the layer split, the tile sweep, offloading)."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
import platform
import subprocess
import time

from benchmarks.gpu_check import jax_checks, jax_timings
from benchmarks.gpu_check.phase import Phase
from benchmarks.gpu_check.report import log
from benchmarks.gpu_check.weights import converted_checkpoint, model_config, weights_file, write_weights


# item kind -> its function of (phase, item); "env" and "weights" are methods of the phase
ITEMS = {"kernels": jax_checks.kernels, "httm_attention": jax_checks.httm_attention, "golden": jax_checks.golden,
         "latency": jax_timings.latency, "dense_estimate": jax_timings.dense_estimate, "split": jax_timings.split,
         "sweep": jax_timings.sweep, "offload": jax_timings.offload, "staged": jax_timings.staged,
         "capacity": jax_timings.capacity}
KINDS = ("env", "weights", *ITEMS)


class JaxPhase(Phase):
    """The jax items in this process; the weights are loaded once, by the first item that needs them."""

    def __init__(self, args):
        super().__init__(args)
        if self.smoke:
            os.environ["JAX_PLATFORMS"] = "cpu"
        import jax

        from benchmarks._common import setup_jax

        setup_jax(precision=None)  # the compile cache; bf16 rows keep jax's default matmul precision
        self.jax = jax
        self._params = None
        self._head_params = None
        self.base = None  # the loaded model's config without merging, set by params()
        self.offload_reference = {}  # frames -> the on-device httm row's outputs (numpy), for the staged row

    def run(self, items):
        handlers = {"env": self.env, "weights": self.weights}
        handlers.update({kind: functools.partial(fn, self) for kind, fn in ITEMS.items()})
        return super().run(items, handlers)

    # ---------------------------------------------------------------- shared by the items
    def base_config(self):
        return model_config(self.smoke)

    def weights_file(self) -> pathlib.Path:
        return weights_file(self.smoke, self.work)

    def params(self):
        """{"params": ...} of the base config, loaded as a user loads them: `load_pretrained` of the converted
        checkpoint with the run's overrides (no sharding: the default device), cached per phase."""
        if self._params is None:
            from httm_jax.weights.load import load_pretrained

            cfg = self.base_config()
            ckpt = converted_checkpoint(self.smoke, self.work, self.rep)
            t = time.time()
            overrides = {k: getattr(cfg, k) for k in ("enable_camera", "enable_depth", "enable_point",
                                                      "enable_track", "dtype")}
            model, self._params = load_pretrained(ckpt, overrides=overrides)
            self.base = dataclasses.replace(model.config, merge=None)
            on = self.devices_of(self._params)
            self.rep.put("placement", "params", {"devices": on, "default_device": str(self.jax.devices()[0])})
            log(f"params from {ckpt.name} (load_pretrained): {time.time() - t:.1f} s on {on}")
        return self._params

    def head_params(self):
        """(params, config) of the model with the camera, depth and point heads, without merging: the GPU run's
        params(); in the smoke run the tiny checkpoint loaded once more with its DPT heads (the offload rows
        compare depth and world_points, and the staged offload's head programs are what read the kept layers)."""
        params = self.params()
        if not self.smoke:
            return params, self.base
        if self._head_params is None:
            self._head_params = self.load_with_heads()
        return self._head_params

    def load_with_heads(self, dtype=None):
        """(params, config without merging) of the converted checkpoint with the camera, depth and point heads, by
        `load_pretrained` (dtype: the weights' dtype, default the stored fp32), not cached."""
        from httm_jax.weights.load import load_pretrained

        ckpt = converted_checkpoint(self.smoke, self.work, self.rep)
        overrides = {"enable_camera": True, "enable_depth": True, "enable_point": True, "enable_track": False,
                     "dtype": self.base_config().dtype}
        model, p = load_pretrained(ckpt, dtype=dtype, overrides=overrides)
        return p, dataclasses.replace(model.config, merge=None)

    @staticmethod
    def devices_of(tree) -> list[str]:
        """The devices holding a pytree's arrays (e.g. ["cuda:0"])."""
        import jax

        return sorted({str(d) for leaf in jax.tree_util.tree_leaves(tree) if hasattr(leaf, "devices")
                       for d in leaf.devices()})

    def device_memory(self) -> dict:
        stats = self.jax.devices()[0].memory_stats() or {}
        return {k: stats[k] for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in stats}

    @staticmethod
    def compiled_memory(compiled) -> dict:
        try:
            m = compiled.memory_analysis()
        except Exception:  # not every backend reports it
            return {}
        keys = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
                "generated_code_size_in_bytes", "host_temp_size_in_bytes", "host_argument_size_in_bytes",
                "host_output_size_in_bytes", "alias_size_in_bytes")
        return {k: int(getattr(m, k)) for k in keys if m is not None and hasattr(m, k)}

    def timed(self, fn, *args):
        """AOT compile, then one run (and a second when the first is short). -> (out, record)."""
        jax = self.jax
        t = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        rec = {"compile_s": time.perf_counter() - t, "compiled_memory": self.compiled_memory(compiled)}
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs = [time.perf_counter() - t]
        if runs[0] < self.scale.repeat_below_s or self.smoke:
            t = time.perf_counter()
            out = jax.block_until_ready(compiled(*args))
            runs.append(time.perf_counter() - t)
        rec["runs_s"] = runs
        rec["run_s"] = min(runs)
        return out, rec

    # ---------------------------------------------------------------- items about the run itself
    def env(self, item):
        jax = self.jax
        import jaxlib

        dev = jax.devices()[0]
        env = {"python": platform.python_version(), "platform": platform.platform(), "jax": jax.__version__,
               "jaxlib": jaxlib.__version__, "backend": jax.default_backend(), "device_kind": dev.device_kind,
               "device_count": jax.device_count(), "cpu_count": os.cpu_count(),
               "memory": self.device_memory()}
        try:
            from jax._src.lib import cuda_versions

            if cuda_versions is not None:
                env["cuda_runtime"] = cuda_versions.cuda_runtime_get_version()
                env["cudnn"] = cuda_versions.cudnn_get_version()
                env["cuda_driver"] = cuda_versions.cuda_driver_get_version()
        except Exception as err:
            env["cuda_versions_error"] = str(err)
        for mod in ("triton", "flax", "chex", "orbax.checkpoint", "torch", "numpy"):
            try:
                m = __import__(mod, fromlist=["_"])
                env[mod] = getattr(m, "__version__", "?")
            except Exception:
                env[mod] = None
        try:
            q = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version,compute_cap",
                                "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
            env["nvidia_smi"] = q.stdout.strip() or q.stderr.strip()
        except (OSError, subprocess.SubprocessError) as err:
            env["nvidia_smi"] = f"unavailable: {err}"
        env["pallas_interpret"] = not jax.default_backend() == "gpu"
        self.rep.put("environment", "jax", env)
        log(json.dumps(env))

    def weights(self, item):
        path = self.weights_file()
        if self.smoke:
            self.rep.put("weights", "file", {"path": str(path), "note": "smoke: the tiny fixture's weights"})
        elif path.exists():  # same seed, same values: a rerun on a warm machine reuses the file
            self.rep.put("weights", "file", {"path": str(path), "bytes": path.stat().st_size, "reused": True})
        else:
            self.rep.put("weights", "file", write_weights(path))
        converted_checkpoint(self.smoke, self.work, self.rep)  # converted once here: the rows load it
