"""CLI commands of the pipeline: synth, ingest, run, status, evaluate, demo."""
from __future__ import annotations

import json
import time
from pathlib import Path

import click

from dancestream.commands.progress import make_progress
from dancestream.errors import DanceError


def make_client(address: str | None, workers: int | None):
    """A distributed Client for ``--scheduler``/``--workers``, or None for the local threads."""
    if address is None and (workers is None or workers <= 0):
        return None, None
    import dask
    from distributed import Client, LocalCluster

    if address is not None:
        return Client(address), None
    # distributed's statistical profiler keeps a profile per second of the last
    # ``admin.low-level-log-length`` seconds in every worker: ~60 MB more per worker after
    # 10 minutes (measured), and it samples every 10 ms. The run does not need it.
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    return Client(cluster), cluster


def _print_plan(plan, echo=click.echo) -> None:
    for s in plan.summary():
        what = "recomputed from scratch" if s["recreated"] else f"{s['done']} done"
        echo(f"  {s['stage']:<24} {s['todo']:>6} of {s['total']} frames to compute ({what})")


def do_run(store: Path | str, graph_path: Path | None, recompute=(), address=None, workers=None, quiet=False, echo=click.echo):
    """Plan, print what will be computed, run; returns the RunReport."""
    from dancestream.engine import store as st
    from dancestream.engine.graph import load_graph
    from dancestream.engine.lock import store_lock
    from dancestream.engine.runner import make_plan, run_plan

    graph = load_graph(graph_path)
    client, cluster = make_client(address, workers)
    try:
        with store_lock(st.store_path(store), f"dancestream run {store}"):
            plan = make_plan(store, graph, recompute)
            if not quiet:
                echo(f"graph {graph.name} ({graph.source}) on {store}: {plan.ctx.n_frames} frames, {len(plan.ctx.cameras)} cameras")
                _print_plan(plan, echo)
            report = run_plan(plan, client, None, make_progress(quiet))
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    return report


@click.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--frames", default=60, show_default=True, help="Number of frames.")
@click.option("--cameras", default=8, show_default=True, help="Number of input cameras.")
@click.option("--seed", default=0, show_default=True, help="Random seed (body, motion, cameras, noise).")
@click.option("--kimono", is_flag=True, help="Loose garments: wide sleeves and a flaring robe.")
@click.option("--size", default=1.0, show_default=True, help="Body size factor (1.0 = about 1.7 m).")
@click.option("--heldout", default=1, show_default=True, help="Extra cameras left out of the input (for free-viewpoint checks).")
def synth(out: Path, frames: int, cameras: int, seed: int, kimono: bool, size: float, heldout: int) -> None:
    """Write a synthetic take to OUT (EasyMocap layout) with its ground truth in OUT/gt.zarr."""
    from dancestream.synth import make_take

    t0 = time.perf_counter()
    make_take(out, frames=frames, cameras=cameras, seed=seed, kimono=kimono, size=size, heldout=heldout)
    click.echo(f"wrote take {out} ({cameras} cameras x {frames} frames, ground truth in {out / 'gt.zarr'}) in {time.perf_counter() - t0:.1f} s")


@click.command()
@click.argument("take", type=click.Path(path_type=Path))
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--fps", type=float, default=None, help="Frame rate of image folders (default 30; videos carry theirs).")
def ingest(take: Path, store: Path, fps: float | None) -> None:
    """Validate TAKE and write its frames, backgrounds and calibration into STORE."""
    from dancestream.take.ingest import ingest as do_ingest

    t0 = time.perf_counter()
    what = do_ingest(take, store, fps=fps)
    if what == "unchanged":
        click.echo(f"{store} already holds take {take}; nothing to do")
    else:
        click.echo(f"ingested {take} into {store} in {time.perf_counter() - t0:.1f} s")


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--graph", "graph_path", type=click.Path(path_type=Path), default=None, help="Graph file (default graphs/paper.toml).")
@click.option("--recompute", multiple=True, help="Stage to recompute from scratch (repeatable; 'all' for every stage).")
@click.option("--scheduler", "address", default=None, help="Address of a running dask.distributed scheduler.")
@click.option("--workers", type=int, default=None, help="Start a LocalCluster with this many worker processes.")
@click.option("--quiet", is_flag=True, help="No progress output.")
def run(store: Path, graph_path: Path | None, recompute: tuple[str, ...], address: str | None, workers: int | None, quiet: bool) -> None:
    """Run a graph over STORE, computing only the frames that are not done."""
    report = do_run(store, graph_path, recompute, address, workers, quiet)
    if not quiet:
        _print_times(report)


