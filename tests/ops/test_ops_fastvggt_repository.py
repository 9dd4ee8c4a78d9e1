"""Opt-in: our FastVGGT merge against the repository's own torch function (merging/merge.py of
mystorm16/FastVGGT). Set FASTVGGT_SRC to a checkout of that repository; skipped when it (or torch) is absent.
The repository's per-cell draw (torch.randint with a generator seeded 33) is replayed here and passed to
ours as `pick`, so both use the same dst pattern. On an exact tie of two bf16 scores the repository's winner
depends on the order of its dst list, which comes from torch's unstable argsort (not by position); ours takes
the first dst by position. The inputs are therefore drawn (fixed seeds) so that no candidate has a tie.
"""

import importlib.util
import os
import pathlib

import jax
import numpy as np
import pytest

from httm_jax.ops import FastVGGTConfig
from httm_jax.ops import fastvggt as fv

SRC = os.environ.get("FASTVGGT_SRC", "")
MERGE_PY = pathlib.Path(SRC) / "merging" / "merge.py" if SRC else None

pytestmark = pytest.mark.skipif(not (MERGE_PY and MERGE_PY.is_file()),
                                reason="set FASTVGGT_SRC to a FastVGGT checkout to run this opt-in test")


def _repository_merge():
    torch = pytest.importorskip("torch")
    spec = importlib.util.spec_from_file_location("fastvggt_repository_merge", MERGE_PY)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return torch, mod.token_merge_bipartite2d


@pytest.mark.parametrize("S,ph,pw", [(3, 4, 5), (2, 6, 7)])
def test_fastvggt_equals_repository_function(S, ph, pw):
    torch, merge_fn = _repository_merge()
    nsp, B, H, E, C = 5, 1, 2, 8, 16
    L = S * (nsp + ph * pw)
    rng = np.random.default_rng(0)
    q, k, v = (rng.standard_normal((B, H, L, E)).astype(np.float32) for _ in range(3))
    cfg = FastVGGTConfig(num_special_tokens=nsp)
    pick = torch.randint(4, size=(S - 1, ph // 2, pw // 2), generator=torch.Generator().manual_seed(33)).numpy()
    plan = fv.fastvggt_plan(S, (ph, pw), cfg, pick)
    for seed in range(100):                                   # inputs without a bf16 tie (see the docstring)
        x = np.random.default_rng(seed).standard_normal((B, L, C)).astype(np.float32)
        xt = torch.from_numpy(x[0])
        xb = (xt / xt.norm(dim=-1, keepdim=True)).to(torch.bfloat16)
        sim = xb[plan.cand_idx] @ xb[plan.dst_idx].T
        if int(((sim == sim.max(1, keepdim=True).values).sum(1) > 1).sum()) == 0:
            break
    gen = torch.Generator().manual_seed(33)
    m, u = merge_fn(torch.from_numpy(x), pw, ph, 2, 2, int(L * 0.9), False, gen, enable_protection=True)
    flat = lambda t: torch.from_numpy(t).permute(0, 2, 1, 3).reshape(B, L, H * E)  # noqa: E731
    qm, km, vm = m(flat(q), mode="mean", extra_tensors=flat(k), extra_tensors_2=flat(v))
    heads = lambda t: t.reshape(B, -1, H, E).permute(0, 2, 1, 3)  # noqa: E731
    o = torch.nn.functional.scaled_dot_product_attention(heads(qm), heads(km), heads(vm))
    want = u(o.permute(0, 2, 1, 3).reshape(B, -1, H * E)).reshape(B, L, H, E).permute(0, 2, 1, 3).numpy()
    got = jax.jit(lambda q, k, v, x: fv.fastvggt_attention(q, k, v, x, num_frames=S, patch_hw=(ph, pw),
                                                           config=cfg, pick=pick))(q, k, v, x)
    assert qm.shape[1] == fv.fastvggt_plan(S, (ph, pw), cfg, pick).num_rows
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5)
