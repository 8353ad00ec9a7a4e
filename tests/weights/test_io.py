"""safetensors + sidecar I/O: round trip, atomic writes, sidecar handling, architecture inference, load_model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from maqp.errors import ConfigError, WeightsError
from maqp.weights import (
    SIDECAR_FORMAT,
    count_parameters,
    infer_architecture,
    load_model,
    load_weights,
    save_weights,
    sha256_file,
    sidecar_path,
)


def _sd() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(3)
    base = torch.randn(6, 4, generator=g)
    return {
        "a.weight": torch.randn(2, 3, 3, 3, generator=g),
        "a.bias": torch.randn(2, generator=g),
        "bn.num_batches_tracked": torch.tensor(12),
        "bn.running_mean": torch.zeros(2),
        "t": base.t(),  # non-contiguous
        "v": base[1:3],  # shares storage with t
        "h": torch.randn(3, generator=g).half(),
    }


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_round_trip_and_sidecar(tmp_path: Path) -> None:
    sd = _sd()
    meta = {"arch": "ggcnn", "in_channels": 1, "provenance": {"source": "x.pt", "sha256": "0" * 64}}
    p = tmp_path / "w.safetensors"
    save_weights(p, sd, meta)
    assert _files(tmp_path) == ["w.json", "w.safetensors"]
    got, side = load_weights(p)
    assert set(got) == set(sd)
    for k, v in sd.items():
        assert got[k].dtype == v.dtype and torch.equal(got[k], v)
    assert side == {"format": SIDECAR_FORMAT, **meta}
    assert json.loads(sidecar_path(p).read_text()) == side


def test_overwrite_replaces_both_files(tmp_path: Path) -> None:
    p = tmp_path / "w.safetensors"
    save_weights(p, {"x": torch.zeros(2)}, {"arch": "a"})
    save_weights(p, {"x": torch.ones(3)}, {"arch": "b"})
    sd, meta = load_weights(p)
    assert sd["x"].tolist() == [1.0, 1.0, 1.0] and meta["arch"] == "b"
    assert _files(tmp_path) == ["w.json", "w.safetensors"]


@pytest.fixture(params=["tmpfile", "named"])
def write_mode(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Both ways save_weights stages a file: unnamed (O_TMPFILE, Linux) and a named .NAME.*.tmp fallback."""
    import os

    if request.param == "named":
        monkeypatch.delattr(os, "O_TMPFILE", raising=False)
    elif not hasattr(os, "O_TMPFILE"):
        pytest.skip("no O_TMPFILE on this platform")
    return str(request.param)


