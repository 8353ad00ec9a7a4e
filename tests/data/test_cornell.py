"""Cornell loader: generated folders (formats, bad inputs, depth generation) and the real folder (``shared``)."""

import glob
import logging
import os
import shutil

import numpy as np
import pytest
import tifffile
import torch

from maqp.data import DataConfig, create_dataset
from maqp.data.cornell import (
    CornellDataset,
    generate_cornell_depth,
    parse_cornell_rects,
    read_cornell_pcd,
)
from maqp.data.pipeline import ROTATIONS
from maqp.errors import DataError
from maqp.grasp.rectangles import rect_angles, rect_centers, rect_lengths, wrap_angle

from .fixtures import rect_file_text, toy_scene, write_cornell

SMALL = DataConfig(input_size=64)


# ------------------------------------------------------------------ generated folders
def test_generated_folder_loads(tmp_path, caplog):
    stems = write_cornell(tmp_path, n=3, nan_in=(1,))
    write_cornell(tmp_path, n=1, folder="02")
    with caplog.at_level(logging.WARNING, logger="maqp.data.cornell"):
        ds = CornellDataset(tmp_path, SMALL)
    assert ds.index == [f"01/{s}" for s in stems] + ["02/pcd0100"]
    assert ds.skipped_rects == 1 and ds.skipped_rects_by_item == {"01/pcd0101": 1}
    assert sum("skipped 1 grasp rectangle" in r.getMessage() for r in caplog.records) == 1
    scene = toy_scene(center=(45, 77))
    np.testing.assert_array_equal(ds.load_rects(1), scene.rects)  # the NaN rectangle is gone, the rest kept
    np.testing.assert_array_equal(ds.load_depth(1), scene.depth)
    np.testing.assert_array_equal(ds.load_rgb(1), scene.rgb)
    s = ds[1]
    assert s["x"].shape == (4, 64, 64) and torch.isfinite(s["x"]).all()


def test_rect_file_parsing(tmp_path):
    p = tmp_path / "pcd0100cpos.txt"
    # (x, y) = (col, row); round half to even like the reference's round(); blank lines ignored
    p.write_text("10.5 20.5\n11.5 21.4\n\n30 40\n31 41\n")
    rects, skipped = parse_cornell_rects(p)
    np.testing.assert_array_equal(rects, [[[20, 10], [21, 12], [40, 30], [41, 31]]])
    assert skipped == 0
    p.write_text("1 2\n3 4\nnan 5\n6 7\n1 2\n3 4\n5 6\n7 inf\n")
    rects, skipped = parse_cornell_rects(p)
    assert rects.shape == (0, 4, 2) and skipped == 2


def test_bad_line_count_names_file(tmp_path):
    write_cornell(tmp_path, n=2)
    bad = tmp_path / "01" / "pcd0101cpos.txt"
    bad.write_text(rect_file_text(toy_scene().rects) + "12 13\n", newline="")
    with pytest.raises(DataError, match=r"pcd0101cpos\.txt has 13 non-blank lines"):
        CornellDataset(tmp_path, SMALL)
    bad.write_text("1 2\n3 4\n5 six\n7 8\n")
    with pytest.raises(DataError, match=r"pcd0101cpos\.txt, line 3: not a number"):
        CornellDataset(tmp_path, SMALL)
    bad.write_text("1 2 3\n3 4\n5 6\n7 8\n")
    with pytest.raises(DataError, match="line 1: expected two numbers"):
        CornellDataset(tmp_path, SMALL)


