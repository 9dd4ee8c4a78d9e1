"""httm_jax against the official PyTorch VGGT on this CPU, stage by stage, in one run.

    VGGT_SRC=/path/to/vggt PYTHONPATH=.:/path/to/torchvision-stub python3 benchmarks/vs_torch.py

VGGT_SRC is a checkout of facebookresearch/vggt (the official code); the torchvision stand-in is only needed
where torchvision is not installed. Without torch or VGGT_SRC the script says so and times httm_jax alone.

What runs: the VGGT-1B architecture (camera + depth + point heads, no track head), fp32, dense attention,
`--frames` llff_fern frames (default 2) through the official preprocessing (518 wide: 518x392). Both sides get
the same weights: `--weights model.safetensors` (a torch-named state dict, e.g. the released checkpoint), or
else the official model's own random init, mapped onto httm_jax by `httm_jax.weights.keys` (the torch parameters then
view the jax buffers, so the 5 GB of weights exist once).
Stages, each timed on its own inputs (the upstream outputs of the same side):

  patch_embed  DINOv2 ViT-L/14 (24 blocks) on the normalised frames
  blocks       the 24 frame / global attention block pairs
  camera_head  4 refinement iterations on the last layer's tokens
  depth_head   DPT, 2 channels        point_head  DPT, 4 channels
  forward      the whole model, images -> predictions

torch runs with `--torch-threads` (default 2) threads, jax on all CPU devices of XLA's thread pool. Repeats
are interleaved (torch, jax, torch, jax, ...) and the minimum of `--repeats` is reported, so a loaded machine
shifts both sides alike; the load average is recorded. Writes JSON (default
benchmarks/results/vs_torch.json) and prints a table.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time

try:
    from benchmarks._common import FRAMES, RESULTS, install_stand_ins, machine, print_table, setup_jax, write_result
except ImportError:  # run as a script: benchmarks/ is on sys.path
    from _common import FRAMES, RESULTS, install_stand_ins, machine, print_table, setup_jax, write_result

STAGES = ("patch_embed", "blocks", "camera_head", "depth_head", "point_head", "forward")


# ------------------------------------------------------------------------------------------------ torch side
def load_official(src: str | None):
    """(torch, official vggt modules) or (None, reason)."""
    try:
        import torch
    except ImportError:
        return None, "torch is not installed (pip install torch==2.13.0)"
    if not src:
        return None, "VGGT_SRC is not set (point it at a checkout of facebookresearch/vggt)"
    if not (pathlib.Path(src) / "vggt" / "models" / "vggt.py").is_file():
        return None, f"VGGT_SRC={src} holds no vggt/models/vggt.py"
    sys.path.insert(0, src)
    install_stand_ins()  # packages the model code imports but inference does not use, where absent
    try:
        from vggt.models.vggt import VGGT as TorchVGGT
        from vggt.utils.load_fn import load_and_preprocess_images
    except ImportError as e:
        return None, f"the official vggt code does not import ({e}); put a torchvision (or the stand-in) on PYTHONPATH"
    return (torch, TorchVGGT, load_and_preprocess_images), None


class TorchStages:
    """Callables of the official model's stages on fixed inputs (no grad)."""

    def __init__(self, torch, model, images, inputs=None):
        """images [B, S, 3, H, W]; inputs: None (each stage reads the upstream stages' outputs) or shared
        random stage inputs {"patches": [B*S, hw, C], "layers": {layer: [B, S, P, 2C]}} (numpy)."""
        self.torch, self.m, self.images = torch, model, images
        agg = model.aggregator
        b, s, _, h, w = images.shape
        with torch.no_grad():
            self.norm_images = ((images - agg._resnet_mean) / agg._resnet_std).view(b * s, 3, h, w)
            if inputs is None:
                self.tokens = self._tokens(self.patch_embed())
                self.layers = self.blocks()
            else:
                self.tokens = self._tokens(torch.from_numpy(inputs["patches"]))
                self.layers = [None] * agg.depth
                for i, x in inputs["layers"].items():
                    self.layers[i] = torch.from_numpy(x)

    def patch_embed(self):
        return self.m.aggregator.patch_embed(self.norm_images)["x_norm_patchtokens"]

    def _tokens(self, patches):
        from vggt.models.aggregator import slice_expand_and_flatten

        agg, torch = self.m.aggregator, self.torch
        b, s, _, h, w = self.images.shape
        cam = slice_expand_and_flatten(agg.camera_token, b, s)
        reg = slice_expand_and_flatten(agg.register_token, b, s)
        tokens = torch.cat([cam, reg, patches], dim=1)
        pos = agg.position_getter(b * s, h // agg.patch_size, w // agg.patch_size, device=tokens.device) + 1
        pos = torch.cat([torch.zeros(b * s, agg.patch_start_idx, 2, dtype=pos.dtype), pos], dim=1)
        self.pos = pos
        return tokens

    def blocks(self):
        agg = self.m.aggregator
        b, s = self.images.shape[:2]
        _, p, c = self.tokens.shape
        tokens, out = self.tokens, []
        for i in range(agg.depth):
            tokens, _, fi = agg._process_frame_attention(tokens, b, s, p, c, i, pos=self.pos)
            tokens, _, gi = agg._process_global_attention(tokens, b, s, p, c, i, pos=self.pos)
            out.append(self.torch.cat([fi[0], gi[0]], dim=-1))
        return out

    def camera_head(self):
        return self.m.camera_head(self.layers)

    def depth_head(self):
        return self.m.depth_head(self.layers, images=self.images, patch_start_idx=5)

    def point_head(self):
        return self.m.point_head(self.layers, images=self.images, patch_start_idx=5)

    def forward(self):
        return self.m(self.images)

    def run(self, stage):
        with self.torch.no_grad():
            return getattr(self, stage)()


# ------------------------------------------------------------------------------------------------ jax side
class JaxStages:
    """Jitted httm_jax stages on fixed inputs; each `run` blocks until the result is ready."""

    def __init__(self, cfg, params, images, inputs=None):
        import jax
        import jax.numpy as jnp

        from httm_jax.models.aggregator import Aggregator, frame_tokens, normalize
        from httm_jax.models.camera_head import CameraHead
        from httm_jax.models.dino import DinoViT
        from httm_jax.models.dpt_head import DPTHead
        from httm_jax.models.vggt import VGGT

        self.jax = jax
        p = params["params"]
        pa = p["aggregator"]
        b, s, height, width, _ = images.shape
        psz = cfg.patch_size
        psi = 1 + cfg.num_register_tokens
        self.images = images
        model = VGGT(cfg)
        dino = DinoViT(cfg.dino, img_size=cfg.img_size, patch_size=psz, dtype=cfg.compute_dtype)
        agg = Aggregator(cfg, cfg.output_layers())

        def blocks(pf, pg, tokens):
            """[B*S, P, C] -> {layer: [B, S, P, 2C]} for the layers the heads read (the aggregator's scan)."""
            return agg.blocks(pf, pg, tokens, (b, s), (height // psz, width // psz))

        self.norm_images = normalize(images)
        self.fns = {
            "patch_embed": (jax.jit(lambda pp, x: dino.apply({"params": pp}, x)), (pa["patch_embed"], self.norm_images)),
            "forward": (jax.jit(model.apply), (params, images)),
        }
        self.first_s = {}
        patches = self._call("patch_embed", first=True) if inputs is None else jnp.asarray(inputs["patches"])
        tokens = frame_tokens(pa["camera_token"], pa["register_token"], patches, b, s)
        self.fns["blocks"] = (jax.jit(blocks), (pa["frame_blocks"], pa["global_blocks"], tokens))
        layers = (self._call("blocks", first=True) if inputs is None
                  else {i: jnp.asarray(x) for i, x in inputs["layers"].items()})
        cam = CameraHead(cfg.camera_head)
        dh, ph = DPTHead(cfg.depth_head_config()), DPTHead(cfg.point_head_config())
        chunk = cfg.dpt_frames_chunk
        self.fns["camera_head"] = (jax.jit(lambda pp, t: cam.apply({"params": pp}, t)),
                                   (p["camera_head"], layers[cfg.depth - 1]))
        self.fns["depth_head"] = (jax.jit(lambda pp, t, im: dh.apply({"params": pp}, t, im, psi, frames_chunk=chunk)),
                                  (p["depth_head"], layers, images))
        self.fns["point_head"] = (jax.jit(lambda pp, t, im: ph.apply({"params": pp}, t, im, psi, frames_chunk=chunk)),
                                  (p["point_head"], layers, images))
        self.layers = layers

    def _call(self, stage, first=False):
        fn, args = self.fns[stage]
        t0 = time.perf_counter()
        out = self.jax.block_until_ready(fn(*args))
        if first:
            self.first_s[stage] = time.perf_counter() - t0
        return out

    def compile(self, stage):
        """Seconds of the stage's first call (compile + one run), calling it now unless already done."""
        if stage not in self.first_s:
            self._call(stage, first=True)
        return self.first_s[stage]

    def run(self, stage):
        return self._call(stage)


# ------------------------------------------------------------------------------------------------ helpers
def cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def frame_paths(scene: str, n: int) -> list[str]:
    from httm_jax.utils.preprocess import list_images

    files = list_images(FRAMES / scene)
    if len(files) < n:
        raise SystemExit(f"benchmarks/frames/{scene} has {len(files)} frames, fewer than --frames {n}")
    return [str(p) for p in files[:n]]


def rel_err(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


def shared_params(torch, tmodel, cfg) -> dict:
    """httm_jax params {"params": ...} holding the torch model's weights, with the torch parameters then
    pointed at the same memory (views of the jax buffers), so the 5 GB of VGGT-1B weights exist once.

    Converted one Flax leaf at a time (each torch tensor's storage is released as soon as its leaf exists),
    so the peak stays near one copy of the weights. Linear weights become transposed views (torch's GEMM
    reads them without a copy); conv weights are copied to torch's contiguous layout (a few hundred MB).
    """
    import jax.numpy as jnp

    from httm_jax.models.vggt import abstract_params
    from flax.traverse_util import flatten_dict as flatten_tree, unflatten_dict as unflatten_tree

    from httm_jax.weights.keys import convert_tensors, key_mapping as plan

    tensors = dict(tmodel.named_parameters())
    tensors.update(dict(tmodel.named_buffers()))
    keys = list(tmodel.state_dict().keys())
    leaf_plan = plan(abstract_params(cfg), {k: tuple(tensors[k].shape) for k in keys})
    by_path: dict = {}
    for key in keys:
        by_path.setdefault(leaf_plan[key].path, []).append(key)
    out = {}
    for path, leaf_keys in by_path.items():
        (leaf,) = flatten_tree(convert_tensors(((k, tensors[k].detach().numpy()) for k in leaf_keys),
                                               leaf_plan)).values()
        leaf = out[path] = jnp.asarray(leaf)
        view = torch.from_dlpack(leaf)
        for key in leaf_keys:
            t = leaf_plan[key]
            v = view if t.index is None else view[t.index]
            if t.transform == "linear":
                v = v.T
            elif t.transform == "conv":
                v = v.permute(3, 2, 0, 1).contiguous()
            tensors[key].data = v
    return {"params": unflatten_tree(out)}


def torch_state_dict_from_file(path: str) -> dict:
    from safetensors.numpy import load_file

    return load_file(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2, help="llff_fern frames (default 2)")
    ap.add_argument("--scene", default="llff_fern")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timed runs per side and stage (min is kept)")
    ap.add_argument("--stages", default=",".join(STAGES), help=f"comma list of {', '.join(STAGES)}")
    ap.add_argument("--weights", default=None, help="a torch-named .safetensors state dict for both sides")
    ap.add_argument("--torch-threads", type=int, default=2)
    ap.add_argument("--jax-only", action="store_true", help="time httm_jax alone even when torch is at hand")
    ap.add_argument("--random-inputs", action="store_true",
                    help="feed every stage shared random N(0, 1) inputs instead of the upstream stages' outputs "
                         "(a quick run: no patch embed / blocks pass is needed for the heads)")
    ap.add_argument("--config", default=None,
                    help="a reference config.json for httm_jax (e.g. tests/fixtures/tiny/config.json; implies "
                         "--jax-only: the official VGGT class builds VGGT-1B only). Default: VGGT-1B")
    ap.add_argument("--out", default=str(RESULTS / "vs_torch.json"))
    args = ap.parse_args(argv)
    stages = [s for s in args.stages.split(",") if s]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise SystemExit(f"unknown stage(s) {bad}: choose from {', '.join(STAGES)}")

    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    setup_jax("highest")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from httm_jax.models.vggt import VGGTConfig, random_params
    from httm_jax.weights.config import read_config
    from httm_jax.utils.preprocess import load_and_preprocess_images
    from httm_jax.weights.keys import from_torch_state_dict

    if args.config:
        args.jax_only = True
    official, why_not = (None, "--jax-only given") if args.jax_only else load_official(os.environ.get("VGGT_SRC"))
    print(f"torch side: {'official VGGT at ' + os.environ['VGGT_SRC'] if official else 'none: ' + why_not}")
    paths = frame_paths(args.scene, args.frames)
    cfg = (VGGTConfig(enable_track=False) if args.config is None
           else read_config(args.config, enable_track=False))

    t0 = time.perf_counter()
    torch_stages = None
    if official:
        torch, TorchVGGT, official_preprocess = official
        torch.set_num_threads(args.torch_threads)
        torch.manual_seed(0)
        tmodel = TorchVGGT(enable_track=False).eval()
        if args.weights:
            sd = {k: torch.from_numpy(v) for k, v in torch_state_dict_from_file(args.weights).items()}
            sd = {k: v for k, v in sd.items() if not k.startswith("track_head.")}
            tmodel.load_state_dict(sd, strict=True)
            del sd
        timages = official_preprocess(paths)[None]  # [1, S, 3, H, W]
        images = jnp.asarray(timages.permute(0, 1, 3, 4, 2).numpy())
        ours = load_and_preprocess_images(paths)
        print(f"preprocessing: ours vs official max |diff| {float(np.abs(ours - np.asarray(images[0])).max()):.2e}")
        params = shared_params(torch, tmodel, cfg)
        weights_note = args.weights or "the official model's random init (torch.manual_seed(0)), shared"
    else:
        images = jnp.asarray(load_and_preprocess_images(paths))[None]
        if args.weights:
            sd = {k: v for k, v in torch_state_dict_from_file(args.weights).items() if not k.startswith("track_head.")}
            params = from_torch_state_dict(sd, cfg)
            del sd
            weights_note = args.weights
        else:
            params = random_params(cfg, seed=0)
            weights_note = "httm_jax.models.vggt.random_params(seed=0)"
    params = jax.tree_util.tree_map(jnp.asarray, params)
    setup_s = time.perf_counter() - t0
    print(f"weights ready in {setup_s:.1f} s ({weights_note}); images {tuple(images.shape)}")

    inputs = None
    if args.random_inputs:
        rng = np.random.default_rng(0)
        b, s_, height, width = images.shape[:4]
        hw = (height // cfg.patch_size) * (width // cfg.patch_size)
        n_tok = 1 + cfg.num_register_tokens + hw
        inputs = {"patches": rng.standard_normal((b * s_, hw, cfg.embed_dim), np.float32),
                  "layers": {i: rng.standard_normal((b, s_, n_tok, 2 * cfg.embed_dim), np.float32)
                             for i in cfg.output_layers()}}
    load_before = os.getloadavg()
    jstages = JaxStages(cfg, params, images, inputs)
    compile_s = {s: round(jstages.compile(s), 2) for s in stages}  # first call: compile + one run
    if official:
        torch_stages = TorchStages(torch, tmodel, timages, inputs)

    times = {s: {"jax": [], "torch": []} for s in stages}
    errs, last = {}, {}
    for r in range(args.repeats):
        for s in stages:
            for side, st in (("torch", torch_stages), ("jax", jstages)):
                if st is None:
                    continue
                t0 = time.perf_counter()
                out = st.run(s)
                times[s][side].append(time.perf_counter() - t0)
                if s == "forward" and r == args.repeats - 1:
                    last[side] = out
                del out
        print(f"repeat {r + 1}/{args.repeats} done, load average {os.getloadavg()[0]:.1f}", flush=True)
    if len(last) == 2:  # same weights, same images: the two forwards must agree
        for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
            errs[k] = rel_err(last["jax"][k], last["torch"][k])
        print("forward outputs, max |jax - torch| / max |torch|: " + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
    del last
    load_after = os.getloadavg()

    rows = []
    for s in stages:
        row = {"stage": s, "jax_s": round(min(times[s]["jax"]), 3)}
        if times[s]["torch"]:
            row["torch_s"] = round(min(times[s]["torch"]), 3)
            row["ratio"] = round(row["jax_s"] / row["torch_s"], 3)
        row["jax_compile_s"] = compile_s[s]
        rows.append(row)
    info = machine()
    info.update(cpu=cpu_name(), load_avg_before=[round(x, 1) for x in load_before],
                load_avg_after=[round(x, 1) for x in load_after], xla_flags=os.environ.get("XLA_FLAGS", ""),
                matmul_precision=str(jax.config.jax_default_matmul_precision))
    if official:
        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
    result = {
        "what": f"{'VGGT-1B' if args.config is None else args.config} (camera + depth + point heads), fp32, dense, "
                f"{args.frames} {args.scene} frames at {images.shape[3]}x{images.shape[2]}",
        "torch_side": "official VGGT" if official else f"none ({why_not})",
        "weights": weights_note,
        "repeats": args.repeats,
        "stage_inputs": "shared random N(0, 1)" if args.random_inputs else "each side's own upstream outputs",
        "rows": rows,
        "runs_s": {s: {k: [round(t, 3) for t in v] for k, v in times[s].items() if v} for s in stages},
        "forward_rel_err": errs,
        "machine": info,
    }
    cols = ["stage", "torch_s", "jax_s", "ratio", "jax_compile_s"] if official else ["stage", "jax_s", "jax_compile_s"]
    print_table(rows, cols, title=f"{result['what']}; {info['cpu']}, {info['cpu_count']} cores; min of "
                f"{args.repeats} interleaved runs; load average {load_before[0]:.1f} -> {load_after[0]:.1f}")
    write_result(result, args.out, "vs_torch.json")


if __name__ == "__main__":
    main()