def _failing_writes(monkeypatch: pytest.MonkeyPatch, fail_on: set[int]) -> list[int]:
    """Make the staged writes numbered ``fail_on`` (from 1; a save writes weights, then sidecar) write half their
    bytes, then fail (ENOSPC)."""
    import os

    from maqp.weights import io as wio

    calls: list[int] = []
    real = wio._write_all

    def flaky(fd: int, data: bytes) -> None:
        calls.append(len(data))
        if len(calls) in fail_on:
            os.write(fd, data[: len(data) // 2])
            raise OSError(28, "No space left on device")
        real(fd, data)

    monkeypatch.setattr(wio, "_write_all", flaky)
    return calls


def test_failed_write_leaves_no_partial_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, write_mode: str) -> None:
    p = tmp_path / "w.safetensors"
    save_weights(p, {"x": torch.zeros(2)}, {"arch": "old"})
    before = (p.read_bytes(), sidecar_path(p).read_text())
    calls = _failing_writes(monkeypatch, {1, 2})
    with pytest.raises(WeightsError, match="cannot write .*w.safetensors.*No space left"):
        save_weights(p, {"x": torch.ones(2)}, {"arch": "new"})
    assert len(calls) == 1
    assert _files(tmp_path) == ["w.json", "w.safetensors"]  # no temporary debris
    assert (p.read_bytes(), sidecar_path(p).read_text()) == before  # the old pair is intact
    q = tmp_path / "fresh.safetensors"
    with pytest.raises(WeightsError):
        save_weights(q, {"x": torch.ones(2)}, {})
    assert not q.exists() and not sidecar_path(q).exists() and len(calls) == 2
    assert _files(tmp_path) == ["w.json", "w.safetensors"]


def test_sidecar_write_failure_keeps_old_pair(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, write_mode: str) -> None:
    p = tmp_path / "w.safetensors"
    save_weights(p, {"x": torch.zeros(2)}, {"arch": "old"})
    calls = _failing_writes(monkeypatch, {2})
    with pytest.raises(WeightsError, match="No space left"):
        save_weights(p, {"x": torch.ones(2)}, {"arch": "new"})
    assert len(calls) == 2
    monkeypatch.undo()
    sd, meta = load_weights(p)
    assert sd["x"].tolist() == [0.0, 0.0] and meta["arch"] == "old"  # weights not replaced before the sidecar was ready
    assert _files(tmp_path) == ["w.json", "w.safetensors"]


_KILL_SCRIPT = """
import os, signal, sys, torch
from maqp.weights import io as wio, save_weights
if sys.argv[2] == "named":
    del os.O_TMPFILE
def killed(fd, data):
    os.write(fd, data[: len(data) // 2])
    os.kill(os.getpid(), signal.SIGKILL)
wio._write_all = killed
save_weights(sys.argv[1], {"x": torch.ones(1000)}, {"arch": "new"})
"""


def test_killed_save_leaves_no_temporary_file(tmp_path: Path) -> None:
    """A save SIGKILLed in the middle of writing the weights leaves the old pair and nothing else (O_TMPFILE)."""
    import os
    import signal
    import subprocess
    import sys

    if not hasattr(os, "O_TMPFILE"):
        pytest.skip("no O_TMPFILE on this platform: the named fallback can leave one .tmp file when killed")
    p = tmp_path / "w.safetensors"
    save_weights(p, {"x": torch.zeros(2)}, {"arch": "old"})
    before = (p.read_bytes(), sidecar_path(p).read_text())
    r = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, str(p), "tmpfile"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert _files(tmp_path) == ["w.json", "w.safetensors"]  # no 0-byte or partial .tmp left behind
    assert (p.read_bytes(), sidecar_path(p).read_text()) == before


def test_overwrite_false_and_directory_targets_write_nothing(tmp_path: Path) -> None:
    p = tmp_path / "w.safetensors"
    save_weights(p, {"x": torch.zeros(2)}, {"arch": "old"})
    before = (p.read_bytes(), sidecar_path(p).read_text())
    with pytest.raises(ConfigError, match="w.safetensors and .*w.json already exist; pass --overwrite"):
        save_weights(p, {"x": torch.ones(2)}, {"arch": "new"}, overwrite=False)
    assert (p.read_bytes(), sidecar_path(p).read_text()) == before
    q = tmp_path / "d.safetensors"
    sidecar_path(q).mkdir()  # the sidecar path is a directory: refused before the weights are written
    with pytest.raises(ConfigError, match="d.json is a directory"):
        save_weights(q, {"x": torch.ones(2)}, {})
    assert not q.exists()
    assert _files(tmp_path) == ["d.json", "w.json", "w.safetensors"]


def test_written_files_follow_the_umask(tmp_path: Path) -> None:
    import os

    old = os.umask(0o022)
    try:
        p = tmp_path / "w.safetensors"
        save_weights(p, {"x": torch.zeros(2)}, {})
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777, sidecar_path(p).stat().st_mode & 0o777) == (0o644, 0o644)


@pytest.mark.parametrize(
    "path, sd, meta, needle",
    [
        ("w.pt", {"x": torch.zeros(1)}, {}, "must end in .safetensors"),
        ("nofolder/w.safetensors", {"x": torch.zeros(1)}, {}, "does not exist"),
        ("w.safetensors", {}, {}, "non-empty"),
        ("w.safetensors", {"x": [1, 2]}, {}, "not a tensor"),
        ("w.safetensors", {3: torch.zeros(1)}, {}, "not a string"),
        ("w.safetensors", {"x": torch.zeros(1)}, {"bad": object()}, "not JSON-serialisable"),
        ("w.safetensors", {"x": torch.zeros(1)}, {"w": float("nan")}, "not JSON-serialisable"),
        ("w.safetensors", {"x": torch.zeros(1)}, {"format": "other/2"}, "meta\\['format'\\]"),
    ],
)
def test_save_rejects_bad_input_and_writes_nothing(tmp_path: Path, path: str, sd: dict, meta: dict,
                                                    needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        save_weights(tmp_path / path, sd, meta)
    assert _files(tmp_path) == []


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="not found: .*missing.safetensors"):
        load_weights(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}")
    with pytest.raises(WeightsError, match="junk.safetensors is not a readable safetensors file"):
        load_weights(junk)
    pt = tmp_path / "model.safetensors"
    torch.save({"x": torch.zeros(2)}, pt)
    with pytest.raises(WeightsError, match="maqp weights import"):
        load_weights(pt)
    p = tmp_path / "t.safetensors"
    save_weights(p, {"x": torch.zeros(4)}, {})
    p.write_bytes(p.read_bytes()[:-3])  # truncated data section
    with pytest.raises(WeightsError, match="t.safetensors"):
        load_weights(p)


def test_sidecar_variants(tmp_path: Path) -> None:
    p = tmp_path / "w.safetensors"
    save_weights(p, {"x": torch.zeros(2)}, {"arch": "ggcnn"})
    side = sidecar_path(p)
    side.unlink()
    assert load_weights(p)[1] == {}  # no sidecar
    side.write_text('{"name": "someone else\'s"}')
    with pytest.warns(UserWarning, match="not a maqp sidecar"):
        assert load_weights(p)[1] == {}
    side.write_text("{broken")
    with pytest.raises(WeightsError, match="w.json is not readable JSON"):
        load_weights(p)
    side.write_text(json.dumps({"format": "maqp-weights/9"}))
    with pytest.raises(WeightsError, match="not supported"):
        load_weights(p)