def test_corrupt_and_missing_files_name_the_file(tmp_path):
    write_cornell(tmp_path, n=3)
    (tmp_path / "01" / "pcd0100d.tiff").write_bytes(b"II*\x00garbage" * 10)
    (tmp_path / "01" / "pcd0101r.png").unlink()
    (tmp_path / "01" / "pcd0102d.tiff").unlink()
    ds = CornellDataset(tmp_path, SMALL)
    with pytest.raises(DataError, match=r"cannot read depth TIFF .*pcd0100d\.tiff"):
        ds[0]
    with pytest.raises(DataError, match=r"RGB image not found: .*pcd0101r\.png"):
        ds[1]
    with pytest.raises(DataError, match=r"pcd0102d\.tiff .*maqp data cornell-depth"):
        ds[2]
    assert CornellDataset(tmp_path, DataConfig(input_size=64, channels="rgb"))[0]["x"].shape == (3, 64, 64)
    (tmp_path / "01" / "pcd0102r.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(DataError, match=r"cannot read RGB image .*pcd0102r\.png"):
        CornellDataset(tmp_path, DataConfig(input_size=64, channels="rgb"))[2]


def test_empty_or_missing_folder(tmp_path):
    with pytest.raises(DataError, match=r"no pcd\*cpos\.txt files .*expected ROOT/<NN>/pcdNNNNcpos\.txt"):
        CornellDataset(tmp_path)
    (tmp_path / "01").mkdir()
    with pytest.raises(DataError, match="expected"):
        CornellDataset(tmp_path)
    with pytest.raises(DataError, match="not found"):
        CornellDataset(tmp_path / "nope")


def test_items_without_valid_rects_are_dropped(tmp_path, caplog):
    write_cornell(tmp_path, n=2)
    (tmp_path / "01" / "pcd0100cpos.txt").write_text("NaN NaN\n1 2\n3 4\n5 6\n")
    with caplog.at_level(logging.WARNING, logger="maqp.data.cornell"):
        ds = CornellDataset(tmp_path, SMALL)
    assert ds.index == ["01/pcd0101"] and ds.skipped_items == ["01/pcd0100"]
    assert any("dropped 1 item" in r.getMessage() for r in caplog.records)


# ------------------------------------------------------------------ depth generation from point clouds
def _write_pcd(path, points):
    header = ["# .PCD v.7 - Point Cloud Data file format", "FIELDS x y z rgb index", "SIZE 4 4 4 4 4",
              "TYPE F F F F U", "COUNT 1 1 1 1 1", "WIDTH 9", "HEIGHT 1", "POINTS 9", "DATA ascii"]
    body = [f"{x} {y} {z} 4.2108e+06 {i}" for x, y, z, i in points]
    path.write_text("\n".join(header + body) + "\n")


def test_generate_cornell_depth(tmp_path):
    h, w = 4, 5
    rng = np.random.default_rng(1)
    pts, expect = [], np.zeros((h, w))
    for i in range(h * w):
        if i in (6, 13):  # two pixels without a point
            continue
        x, y, z = rng.uniform(-200, 200), rng.uniform(-200, 200), rng.uniform(600, 900)
        pts.append((x, y, z, i))
        expect.flat[i] = np.sqrt(x * x + y * y + z * z) / 1000
    (tmp_path / "01").mkdir()
    _write_pcd(tmp_path / "01" / "pcd0100.txt", pts)
    raw = read_cornell_pcd(tmp_path / "01" / "pcd0100.txt", (h, w))
    np.testing.assert_allclose(raw, expect, rtol=1e-6)  # Euclidean norm / 1000, not z
    # a stray non-point line in the body switches to the line-by-line rule: same image
    odd = tmp_path / "odd.txt"
    odd.write_text((tmp_path / "01" / "pcd0100.txt").read_text() + "# trailing comment\nnan_is_not 1 2 3 4\n")
    np.testing.assert_array_equal(read_cornell_pcd(odd, (h, w)), raw)
    calls = []
    res = generate_cornell_depth(tmp_path, shape=(h, w), progress=lambda d, t: calls.append((d, t)))
    out = tmp_path / "01" / "pcd0100d.tiff"
    assert res.written == [out] and calls == [(1, 1)]
    d = tifffile.imread(str(out))
    assert d.dtype == np.float32 and d.shape == (h, w)
    known = expect > 0
    np.testing.assert_allclose(d[known], expect[known], rtol=1e-6)
    for i in (6, 13):  # inpainted from the neighbours
        r, c = divmod(i, w)
        nb = [expect[r + dr, c + dc] for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
              if 0 <= r + dr < h and 0 <= c + dc < w]
        assert min(nb) <= d[r, c] <= max(nb)
    before = out.stat().st_mtime_ns
    res = generate_cornell_depth(tmp_path, shape=(h, w))
    assert res.written == [] and res.skipped == [tmp_path / "01" / "pcd0100.txt"]
    assert out.stat().st_mtime_ns == before
    res = generate_cornell_depth(tmp_path, shape=(h, w), overwrite=True)
    assert res.written == [out]
    _write_pcd(tmp_path / "01" / "pcd0101.txt", [(1, 2, 3, h * w)])
    with pytest.raises(DataError, match=r"pcd0101\.txt: pixel index out of range"):
        generate_cornell_depth(tmp_path, shape=(h, w))
    with pytest.raises(DataError, match="folder not found"):
        generate_cornell_depth(tmp_path / "missing")
    (tmp_path / "e").mkdir()
    with pytest.raises(DataError, match="no point clouds"):
        generate_cornell_depth(tmp_path / "e")



@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_generate_cornell_depth_failed_write_leaves_no_temporary_file(tmp_path, monkeypatch, exc):
    (tmp_path / "01").mkdir()
    _write_pcd(tmp_path / "01" / "pcd0100.txt", [(1.0, 2.0, 700.0, i) for i in range(20)])
    real = tifffile.imwrite

    def failing(fh, data, **kw):
        real(fh, data, **kw)  # some bytes reach the temporary file, then the disk is full / the user interrupts
        raise exc

    monkeypatch.setattr(tifffile, "imwrite", failing)
    with pytest.raises(DataError if isinstance(exc, OSError) else KeyboardInterrupt) as ei:
        generate_cornell_depth(tmp_path, shape=(4, 5))
    if isinstance(exc, OSError):
        assert "pcd0100d.tiff" in str(ei.value) and "No space left" in str(ei.value)
    assert sorted(p.name for p in (tmp_path / "01").iterdir()) == ["pcd0100.txt"]


# ------------------------------------------------------------------ the real folder
@pytest.fixture(scope="module")
def real(shared):
    root = shared / "data" / "cornell"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    return root


def _count_nan_rects(root):
    n = 0
    for f in sorted(glob.glob(os.path.join(str(root), "*", "pcd*cpos.txt"))):
        lines = [ln for ln in open(f).read().splitlines() if ln.strip()]
        n += sum(any("nan" in ln.lower() for ln in lines[k:k + 4]) for k in range(0, len(lines), 4))
    return n


def test_real_every_sample(real):
    ds = create_dataset("cornell", root=real, config=DataConfig(input_size=224))
    assert len(ds) == len(glob.glob(str(real / "*" / "pcd*cpos.txt"))) == 70
    assert ds.skipped_rects == _count_nan_rects(real) >= 1
    for i in range(len(ds)):
        depth = ds.load_depth(i)
        lo, hi = np.percentile(depth, [1, 99])
        assert 0.3 <= lo and hi <= 2.1, (ds.index[i], lo, hi)
        s = ds[i]
        assert s["x"].shape == (4, 224, 224)
        x = s["x"].numpy()  # numpy reductions: cheap on a busy machine
        assert np.isfinite(x).all()
        assert np.abs(x[0]).max() <= 1 and abs(float(x[0].mean())) < 1e-4
        assert abs(float(x[1:].mean())) < 1e-4 and np.abs(x[1:]).max() <= 1
        r = s["rects"]
        assert r.shape[0] == ds.load_rects(i).shape[0] > 0
        assert (r >= 0).all() and (r < 224).all(), ds.index[i]
        pos, cos, sin, width = (s[k].numpy() for k in ("pos", "cos", "sin", "width"))
        assert pos.sum() > 0 and set(np.unique(pos).tolist()) <= {0.0, 1.0}
        assert np.abs(cos).max() <= 1 and np.abs(sin).max() <= 1
        assert width.min() >= 0 and width.max() <= 1 and width.max() > 0


def test_real_deterministic_and_cheap_path(real):
    ds = create_dataset("cornell", root=real, split="test", config=DataConfig(input_size=224))
    for i in (0, len(ds) - 1):
        a, b, c = ds[i], ds[i], ds.sample(i, exact=True)
        for k in ("x", "pos", "cos", "sin", "width"):
            assert torch.equal(a[k], b[k]) and torch.equal(a[k], c[k])
        np.testing.assert_array_equal(a["rects"], c["rects"])


def test_real_split_is_disjoint_and_seeded(real):
    tr = create_dataset("cornell", root=real, split="train")
    te = create_dataset("cornell", root=real, split="test")
    full = create_dataset("cornell", root=real)
    assert (len(tr), len(te)) == (63, 7)
    assert sorted(tr.index + te.index) == sorted(full.index) and not set(tr.index) & set(te.index)
    assert te.index == [full.index[j] for j in te.source_indices]


@pytest.mark.parametrize("rot", ROTATIONS[1:])
def test_real_augmented_targets_follow_rects(real, rot):
    ds = create_dataset("cornell", root=real, config=DataConfig(input_size=224))
    i = 3
    base, s = ds.sample(i), ds.sample(i, rot, 0.8)
    r0, r = base["rects"], s["rects"]
    np.testing.assert_allclose(rect_lengths(r), rect_lengths(r0) / 0.8, atol=3)
    assert np.cos(2 * (rect_angles(r) - wrap_angle(rect_angles(r0) + rot))).min() > 0.98
    # the same physical spots: depth differences between grasp centres are preserved
    c0 = np.round(rect_centers(r0)).astype(int)
    c1 = np.round(rect_centers(r)).astype(int)
    d0 = base["x"][0].numpy()[c0[:, 0], c0[:, 1]]
    d1 = s["x"][0].numpy()[c1[:, 0], c1[:, 1]]
    np.testing.assert_allclose(d1 - d1[0], d0 - d0[0], atol=0.02)
    # and the maps are drawn from the rotated rectangles
    th = rect_angles(r)[-1]
    assert s["pos"][0, c1[-1, 0], c1[-1, 1]] == 1
    assert s["cos"][0, c1[-1, 0], c1[-1, 1]].item() == pytest.approx(np.cos(2 * th), abs=1e-5)


def test_real_copy_with_corruption(real, tmp_path):
    # a tmp copy of two real samples (never write into the shared folder)
    (tmp_path / "01").mkdir()
    for stem in ("pcd0100", "pcd0101"):
        for suf in ("cpos.txt", "d.tiff", "r.png"):
            shutil.copy(real / "01" / f"{stem}{suf}", tmp_path / "01" / f"{stem}{suf}")
    ds = CornellDataset(tmp_path)
    assert len(ds) == 2 and torch.isfinite(ds[1]["x"]).all()
    (tmp_path / "01" / "pcd0101d.tiff").write_bytes((real / "01" / "pcd0101d.tiff").read_bytes()[:500])
    with pytest.raises(DataError, match=r"pcd0101d\.tiff"):
        ds[1]
