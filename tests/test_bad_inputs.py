"""A standing corpus of bad inputs, each with its expected outcome (issue 21: inputs and outputs that cannot surprise).

Every bad file is generated here, in a temporary folder, by code (no committed binaries): corrupt, truncated, empty
and huge-header images / TIFFs / .npy arrays, rectangle files with NaN / inf / 1e300 / words / odd line counts, depth
in millimetres or 1e30, broken replay folders for ``maqp run --source replay:DIR``, and output folders that already
hold a run or cannot be written. The rule checked throughout: a library call ends in a :class:`DataError` naming the
file (or a documented, tested behaviour), a CLI call prints one ``error:`` line (no traceback) with its exit code (2
bad input, 1 output not writable), and nothing exits 0 without its output.
"""

from __future__ import annotations

import json
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
from PIL import Image
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.data import DataConfig, create_dataset
from maqp.data.checks import MAX_IMAGE_PIXELS, DepthUnitsWarning, read_npy_array, read_pil_image, read_tiff_array
from maqp.data.cornell import parse_cornell_rects, read_depth_tiff, read_rgb_png
from maqp.data.jacquard import parse_jacquard_grasps
from maqp.errors import DataError
from maqp.grasp.rectangles import grasps_to_rects

runner = CliRunner()
H, W, S = 48, 64, 32  # tiny Cornell-layout images, 32-px network input


