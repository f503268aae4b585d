"""File formats: round trips (hypothesis), fuzzing, detection, errors, trimesh cross-checks."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aracmm import io
from aracmm import shapes as S

SETTINGS = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
NIST = Path(__file__).parent / "data" / "nist-spheres"
if not NIST.is_dir():  # CI: shared/ lies beside the clone
    NIST = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "nist-spheres"


def coords(n_min: int = 1, n_max: int = 30, f32: bool = False) -> st.SearchStrategy[np.ndarray]:
    elem = st.floats(-1e4, 1e4, allow_nan=False, width=32 if f32 else 64)
    return st.integers(n_min, n_max).flatmap(
        lambda n: st.lists(elem, min_size=3 * n, max_size=3 * n).map(
            lambda v: np.array(v, dtype=np.float64).reshape(-1, 3)
        )
    )


def triangles(f32: bool = False) -> st.SearchStrategy[np.ndarray]:
    return coords(1, 20, f32).map(lambda v: np.concatenate([v, v + 1.0, v * 0.5]))  # (3n, 3)


def small_mesh() -> S.Mesh:
    return S.naca4_wing(n_chord=12, n_span=3)


# --------------------------------------------------------------------------------------------
# STL


@SETTINGS
@given(v=triangles(f32=True))
def test_binary_stl_round_trip_is_exact_for_float32(tmp_path: Path, v: np.ndarray) -> None:
    tri = v.reshape(-1, 3, 3).astype(np.float32).astype(np.float64)
    p = tmp_path / "t.stl"
    io.write_stl(p, tri)
    raw, fmt = io.read_stl_triangles(p)
    assert fmt == "stl-binary"
    np.testing.assert_array_equal(np.asarray(raw, dtype=np.float64), tri)
    rec = np.frombuffer(p.read_bytes(), dtype=io.STL_RECORD, offset=84)
    expect = S.face_normals(tri.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(rec["normal"], expect, atol=1e-6)
    assert p.stat().st_size == 84 + 50 * len(tri)


@SETTINGS
@given(v=triangles())
def test_ascii_stl_round_trip_is_exact_for_float64(tmp_path: Path, v: np.ndarray) -> None:
    tri = v.reshape(-1, 3, 3)
    p = tmp_path / "a.stl"
    io.write_stl(p, tri, ascii=True, name="my part")
    raw, fmt = io.read_stl_triangles(p)
    assert fmt == "stl-ascii"
    np.testing.assert_array_equal(raw, tri)
    assert p.read_text().startswith("solid my_part\n")


def test_read_stl_merges_vertices_into_a_watertight_mesh(tmp_path: Path) -> None:
    w = small_mesh()
    p = tmp_path / "w.stl"
    io.write_stl(p, w.vertices, w.faces)
    m = io.read_stl(p)
    assert len(m.vertices) == len(w.vertices) and len(m.faces) == len(w.faces)
    assert S.Mesh(m.vertices, m.faces).is_watertight()
    np.testing.assert_allclose(m.triangles, w.triangles, atol=1e-4)  # float32 storage
    soup = io.read_stl(p, merge=False)
    assert len(soup.vertices) == 3 * len(w.faces)


def test_binary_stl_whose_header_starts_with_solid_is_read_as_binary(tmp_path: Path) -> None:
    tri = small_mesh().triangles
    rec = np.zeros(len(tri), dtype=io.STL_RECORD)
    rec["vertices"] = tri
    header = b"solid exported by a CAD package facet normal".ljust(80, b" ")
    p = tmp_path / "solid.stl"
    p.write_bytes(header + struct.pack("<I", len(tri)) + rec.tobytes())
    raw, fmt = io.read_stl_triangles(p)
    assert fmt == "stl-binary"
    np.testing.assert_allclose(raw, tri, atol=1e-4)


def test_ascii_stl_accepts_upper_case_and_loose_whitespace(tmp_path: Path) -> None:
    text = (
        "SOLID x\n  FACET NORMAL 0 0 1\n OUTER LOOP\nVERTEX 0 0 0\n\tVERTEX 1 0 0\n"
        "VERTEX 0 1 0\nENDLOOP\nENDFACET\nENDSOLID x"
    )
    p = tmp_path / "u.stl"
    p.write_text(text)
    raw, fmt = io.read_stl_triangles(p)
    assert fmt == "stl-ascii"
    np.testing.assert_array_equal(raw, [[[0, 0, 0], [1, 0, 0], [0, 1, 0]]])


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty"),
        (b"solid x\nendsolid x\n", "no triangles"),
        (b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\n", "endsolid"),
        (
            b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
            b"vertex 0 1 0\nendloop\nendfacet\nfacet normal\nendsolid x\n",
            "not a whole number of facets",
        ),
        (
            b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 zero 0\n"
            b"vertex 0 1 0\nendloop\nendfacet\nendsolid x\n",
            "not a number",
        ),
        (
            b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 nan\nvertex 1 0 0\n"
            b"vertex 0 1 0\nendloop\nendfacet\nendsolid x\n",
            "NaN",
        ),
        (b"\x00" * 84, "no triangles"),
        (b"\x00" * 40, "too short"),
        (b"\x00" * 80 + struct.pack("<I", 3) + b"\x00" * 100, "truncated binary STL"),
        (b"\x00" * 80 + struct.pack("<I", 1) + b"\x00" * 70, "does not match"),
    ],
)
def test_malformed_stl_raises_one_line_naming_the_file(
    tmp_path: Path, content: bytes, message: str
) -> None:
    p = tmp_path / "bad.stl"
    p.write_bytes(content)
    with pytest.raises(io.FileFormatError) as err:
        io.read_stl(p)
    text = str(err.value)
    assert message in text and str(p) in text and "\n" not in text


def test_binary_stl_with_nan_coordinates_is_refused(tmp_path: Path) -> None:
    tri = small_mesh().triangles.copy()
    tri[3, 1, 2] = np.nan
    rec = np.zeros(len(tri), dtype=io.STL_RECORD)
    rec["vertices"] = tri
    p = tmp_path / "nan.stl"
    p.write_bytes(b" " * 80 + struct.pack("<I", len(tri)) + rec.tobytes())
    with pytest.raises(io.FileFormatError, match="triangle 3"):
        io.read_stl(p)


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(io.FileFormatError, match="no such file"):
        io.read_mesh(tmp_path / "nope.stl")
    with pytest.raises(io.FileFormatError, match="directory"):
        io.read_points(tmp_path)


@pytest.mark.parametrize("binary", [True, False])
def test_truncated_mesh_files_always_raise(tmp_path: Path, binary: bool) -> None:
    """Every cut of a file short of its end is an error, never a shorter mesh."""
    w = small_mesh()
    for ext in ("stl", "ply"):
        full = tmp_path / f"full.{ext}"
        if ext == "stl":
            io.write_stl(full, w.vertices, w.faces, ascii=not binary)
        else:
            io.write_ply(full, w.vertices, w.faces, ascii=not binary)
        data = full.read_bytes()
        cut = tmp_path / f"cut.{ext}"
        rng = np.random.default_rng(len(data))
        # every cut inside the last 40 bytes and 40 random ones elsewhere
        positions = set(range(max(1, len(data) - 40), len(data) - 1)) | set(
            rng.integers(1, len(data) - 1, 40).tolist()
        )
        for n in sorted(positions):
            cut.write_bytes(data[:n])
            if ext == "stl" and not binary and n >= data.rindex(b"endsolid") + 8:
                continue  # only the closing name is cut: nothing is lost
            with pytest.raises(io.FileFormatError):
                io.read_mesh(cut)


# --------------------------------------------------------------------------------------------
# PLY


@SETTINGS
@given(
    v=coords(3, 30),
    ascii=st.booleans(),
    with_faces=st.booleans(),
    with_colors=st.booleans(),
    double=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_ply_round_trip(
    tmp_path: Path,
    v: np.ndarray,
    ascii: bool,
    with_faces: bool,
    with_colors: bool,
    double: bool,
    seed: int,
) -> None:
    rng = np.random.default_rng(seed)
    faces = rng.integers(0, len(v), size=(rng.integers(1, 20), 3)) if with_faces else None
    colors = rng.integers(0, 256, size=(len(v), 3)).astype(np.uint8) if with_colors else None
    dev = rng.normal(size=len(v))
    p = tmp_path / "r.ply"
    io.write_ply(p, v, faces, colors=colors, scalars={"deviation": dev}, ascii=ascii, double=double)
    back = io.read_ply(p)
    expect = v if double else v.astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(back.points, expect)
    if with_faces:
        assert back.faces is not None
        np.testing.assert_array_equal(back.faces, faces)
    else:
        assert back.faces is None
    if with_colors:
        assert back.colors is not None
        np.testing.assert_array_equal(back.colors, colors)
    else:
        assert back.colors is None
    assert back.format == ("ply-ascii" if ascii else "ply-binary_little_endian")


def test_ply_big_endian_and_polygons_are_read(tmp_path: Path) -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=">f4")
    header = (
        b"ply\nformat binary_big_endian 1.0\ncomment a quad\nelement vertex 4\n"
        b"property float x\nproperty float y\nproperty float z\nelement face 1\n"
        b"property list uchar int vertex_indices\nend_header\n"
    )
    body = v.tobytes() + struct.pack(">B4i", 4, 0, 1, 2, 3)
    p = tmp_path / "be.ply"
    p.write_bytes(header + body)
    m = io.read_mesh(p)
    np.testing.assert_array_equal(m.vertices, v.astype(np.float64))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])


def test_ply_ascii_mixed_polygons_and_extra_elements(tmp_path: Path) -> None:
    text = (
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty double x\nproperty double y\n"
        "property double z\nproperty float nx\nelement face 2\n"
        "property list uchar int vertex_index\nelement edge 1\nproperty int vertex1\n"
        "property int vertex2\nend_header\n"
        "0 0 0 1\n1 0 0 1\n1 1 0 1\n0 1 0 1\n2 2 2 1\n3 0 1 2\n4 0 2 3 4\n0 1\n"
    )
    p = tmp_path / "mix.ply"
    p.write_text(text)
    m = io.read_mesh(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
        (b"ply\nformat weird 1.0\nend_header\n", "unsupported format"),
        (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no vertex element"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n0 0 0\n",
            "truncated",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"end_header\n0 0\n",
            "no 'z'",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
            b"end_header\n0 0 0\n3 0 1 2\n",
            "out of range",
        ),
        (b"PK\x03\x04 not a ply", "not a PLY"),
    ],
)
def test_malformed_ply_raises(tmp_path: Path, content: bytes, message: str) -> None:
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(io.FileFormatError, match=message):
        io.read_ply(p)


def test_read_mesh_refuses_point_files(tmp_path: Path) -> None:
    p = tmp_path / "pts.ply"
    io.write_ply(p, np.eye(3))
    with pytest.raises(io.FileFormatError, match="no faces"):
        io.read_mesh(p)
    c = tmp_path / "pts.csv"
    io.write_csv_points(c, np.eye(3))
    with pytest.raises(io.FileFormatError, match="not a mesh"):
        io.read_mesh(c)


# --------------------------------------------------------------------------------------------
# Point files


@SETTINGS
@given(v=coords(1, 40), header=st.booleans(), kind=st.sampled_from(["csv", "xyz", "ds"]))
def test_point_file_round_trip(tmp_path: Path, v: np.ndarray, header: bool, kind: str) -> None:
    p = tmp_path / f"p.{kind}"
    if kind == "ds":
        io.write_ds(p, v)
    else:
        io.write_points(p, v, header=header)
    back = io.read_points(p)
    np.testing.assert_array_equal(back.points, v)
    assert back.faces is None


def test_csv_columns_by_name_delimiters_and_missing_points(tmp_path: Path) -> None:
    p = tmp_path / "s.csv"
    p.write_text("i;k;Z;Y;X;status\n0;0;3;2;1;ok\n0;1;6;5;4;ok\n0;2;nan;nan;nan;miss\n")
    with pytest.raises(io.FileFormatError, match="NaN"):
        io.read_csv_points(p)
    pts = io.read_csv_points(p, drop_nonfinite=True)
    np.testing.assert_array_equal(pts, [[1, 2, 3], [4, 5, 6]])
    t = tmp_path / "t.csv"
    t.write_text("1\t2\t3\n4\t5\t6\n")
    np.testing.assert_array_equal(io.read_csv_points(t), [[1, 2, 3], [4, 5, 6]])


def test_xyz_with_comments_and_extra_columns(tmp_path: Path) -> None:
    p = tmp_path / "s.xyz"
    p.write_text("# scan\nx y z nx ny nz\n1 2 3 0 0 1\n\n4 5 6 0 0 1\n")
    np.testing.assert_array_equal(io.read_xyz(p), [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("a.csv", "x,y,z\n1,2\n", "need at least 3"),
        ("b.csv", "x,y,z\n1,2,three\n", "'three' is not a number"),
        ("c.csv", "x,y,z\n", "header but no data"),
        ("d.xyz", "# nothing\n", "no data"),
        ("e.ds", "3\n1 2 3\n4 5 6\n", "says 3 points"),
        ("f.ds", "x\n1 2 3\n", "point count"),
        ("g.ds", "1\n1 2\n", "expected 3 numbers"),
    ],
)
def test_malformed_point_files(tmp_path: Path, name: str, content: str, message: str) -> None:
    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(io.FileFormatError, match=message):
        io.read_points(p)


def test_nist_ds_files_are_read() -> None:
    if not NIST.is_dir():
        pytest.skip("shared/reference/nist-spheres is not beside the repository")
    for f in sorted(NIST.glob("*.ds")):
        pts = io.read_ds(f)
        lines = [ln for ln in f.read_text().splitlines() if ln.strip()]
        assert len(pts) == int(lines[0])
        np.testing.assert_array_equal(pts[-1], [float(x) for x in lines[-1].split()])


# --------------------------------------------------------------------------------------------
# Fuzzing: random or corrupted bytes give a clean FileFormatError or sane data, never a crash


def _check_parse(path: Path) -> None:
    try:
        data = io.read_points(path)
    except io.FileFormatError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        return
    assert data.points.ndim == 2 and data.points.shape[1] == 3 and len(data.points)
    assert np.isfinite(data.points).all()
    if data.faces is not None:
        assert data.faces.ndim == 2 and data.faces.shape[1] == 3
        assert data.faces.size == 0 or (
            data.faces.min() >= 0 and data.faces.max() < len(data.points)
        )


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(blob=st.binary(max_size=400), ext=st.sampled_from(["stl", "ply", "csv", "xyz", "ds", "bin"]))
def test_fuzz_random_bytes(tmp_path: Path, blob: bytes, ext: str) -> None:
    p = tmp_path / f"f.{ext}"
    p.write_bytes(blob)
    _check_parse(p)


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory: pytest.TempPathFactory) -> list[bytes | tuple[str, bytes]]:
    d = tmp_path_factory.mktemp("valid")
    w = S.naca4_wing(n_chord=6, n_span=2)
    out: list[bytes | tuple[str, bytes]] = []
    for name, write in [
        ("b.stl", lambda p: io.write_stl(p, w.vertices, w.faces)),
        ("a.stl", lambda p: io.write_stl(p, w.vertices, w.faces, ascii=True)),
        (
            "b.ply",
            lambda p: io.write_ply(p, w.vertices, w.faces, colors=np.zeros((len(w.vertices), 3))),
        ),
        ("a.ply", lambda p: io.write_ply(p, w.vertices, w.faces, ascii=True)),
        ("p.csv", lambda p: io.write_csv_points(p, w.vertices)),
        ("p.ds", lambda p: io.write_ds(p, w.vertices)),
    ]:
        path = d / name
        write(path)
        out.append((name, path.read_bytes()))
    return out


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_fuzz_corrupted_valid_files(
    tmp_path: Path, valid_files: list[tuple[str, bytes]], data: st.DataObject
) -> None:
    name, blob = data.draw(st.sampled_from(valid_files))
    b = bytearray(blob)
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        b = b[: data.draw(st.integers(0, len(b)))]
    p = tmp_path / name
    p.write_bytes(bytes(b))
    _check_parse(p)


# --------------------------------------------------------------------------------------------
# Atomic writes, dispatch, trimesh


def test_atomic_write_leaves_the_old_file_on_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    p = tmp_path / "keep.stl"
    w = small_mesh()
    io.write_stl(p, w.vertices, w.faces)
    before = p.read_bytes()

    def boom(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        io.write_stl(p, w.vertices[:3], [[0, 1, 2]])
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["keep.stl"]  # no temporary left


def test_writing_into_a_missing_directory_is_a_clean_error(tmp_path: Path) -> None:
    with pytest.raises(io.FileFormatError, match="does not exist"):
        io.write_points(tmp_path / "no" / "p.csv", np.eye(3))


def test_content_detection_without_extension(tmp_path: Path) -> None:
    w = small_mesh()
    for ascii in (False, True):
        p = tmp_path / f"scan_{ascii}"
        io.write_stl(p, w.vertices, w.faces, ascii=ascii)
        assert io.read_mesh(p).format == ("stl-ascii" if ascii else "stl-binary")
    q = tmp_path / "cloud"
    io.write_ply(q, w.vertices)
    assert io.read_points(q).format.startswith("ply")


def test_trimesh_reads_our_files(tmp_path: Path) -> None:
    w = S.naca4_wing(n_chord=20, n_span=4)
    for name, write in [
        ("b.stl", lambda p: io.write_stl(p, w.vertices, w.faces)),
        ("a.stl", lambda p: io.write_stl(p, w.vertices, w.faces, ascii=True)),
        ("b.ply", lambda p: io.write_ply(p, w.vertices, w.faces)),
        ("a.ply", lambda p: io.write_ply(p, w.vertices, w.faces, ascii=True)),
    ]:
        p = tmp_path / name
        write(p)
        t = trimesh.load(p, process=name.endswith(".stl"))
        assert len(t.faces) == len(w.faces)
        np.testing.assert_allclose(t.area, w.area, rtol=1e-6)
        np.testing.assert_allclose(t.volume, w.volume, rtol=1e-6)
        assert t.is_watertight


def test_we_read_trimesh_files(tmp_path: Path) -> None:
    t = trimesh.creation.icosphere(subdivisions=2, radius=7.0)
    for name, kw in [("t.stl", {}), ("ta.stl", {"file_type": "stl_ascii"}), ("t.ply", {})]:
        p = tmp_path / name
        t.export(p, **kw)
        m = io.read_mesh(p)
        mesh = S.Mesh(m.vertices, m.faces)
        assert len(m.faces) == len(t.faces)
        assert mesh.is_watertight()
        np.testing.assert_allclose(mesh.volume, t.volume, rtol=1e-5)
    cloud = trimesh.PointCloud(t.vertices, colors=np.tile([10, 20, 30, 255], (len(t.vertices), 1)))
    p = tmp_path / "c.ply"
    cloud.export(p)
    back = io.read_points(p)
    np.testing.assert_allclose(back.points, t.vertices, atol=1e-5)
    assert back.colors is not None and (back.colors == [10, 20, 30]).all()
