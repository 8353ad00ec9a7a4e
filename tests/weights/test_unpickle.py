"""read_checkpoint on checkpoints written by torch.save (zip and legacy formats), compared with torch's own view."""

from __future__ import annotations

import io
import zipfile
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from torch import nn

from maqp.errors import WeightsError
from maqp.weights import inspect_checkpoint, read_checkpoint
from maqp.weights.zipformat import read_zip
from tests.weights._helpers import TinyNet, torch_save_bytes

FORMATS = [pytest.param(False, id="zip"), pytest.param(True, id="legacy")]


def _write(tmp_path: Path, obj: object, legacy: bool, name: str = "ck.pt") -> Path:
    p = tmp_path / name
    p.write_bytes(torch_save_bytes(obj, legacy=legacy))
    return p


def _assert_same(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> None:
    assert list(got) == list(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype, k
        assert got[k].shape == v.shape, k
        assert torch.equal(got[k], v.detach()), k
        assert got[k].device.type == "cpu" and got[k].is_contiguous()


def _dtype_zoo() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "f32": torch.randn(3, 4, generator=g),
        "f64": torch.randn(5, generator=g, dtype=torch.float64),
        "f16": torch.randn(2, 3, generator=g).half(),
        "bf16": torch.randn(7, generator=g).bfloat16(),
        "i64": torch.arange(-3, 3),
        "i32": torch.arange(6, dtype=torch.int32).reshape(2, 3),
        "i16": torch.tensor([-7, 9], dtype=torch.int16),
        "i8": torch.tensor([-1, 2, -3], dtype=torch.int8),
        "u8": torch.tensor([0, 255, 7], dtype=torch.uint8),
        "bool": torch.tensor([True, False, True]),
        "c64": torch.randn(3, generator=g, dtype=torch.complex64),
        "scalar": torch.tensor(3.25),
        "empty": torch.zeros(0, 4),
    }


@pytest.mark.parametrize("legacy", FORMATS)
def test_state_dict_all_dtypes(tmp_path: Path, legacy: bool) -> None:
    sd = _dtype_zoo()
    _assert_same(read_checkpoint(_write(tmp_path, sd, legacy)), sd)


def test_new_dtypes_use_rebuild_v3(tmp_path: Path) -> None:
    """uint16/uint32 tensors are pickled with _rebuild_tensor_v3 over an untyped storage."""
    sd = {"u16": torch.tensor([1, 65535, 3], dtype=torch.uint16), "u32": torch.tensor([7, 2**32 - 1], dtype=torch.uint32)}
    raw = torch_save_bytes(sd)
    assert b"_rebuild_tensor_v3" in zipfile.ZipFile(io.BytesIO(raw)).read("archive/data.pkl")
    p = tmp_path / "v3.pt"
    p.write_bytes(raw)
    got = read_checkpoint(p)
    for k, v in sd.items():
        assert got[k].dtype == v.dtype and got[k].tolist() == v.tolist()


@pytest.mark.parametrize("legacy", FORMATS)
def test_views_offsets_strides_and_shared_storage(tmp_path: Path, legacy: bool) -> None:
    base = torch.arange(40, dtype=torch.float32)
    sd = {
        "slice": base[3:11],
        "transposed": base[:20].view(4, 5).t(),
        "strided": base[1::7],
        "expanded": torch.tensor([1.0, 2.0]).expand(3, 2),
        "whole": base,
    }
    got = read_checkpoint(_write(tmp_path, sd, legacy))
    _assert_same(got, {k: v.contiguous() for k, v in sd.items()})
    got["slice"][0] = -1.0  # independent copies, not views of one buffer
    assert got["whole"][3] == 3.0


@pytest.mark.parametrize("legacy", FORMATS)
def test_whole_module_pickle_matches_state_dict(tmp_path: Path, legacy: bool) -> None:
    net = TinyNet()
    c = inspect_checkpoint(_write(tmp_path, net, legacy))
    _assert_same(c.state_dict, net.state_dict())  # same keys in nn.Module order: params, buffers, children
    assert "blocks.0.bn.num_batches_tracked" in c.state_dict
    assert not any(k.endswith(("scratch", "absent")) for k in c.state_dict)  # non-persistent / None skipped
    assert c.module_class == "tests.weights._helpers.TinyNet"
    assert c.module_attributes.get("flag") == 1
    assert c.dropout_p == pytest.approx(0.25)
    assert c.format == ("legacy" if legacy else "zip")


@pytest.mark.parametrize("legacy", FORMATS)
@pytest.mark.parametrize("key", ["state_dict", "model_state_dict", "model", "net"])
def test_checkpoint_dict_containers(tmp_path: Path, legacy: bool, key: str) -> None:
    net = TinyNet(cin=1, c=2)
    inner: object = net if key == "model" else net.state_dict()
    obj = {"epoch": 7, "best_iou": 0.93, "optimizer": {"lr": 1e-3, "betas": (0.9, 0.999)}, key: inner}
    c = inspect_checkpoint(_write(tmp_path, obj, legacy))
    _assert_same(c.state_dict, net.state_dict())
    assert c.container == key
    assert set(c.extra_keys) == {"epoch", "best_iou", "optimizer"}


@pytest.mark.parametrize("legacy", FORMATS)
def test_common_checkpoint_extras_are_inert(tmp_path: Path, legacy: bool) -> None:
    """numpy scalars / arrays, argparse.Namespace, sets and paths next to the weights: recorded, never run."""
    import argparse

    import numpy as np

    sd = {"w": torch.arange(3.0)}
    obj = {
        "state_dict": sd,
        "iou": np.float64(0.93),
        "hist": np.arange(4),
        "args": argparse.Namespace(lr=0.001, network="grconvnet"),
        "tags": {"a", "b"},
        "out": Path("runs/x"),
        "dev": torch.device("cpu"),
        "shape": torch.Size([2, 3]),
        "dtype": torch.float16,
    }
    c = inspect_checkpoint(_write(tmp_path, obj, legacy))
    _assert_same(c.state_dict, sd)
    assert set(c.extra_keys) == set(obj) - {"state_dict"}


def test_ordered_dict_with_metadata_and_parameters(tmp_path: Path) -> None:
    sd = nn.Linear(3, 2).state_dict()  # an OrderedDict carrying _metadata (set by BUILD)
    assert hasattr(sd, "_metadata")
    params = OrderedDict((k, nn.Parameter(v.clone())) for k, v in sd.items())
    for obj in (sd, params):
        _assert_same(read_checkpoint(_write(tmp_path, obj, False)), {k: v.detach() for k, v in obj.items()})


def test_big_endian_zip_is_swapped(tmp_path: Path) -> None:
    sd = {"f": torch.tensor([1.5, -2.25, 3.0e8]), "i": torch.tensor([1, -2, 2**40]), "h": torch.tensor([0.5]).half(),
          "c": torch.tensor([1 + 2j], dtype=torch.complex64), "b": torch.tensor([1, 2], dtype=torch.uint8)}
    src = _write(tmp_path, sd, False, "le.pt")
    refs = read_zip(src, str(src)).storages
    dst = tmp_path / "be.pt"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            blob = zin.read(info)
            name = info.filename
            if name.endswith("/byteorder"):
                blob = b"big"
            elif "/data/" in name:
                ref = refs[name.rsplit("/", 1)[1]]
                esize = torch.empty((), dtype=ref.dtype).element_size()
                part = esize // 2 if ref.dtype.is_complex else esize
                blob = b"".join(blob[i: i + part][::-1] for i in range(0, len(blob), part))
            zout.writestr(info, blob)
    _assert_same(read_checkpoint(dst), sd)


def test_any_archive_folder_name(tmp_path: Path) -> None:
    """torch names the zip folder after the file; only the one data.pkl matters."""
    sd = {"w": torch.arange(4.0)}
    src = _write(tmp_path, sd, False, "a.pt")
    dst = tmp_path / "b.pt"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            zout.writestr(info.filename.replace("archive/", "my_model_epoch_3/", 1), zin.read(info))
    _assert_same(read_checkpoint(dst), sd)


@pytest.mark.parametrize("legacy", FORMATS)
def test_location_tags_are_ignored(tmp_path: Path, legacy: bool) -> None:
    raw = torch_save_bytes({"w": torch.arange(3.0)}, legacy=legacy)
    # rewrite the 'cpu' location tag (same length keeps the pickle valid) → tensors still land on CPU
    raw = raw.replace(b"X\x03\x00\x00\x00cpu", b"X\x03\x00\x00\x00xpu") if legacy else raw
    p = tmp_path / "loc.pt"
    if legacy:
        p.write_bytes(raw)
    else:
        with zipfile.ZipFile(io.BytesIO(raw)) as zin, zipfile.ZipFile(p, "w") as zout:
            for info in zin.infolist():
                blob = zin.read(info)
                if info.filename.endswith("data.pkl"):
                    assert b"cpu" in blob
                    blob = blob.replace(b"cpu", b"xpu")
                zout.writestr(info, blob)
    got = read_checkpoint(p)
    assert got["w"].device.type == "cpu" and got["w"].tolist() == [0.0, 1.0, 2.0]


def test_not_a_state_dict(tmp_path: Path) -> None:
    for obj, needle in (({"epoch": 3, "lr": 0.1}, "no weights found"), ([torch.ones(2)], "not a state dict")):
        with pytest.raises(WeightsError, match=needle) as ei:
            read_checkpoint(_write(tmp_path, obj, False))
        assert str(tmp_path) in str(ei.value)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_torchscript_archive_refused(tmp_path: Path) -> None:
    p = tmp_path / "script.pt"
    torch.jit.save(torch.jit.script(nn.Linear(2, 2)), str(p))
    with pytest.raises(WeightsError, match="TorchScript"):
        read_checkpoint(p)