def test_sha256_and_counts(tmp_path: Path) -> None:
    import hashlib

    f = tmp_path / "blob"
    f.write_bytes(b"abc" * 1000)
    assert sha256_file(f, chunk=7) == hashlib.sha256(b"abc" * 1000).hexdigest()
    with pytest.raises(WeightsError, match="cannot read"):
        sha256_file(tmp_path / "none")
    sd = _sd()
    assert count_parameters(sd) == 2 * 27 + 2 + 24 + 8 + 3


# ------------------------------------------------------------------------------------------------ with maqp.models
models = pytest.importorskip("maqp.models")

ARCH_CASES = [
    ("ggcnn", 1, 32), ("ggcnn", 4, 16), ("ggcnn2", 1, 32), ("ggcnn2", 4, 16), ("ggcnn2tc", 4, 32),
    ("grconvnet", 4, 16), ("grconvnet", 3, 32), ("fcgnet", 4, 32), ("seresunet", 4, 32), ("seresunet", 1, 32),
]


@pytest.mark.parametrize("arch, cin, cs", ARCH_CASES)
def test_infer_architecture(arch: str, cin: int, cs: int) -> None:
    with torch.device("meta"):  # shapes only, no memory
        sd = models.create_model(arch, in_channels=cin, channel_size=cs).state_dict()
    assert infer_architecture(sd) == {"arch": arch, "in_channels": cin, "channel_size": cs}
    assert infer_architecture({f"module.{k}": v for k, v in sd.items()})["arch"] == arch


def test_infer_architecture_unknown() -> None:
    with pytest.raises(WeightsError, match="cannot recognise the architecture.*fc.weight"):
        infer_architecture({"fc.weight": torch.zeros(2, 2)})


def test_every_registered_model_is_recognised() -> None:
    for name in models.list_models():
        with torch.device("meta"):
            sd = models.create_model(name).state_dict()
        assert infer_architecture(sd)["arch"] == name


def _small(arch: str = "grconvnet", cin: int = 4, cs: int = 8) -> torch.nn.Module:
    torch.manual_seed(0)
    return models.create_model(arch, in_channels=cin, channel_size=cs)


def test_load_model_from_sidecar_and_without(tmp_path: Path) -> None:
    net = _small()
    p = tmp_path / "g.safetensors"
    save_weights(p, net.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 8})
    m = load_model(p)
    assert not m.training and m.config.name == "grconvnet" and m.config.channel_size == 8
    for k, v in net.state_dict().items():
        assert torch.equal(m.state_dict()[k], v)
    sidecar_path(p).unlink()
    m = load_model(p)  # inferred from the shapes
    assert (m.config.name, m.config.in_channels, m.config.channel_size) == ("grconvnet", 4, 8)
    x = torch.randn(2, 4, 48, 48)  # any side the network maps to itself
    net.eval()
    with torch.no_grad():
        for a, b in zip(net(x), m(x)):
            assert torch.equal(a, b)


def test_load_model_wrong_arch_lists_keys(tmp_path: Path) -> None:
    p = tmp_path / "g.safetensors"
    save_weights(p, _small("ggcnn2", 1, 32).state_dict(), {"arch": "ggcnn2"})
    with pytest.raises(WeightsError, match=r"(?s)g\.safetensors do not fit ggcnn2tc.*missing: features\.14\.weight"):
        load_model(p, arch="ggcnn2tc")
    with pytest.raises(WeightsError, match=r"features\.0\.weight: file \(16,1,11,11\) vs model \(16,4,11,11\)"):
        load_model(p, in_channels=4)
    with pytest.raises(ConfigError, match="unknown argument"):
        load_model(p, colour="red")


def test_load_model_keeps_trained_input_size_and_width_scale(tmp_path):
    """A network trained at another size records it in the sidecar; load_model must keep it (not the default)."""
    from maqp.models import create_model
    from maqp.weights import load_model, save_weights

    model = create_model("ggcnn2", in_channels=4)
    path = tmp_path / "small.safetensors"
    save_weights(path, model.state_dict(), {"arch": "ggcnn2", "in_channels": 4, "input_size": 96,
                                             "width_scale_train": 48.0})
    loaded = load_model(path)
    assert loaded.config.input_size == 96
    assert loaded.config.width_scale_train == 48.0


def test_every_shipped_sidecar_passes_validation() -> None:
    """The bounds of read_sidecar refuse no sidecar maqp itself ships (the zoo models)."""
    from maqp.weights.io import validate_sidecar

    zoo = Path(__file__).resolve().parents[2] / "src" / "maqp" / "zoo"
    sidecars = [f for f in sorted(zoo.glob("*.json")) if json.loads(f.read_text()).get("format") == SIDECAR_FORMAT]
    assert len(sidecars) >= 4
    for f in sidecars:
        validate_sidecar(json.loads(f.read_text()), f)
        assert load_weights(f.with_suffix(".safetensors"))[1]["arch"]
