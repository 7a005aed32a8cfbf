"""Graph files (``graphs/*.toml``): the capture volume, the engine settings, the stages."""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dancestream.errors import GraphError
from dancestream.grid import Grid

#: graphs/ beside the package (source checkout) — the default graphs.
GRAPHS_DIR = Path(__file__).resolve().parents[2] / "graphs"


@dataclass
class StageSpec:
    plugin: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class Graph:
    """A parsed graph file."""

    name: str
    grid: Grid
    stages: list[StageSpec]
    block: int = 16
    source: str = ""


def default_graph_path() -> Path:
    """``graphs/paper.toml`` of the checkout, or the copy packaged with dancestream."""
    p = GRAPHS_DIR / "paper.toml"
    if p.exists():
        return p
    return Path(__file__).resolve().parents[1] / "graphs" / "paper.toml"


def load_graph(path: Path | None = None) -> Graph:
    """Parse a graph file; one-line :class:`GraphError` naming the file on any problem."""
    path = Path(path) if path is not None else default_graph_path()
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GraphError(f"{path}: graph file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise GraphError(f"{path}: not valid TOML ({e})") from None
    return parse_graph(doc, str(path))


def parse_graph(doc: dict, source: str = "<graph>") -> Graph:
    vol = doc.get("volume", {})
    try:
        grid = Grid.from_dict(vol)
    except (TypeError, ValueError) as e:
        raise GraphError(f"{source}: bad [volume]: {e}") from None
    stages = []
    for i, s in enumerate(doc.get("stage", [])):
        if not isinstance(s, dict) or "plugin" not in s:
            raise GraphError(f"{source}: [[stage]] number {i + 1} has no 'plugin'")
        params = s.get("params", {})
        if not isinstance(params, dict):
            raise GraphError(f"{source}: stage {s['plugin']}: 'params' must be a table")
        stages.append(StageSpec(str(s["plugin"]), dict(params)))
    if not stages:
        raise GraphError(f"{source}: no [[stage]] entries")
    names = [s.plugin for s in stages]
    if len(set(names)) != len(names):
        raise GraphError(f"{source}: a stage is listed twice")
    block = int(doc.get("engine", {}).get("block", 16))
    if block < 1:
        raise GraphError(f"{source}: [engine] block must be >= 1")
    return Graph(str(doc.get("name", Path(source).stem)), grid, stages, block, source)
