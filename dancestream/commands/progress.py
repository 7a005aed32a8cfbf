"""Drawing the engine's progress events: a bar per stage on a terminal, lines otherwise."""
from __future__ import annotations

import sys
import time
from typing import Callable

import click


def make_progress(quiet: bool = False, every: int = 25, stream=None) -> Callable[[dict], None] | None:
    """A callback for :func:`dancestream.engine.runner.run_plan` events.

    On a terminal each stage gets a tqdm bar (frames done / total, rate, ETA); when output is
    not a terminal, one line per ``every`` frames per stage; nothing when ``quiet``.
    """
    if quiet:
        return None
    stream = stream or sys.stderr
    if stream.isatty():
        from tqdm import tqdm

        bars: dict[str, tqdm] = {}

        def draw(e: dict) -> None:
            name = e["stage"]
            if e["event"] == "start":
                bars[name] = tqdm(total=e["total"], initial=e["done"], desc=f"{name:<24}", unit="frame", file=stream, position=len(bars), leave=True, dynamic_ncols=True)
            elif name in bars:
                bar = bars[name]
                bar.update(e["done"] - bar.n)
                if e["event"] == "end":
                    bar.close()

        return draw

    last: dict[str, int] = {}
    first: dict[str, int] = {}
    t0: dict[str, float] = {}

    def line(e: dict) -> None:
        name, d, n = e["stage"], e["done"], e["total"]
        if e["event"] == "start":
            last[name], first[name], t0[name] = d, d, time.perf_counter()
            return
        if e["event"] == "end" or d - last.get(name, 0) >= every or d == n:
            if d == last.get(name) and e["event"] == "end":
                return
            dt = time.perf_counter() - t0.get(name, time.perf_counter())
            rate = (d - first.get(name, 0)) / dt if dt > 0 else 0.0
            click.echo(f"{name}: {d}/{n} frames ({rate:.1f} frames/s)", file=stream)
            last[name] = d

    return line