# ---------------------------------------------------------------------------------------------- file makers
def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_claiming(path: Path, width: int, height: int, grey16: bool = False) -> Path:
    """A PNG whose header claims ``width×height`` pixels, with almost no pixel data (a decompression bomb's header;
    writing a real 20000×20000 image would take gigabytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 16 if grey16 else 8, 0 if grey16 else 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + _chunk(b"IEND", b""))
    return path


def tiff_claiming(path: Path, width: int, height: int) -> Path:
    """A little-endian float32 TIFF whose tags claim ``width×height`` pixels, with 16 bytes of data."""
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 32), (259, 3, 1, 1), (262, 3, 1, 1),
               (273, 4, 1, 8), (277, 3, 1, 1), (278, 4, 1, height), (279, 4, 1, width * height * 4), (339, 3, 1, 3)]
    ifd_offset = 8 + 16
    ifd = struct.pack("<H", len(entries))
    for tag, typ, count, value in entries:
        ifd += struct.pack("<HHI", tag, typ, count) + (struct.pack("<HH", value, 0) if typ == 3
                                                         else struct.pack("<I", value))
    ifd += struct.pack("<I", 0)
    path.write_bytes(b"II*\x00" + struct.pack("<I", ifd_offset) + b"\0" * 16 + ifd)
    return path


def truncated(path: Path, fraction: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * fraction))])
    return path


def write_cornell(root: Path, n: int = 2, depth: np.ndarray | None = None) -> Path:
    """``root/01/pcd01NN{d.tiff, r.png, cpos.txt}``: a table (1 m) with a box and two rectangles on it."""
    folder = root / "01"
    folder.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:H, 0:W]
    for k in range(n):
        cr, cc = 20 + k, 30 + 2 * k
        d = (1.0 + 0.001 * yy).astype(np.float32) if depth is None else depth
        rgb = np.full((H, W, 3), 100, np.uint8)
        rgb[cr - 5:cr + 6, cc - 5:cc + 6] = (200, 40, 40)
        rects = grasps_to_rects(np.tile([float(cr), float(cc)], (2, 1)), np.array([0.3, -0.8]),
                                np.array([16.0, 14.0]), np.array([6.0, 6.0]))
        stem = folder / f"pcd01{k:02d}"
        tifffile.imwrite(f"{stem}d.tiff", d)
        Image.fromarray(rgb).save(f"{stem}r.png")
        Path(f"{stem}cpos.txt").write_text("\n".join(f"{c:.1f} {r:.1f}" for q in np.round(rects) for r, c in q)
                                           + "\n")
    return root


def cornell(root: Path, strict: bool = False):
    return create_dataset("cornell", root=root, config=DataConfig(input_size=S, strict_depth=strict))


def one_error_line(output: str) -> str:
    """The CLI printed exactly one ``error:`` line and no traceback; returns that line."""
    assert "Traceback" not in output, output
    errors = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, output
    return errors[0]


# ---------------------------------------------------------------------------------------------- image files
def _good_png(path: Path, size=(8, 8)) -> Path:
    Image.fromarray(np.full((*size, 3), 50, np.uint8)).save(path)
    return path


def _good_tiff(path: Path, size=(40, 40)) -> Path:
    tifffile.imwrite(str(path), np.full(size, 0.7, np.float32))
    return path


IMAGE_CASES = {
    # name: (make(path) -> path, expected DataError substring)
    "png 20000x20000 header": (lambda p: png_claiming(p, 20000, 20000), "Mpx limit"),
    "png 9000x9000 header (PIL would only warn)": (lambda p: png_claiming(p, 9000, 9000), "Mpx limit"),
    "png truncated": (lambda p: truncated(_good_png(p, (64, 64))), "corrupt, truncated"),
    "png garbage after signature": (lambda p: (p.write_bytes(b"\x89PNG\r\n\x1a\n garbage"), p)[1], "corrupt"),
    "png empty file": (lambda p: (p.write_bytes(b""), p)[1], "corrupt"),
    "text named .png": (lambda p: (p.write_text("hello"), p)[1], "corrupt"),
    "png 0x0 header": (lambda p: png_claiming(p, 0, 0), ""),
}

TIFF_CASES = {
    "tiff 20000x20000 header": (lambda p: tiff_claiming(p, 20000, 20000), "Mpx limit"),
    "tiff truncated": (lambda p: truncated(_good_tiff(p, (200, 200)), 0.3), "corrupt, truncated"),
    "tiff garbage": (lambda p: (p.write_bytes(b"II*\x00" + b"\xff" * 40), p)[1], "corrupt, truncated"),
    "tiff empty file": (lambda p: (p.write_bytes(b""), p)[1], "corrupt, truncated"),
    "tiff 3-channel as depth": (lambda p: _tiff(p, np.zeros((8, 8, 3), np.float32), photometric="rgb"),
                                "expected a single-channel"),
}


@pytest.mark.parametrize("case", sorted(IMAGE_CASES))
def test_bad_png_is_one_data_error_naming_the_file(tmp_path, case):
    make, needle = IMAGE_CASES[case]
    p = make(tmp_path / "bad.png")
    with pytest.raises(DataError) as ei:
        read_rgb_png(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)
    assert "\n" not in str(ei.value)


@pytest.mark.parametrize("case", sorted(TIFF_CASES))
def test_bad_tiff_is_one_data_error_naming_the_file(tmp_path, case):
    make, needle = TIFF_CASES[case]
    p = make(tmp_path / "bad.tiff")
    with pytest.raises(DataError) as ei:
        read_depth_tiff(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)


def test_huge_headers_are_refused_before_decoding(tmp_path):
    """The size comes from the header: refusing a 400-Mpx claim takes milliseconds and no memory."""
    p = png_claiming(tmp_path / "bomb.png", 20000, 20000)
    t = tiff_claiming(tmp_path / "bomb.tiff", 20000, 20000)
    t0 = time.perf_counter()
    for fn, path in ((read_pil_image, p), (read_tiff_array, t)):
        with pytest.raises(DataError, match="larger than the 50 Mpx limit|more than the 50 Mpx limit"):
            fn(path, "image")
    assert time.perf_counter() - t0 < 1.0
    assert 20000 * 20000 > MAX_IMAGE_PIXELS >= 8000 * 6000


def test_bad_npy_arrays(tmp_path):
    trunc = tmp_path / "t.npy"
    np.save(trunc, np.ones((50, 50), np.float32))
    truncated(trunc, 0.5)
    obj = tmp_path / "o.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    one = tmp_path / "1d.npy"
    np.save(one, np.ones(5))
    for p, needle in ((trunc, "corrupt, truncated"), (obj, "corrupt, truncated"), (one, "expected an H×W image")):
        with pytest.raises(DataError) as ei:
            read_npy_array(p, "depth image")
        assert str(p) in str(ei.value) and needle in str(ei.value), str(ei.value)


# ---------------------------------------------------------------------------------------------- rectangle files
RECT_CASES = {
    # name: (file text, expected: ("error", substring) or ("rects", kept, skipped))
    "1e300": ("1e300 40\n10 40\n10 50\n20 50\n", ("error", "line 1: value 1e+300 is out of range")),
    "-1e6 on line 3": ("10 40\n10 41\n-1e6 50\n20 50\n", ("error", "line 3")),
    "NaN rectangle skipped": ("NaN NaN\n10 40\n10 50\nNaN NaN\n1 2\n3 4\n5 6\n7 8\n", ("rects", 1, 1)),
    "inf rectangle skipped": ("inf 3\n10 40\n10 50\n20 50\n", ("rects", 0, 1)),
    "word": ("10 40\nabc 41\n10 50\n20 50\n", ("error", "line 2: not a number")),
    "three values": ("10 40 3\n10 41\n10 50\n20 50\n", ("error", "line 1: expected two numbers")),
    "5 lines": ("1 2\n3 4\n5 6\n7 8\n9 10\n", ("error", "not a multiple of 4")),
    "3 lines": ("1 2\n3 4\n5 6\n", ("error", "not a multiple of 4")),
    "empty": ("", ("rects", 0, 0)),
    "binary": (None, ("error", "cannot read rectangle file")),
}


@pytest.mark.parametrize("case", sorted(RECT_CASES))
def test_cornell_rectangle_files(tmp_path, case):
    text, expected = RECT_CASES[case]
    p = tmp_path / "pcd0100cpos.txt"
    if text is None:
        p.write_bytes(b"\xff\xfe\x00\x81" * 10)
    else:
        p.write_text(text)
    if expected[0] == "error":
        with pytest.raises(DataError) as ei:
            parse_cornell_rects(p)
        assert str(p) in str(ei.value) and expected[1] in str(ei.value), str(ei.value)
    else:
        rects, skipped = parse_cornell_rects(p)
        assert (rects.shape[0], skipped) == expected[1:]


def test_jacquard_grasp_file_with_1e300(tmp_path):
    p = tmp_path / "0_x_grasps.txt"
    p.write_text("100;100;10;30;10\n1e300;100;10;30;10\n")
    with pytest.raises(DataError, match=r"line 2: value 1e\+300 is out of range"):
        parse_jacquard_grasps(p)
    p.write_text("100;100;10;30;10\nnan;100;10;30;10\n")
    rects, skipped = parse_jacquard_grasps(p)
    assert rects.shape == (1, 4, 2) and skipped == 1


def test_rectangle_far_outside_the_image_names_the_file(tmp_path):
    root = write_cornell(tmp_path / "c", n=1)
    f = root / "01" / "pcd0100cpos.txt"
    f.write_text("5000 20\n5000 30\n5010 30\n5010 20\n")  # finite, < MAX_RECT_COORD, but 80 images to the right
    ds = cornell(root)
    with pytest.raises(DataError, match=r"far outside the 48×64 image") as ei:
        ds[0]
    assert str(f) in str(ei.value)


# ---------------------------------------------------------------------------------------------- depth values
def _ramp(scale: float = 1.0) -> np.ndarray:
    yy = np.mgrid[0:H, 0:W][0]
    return ((1.0 + 0.001 * yy) * scale).astype(np.float32)


DEPTH_CASES = {
    # name: (depth array, expected in the default mode, expected with strict_depth); "warn" = a DepthUnitsWarning
    # and the item recorded in ds.depth_warnings, "ok" = accepted silently, or a DataError substring
    "float millimetres 1000-1048": (_ramp(1000.0), "warn", "looks like millimetres"),
    "uint16 millimetres": (_ramp(1000.0).astype(np.uint16), "warn", "looks like millimetres"),
    "1e30 everywhere": (np.full((H, W), 1e30, np.float32), "no valid pixel", "above 10000 m"),
    "1e30 in a few pixels": (np.where(np.eye(H, W, dtype=bool), np.float32(1e30), _ramp()), "warn", "above 10000 m"),
    "metres": (_ramp(), "ok", "ok"),
    "all zero": (np.zeros((H, W), np.float32), "no valid pixel", "no valid pixel"),
    "NaN holes": (np.where(np.eye(H, W, dtype=bool), np.float32(np.nan), _ramp()), "ok", "ok"),
}


@pytest.mark.parametrize("case", sorted(DEPTH_CASES))
@pytest.mark.parametrize("strict", [False, True])
def test_depth_units(tmp_path, case, strict):
    depth, lenient, strict_outcome = DEPTH_CASES[case]
    expected = strict_outcome if strict else lenient
    ds = cornell(write_cornell(tmp_path / "c", n=1, depth=depth), strict=strict)
    if expected in ("ok", "warn"):
        with pytest.warns(DepthUnitsWarning) if expected == "warn" else _no_depth_warning():
            s = ds[0]
        assert torch.isfinite(s["x"]).all()
        assert bool(ds.depth_warnings) == (expected == "warn")
        if expected == "warn":
            assert "pcd0100d.tiff" in next(iter(ds.depth_warnings.values()))
    else:
        import warnings

        with pytest.raises(DataError, match=expected) as ei, warnings.catch_warnings():
            warnings.simplefilter("ignore", DepthUnitsWarning)  # 1e30 everywhere: warned, then nothing is left
            ds[0]
        assert "pcd0100d.tiff" in str(ei.value)


class _no_depth_warning:
    def __enter__(self):
        import warnings

        self._cm = warnings.catch_warnings(record=True)
        self.log = self._cm.__enter__()
        warnings.simplefilter("always")

    def __exit__(self, *exc):
        self._cm.__exit__(*exc)
        assert not [w for w in self.log if issubclass(w.category, DepthUnitsWarning)]


def test_one_valid_depth_pixel_fills_fast(tmp_path):
    """Hole filling is bounded: a 480×640 depth with a single valid pixel (77 s / 814 MB before) fills in well under a
    second, with that pixel's value (the nearest-valid fallback for holes over 65 536 px)."""
    from maqp.data.inpaint import inpaint_missing

    d = np.zeros((480, 640), np.float32)
    d[5, 600] = 0.85
    t0 = time.perf_counter()
    out = inpaint_missing(d)
    assert time.perf_counter() - t0 < 1.0
    assert np.all(out == np.float32(0.85))


