"""`httm-vggt view`: a reconstruction folder -> one self-contained interactive 3D viewer page."""

from __future__ import annotations

import argparse
import pathlib

from httm_jax.cli.common import EXIT_OK, CLIError, consoles


def add_parser(sub) -> None:
    v = sub.add_parser(
        "view", help="write a self-contained interactive 3D viewer (HTML + WebGL) of a reconstruction",
        description="Write RECON_DIR/viewer.html: points coloured by image or confidence, camera frustums with "
                    "their frames, a confidence slider and a frame filter. One file, no network needed.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    v.add_argument("recon", metavar="RECON_DIR", help="a folder written by `httm-vggt reconstruct`")
    v.add_argument("--out", default=None, metavar="FILE",
                   help="where to write the page (default RECON_DIR/viewer.html)")
    v.add_argument("--max-points", type=int, default=300_000, metavar="N", help="subsample to at most N points")
    v.add_argument("--open", action="store_true", help="open the page in the default browser")
    v.add_argument("--force", action="store_true", help="replace an existing --out file")
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=run)


def run(args) -> int:
    out_console, _ = consoles(args.quiet)
    from httm_jax.io.viewer import write_viewer
    from httm_jax.run import Reconstruction

    recon = pathlib.Path(args.recon)
    if not recon.exists():
        raise CLIError(f"no reconstruction at {args.recon}: pass a folder written by `httm-vggt reconstruct`")
    if not recon.is_dir():
        raise CLIError(f"{recon} is a file: view takes the reconstruction folder written by `httm-vggt reconstruct` "
                       f"(the one holding predictions.npz): httm-vggt view {recon.parent}")
    out = pathlib.Path(args.out) if args.out else recon / "viewer.html"
    if args.max_points < 1:
        raise CLIError(f"--max-points {args.max_points} must be >= 1")
    from httm_jax import safety

    safety.check_output_file(out, force=args.force, inputs=[recon, recon / "predictions.npz"], option="--out")
    info = write_viewer(Reconstruction.load(recon), out, max_points=args.max_points,
                        title=recon.resolve().name, inputs=[recon, recon / "predictions.npz"], force=args.force)
    out_console.print(f"wrote {out} ({info['num_points']:,} points, {info['num_frames']} cameras, "
                      f"{info['bytes'] / 1e6:.1f} MB; self-contained, no network needed)")
    if args.open:
        import webbrowser

        webbrowser.open(out.resolve().as_uri())
    else:
        out_console.print(f"open it in a browser: {out.resolve().as_uri()}")
    return EXIT_OK
