"""dancestream bench: the code path end to end on a tiny take (keys and sanity, not timings)."""
from __future__ import annotations

import json

from click.testing import CliRunner

from dancestream.bench import SECTIONS, run_bench
from dancestream.cli import cli
from dancestream.grid import Grid


def test_run_bench_smoke(tiny_take, tmp_path):
    out = tmp_path / "bench.json"
    lines = []
    res = run_bench(tiny_take, frames=2, json_path=out, echo=lines.append, grid=Grid(voxel=0.05))
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    for stage in ("silhouette", "hull", "colour"):
        r = res[stage]
        for key in ("median_ms", "plain_median_ms", "speedup", "median_cpu_ms", "plain_median_cpu_ms", "cpu_speedup",
                    "setup_s", "peak_mb", "baseline_mb", "plain_peak_mb"):
            assert key in r and r[key] >= 0, (stage, key)
        assert r["peak_mb"] >= r["baseline_mb"] > 10
    sc = res["scaling"]
    assert sc["1_proc_frames_per_s"] > 0 and sc["2_proc_frames_per_s"] > 0 and sc["speedup_2_vs_1"] > 0
    assert len(sc["round_speedups"]) == sc["rounds"] >= 3  # interleaved rounds, their median reported
    assert min(sc["round_speedups"]) <= sc["speedup_2_vs_1"] <= max(sc["round_speedups"])
    assert set(SECTIONS) <= set(res) and any("hull" in s for s in lines)


def test_bench_command_one_section(tiny_take, tmp_path, monkeypatch):
    import dancestream.bench as B

    seen = {}

    def fake(take, frames, json_path, echo, sections=None):
        seen.update(take=take, frames=frames, json_path=json_path, sections=sections)
        return {}

    monkeypatch.setattr(B, "run_bench", fake)
    r = CliRunner().invoke(cli, ["bench", "--take", str(tiny_take), "--frames", "3", "--json", str(tmp_path / "b.json"), "--section", "hull"])
    assert r.exit_code == 0, r.output
    assert seen["frames"] == 3 and seen["sections"] == ["hull"] and seen["take"] == tiny_take