# ---------------------------------------------------------------------------------------------- maqp evaluate
@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    from maqp.models import create_model
    from maqp.weights import save_weights

    torch.manual_seed(0)
    model = create_model("grconvnet", in_channels=4, channel_size=4)
    p = tmp_path_factory.mktemp("w") / "tiny.safetensors"
    save_weights(p, model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4, "input_size": S,
                                         "width_scale_train": S / 2})
    return p


def evaluate(weights: Path, root: Path, *args: str):
    return runner.invoke(build_app(), ["evaluate", "--weights", str(weights), "--dataset", "cornell", "--root",
                                       str(root), "--split", "all", "--json", *args])


def test_evaluate_warns_once_on_millimetre_depth_and_strict_refuses(tmp_path, tiny_weights):
    root = write_cornell(tmp_path / "mm", n=2, depth=_ramp(1000.0))
    r = evaluate(tiny_weights, root)
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    warns = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert len(warns) == 1 and "2 of 2 item(s)" in warns[0] and "millimetres" in warns[0], r.output
    assert "--strict-depth" in warns[0]
    assert json.loads(r.stdout.strip().splitlines()[-1])["depth_warnings"] == 2
    r = evaluate(tiny_weights, root, "--strict-depth")
    assert r.exit_code == 2
    line = one_error_line(r.output)
    assert "pcd0100d.tiff" in line and "millimetres" in line


