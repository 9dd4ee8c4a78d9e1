"""A torch phase: the PyTorch originals on the same card and weights file (official VGGT with bf16 autocast;
FastVGGT as its repository runs it), one package per process since both call their package `vggt`."""

from __future__ import annotations

import json
import pathlib
import sys
import time

from benchmarks.gpu_check.phase import Phase
from benchmarks.gpu_check.report import log
from benchmarks.gpu_check.weights import ensure_weights_file, head_filter, model_config

REFS_SUBDIR = {"vggt": "vggt", "fastvggt": "FastVGGT"}  # impl -> its folder under --refs


class TorchPhase(Phase):
    """The PyTorch originals (official VGGT with bf16 autocast; FastVGGT as its repository runs it)."""

    def __init__(self, args, impl: str):
        super().__init__(args)
        self.impl = impl

    def run(self, items):
        return super().run(items, {"torch": self.row})

    def available(self) -> str | None:
        try:
            import torch  # noqa: F401
        except ImportError:
            return "torch is not installed"
        if not self.args.refs:
            return "no reference sources: pass --refs or set HTTM_REFS (folder with vggt/ and FastVGGT/)"
        sub = REFS_SUBDIR[self.impl]
        root = pathlib.Path(self.args.refs) / sub
        if not (root / "vggt" / "models" / "vggt.py").exists():
            return f"{root} does not hold the {sub} sources (vggt/models/vggt.py)"
        if self.impl == "fastvggt" and self.smoke:
            return ("smoke: FastVGGT's fork fixes the VGGT-1B architecture (ViT-L patch embed, layers 4/11/17/23) "
                    "and calls torch.cuda.synchronize: it needs a GPU")
        return None

    def import_refs(self):
        """The reference package on sys.path, a torchvision stand-in from --refs/stubs when torchvision is
        absent, and stand-ins (listed in the JSON's torch_stand_ins) for the packages its files import but
        the timed forward does not use."""
        from benchmarks._common import install_stand_ins

        refs = pathlib.Path(self.args.refs)
        sys.path.insert(0, str(refs / REFS_SUBDIR[self.impl]))
        try:
            import torchvision  # noqa: F401
        except ImportError:
            if (refs / "stubs").is_dir():
                sys.path.insert(0, str(refs / "stubs"))
        for name in install_stand_ins():
            with self.rep.edit() as data:
                data.setdefault("torch_stand_ins", [])
                if name not in data["torch_stand_ins"]:
                    data["torch_stand_ins"].append(name)

    def build(self, cfg):
        """The reference model for our VGGTConfig (VGGT-1B: the reference constructor itself)."""
        import torch

        from vggt.models.vggt import VGGT as TorchVGGT

        heads = dict(enable_camera=cfg.enable_camera, enable_point=cfg.enable_point, enable_depth=cfg.enable_depth,
                     enable_track=False)
        if self.impl == "fastvggt":
            return TorchVGGT(merging=0, **heads)
        from httm_jax.models.vggt import VGGTConfig

        if cfg == VGGTConfig(enable_track=False, dtype=cfg.dtype):
            return TorchVGGT(**heads)
        # another architecture (the smoke run's tiny config): the same classes, sized by the config
        from functools import partial

        from vggt.heads.camera_head import CameraHead
        from vggt.heads.dpt_head import DPTHead
        from vggt.layers.attention import MemEffAttention
        from vggt.layers.block import Block
        from vggt.layers.vision_transformer import DinoVisionTransformer
        from vggt.models.aggregator import Aggregator

        m = TorchVGGT.__new__(TorchVGGT)
        torch.nn.Module.__init__(m)
        m.aggregator = Aggregator(img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=cfg.embed_dim,
                                  depth=cfg.depth, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio,
                                  num_register_tokens=cfg.num_register_tokens, qk_norm=cfg.qk_norm,
                                  rope_freq=cfg.rope_freq, init_values=cfg.init_values, patch_embed="conv")
        d = cfg.dino
        m.aggregator.patch_embed = DinoVisionTransformer(
            img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=d.embed_dim, depth=d.depth,
            num_heads=d.num_heads, mlp_ratio=d.mlp_ratio, block_fn=partial(Block, attn_class=MemEffAttention),
            num_register_tokens=d.num_register_tokens, interpolate_antialias=d.interpolate_antialias,
            interpolate_offset=d.interpolate_offset, block_chunks=0, init_values=d.init_values)
        c = cfg.camera_head
        m.camera_head = CameraHead(dim_in=c.dim_in, trunk_depth=c.trunk_depth, num_heads=c.num_heads,
                                   mlp_ratio=c.mlp_ratio, init_values=c.init_values) if cfg.enable_camera else None
        p = cfg.dpt
        dpt = dict(dim_in=p.dim_in, patch_size=cfg.patch_size, features=p.features, out_channels=list(p.out_channels),
                   intermediate_layer_idx=list(p.intermediate_layer_idx))
        m.depth_head = (DPTHead(output_dim=2, activation="exp", conf_activation="expp1", **dpt)
                        if cfg.enable_depth else None)
        m.point_head = (DPTHead(output_dim=4, activation="inv_log", conf_activation="expp1", **dpt)
                        if cfg.enable_point else None)
        m.track_head = None
        return m

    def load(self, cfg, path: pathlib.Path, device):
        """The reference model with the weights file's tensors for the heads `cfg` enables, on `device`, eval."""
        import numpy as np
        import torch

        from httm_jax.weights.safetensors_io import iter_tensors, read_header

        with torch.device(device):  # random init where the model runs: the 1B init is slow on a CPU
            model = self.build(cfg)
        header = read_header(path)
        names = [n for n in header.tensors if head_filter(cfg)(n)]
        sd = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in iter_tensors(header, names)}
        missing, unexpected = model.load_state_dict(sd, strict=False)
        if missing or unexpected:
            raise RuntimeError(f"{self.impl}: the weights file does not fit the model: missing {missing[:5]} "
                               f"({len(missing)}), unexpected {unexpected[:5]} ({len(unexpected)})")
        del sd
        model = model.to(device).eval()
        if self.impl == "fastvggt":
            model = model.to(torch.bfloat16)  # as FastVGGT's eval scripts run it
            model.update_patch_dimensions(self.scale.width // 14, self.scale.height // 14)
        return model

    def row(self, item):
        reason = self.available()
        if reason:
            return reason
        self.import_refs()
        import torch

        _, impl, slot = item.split(":")
        frames = self.scale.frames[slot]
        cuda = torch.cuda.is_available()
        device = torch.device("cuda" if cuda else "cpu")
        cfg = model_config(self.smoke)
        path = ensure_weights_file(self.smoke, self.work, self.rep)
        t = time.time()
        model = self.load(cfg, path, device)
        load_s = time.time() - t
        gen = torch.Generator(device="cpu").manual_seed(frames)
        images = torch.rand((1, frames, 3, self.scale.height, self.scale.width), generator=gen).to(device)
        rec = {"impl": impl, "slot": slot, "frames": frames, "height": self.scale.height, "width": self.scale.width,
               "device": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__,
               "precision": "bf16 weights + bf16 autocast" if impl == "fastvggt" else "fp32 weights + bf16 autocast",
               "build_and_load_s": round(load_s, 1), "same_weights_file": str(path)}

        def forward():
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16):
                out = model(images)
            if cuda:
                torch.cuda.synchronize()
            return out

        try:
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            runs = []
            for i in range(2):
                t = time.perf_counter()
                out = forward()
                runs.append(time.perf_counter() - t)
                if runs[0] >= self.scale.repeat_below_s and not self.smoke:
                    break
            rec["runs_s"] = runs
            rec["run_s"] = min(runs[1:] or runs)  # the first run pays cuDNN/cuBLAS start-up
            rec["first_run_s"] = runs[0]
            rec["outputs_finite"] = bool(all(torch.isfinite(v.float()).all() for k, v in out.items()
                                             if k not in ("images", "pose_enc_list") and torch.is_tensor(v)))
            if cuda:
                rec["peak_memory_bytes"] = int(torch.cuda.max_memory_allocated())
            del out
        except torch.cuda.OutOfMemoryError as err:
            rec["error"] = f"out of memory: {str(err)[:300]}"
            torch.cuda.empty_cache()
        self.rep.put("torch", f"{impl}@{frames}", rec)
        log(f"torch {impl}@{frames}: {json.dumps({k: rec.get(k) for k in ('run_s', 'error', 'peak_memory_bytes')})}")
        return None
