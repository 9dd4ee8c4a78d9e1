"""`httm-vggt bench`'s summary table at a narrow terminal: no cell is cut to "0.…" (a table wider than the
console is printed turned: a row per figure, a column per frame count)."""
import io

from rich.console import Console

from httm_jax.cli.bench import _print_rows

ROWS = [{"frames": s, "tokens": 300 * s, "dense_s": 0.051942 * s, "dense_compile_s": 18.57,
         "dense_attention_flop_share": 0.08356, "fastvggt_s": 0.04123 * s, "fastvggt_compile_s": 19.2,
         "fastvggt_speedup": 1.2345, "httm_s": 0.03321 * s, "httm_compile_s": 21.3, "httm_speedup": 1.5642,
         "httm_attention_flop_share": 0.0123} for s in (2, 4, 8)]


def _render(rows, width):
    buf = io.StringIO()
    _print_rows(Console(file=buf, width=width, highlight=False), rows)
    return buf.getvalue()


def test_every_cell_whole_at_80_columns():
    text = _render(ROWS, 80)
    assert "…" not in text, text
    assert max(len(line) for line in text.splitlines()) <= 80, text
    for r in ROWS:
        for k, v in r.items():
            assert k in text
            assert (f"{v:.4g}" if isinstance(v, float) else str(v)) in text, (k, v, text)


def test_a_table_that_fits_keeps_a_row_per_frame_count():
    text = _render([{k: r[k] for k in ("frames", "tokens", "dense_s")} for r in ROWS], 80)
    header = next(line for line in text.splitlines() if "frames" in line)
    assert "tokens" in header and "dense_s" in header and "…" not in text