def test_evaluate_metre_depth_has_no_warning(tmp_path, tiny_weights):
    r = evaluate(tiny_weights, write_cornell(tmp_path / "m", n=2))
    assert r.exit_code == 0, r.output
    assert "warning:" not in r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["depth_warnings"] == 0


EVAL_FILE_CASES = {
    # name: (break(root) -> path at fault, message substring)
    "1e300 in cpos.txt": (lambda root: _write(root / "01" / "pcd0100cpos.txt", "1e300 40\n10 40\n10 50\n20 50\n"),
                          "line 1"),
    "20000x20000 rgb png": (lambda root: png_claiming(root / "01" / "pcd0101r.png", 20000, 20000), "Mpx limit"),
    "truncated depth tiff": (lambda root: truncated(root / "01" / "pcd0100d.tiff", 0.2), "corrupt, truncated"),
    "1e30 depth everywhere": (lambda root: _tiff(root / "01" / "pcd0100d.tiff", np.full((H, W), 1e30, np.float32)),
                           "no valid pixel"),
}


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


def _tiff(p: Path, a: np.ndarray, **kw) -> Path:
    tifffile.imwrite(str(p), a, **kw)
    return p


@pytest.mark.parametrize("case", sorted(EVAL_FILE_CASES))
def test_evaluate_bad_files_are_one_line(tmp_path, tiny_weights, case):
    brk, needle = EVAL_FILE_CASES[case]
    root = write_cornell(tmp_path / "c", n=2)
    bad = brk(root)
    r = evaluate(tiny_weights, root)
    assert r.exit_code == 2, r.output
    line = one_error_line(r.output)
    assert bad.name in line and needle in line, line


