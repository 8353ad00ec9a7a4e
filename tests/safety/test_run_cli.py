"""``maqp run``: end to end over replay folders and the synthetic source, bad frames, bad arguments."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from maqp.cli.main import build_app

runner = CliRunner()

STATUS_PREFIXES = ("ok", "no_grasp", "grasp_out_of_depth_range", "grasp_no_depth", "grasp_near_hand", "hand_covers_frame",
                   "segmentation_failed", "segmentation_timeout", "invalid_frame", "source_error")


def invoke(*args: str):
    return runner.invoke(build_app(), ["run", *args, "--no-progress", "--threads", "1"])


def read_lines(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    from maqp.models import create_model
    from maqp.weights import save_weights

    torch.manual_seed(0)
    model = create_model("grconvnet", in_channels=4, channel_size=8)
    p = tmp_path_factory.mktemp("w") / "tiny.safetensors"
    save_weights(p, model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 8})
    return p


@pytest.fixture(scope="module")
def patch224(tmp_path_factory) -> Path:
    from maqp.patch import init_patches, save_patch

    d = tmp_path_factory.mktemp("patch")
    save_patch(d, init_patches(224, generator=torch.Generator().manual_seed(0)))
    return d


def _write_pair(folder: Path, stem: str, h: int = 480, w: int = 640, depth_hw: tuple[int, int] | None = None,
                seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(folder / f"{stem}-color.png")
    dh, dw = depth_hw or (h, w)
    depth = (500 + rng.integers(0, 50, (dh, dw))).astype(np.uint16)
    depth[::7, ::11] = 0  # holes
    Image.fromarray(depth).save(folder / f"{stem}-depth.png")


# ------------------------------------------------------------------------------------------------ real data


@pytest.mark.realdata
def test_replay_realsense_end_to_end_with_real_weights(shared, tmp_path, patch224):
    weights = shared / "weights" / "grconvnet3_cornell_rgbd_ch16.safetensors"
    replay = shared / "data" / "realsense" / "remote"
    out = tmp_path / "run"
    r = invoke("--weights", str(weights), "--patch", str(patch224), "--source", f"replay:{replay}",
               "--segmenter", "classical", "--out", str(out))
    assert r.exit_code == 0, r.output
    lines = read_lines(out)
    assert len(lines) == 10
    assert len(list((out / "frames").glob("*.png"))) == 10
    assert (out / "video.mp4").is_file() or (out / "video.gif").is_file()
    for line in lines:
        assert line["status"].startswith(STATUS_PREFIXES)
        assert line["flags"]["depth_holes_crop"] > 0  # the recorded frames have holes inside the crop
        assert line["flags"]["depth_inpainted"] is True
        assert line["timings"]["total"] > 0 and line["frame_shape"] == [480, 640]
        if line["ok"]:
            g = line["grasp"]
            assert 0 <= g["row"] < 480 and 0 <= g["col"] < 640
            assert 0.1 < g["depth_m"] < 0.8 and g["point_m"][2] == pytest.approx(g["depth_m"])
    assert sum(line["ok"] for line in lines) >= 8  # an object on a table: grasps are found
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 10 and "total" in summary["median_latency"]
    assert "median latency" in r.output


@pytest.mark.realdata
def test_replay_real_weights_with_hand_masks_runs_glmbs(shared, tmp_path, patch224):
    """Masks given per frame (mask:DIR) put a 'hand' inside the crop: GLMBS runs on real frames, and no grasp lies
    on the (dilated) mask."""
    weights = shared / "weights" / "grconvnet3_cornell_rgbd_ch16.safetensors"
    replay = shared / "data" / "realsense" / "remote"
    masks = tmp_path / "masks"
    masks.mkdir()
    for stem in ("00", "03"):
        m = np.zeros((480, 640), np.uint8)
        m[180:260, 260:340] = 255  # over the object in the middle of the crop
        Image.fromarray(m).save(masks / f"{stem}.png")
    out = tmp_path / "run"
    r = invoke("--weights", str(weights), "--patch", str(patch224), "--source", f"replay:{replay}",
               "--segmenter", f"mask:{masks}", "--out", str(out), "--max-frames", "2", "--no-video")
    assert r.exit_code == 0, r.output
    lines = read_lines(out)
    assert len(lines) == 2
    for line in lines:
        assert line["hand_px_crop"] == 80 * 80
        assert line["rho"] is not None and line["rho"] > 0
        assert line["timings"]["adapt"] > 0
        if line["ok"]:
            g = line["grasp"]
            assert not (179 <= g["row"] <= 260 and 259 <= g["col"] <= 340)


# ------------------------------------------------------------------------------------------------ synthetic


def test_synthetic_source_with_ground_truth_masks(tmp_path, tiny_weights):
    out = tmp_path / "syn"
    r = invoke("--weights", str(tiny_weights), "--source", "synthetic:0", "--source-opt", "num_frames=3",
               "--segmenter", "gt", "--protection", "zero", "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    lines = read_lines(out)
    assert len(lines) == 3
    from maqp.safety.sources import create_source

    with create_source("synthetic:0", num_frames=3) as src:
        expected = [int(f.meta["hand_mask"].sum()) for f in src]
    assert [line["hand_px"] for line in lines] == expected  # the ground-truth masks were used
    for line in lines:
        assert line["status"].startswith(STATUS_PREFIXES)
        assert line["protection"] == "zero"
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 3


def test_deadline_via_cli_fails_closed(tmp_path, tiny_weights):
    out = tmp_path / "dl"
    r = invoke("--weights", str(tiny_weights), "--source", "synthetic:1", "--source-opt", "num_frames=2",
               "--segmenter", "classical", "--protection", "zero", "--deadline-ms", "0.001", "--out", str(out),
               "--no-video")
    assert r.exit_code == 0, r.output
    lines = read_lines(out)
    assert [line["status"] for line in lines] == ["segmentation_timeout"] * 2
    assert all(line["grasp"] is None for line in lines)


def test_source_error_frames_are_logged_and_the_loop_goes_on(tmp_path, tiny_weights):
    folder = tmp_path / "replay"
    folder.mkdir()
    _write_pair(folder, "1")
    _write_pair(folder, "2", depth_hw=(240, 320))  # colour and depth sizes differ → error frame
    _write_pair(folder, "3")
    (folder / "3-color.png").write_bytes(b"not a png")  # corrupt → error frame
    _write_pair(folder, "4", seed=4)
    out = tmp_path / "run"
    r = invoke("--weights", str(tiny_weights), "--source", f"replay:{folder}", "--segmenter", "none",
               "--protection", "none", "--out", str(out))
    assert r.exit_code == 0, r.output
    lines = read_lines(out)
    assert [line["name"] for line in lines] == ["1", "2", "3", "4"]
    assert lines[1]["status"] == "source_error" and "size mismatch" in lines[1]["error"]
    assert lines[2]["status"] == "source_error" and "3-color.png" in lines[2]["error"]
    assert not lines[0]["status"].startswith(("source_error", "pipeline_error", "loop_error"))
    assert not lines[3]["status"].startswith(("source_error", "pipeline_error", "loop_error"))
    assert len(list((out / "frames").glob("*.png"))) == 4
    assert "source_error 2" in r.output


def test_show_without_a_display_runs_headless(tmp_path, tiny_weights, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    out = tmp_path / "show"
    r = invoke("--weights", str(tiny_weights), "--source", "synthetic:0", "--source-opt", "num_frames=1",
               "--segmenter", "gt", "--protection", "zero", "--out", str(out), "--show", "--no-video")
    assert r.exit_code == 0, r.output
    assert "no display" in r.output
    assert len(read_lines(out)) == 1


# ------------------------------------------------------------------------------------------------ arguments


def test_bad_arguments_are_clear_errors(tmp_path, tiny_weights, patch224):
    base = ["--weights", str(tiny_weights), "--out", str(tmp_path / "x")]
    r = invoke(*base, "--source", "synthetic:0")
    assert r.exit_code == 2 and "needs --patch" in r.output
    r = invoke(*base, "--source", "replay:/nonexistent", "--protection", "zero", "--segmenter", "gt")
    assert r.exit_code == 2 and "synthetic" in r.output
    r = invoke(*base, "--source", "synthetic:0", "--protection", "zero", "--segmenter", "magic")
    assert r.exit_code == 2 and "magic" in r.output
    r = invoke(*base, "--source", "bogus:1", "--protection", "zero", "--segmenter", "none")
    assert r.exit_code == 2 and "error:" in r.output
    r = invoke("--weights", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "x"),
               "--source", "synthetic:0", "--protection", "zero")
    assert r.exit_code == 2 and "missing.safetensors" in r.output
    r = invoke(*base, "--source", "synthetic:0", "--protection", "maqp", "--patch", str(tmp_path / "nopatch"))
    assert r.exit_code == 2 and "nopatch" in r.output
    r = invoke(*base, "--source", "synthetic:0", "--protection", "zero", "--crop", "zoom")
    assert r.exit_code == 2 and "crop" in r.output


def test_patch_of_other_weights_is_refused_unless_allowed(tmp_path, tiny_weights):
    from maqp.patch import init_patches, save_patch

    d = tmp_path / "p"
    save_patch(d, init_patches(224), {"network": {"arch": "grconvnet", "weights_sha256": "0" * 64}})
    base = ["--weights", str(tiny_weights), "--patch", str(d), "--source", "synthetic:0", "--source-opt",
            "num_frames=1", "--segmenter", "gt", "--no-video"]
    r = invoke(*base, "--out", str(tmp_path / "a"))
    assert r.exit_code == 2 and "other weights" in r.output
    r = invoke(*base, "--out", str(tmp_path / "b"), "--allow-other-network")
    assert r.exit_code == 0, r.output
    assert read_lines(tmp_path / "b")[0]["protection"] == "maqp"


# ------------------------------------------------------------------------------------------------ loop


def test_run_stream_survives_a_failing_pipeline(tmp_path):
    from maqp.cli.run import run_stream
    from maqp.safety.sources import make_frame

    class Src(list):
        def __enter__(self):
            return self

        def __exit__(self, *a):
            pass

    rgb = np.zeros((60, 80, 3), np.uint8)
    depth = np.full((60, 80), 0.5, np.float32)
    src = Src([make_frame(rgb, depth, None, i, i / 6, f"f{i}") for i in range(3)])
    calls = []

    def pipe(rgb, depth, intrinsics, key=None):
        calls.append(key)
        raise ValueError("bad frame")

    summary = run_stream(pipe, src, tmp_path, video=False, progress=False)
    lines = read_lines(tmp_path)
    assert calls == ["f0", "f1", "f2"] and len(lines) == 3
    assert all(line["status"] == "loop_error: ValueError: bad frame" for line in lines)
    assert summary["statuses"] == {"loop_error": 3} and summary["grasps"] == 0


def test_zoo_spec_and_the_bundled_patch_of_a_float16_zoo_file(tmp_path):
    """`--weights zoo:NAME` resolves to the bundled file, and the float16 export of FCG-Net is recognised as the
    network its bundled patch was trained on (through the training run's SHA-256 in its sidecar)."""
    from maqp.zoo import ZOO_DIR

    patch = ZOO_DIR / "patches" / "fcgnet_synth_rgbd.safetensors"
    out = tmp_path / "zoo"
    r = invoke("--weights", "zoo:fcgnet_synth_rgbd", "--patch", str(patch), "--source", "synthetic:0",
               "--source-opt", "num_frames=1", "--segmenter", "gt", "--protection", "maqp", "--out", str(out),
               "--json")
    assert r.exit_code == 0, r.output
    assert [line["protection"] for line in read_lines(out)] == ["maqp"]
    # another network's patch is still refused
    other = ZOO_DIR / "patches" / "grconvnet_synth_rgbd_ch16.safetensors"
    r = invoke("--weights", "zoo:fcgnet_synth_rgbd", "--patch", str(other), "--source", "synthetic:0",
               "--source-opt", "num_frames=1", "--segmenter", "gt", "--protection", "maqp", "--out",
               str(tmp_path / "other"))
    assert r.exit_code == 2 and "error:" in r.output and "Traceback" not in r.output, r.output


def test_clearance_option(tmp_path, tiny_weights):
    out = tmp_path / "clear"
    r = invoke("--weights", str(tiny_weights), "--source", "synthetic:0", "--source-opt", "num_frames=2",
               "--segmenter", "gt", "--protection", "zero", "--clearance-m", "0.03", "--num-grasps", "3",
               "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    lines = read_lines(out)
    assert len(lines) == 2 and all(line["status"].startswith(STATUS_PREFIXES) for line in lines)
    r = invoke("--weights", str(tiny_weights), "--source", "synthetic:0", "--segmenter", "gt", "--protection",
               "zero", "--clearance-m", "-1", "--out", str(tmp_path / "bad"))
    assert r.exit_code == 2 and "clearance_m" in r.output and "Traceback" not in r.output, r.output
