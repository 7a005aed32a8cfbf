"""Exports read back by independent readers: plyfile (PLY), a BVH parser + forward kinematics
written here, a plain OBJ line reader, pygltflib (glTF)."""
from __future__ import annotations

import re

import numpy as np
import pygltflib
import pytest
from plyfile import PlyData
from scipy.spatial import cKDTree
from store_factory import GRID, make_store

import dancestream
from dancestream.cli import main
from dancestream.errors import StoreError
from dancestream.model.skeleton import JOINTS, PARTS

Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # world (x, y, z) -> (x, z, -y)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    path = tmp_path_factory.mktemp("e") / "s.zarr"
    gt = make_store(path, n_frames=5, root_shift=(0.02, -0.01, 0.0))
    return path, gt


# --------------------------------------------------------------------------- PLY


def test_ply_per_frame_and_per_part(built, tmp_path):
    path, gt = built
    out = tmp_path / "ply"
    assert main(["export", str(path), "--format", "ply", "--out", str(out), "--frames", "1:3"]) == 0
    files = sorted(out.glob("*.ply"))
    assert [f.name for f in files] == ["frame_000001.ply", "frame_000002.ply"]
    ply = PlyData.read(str(files[0]))
    assert ply.header.count("binary_little_endian") == 1
    v = ply["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "red", "green", "blue", "label"]
    assert v["x"].dtype == np.float32 and v["red"].dtype == np.uint8
    surf = gt["surface"][1]
    assert v.count == int(surf.sum())
    idx = GRID.index(np.stack([v["x"], v["y"], v["z"]], axis=1).astype(float))
    assert surf[tuple(idx.T)].all()
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), gt["rgb"][1][tuple(idx.T)])
    np.testing.assert_array_equal(v["label"], gt["labels"][1][tuple(idx.T)])

    per = tmp_path / "per"
    assert main(["export", str(path), "--format", "ply", "--out", str(per), "--frames", "0:1", "--per-part", "--interior"]) == 0
    files = sorted(per.glob("frame_000000_*.ply"))
    assert len(files) == len(PARTS)
    arm = PlyData.read(str(per / "frame_000000_L-UpperArm.ply"))["vertex"]
    assert arm.count == int((gt["labels"][0] == PARTS.index("L-UpperArm") + 1).sum())


# --------------------------------------------------------------------------- BVH