def test_evaluate_figures_folder_rule(tmp_path, tiny_weights):
    root = write_cornell(tmp_path / "c", n=2)
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "0009_fail.png").write_bytes(b"old figure")
    (figs / "notes.txt").write_text("mine")
    r = evaluate(tiny_weights, root, "--figures", str(figs))
    assert r.exit_code == 2
    assert "--overwrite" in one_error_line(r.output)
    assert (figs / "0009_fail.png").read_bytes() == b"old figure"  # untouched
    r = evaluate(tiny_weights, root, "--figures", str(figs), "--overwrite", "--num-figures", "1")
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in figs.iterdir())
    assert "0009_fail.png" not in names and "notes.txt" in names and len(names) == 2, names
    # a folder that cannot be created: one line naming it, exit 1
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = evaluate(tiny_weights, root, "--figures", str(blocker / "figs"))
    assert r.exit_code == 1, r.output
    assert str(blocker) in one_error_line(r.output)


# ---------------------------------------------------------------------------------------------- maqp run replay:DIR
@pytest.fixture(scope="module")
def run_weights(tmp_path_factory) -> Path:
    from maqp.models import create_model
    from maqp.weights import save_weights

    torch.manual_seed(0)
    model = create_model("grconvnet", in_channels=4, channel_size=4)
    p = tmp_path_factory.mktemp("rw") / "tiny224.safetensors"
    save_weights(p, model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4})
    return p


def pair(folder: Path, stem: str, h: int = 240, w: int = 320, depth: np.ndarray | None = None,
         depth_ext: str = ".png") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((h, w, 3), 120, np.uint8)).save(folder / f"{stem}-color.png")
    d = np.full((h, w), 600, np.uint16) if depth is None else depth
    if depth_ext == ".png":
        Image.fromarray(d).save(folder / f"{stem}-depth.png")
    else:
        np.save(folder / f"{stem}-depth.npy", d)


def run(weights: Path, folder: Path, out: Path, *args: str):
    return runner.invoke(build_app(), ["run", "--weights", str(weights), "--source", f"replay:{folder}", "--out",
                                       str(out), "--protection", "none", "--segmenter", "none", "--no-video",
                                       "--no-progress", "--threads", "1", *args])


