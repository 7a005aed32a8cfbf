"""``dancestream bench``: per-frame stage timings and memory against plain references."""
from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.option("--frames", default=5, show_default=True, help="Frames timed per stage (plain references: 2).")
@click.option("--json", "json_path", type=click.Path(path_type=Path), default=None, help="Write the figures as JSON here.")
@click.option("--take", type=click.Path(path_type=Path, exists=True, file_okay=False), default=None,
              help="Take folder (default: synthesise the default take in a temporary folder).")
@click.option("--section", "sections", multiple=True, type=click.Choice(["silhouette", "hull", "colour", "scaling"]),
              help="Only these sections (repeatable; default: all).")
def bench(frames: int, json_path: Path | None, take: Path | None, sections: tuple[str, ...]) -> None:
    """Median ms per frame and peak memory of the per-frame stages, each against its plain reference."""
    from dancestream.bench import run_bench

    run_bench(take, frames, json_path, echo=click.echo, sections=list(sections) or None)
