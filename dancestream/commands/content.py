"""Commands that read a store: ``query``, ``show``, ``plot``, ``render``, ``export``."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from dancestream.errors import DanceError, StoreError


def _open(store: str):
    from dancestream.query import open_store

    return open_store(store)


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise DanceError(f"--size {s!r}: expected WIDTHxHEIGHT, e.g. 480x360") from None
    if w < 16 or h < 16:
        raise DanceError(f"--size {s!r}: too small")
    return w + (w % 2), h + (h % 2)


@click.command()
@click.argument("store")
@click.option("--frame", type=int, required=True, help="Frame number.")
@click.option("--part", required=True, help="Part name, e.g. L-ForeArm.")
@click.option("--labels", type=click.Choice(["part", "provisional"]), default="part", show_default=True,
              help="Which label array to select by.")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the voxels to .ply or .csv.")
def query(store: str, frame: int, part: str, labels: str, out: str | None) -> None:
    """Voxels of one PART at one FRAME: count, volume, centroid; optionally written to PLY/CSV.

    All the part's voxel centres are given; colours are observed on surface voxels (interior
    voxels take their nearest surface voxel's colour; the CSV's 'surface' column says which).
    """
    from dancestream.export.ply import write_csv, write_ply
    from dancestream.model.skeleton import label_of

    tree = _open(store)
    pv = tree.dance.part(part, frame=frame, labels=labels)
    c = pv.centroid
    click.echo(f"{part} at frame {frame}: {len(pv.points)} voxels ({int(pv.surface.sum())} surface), "
               f"volume {pv.volume * 1e3:.3f} L, centroid ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m")
    if out:
        path = Path(out)
        lab = np.full(len(pv.points), label_of(part), np.uint8)
        if path.suffix.lower() == ".ply":
            write_ply(path, pv.points, pv.colours, lab, [f"dancestream frame {frame} part {part}; world metres, z up"])
        elif path.suffix.lower() == ".csv":
            write_csv(path, pv.points, pv.colours, lab, pv.surface)
        else:
            raise DanceError(f"{out}: --out must end in .ply or .csv")
        click.echo(str(path))


@click.command()
@click.argument("store")
@click.option("--frame", type=int, required=True, help="Frame number.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Output PNG.")
def show(store: str, frame: int, out: str) -> None:
    """A sheet of one FRAME: input views with silhouettes, coloured hull and labels from two views, skeleton, legend."""
    from dancestream.export.pictures import write_sheet

    click.echo(str(write_sheet(_open(store), frame, Path(out))))


@click.command()
@click.argument("store")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Output PNG.")
@click.option("--threshold", type=float, default=0.5, show_default=True, help="Fit score under which a part has failed.")
def plot(store: str, out: str, threshold: float) -> None:
    """Plots over time: joint trajectories, volume ratios, fit scores with failures marked."""
    from dancestream.export.pictures import write_plots

    click.echo(str(write_plots(_open(store), Path(out), threshold)))


@click.command()
@click.argument("store")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Output .mp4.")
@click.option("--orbit", "mode", flag_value="orbit", default=True, help="Circle the dancer (default).")
@click.option("--camera", "calib", type=click.Path(exists=True), default=None,
              help="Render from a calibrated camera: a folder (or its intri.yml) with intri.yml/extri.yml.")
@click.option("--name", default=None, help="Camera name in the calibration (default: the first).")
@click.option("--frames", "frames_spec", default=None, help="Frames a:b (half-open) or a:b:step.")
@click.option("--size", default="480x360", show_default=True, help="Orbit video size WIDTHxHEIGHT.")
@click.option("--turns", type=float, default=1.0, show_default=True, help="Orbit turns over the video.")
@click.option("--fps", type=float, default=None, help="Video frame rate (default: the take's).")
def render(store: str, out: str, mode: str, calib: str | None, name: str | None, frames_spec: str | None,
           size: str, turns: float, fps: float | None) -> None:
    """Free-viewpoint MP4 of the coloured voxels (z-buffered splats) from an orbit or a real camera."""
    from dancestream.export.render import read_cameras, render_video
    from dancestream.query import parse_frames

    tree = _open(store)
    frames = parse_frames(frames_spec, tree.dance.frames)
    cams = None
    if calib is not None:
        found = read_cameras(Path(calib))
        cams = found[0] if name is None else next((c for c in found if c.name == name), None)
        if cams is None:
            raise DanceError(f"{calib}: no camera {name!r} (cameras: {', '.join(c.name for c in found)})")
    n = render_video(tree, Path(out), cams, frames, _size(size), fps, turns)
    click.echo(f"{out} ({n} frames)")


@click.command()
@click.argument("store")
@click.option("--format", "fmt", type=click.Choice(["ply", "bvh", "obj", "gltf"]), required=True)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="export", show_default=True, help="Output folder.")
@click.option("--frames", "frames_spec", default=None, help="Frames a:b (half-open) or a:b:step (default: all done).")
@click.option("--per-part", is_flag=True, help="One file (PLY) or object (OBJ/glTF) per part.")
@click.option("--interior", is_flag=True, help="PLY: include interior voxels, not only the coloured surface.")
def export(store: str, fmt: str, out_dir: str, frames_spec: str | None, per_part: bool, interior: bool) -> None:
    """Export voxels (PLY), the skeleton (BVH) or per-frame meshes (OBJ, glTF .glb) for other tools."""
    from dancestream.query import parse_frames

    tree = _open(store)
    acc = tree.dance
    out = Path(out_dir)
    if fmt == "bvh":
        from dancestream.export.bvh import write_bvh

        sel = None if frames_spec is None else parse_frames(frames_spec, acc.frames)
        if sel is not None:
            sel = sel[np.isin(sel, acc.done_frames("pose"))]
        click.echo(str(write_bvh(tree, out / "skeleton.bvh", sel)))
        return
    sel = parse_frames(frames_spec, acc.frames)
    done = acc.frames[acc.done("hull") | acc.done("labels")]
    sel = sel[np.isin(sel, done)]
    if len(sel) == 0:
        raise StoreError(f"no selected frame is done for 'hull' (done: {len(done)} frames)")
    paths: list[Path] = []
    if fmt == "ply":
        from dancestream.export.ply import export_frames

        paths = export_frames(tree, out, sel, per_part=per_part, interior=interior)
    else:
        from dancestream.export.mesh import frame_meshes, write_gltf, write_obj

        for f in sel:
            meshes = frame_meshes(tree, int(f), per_part=per_part)
            if fmt == "obj":
                paths.append(write_obj(meshes, out / f"frame_{int(f):06d}.obj"))
            else:
                paths.append(write_gltf(meshes, out / f"frame_{int(f):06d}.glb"))
    click.echo(f"{len(paths)} file(s) in {out}")
