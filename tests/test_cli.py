"""CLI: help everywhere, one-line errors with non-zero exit, ingest/run/status on a tiny take."""
from __future__ import annotations

import subprocess
import sys


from dancestream.cli import COMMANDS, cli, main

from conftest import write_tiny_take

GRAPH = """
name = "t"
[volume]
voxel = 0.05
[engine]
block = 2
[[stage]]
plugin = "test.bright"
[[stage]]
plugin = "test.count"
"""


def test_help_everywhere(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("demo", "synth", "ingest", "run", "status", "evaluate"):
        assert name in out
    listed = cli.list_commands(None)
    assert set(listed) <= set(COMMANDS)
    for name in listed:
        assert main([name, "--help"]) == 0, name
        assert "Usage: dancestream " + name in capsys.readouterr().out


def test_errors_are_one_line_and_nonzero(tmp_path, capsys):
    code = main(["ingest", str(tmp_path / "missing"), str(tmp_path / "s.zarr")])
    err = capsys.readouterr().err
    assert code != 0
    assert err.strip().count("\n") == 0 and "take folder not found" in err
    assert "Traceback" not in err
    code = main(["status", str(tmp_path)])
    err = capsys.readouterr().err
    assert code != 0 and "not a dancestream store" in err


def test_debug_shows_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dancestream.cli", "--debug", "status", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_ingest_run_status(tmp_path, capsys):
    take = write_tiny_take(tmp_path / "take", frames=5)
    store = tmp_path / "s.zarr"
    graph = tmp_path / "g.toml"
    graph.write_text(GRAPH)
    assert main(["ingest", str(take), str(store)]) == 0
    # conftest registered the test stages in this process; run in-process
    assert main(["run", str(store), "--graph", str(graph), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["status", str(store), "--graph", str(graph)]) == 0
    out = capsys.readouterr().out
    assert "tmask" in out and "5/5 done" in out
    assert "a rerun would compute nothing" in out
    assert main(["run", str(store), "--graph", str(graph)]) == 0
    out = capsys.readouterr().out
    assert "0 of 5 frames to compute (5 done)" in out
