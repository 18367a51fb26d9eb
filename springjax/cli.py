"""The ``springjax`` command line: ``springjax --help`` lists the commands."""

import sys
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    name="springjax",
    help="Differentiable SPRING human body shape model on free CC0 MakeHuman data.",
    no_args_is_help=True,
    add_completion=False,
)


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=1)


@app.command()
def info() -> None:
    """Versions, where the data lives, and template statistics."""
    import importlib.metadata as md

    import springjax
    from springjax import assets

    typer.echo(f"springjax {springjax.__version__}  (Python {sys.version.split()[0]})")
    for pkg in ("jax", "equinox", "optimistix", "lineax", "numpy", "scipy", "trimesh"):
        try:
            typer.echo(f"  {pkg:<11} {md.version(pkg)}")
        except md.PackageNotFoundError:
            typer.echo(f"  {pkg:<11} not installed")
    typer.echo(f"cache folder: {assets.cache_dir()}")
    try:
        t0 = time.perf_counter()
        folder = assets.data_dir()
        t = springjax.load_template()
        dt = time.perf_counter() - t0
    except assets.AssetError as err:
        _fail(str(err))
    typer.echo(f"data folder:  {folder}  ({assets.WHEEL_FILENAME}, sha256 {assets.WHEEL_SHA256[:12]}…)")
    typer.echo(
        f"template:     {t.n_vertices} vertices, {t.n_faces} triangles, {len(t.quads)} quads, "
        f"stature {t.stature:.3f} m, {len(t.part_names)} parts, {len(t.landmarks)} landmarks "
        f"(loaded in {dt:.2f} s)"
    )
    for i, name in enumerate(t.part_names):
        typer.echo(f"  part {i:2d} {name:<12} {int((t.vertex_parts == i).sum()):5d} vertices")


@app.command()
def template(
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Output mesh: .obj or .ply (PLY has per-part colours)."),
    ],
) -> None:
    """Export the template mesh (metres)."""
    import springjax
    from springjax import io

    try:
        t = springjax.load_template()
        io.write_template(out, t)
    except (ValueError, OSError, springjax.AssetError) as err:
        _fail(str(err))
    typer.echo(f"wrote {out}")


def main() -> None:  # pragma: no cover - console entry point
    app()