def lines_of(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


REPLAY_FRAME_CASES = {
    # name: (build(folder) for frame "2" (frames "1" and "3" are good), expected status prefix of frame 2, substring
    # of its error (source errors) or status (frames the pipeline refuses)
    "sizes differ": (lambda f: pair(f, "2", depth=np.full((120, 160), 600, np.uint16)), "source_error",
                     "size mismatch"),
    "corrupt colour png": (lambda f: (pair(f, "2"), (f / "2-color.png").write_bytes(b"\x89PNG\r\n\x1a\nxx")),
                           "source_error", "2-color.png"),
    "truncated depth png": (lambda f: (pair(f, "2"), truncated(f / "2-depth.png", 0.3)), "source_error",
                            "2-depth.png"),
    "20000x20000 colour header": (lambda f: (pair(f, "2"), png_claiming(f / "2-color.png", 20000, 20000)),
                                  "source_error", "Mpx limit"),
    "8-bit depth png": (lambda f: (pair(f, "2"), Image.fromarray(np.zeros((240, 320), np.uint8))
                                   .save(f / "2-depth.png")), "source_error", "16-bit"),
    "float depth in millimetres": (lambda f: pair(f, "2", depth=np.full((240, 320), 600.0, np.float32),
                                                  depth_ext=".npy"), "source_error", "millimetres"),
    "1x1 frame": (lambda f: pair(f, "2", h=1, w=1), "invalid_frame", "smaller than the 224×224 network input"),
}


@pytest.mark.parametrize("case", sorted(REPLAY_FRAME_CASES))
def test_replay_bad_frame_is_an_error_line_and_the_run_goes_on(tmp_path, run_weights, case):
    build, status, needle = REPLAY_FRAME_CASES[case]
    folder = tmp_path / "replay"
    pair(folder, "1")
    build(folder)
    pair(folder, "3")
    out = tmp_path / "out"
    r = run(run_weights, folder, out)
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    lines = lines_of(out)
    assert [ln["name"] for ln in lines] == ["1", "2", "3"]
    assert lines[1]["status"].startswith(status) and needle in (lines[1].get("error") or lines[1]["status"]), lines[1]
    assert not lines[0]["status"].startswith(("source_error", "loop_error"))
    assert len(list((out / "frames").glob("*.png"))) == 3  # an image for the error frame too


def test_replay_1e30_depth_is_no_reading(tmp_path, run_weights):
    folder = tmp_path / "replay"
    d = np.full((240, 320), 0.6, np.float32)
    d[:10] = 1e30
    pair(folder, "1", depth=d, depth_ext=".npy")
    out = tmp_path / "out"
    r = run(run_weights, folder, out)
    assert r.exit_code == 0, r.output
    (line,) = lines_of(out)
    assert line["status"] != "source_error" and line["source"]["invalid_depth"] == 10 * 320


def test_replay_folder_errors_are_one_line(tmp_path, run_weights):
    only_colour = tmp_path / "c"
    only_colour.mkdir()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(only_colour / "1-color.png")
    empty = tmp_path / "e"
    empty.mkdir()
    bad_intr = tmp_path / "i"
    pair(bad_intr, "1")
    (bad_intr / "intrinsics.json").write_text("{not json")
    for folder, needle in ((only_colour, "1-color.png"), (empty, "no colour/depth pair"),
                           (tmp_path / "missing", "does not exist"), (bad_intr, "intrinsics.json")):
        r = run(run_weights, folder, tmp_path / f"out-{folder.name}")
        assert r.exit_code == 2, r.output
        assert needle in one_error_line(r.output), r.output


def test_replay_colour_without_depth_is_skipped_with_one_warning_line(tmp_path, run_weights):
    folder = tmp_path / "replay"
    pair(folder, "1")
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(folder / "2-color.png")
    out = tmp_path / "out"
    r = run(run_weights, folder, out)
    assert r.exit_code == 0, r.output
    warns = [ln for ln in r.output.splitlines() if "2-color.png" in ln]
    assert len(warns) == 1 and warns[0].startswith("warning:"), r.output
    assert len(lines_of(out)) == 1


# ---------------------------------------------------------------------------------------------- maqp run --out
def test_run_out_rule_overwrite_and_unwritable(tmp_path, run_weights):
    folder = tmp_path / "replay"
    for k in range(3):
        pair(folder, str(k))
    out = tmp_path / "out"
    assert run(run_weights, folder, out).exit_code == 0
    assert len(list((out / "frames").glob("*.png"))) == 3
    (out / "notes.txt").write_text("mine")
    one = tmp_path / "one"
    pair(one, "0")
    r = run(run_weights, one, out)
    assert r.exit_code == 2 and "--overwrite" in one_error_line(r.output)
    assert len(lines_of(out)) == 3  # the old run is untouched
    r = run(run_weights, one, out, "--overwrite")
    assert r.exit_code == 0, r.output
    assert len(lines_of(out)) == 1 and sorted(p.name for p in (out / "frames").iterdir()) == ["0000.png"]
    assert (out / "notes.txt").read_text() == "mine"  # --overwrite removes only the run's files
    assert json.loads((out / "summary.json").read_text())["frames"] == 1
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run(run_weights, one, blocker / "out")
    assert r.exit_code == 1, r.output
    assert str(blocker) in one_error_line(r.output)
    r = run(run_weights, one, blocker)
    assert r.exit_code == 2 and "not a folder" in one_error_line(r.output)


def test_run_with_a_full_disk_exits_nonzero(tmp_path, run_weights, monkeypatch):
    """Frame images that cannot be written (ENOSPC) are counted, no partial PNG is left, and the exit code is 1."""
    folder = tmp_path / "replay"
    pair(folder, "1")
    pair(folder, "2")
    real_save = Image.Image.save

    def full_disk(self, fp, *a, **kw):
        if str(fp).endswith(".png") and "frames" in str(fp):
            Path(fp).write_bytes(b"\x89PNG partial")
            raise OSError(28, "No space left on device")
        return real_save(self, fp, *a, **kw)

    monkeypatch.setattr(Image.Image, "save", full_disk)
    out = tmp_path / "out"
    r = run(run_weights, folder, out)
    assert r.exit_code == 1, r.output
    line = one_error_line(r.output)
    assert "2 of 2 frame image(s) could not be written" in line and "No space left" in line
    assert not list((out / "frames").iterdir())
    assert all("No space left" in ln["write_error"] for ln in lines_of(out))
    assert json.loads((out / "summary.json").read_text())["write_errors"] == 2