def parse_bvh(text: str):
    """Minimal independent BVH reader: joints (name, parent, offset, channels, end sites) and frames."""
    tokens = text.split()
    i = 0
    joints, stack = [], []
    ends: dict[int, list[np.ndarray]] = {}
    assert tokens[0] == "HIERARCHY"
    i = 1
    while tokens[i] != "MOTION":
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            joints.append({"name": tokens[i + 1], "parent": stack[-1] if stack else None})
            i += 2
        elif t == "End":
            assert tokens[i + 1] == "Site" and tokens[i + 2] == "{" and tokens[i + 3] == "OFFSET"
            ends.setdefault(stack[-1], []).append(np.array(tokens[i + 4:i + 7], float))
            assert tokens[i + 7] == "}"
            i += 8
        elif t == "{":
            stack.append(len(joints) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            joints[stack[-1]]["offset"] = np.array(tokens[i + 1:i + 4], float)
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            joints[stack[-1]]["channels"] = tokens[i + 2:i + 2 + n]
            i += 2 + n
        else:
            raise AssertionError(f"unexpected token {t!r}")
    assert not stack
    assert tokens[i + 1] == "Frames:" and tokens[i + 3] == "Frame" and tokens[i + 4] == "Time:"
    n_frames, frame_time = int(tokens[i + 2]), float(tokens[i + 5])
    values = np.array(tokens[i + 6:], float).reshape(n_frames, -1)
    return joints, ends, frame_time, values


def _axis(name: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[name]


def forward_kinematics(joints, ends, row):
    """World positions of every joint and end site for one MOTION row (standard BVH semantics)."""
    k = 0
    world_r, world_p, ends_p = {}, {}, {}
    for j, jt in enumerate(joints):
        local_r, pos = np.eye(3), jt["offset"].copy()
        for ch in jt["channels"]:
            v = row[k]
            k += 1
            if ch.endswith("position"):
                pos = pos + np.eye(3)["XYZ".index(ch[0])] * v
            else:
                local_r = local_r @ _axis(ch[0], v)
        if jt["parent"] is None:
            world_r[j], world_p[j] = local_r, pos
        else:
            p = jt["parent"]
            world_p[j] = world_p[p] + world_r[p] @ jt["offset"]
            world_r[j] = world_r[p] @ local_r
        ends_p[j] = [world_p[j] + world_r[j] @ e for e in ends.get(j, [])]
    assert k == len(row)
    return world_p, ends_p


def _fk_errors(text, truth):
    """Distances (m) between BVH forward kinematics and the true joints ``(F, 16, 3)``, world axes."""
    from dancestream.model.skeleton import BONES

    joints, ends, _, values = parse_bvh(text)
    name = {k: j["name"] for k, j in enumerate(joints)}
    errs = []
    for f in range(len(values)):
        wp, ep = forward_kinematics(joints, ends, values[f])
        got = {BONES[name[k]][0]: p for k, p in wp.items()}
        for lst in ep.values():
            for e in lst:
                d = {j: np.linalg.norm(e - (truth[f][JOINTS.index(j)] @ Y_UP.T)) for j in JOINTS}
                got.setdefault(min(d, key=d.get), e)
        assert set(got) == set(JOINTS)
        errs += [np.linalg.norm(p @ Y_UP - truth[f][JOINTS.index(j)]) for j, p in got.items()]
    return np.array(errs)


def test_bvh_forward_kinematics_reproduces_joint_positions(built, tmp_path):
    path, gt = built
    out = tmp_path / "bvh"
    assert main(["export", str(path), "--format", "bvh", "--out", str(out)]) == 0
    text = (out / "skeleton.bvh").read_text()
    joints, ends, frame_time, values = parse_bvh(text)
    assert [j["name"] for j in joints][0] == "Head" and sorted(j["name"] for j in joints) == sorted(PARTS)
    assert frame_time == pytest.approx(0.1) and len(values) == 5
    assert np.abs(values[0, 3:]).max() < 1e-6  # frame 0 is the rest pose
    assert np.abs(values[4, 3:]).max() > 20  # and the dancer moves
    errs = _fk_errors(text, gt["joints"])
    assert errs.max() < 0.01, f"max FK error {errs.max():.4f} m"
    # a sub-range keeps the same hierarchy (rest = frame 0) and still reproduces the joints
    assert main(["export", str(path), "--format", "bvh", "--out", str(tmp_path / "sub"), "--frames", "2:5"]) == 0
    sub = (tmp_path / "sub" / "skeleton.bvh").read_text()
    assert sub.split("MOTION")[0] == text.split("MOTION")[0]
    assert _fk_errors(sub, gt["joints"][2:5]).max() < 0.01


def test_bvh_refuses_undone_frames(tmp_path):
    path = tmp_path / "s.zarr"
    make_store(path, n_frames=3, not_done={"pose": [1]}, groups=("frames", "pose"))
    from dancestream.export.bvh import write_bvh

    with pytest.raises(StoreError, match="gaps"):
        write_bvh(dancestream.open(path), tmp_path / "x.bvh")
    write_bvh(dancestream.open(path), tmp_path / "x.bvh", frames=[2])
    _, _, _, values = parse_bvh((tmp_path / "x.bvh").read_text())
    assert len(values) == 1


# --------------------------------------------------------------------------- meshes


def _surface_points(gt, f):
    idx = np.argwhere(gt["surface"][f])
    return GRID.centres(idx), gt["rgb"][f][tuple(idx.T)]


def _signed_volume(v, faces):
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_obj_vertex_colours_and_geometry(built, tmp_path):
    path, gt = built
    out = tmp_path / "obj"
    assert main(["export", str(path), "--format", "obj", "--out", str(out), "--frames", "2:3"]) == 0
    lines = (out / "frame_000002.obj").read_text().splitlines()
    vs = np.array([l.split()[1:] for l in lines if l.startswith("v ")], float)
    fs = np.array([[int(t.split("/")[0]) for t in l.split()[1:]] for l in lines if l.startswith("f ")]) - 1
    assert vs.shape[1] == 6 and len(fs) > 500 and fs.min() >= 0 and fs.max() < len(vs)
    world = vs[:, :3] @ Y_UP  # back from Y-up
    pts, cols = _surface_points(gt, 2)
    d, i = cKDTree(pts).query(world)
    assert d.max() < 1.5 * GRID.voxel  # on the hull surface
    same = np.abs(vs[:, 3:] - cols[i] / 255.0).max(axis=1) < 0.002
    assert same.mean() > 0.99  # nearest surface voxel's colour (ties between equidistant voxels aside)
    vol = _signed_volume(world, fs)
    truth = gt["labels"][2].astype(bool).sum() * GRID.voxel**3
    assert 0.75 * truth < vol < 1.15 * truth  # closed, outward-wound surface of about the hull's volume


def test_gltf_read_by_pygltflib(built, tmp_path):
    path, gt = built
    out = tmp_path / "gltf"
    assert main(["export", str(path), "--format", "gltf", "--out", str(out), "--frames", "1:2", "--per-part"]) == 0
    g = pygltflib.GLTF2().load(str(out / "frame_000001.glb"))
    assert g.asset.version == "2.0" and len(g.meshes) == len(PARTS)
    blob = g.binary_blob()

    def read(acc_index, dtype, width):
        acc = g.accessors[acc_index]
        view = g.bufferViews[acc.bufferView]
        data = np.frombuffer(blob[view.byteOffset:view.byteOffset + view.byteLength], dtype=dtype)
        return data.reshape(acc.count, width) if width > 1 else data

    total = 0.0
    for m in g.meshes:
        prim = m.primitives[0]
        pos = read(prim.attributes.POSITION, np.float32, 3)
        col = read(prim.attributes.COLOR_0, np.float32, 3)
        ind = read(prim.indices, np.uint32, 1)
        acc = g.accessors[prim.attributes.POSITION]
        np.testing.assert_allclose(acc.min, pos.min(axis=0), rtol=1e-6)
        np.testing.assert_allclose(acc.max, pos.max(axis=0), rtol=1e-6)
        assert ind.max() < len(pos) and len(ind) % 3 == 0
        assert ((col >= 0) & (col <= 1)).all()
        world = pos.astype(float) @ Y_UP
        part = m.name.split("_frame")[0]
        own = GRID.centres(np.argwhere(gt["labels"][1] == PARTS.index(part) + 1))
        assert cKDTree(own).query(world)[0].max() < 1.5 * GRID.voxel  # each mesh wraps its own part
        total += _signed_volume(world, ind.reshape(-1, 3).astype(np.int64))
    truth = gt["labels"][1].astype(bool).sum() * GRID.voxel**3
    assert 0.6 * truth < total < 1.2 * truth


def test_gltf_embedded_json(built, tmp_path):
    path, _ = built
    from dancestream.export.mesh import frame_meshes, write_gltf

    out = write_gltf(frame_meshes(dancestream.open(path), 0), tmp_path / "f.gltf")
    g = pygltflib.GLTF2().load(str(out))
    assert g.buffers[0].uri.startswith("data:application/octet-stream;base64,")
    assert re.match(r"^\{", out.read_text())
