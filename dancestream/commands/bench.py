"""``dancestream bench``: speed and memory of the stages against plain references."""
from __future__ import annotations

import json
from pathlib import Path

import click


@click.command()
@click.option("--frames", default=5, show_default=True, help="Frames timed per stage (plain references: 2).")
@click.option("--json", "json_path", type=click.Path(path_type=Path), default=None, help="Write the figures as JSON here.")
@click.option("--take", type=click.Path(path_type=Path, exists=True, file_okay=False), default=None,
              help="Take folder (default: synthesise the default take in a temporary folder).")
@click.option("--section", "sections", multiple=True, type=click.Choice(["silhouette", "hull", "colour", "scaling", "fold"]),
              help="Only these sections (repeatable; default: all but --long).")
@click.option("--long", "long_", is_flag=True, help="Also: peak memory of a 2,000-frame take against a 200-frame one.")
@click.option("--long-frames", default=2000, show_default=True, help="Frames of the long take for --long.")
def bench(frames: int, json_path: Path | None, take: Path | None, sections: tuple[str, ...], long_: bool, long_frames: int) -> None:
    """Median ms per frame and peak memory of each stage, against its plain reference in the same run."""
    from dancestream.bench import run_bench

    chosen = list(sections) or ["silhouette", "hull", "colour", "scaling", "fold"]
    result: dict = {}
    frame_sections = [s for s in chosen if s != "fold"]
    if frame_sections:
        result.update(run_bench(take, frames, None, echo=click.echo, sections=frame_sections))
    if "fold" in chosen:
        result["fold"] = fold_section(frames + 1, click.echo)
    if long_:
        from dancestream.bench_long import run_long

        result["long"] = run_long(frames_long=long_frames, echo=click.echo)
    if json_path:
        json_path.write_text(json.dumps(result, indent=2, default=float))
        click.echo(f"wrote {json_path}")


def fold_section(n_frames: int, echo) -> dict:
    """The tracking fold per frame (one core) with recovery, against the published fold."""
    from dancestream.stages.track import bench_fold, single_thread

    with single_thread():
        ours = bench_fold(n_frames=n_frames, recover=True)
        published = bench_fold(n_frames=n_frames, recover=False)
    ratio = published["step_ms_cpu"] / ours["step_ms_cpu"] if ours["step_ms_cpu"] else float("nan")
    echo(
        f"fold (track.ellipsoids, {ours['voxels']:.0f} hull voxels): {ours['step_ms_cpu']:.1f} ms/frame CPU "
        f"(published variant {published['step_ms_cpu']:.1f} ms/frame; x{ratio:.2f}); init {ours['init_s']:.2f} s; target <= 100 ms"
    )
    return {"ours": ours, "published": published, "published_over_ours": ratio}
