"""`python -m httm_jax.cli`: the `httm-vggt` command."""

from httm_jax.cli import console_main

if __name__ == "__main__":      # imported (not run) by tools that walk the package: nothing happens
    console_main()