def _print_times(report) -> None:
    click.echo(f"done in {report.seconds:.1f} s")
    for name, secs in report.stage_seconds.items():
        n = report.stage_frames.get(name, 0)
        setup = report.setup_seconds.get(name)
        extra = f"  (set-up {setup:.2f} s)" if setup is not None else ""
        click.echo(f"  {name:<24} {n:>6} frames  {1000 * secs / max(n, 1):8.1f} ms/frame{extra}")


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--graph", "graph_path", type=click.Path(path_type=Path), default=None, help="Graph file to compare against (default graphs/paper.toml).")
def status(store: Path, graph_path: Path | None) -> None:
    """Done/total frames per stage of STORE, and what a rerun would compute."""
    from dancestream.engine import store as st
    from dancestream.engine.graph import load_graph
    from dancestream.engine.lock import holder
    from dancestream.engine.runner import make_plan

    root = st.open_root(store)
    n = int(root.attrs["n_frames"])
    click.echo(f"{store}: take {root.attrs.get('take')}, {n} frames, {len(root.attrs.get('cameras', []))} cameras")
    h = holder(store) if "://" not in str(store) else None
    if h:
        click.echo(f"  being written by pid {h.get('pid')} on {h.get('host')} since {h.get('started')}")
    for g in sorted(root.group_keys()):
        if "done" in root[g]:
            d = int(st.done(root, g).sum())
            click.echo(f"  {g:<12} {d:>6}/{n} done  ({root[g].attrs.get('stage', 'ingest')})")
        elif "calibrated" in root[g]:
            state = "calibrated" if bool(root[f"{g}/calibrated"][...]) else "not calibrated"
            click.echo(f"  {g:<12} (per take, {state}, {root[g].attrs.get('stage', 'ingest')})")
        else:
            click.echo(f"  {g:<12} (static, {root[g].attrs.get('stage', 'ingest')})")
    try:
        plan = make_plan(store, load_graph(graph_path), write=False)
    except DanceError as e:
        click.echo(f"a rerun would stop: {e}")
        return
    todo = sum(s["todo"] for s in plan.summary())
    click.echo("a rerun would compute nothing" if todo == 0 else "a rerun would compute:")
    if todo:
        _print_plan(plan)


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.argument("gt", type=click.Path(path_type=Path))
@click.option("--json", "json_path", type=click.Path(path_type=Path), default=None, help="Also write the scores as JSON.")
def evaluate(store: Path, gt: Path, json_path: Path | None) -> None:
    """Score STORE against a synthetic take's ground truth GT (the take folder or its gt.zarr)."""
    from dancestream.evaluate import evaluate_store, format_report

    res = evaluate_store(store, gt)
    click.echo(format_report(res))
    if json_path:
        json_path.write_text(json.dumps(res, indent=2))
        click.echo(f"wrote {json_path}")


@click.command()
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("storage"), show_default=True, help="Folder for the demo take and store.")
@click.option("--frames", default=60, show_default=True)
@click.option("--cameras", default=8, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--kimono", is_flag=True)
@click.option("--quiet", is_flag=True)
def demo(out: Path, frames: int, cameras: int, seed: int, kimono: bool, quiet: bool) -> None:
    """Synthesise a take, ingest it, run graphs/paper.toml and summarise (all under --out)."""
    from dancestream.evaluate import evaluate_store, format_report
    from dancestream.synth import make_take
    from dancestream.take.ingest import ingest as do_ingest

    out.mkdir(parents=True, exist_ok=True)
    tag = f"demo-c{cameras}-f{frames}-s{seed}{'-kimono' if kimono else ''}"
    take, store = out / f"{tag}-take", out / f"{tag}.zarr"
    t0 = time.perf_counter()
    if not (take / "gt.zarr").exists():
        click.echo(f"synthesising {cameras} cameras x {frames} frames into {take} ...")
        make_take(take, frames=frames, cameras=cameras, seed=seed, kimono=kimono)
    t_synth = time.perf_counter() - t0
    t0 = time.perf_counter()
    do_ingest(take, store)
    t_ingest = time.perf_counter() - t0
    report = do_run(store, None, quiet=quiet)
    click.echo(f"\nstore: {store}  (open with dancestream.open('{store}'))")
    click.echo(f"frames: {report.plan.ctx.n_frames}, cameras: {len(report.plan.ctx.cameras)}; synth {t_synth:.1f} s, ingest {t_ingest:.1f} s")
    _print_times(report)
    click.echo("\nagainst the ground truth:")
    click.echo(format_report(evaluate_store(store, take)))
    try:
        from dancestream.export.pictures import write_plots, write_sheet
    except ImportError:
        return
    import dancestream

    tree = dancestream.open(store)
    sheet, plots = out / f"{tag}-sheet.png", out / f"{tag}-plots.png"
    write_sheet(tree, min(frames - 1, frames // 2), sheet)
    write_plots(tree, plots)
    click.echo(f"\npictures: {sheet}  {plots}")
