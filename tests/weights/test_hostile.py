"""Hostile and broken checkpoints: refused with a clear error, and nothing they name is ever run or imported."""

from __future__ import annotations

import io
import os
import pickle
import random
import subprocess
import sys
import zipfile
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from maqp.errors import UnsafePickleError, WeightsError
from maqp.weights import import_checkpoint, inspect_checkpoint, read_checkpoint
from tests.weights._helpers import call, glob, legacy_file, pkl, s, torch_save_bytes, zip_file
from tests.weights.hostile_corpus import A5_BUILD_DEFAULTS, code_payloads, state_dict, storage, tensor_v2


def _payloads(marker: Path) -> dict[str, tuple[bytes, str]]:
    """name → (pickle body that would create ``marker`` if run, the global the error must name); the list lives in
    the standing corpus (tests/weights/hostile_corpus.py)."""
    return code_payloads(marker)


PAYLOAD_NAMES = sorted(_payloads(Path("/x")))


def _check_refused(path: Path, marker: Path, refused: str) -> None:
    with pytest.raises(UnsafePickleError) as ei:
        read_checkpoint(path)
    msg = str(ei.value)
    assert f"calls {refused}" in msg, msg
    assert str(path) in msg and "never executes code" in msg
    assert not marker.exists()


@pytest.mark.parametrize("name", ["os.system", "eval", "exec", "subprocess.call", "getattr-chain", "functools.partial",
                                  "py2-commands"])
def test_payloads_are_live(tmp_path: Path, name: str) -> None:
    """Control: the standard unpickler really runs these payloads (they only touch a file in tmp_path)."""
    if sys.platform == "win32":  # pragma: no cover
        pytest.skip("posix payloads")
    marker = tmp_path / "pwned"
    body, _ = _payloads(marker)[name]
    pickle.loads(pkl(body))
    assert marker.exists()


@pytest.mark.parametrize("name", PAYLOAD_NAMES)
def test_raw_pickle_refused(tmp_path: Path, name: str) -> None:
    marker = tmp_path / "pwned"
    body, refused = _payloads(marker)[name]
    p = tmp_path / "evil.pkl"
    p.write_bytes(pkl(body))
    _check_refused(p, marker, refused)


@pytest.mark.parametrize("name", PAYLOAD_NAMES)
def test_legacy_layout_refused(tmp_path: Path, name: str) -> None:
    marker = tmp_path / "pwned"
    body, refused = _payloads(marker)[name]
    p = tmp_path / "evil.pt"
    p.write_bytes(legacy_file(pkl(body)))
    _check_refused(p, marker, refused)


@pytest.mark.parametrize("name", PAYLOAD_NAMES)
def test_zip_layout_refused(tmp_path: Path, name: str) -> None:
    marker = tmp_path / "pwned"
    body, refused = _payloads(marker)[name]
    p = zip_file(tmp_path / "evil.pt", pkl(body))
    _check_refused(p, marker, refused)


@pytest.mark.parametrize("where", ["magic", "sys_info", "keys"])
def test_legacy_header_and_trailer_pickles_are_restricted(tmp_path: Path, where: str) -> None:
    marker = tmp_path / "pwned"
    evil = pkl(call("posix", "system", s(f"touch {marker}")))
    ok_obj = pickle.dumps({}, protocol=2)
    kwargs = {"magic": {"magic_pickle": evil}, "sys_info": {"sys_info_pickle": evil}, "keys": {"keys_pickle": evil}}
    p = tmp_path / "evil.pt"
    p.write_bytes(legacy_file(ok_obj, **kwargs[where]))
    _check_refused(p, marker, "posix.system")


def test_reduce_from_real_pickler_refused(tmp_path: Path) -> None:
    """What a real attacker's __reduce__ produces (pickled by the real pickler, inside a torch-like dict)."""
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (subprocess.call, (["touch", str(marker)],))

    p = tmp_path / "evil.pt"
    torch.save({"state_dict": {"w": torch.ones(2)}, "hook": Evil()}, p)
    _check_refused(p, marker, "subprocess.call")


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_every_pickle_protocol_goes_through_the_allow_list(tmp_path: Path, protocol: int) -> None:
    """GLOBAL, STACK_GLOBAL (protocol ≥ 4) and INST/OBJ-style pickles all resolve through find_class."""
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (os.system, (f"touch {marker}",))

    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"state_dict": Evil()}, protocol=protocol))
    _check_refused(p, marker, f"{os.system.__module__}.system")


def test_extension_registry_goes_through_the_allow_list(tmp_path: Path) -> None:
    """EXT1 opcodes (copyreg extension codes) resolve through find_class too."""
    import copyreg

    marker = tmp_path / "pwned"
    copyreg.add_extension("posix", "system", 0x7A)
    try:
        p = tmp_path / "ext.pkl"
        p.write_bytes(pkl(b"\x82\x7a(" + s(f"touch {marker}") + b"tR"))
        _check_refused(p, marker, "posix.system")
    finally:
        copyreg.remove_extension("posix", "system", 0x7A)


def test_user_classes_are_stubbed_not_imported(tmp_path: Path) -> None:
    """REDUCE / NEWOBJ / BUILD on a class of an importable user module never imports it (its import raises)."""
    sys.modules.pop("tests.weights._trap", None)
    body = (
        glob("collections", "OrderedDict") + b")R("
        + s("a") + call("tests.weights._trap", "Trap", s("arg"))
        + s("b") + glob("tests.weights._trap", "Trap") + b")\x81" + b"}" + s("x") + b"K\x01sb"
        + b"u"
    )
    for p in (tmp_path / "stubs.pkl", tmp_path / "stubs.pt"):
        p.write_bytes(pkl(body) if p.suffix == ".pkl" else legacy_file(pkl(body)))
        with pytest.raises(WeightsError, match="not a torch checkpoint" if p.suffix == ".pkl" else "no weights found"):
            read_checkpoint(p)
    assert "tests.weights._trap" not in sys.modules


@pytest.mark.parametrize(
    "body, needle",
    [
        # BUILD on a tensor description, on a storage type, on a plain dict
        (call("torch._utils", "_rebuild_tensor", b"N", b"K\x00", b")", b")") + b"}b", "not a storage"),
        (glob("torch", "FloatStorage") + b"}" + s("dtype") + b"Nsb", "BUILD applied to storage type"),
        (b"}" + b"}" + s("x") + b"K\x01sb", "corrupt or unsupported"),
        # a storage type that is called, a stub instance that is called
        (glob("torch", "FloatStorage") + b")R", "corrupt or unsupported"),
        (call("models.ggcnn2", "GGCNN2") + b")R", "corrupt or unsupported"),
        # rebuild from a non-storage, a persistent id in a plain pickle
        (call("torch._utils", "_rebuild_tensor_v2", s("x"), b"K\x00", b")", b")", b"\x89", b"N"), "not a storage"),
        (b"(" + s("storage") + b"tQ", "unexpected persistent id"),
        # _rebuild_from_type_v2 with a foreign function
        (call("torch._tensor", "_rebuild_from_type_v2", glob("torch.nn.modules.conv", "Conv2d"),
              glob("torch", "Tensor"), b")", b"N"), "unsupported tensor subclass"),
    ],
)
def test_malformed_records_refused(tmp_path: Path, body: bytes, needle: str) -> None:
    p = tmp_path / "bad.pkl"
    p.write_bytes(pkl(body))
    with pytest.raises(WeightsError, match=needle):
        read_checkpoint(p)


def test_build_on_a_tensor_refused(tmp_path: Path) -> None:
    """BUILD cannot rewrite a tensor description (e.g. its size) after it was rebuilt."""
    storage = b"(" + s("storage") + glob("torch", "FloatStorage") + s("0") + s("cpu") + b"K\x04tQ"
    tensor = call("torch._utils", "_rebuild_tensor_v2", storage, b"K\x00", b"(K\x04t", b"(K\x01t", b"\x89", b"N")
    body = b"}" + s("w") + tensor + b"}" + s("size") + b"(K\x09tsb" + b"s"
    p = zip_file(tmp_path / "build.pt", pkl(body), {"data/0": torch.arange(4.0).numpy().tobytes()})
    with pytest.raises(WeightsError, match="BUILD applied to a tensor"):
        read_checkpoint(p)
    ok = zip_file(tmp_path / "ok.pt", pkl(b"}" + s("w") + tensor + b"s"), {"data/0": torch.arange(4.0).numpy().tobytes()})
    assert read_checkpoint(ok)["w"].tolist() == [0.0, 1.0, 2.0, 3.0]  # the same file without the BUILD is fine


def test_ordered_dict_build_cannot_shadow_methods(tmp_path: Path) -> None:
    """BUILD state on an OrderedDict (a state dict's _metadata) is kept aside: 'items' cannot be replaced."""
    sd = OrderedDict(w=torch.arange(3.0), b=torch.ones(1))
    raw = zipfile.ZipFile(io.BytesIO(torch_save_bytes(sd)))
    data = raw.read("archive/data.pkl")
    assert data.endswith(b"u.")
    evil = data[:-1] + b"}" + s("items") + glob("models.x", "Boom") + b"s" + s("keys") + b"Nsb."
    records = {f"data/{k}": raw.read(f"archive/data/{k}") for k in ("0", "1")}
    got = read_checkpoint(zip_file(tmp_path / "od.pt", evil, records))
    assert list(got) == ["w", "b"] and got["w"].tolist() == [0.0, 1.0, 2.0] and got["b"].tolist() == [1.0]


def test_import_of_hostile_file_writes_nothing(tmp_path: Path) -> None:
    pytest.importorskip("maqp.models")
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.pt"
    p.write_bytes(legacy_file(pkl(call("os", "system", s(f"touch {marker}")))))
    out = tmp_path / "out.safetensors"
    with pytest.raises(UnsafePickleError):
        import_checkpoint(p, "grconvnet", out)
    assert not marker.exists() and not out.exists() and not out.with_suffix(".json").exists()


# ------------------------------------------------------------------------------------------------ broken files
@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
def test_truncated_files(tmp_path: Path, legacy: bool) -> None:
    raw = torch_save_bytes({"w": torch.arange(1000.0), "b": torch.ones(3)}, legacy=legacy)
    for cut in (1, 10, 30, len(raw) // 3, len(raw) // 2, len(raw) - 5):
        p = tmp_path / f"cut{cut}.pt"
        p.write_bytes(raw[:cut])
        with pytest.raises(WeightsError) as ei:
            read_checkpoint(p)
        assert str(p) in str(ei.value)
        assert type(ei.value) is not UnsafePickleError


def test_legacy_storage_count_mismatch(tmp_path: Path) -> None:
    raw = bytearray(torch_save_bytes({"w": torch.arange(4.0)}, legacy=True))
    count_at = len(raw) - 4 * 4 - 8
    assert int.from_bytes(raw[count_at: count_at + 8], "little") == 4
    raw[count_at: count_at + 8] = (5).to_bytes(8, "little")
    p = tmp_path / "count.pt"
    p.write_bytes(bytes(raw))
    with pytest.raises(WeightsError, match="5 elements, the pickle says 4"):
        read_checkpoint(p)


def test_tensor_out_of_storage_bounds(tmp_path: Path) -> None:
    """A record whose size/stride reaches past its storage is refused before as_strided."""
    raw = zipfile.ZipFile(io.BytesIO(torch_save_bytes({"w": torch.arange(4.0)})))
    data = raw.read("archive/data.pkl")
    assert b"K\x04\x85" in data  # size (4,)
    p = zip_file(tmp_path / "oob.pt", data.replace(b"K\x04\x85", b"K\x09\x85", 1), {"data/0": raw.read("archive/data/0")})
    with pytest.raises(WeightsError, match="reaches element 8 of a storage of 4"):
        read_checkpoint(p)


def test_stride_zero_bomb_refused(tmp_path: Path) -> None:
    """size (2**40,) with stride 0 over a 1-element storage passes the bounds check but would allocate 4 TiB."""
    storage = b"(" + s("storage") + glob("torch", "FloatStorage") + s("0") + s("cpu") + b"K\x01tQ"
    huge = b"\x8a\x06" + (2**40).to_bytes(6, "little")  # LONG1
    tensor = call("torch._utils", "_rebuild_tensor_v2", storage, b"K\x00", b"(" + huge + b"t", b"(K\x00t", b"\x89",
                  b"N")
    p = zip_file(tmp_path / "bomb.pt", pkl(b"}" + s("w") + tensor + b"s"), {"data/0": b"\x00\x00\x80?"})
    with pytest.raises(WeightsError, match=r"tensors would materialise 4 TiB .*limit ImportLimits.max_bytes=4 GiB"):
        read_checkpoint(p)
    small = b"(K\x03t"
    tensor = call("torch._utils", "_rebuild_tensor_v2", storage, b"K\x00", small, b"(K\x00t", b"\x89", b"N")
    p = zip_file(tmp_path / "ok.pt", pkl(b"}" + s("w") + tensor + b"s"), {"data/0": b"\x00\x00\x80?"})
    assert read_checkpoint(p)["w"].tolist() == [1.0, 1.0, 1.0]  # a modest expanded view is fine


def test_compressed_bomb_record_refused(tmp_path: Path) -> None:
    storage = b"(" + s("storage") + glob("torch", "ByteStorage") + s("0") + s("cpu") + b"J\x00\x00\x00\x04tQ"
    tensor = call("torch._utils", "_rebuild_tensor_v2", storage, b"K\x00", b"(J\x00\x00\x00\x04t", b"(K\x01t",
                  b"\x89", b"N")
    p = tmp_path / "zbomb.pt"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("archive/data.pkl", pkl(b"}" + s("w") + tensor + b"s"))
        zf.writestr("archive/data/0", b"\x00" * (1 << 26), compress_type=zipfile.ZIP_DEFLATED)
    assert p.stat().st_size < 1 << 20
    with pytest.raises(WeightsError, match="compressed .*refused"):
        read_checkpoint(p)


def test_zip_missing_and_corrupt_records(tmp_path: Path) -> None:
    raw = zipfile.ZipFile(io.BytesIO(torch_save_bytes({"w": torch.arange(4.0)})))
    data = raw.read("archive/data.pkl")
    with pytest.raises(WeightsError, match="missing"):
        read_checkpoint(zip_file(tmp_path / "nodata.pt", data))
    with pytest.raises(WeightsError, match="holds 8 bytes, the pickle needs 16"):
        read_checkpoint(zip_file(tmp_path / "short.pt", data, {"data/0": b"\x00" * 8}))
    good = tmp_path / "good.pt"
    good.write_bytes(torch_save_bytes({"w": torch.arange(4.0)}))
    blob = bytearray(good.read_bytes())
    i = blob.index(b"\x00\x00\x80\x3f")  # 1.0f inside data/0 → CRC mismatch
    blob[i + 3] ^= 0xFF
    bad = tmp_path / "crc.pt"
    bad.write_bytes(bytes(blob))
    with pytest.raises(WeightsError, match="corrupt zip"):
        read_checkpoint(bad)
    with pytest.raises(WeightsError, match="data.pkl"):
        with zipfile.ZipFile(tmp_path / "other.zip", "w") as zf:
            zf.writestr("readme.txt", "hi")
        read_checkpoint(tmp_path / "other.zip")


@pytest.mark.parametrize(
    "content, needle",
    [
        (b"", "empty file"),
        (b"hello, this is not a checkpoint\n" * 4, "corrupt or unsupported"),
        (random.Random(0).randbytes(64), "checkpoint"),
        (pickle.dumps({"a": 1}, protocol=2), "not a torch checkpoint"),
        (b"\x80\x02K\x01.", "not a torch checkpoint"),
    ],
)
def test_garbage_files(tmp_path: Path, content: bytes, needle: str) -> None:
    p = tmp_path / "junk.bin"
    p.write_bytes(content)
    with pytest.raises(WeightsError, match=needle) as ei:
        inspect_checkpoint(p)
    assert str(p) in str(ei.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="checkpoint not found: .*nope.pt"):
        read_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(WeightsError, match="a directory"):
        read_checkpoint(tmp_path)


# ------------------------------------------------------------------------------------------------ the reader is immune
def _four_arg_rebuild(tmp_path: Path, name: str) -> Path:
    """A state dict whose tensor calls _rebuild_tensor_v2 with 4 arguments: it relies on the shim's defaults."""
    tensor = call("torch._utils", "_rebuild_tensor_v2", storage(), b"K\x00", b"(K\x04t", b"(K\x01t")
    return zip_file(tmp_path / name, pkl(state_dict(("w", tensor))), {"data/0": torch.arange(4.0).numpy().tobytes()})


@pytest.mark.parametrize(
    "build",
    [
        A5_BUILD_DEFAULTS,  # (None, {'__defaults__': (1, 2, 3)}) on the shim
        glob("torch._utils", "_rebuild_tensor_v2") + b"}" + s("__defaults__") + b"(K\x01K\x02K\x03tsb",  # as dict
        glob("torch._utils", "_rebuild_tensor_v2") + b"(N}" + s("__code__") + b"Nstb",
        glob("torch._tensor", "_rebuild_from_type_v2") + b"(N}" + s("__kwdefaults__") + b"}stb",
        glob("builtins", "set") + b"(N}" + s("__defaults__") + b"(K\x01tstb",
    ],
    ids=["defaults-slotstate", "defaults-dict", "code", "kwdefaults", "set"],
)
def test_build_on_an_allow_listed_callable_cannot_alter_later_loads(tmp_path: Path, build: bytes) -> None:
    """Issue 21 A5: such a pickle is refused, and every later import in the same process still works."""
    from maqp.weights import unpickle

    before = (unpickle._rebuild_tensor_v2.__defaults__, dict(unpickle._rebuild_tensor_v2.__dict__),
              unpickle._rebuild_tensor_v2.__code__)
    evil = zip_file(tmp_path / "evil.pt", pkl(build + b"0" + state_dict(("w", tensor_v2(storage(), (4,), (1,))))),
                    {"data/0": torch.arange(4.0).numpy().tobytes()})
    for _ in range(2):
        with pytest.raises(UnsafePickleError, match="applies BUILD .* to the callable"):
            read_checkpoint(evil)
    after = (unpickle._rebuild_tensor_v2.__defaults__, dict(unpickle._rebuild_tensor_v2.__dict__),
             unpickle._rebuild_tensor_v2.__code__)
    assert after == before == ((False, None, None), {}, before[2])
    got = read_checkpoint(_four_arg_rebuild(tmp_path, "ok.pt"))  # uses the defaults the attack targeted
    assert got["w"].tolist() == [0.0, 1.0, 2.0, 3.0] and not got["w"].requires_grad
    ck = tmp_path / "real.pt"
    torch.save({"a": torch.arange(3.0), "b": torch.ones(2, 2)}, ck)
    assert read_checkpoint(ck)["b"].tolist() == [[1.0, 1.0], [1.0, 1.0]]


def test_shims_are_fresh_and_attribute_less_per_load(tmp_path: Path) -> None:
    from maqp.weights.unpickle import SafeUnpickler, _Shim

    a = SafeUnpickler(io.BytesIO(b""), "a").find_class("torch._utils", "_rebuild_tensor_v2")
    b = SafeUnpickler(io.BytesIO(b""), "b").find_class("torch._utils", "_rebuild_tensor_v2")
    assert isinstance(a, _Shim) and a is not b and a.fn is b.fn
    with pytest.raises(UnsafePickleError):
        a.__defaults__ = (1,)  # type: ignore[attr-defined]
    with pytest.raises((AttributeError, TypeError)):
        object.__getattribute__(a, "__dict__")


def test_unpickling_opcode_limit_is_exact_enough(tmp_path: Path) -> None:
    """max_pickle_ops counts opcodes: a pickle of ~10k opcodes passes at 20k and is refused at 5k."""
    from maqp.weights.limits import ImportLimits

    body = b"N0" * 5000 + state_dict(("w", tensor_v2(storage(), (4,), (1,))))
    p = zip_file(tmp_path / "ops.pt", pkl(body), {"data/0": torch.arange(4.0).numpy().tobytes()})
    assert read_checkpoint(p, limits=ImportLimits(max_pickle_ops=20_000))["w"].tolist() == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(WeightsError, match="more than 5,000 opcodes"):
        read_checkpoint(p, limits=ImportLimits(max_pickle_ops=5000))


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
def test_max_bytes_is_a_total_with_an_exact_boundary(tmp_path: Path, legacy: bool) -> None:
    """Two 16 KiB tensors: 32 KiB in all passes max_bytes=32 KiB and is refused at 32 KiB − 1 (each alone fits)."""
    from maqp.weights.limits import ImportLimits

    p = tmp_path / "two.pt"
    p.write_bytes(torch_save_bytes({"a": torch.zeros(4096), "b": torch.ones(4096)}, legacy=legacy))
    limits = ImportLimits(max_bytes=32 << 10, max_pickle_bytes=1 << 20)
    got = read_checkpoint(p, limits=limits)
    assert got["b"].sum().item() == 4096.0
    with pytest.raises(WeightsError, match=r"storages declare 32 KiB .*max_bytes=32 KiB"):
        read_checkpoint(p, limits=limits.replace(max_bytes=(32 << 10) - 1))


def test_limits_validation_and_sizes() -> None:
    from maqp.errors import ConfigError
    from maqp.weights.limits import DEFAULT_LIMITS, ImportLimits, format_size, parse_size

    assert DEFAULT_LIMITS.max_bytes == 4 << 30 and DEFAULT_LIMITS.max_compression_ratio == 100
    assert parse_size("4GiB") == 4 << 30 and parse_size("500MB") == 500_000_000 and parse_size("1e6") == 10**6
    assert parse_size(" 80 kib ") == 80 << 10 and parse_size(123) == 123
    for bad in ("", "abc", "-1GB", "0", "4 parsecs"):
        with pytest.raises(ConfigError, match="--max-size"):
            parse_size(bad)
    for field in ("max_bytes", "max_pickle_ops", "max_unpickle_seconds", "max_compression_ratio"):
        with pytest.raises(ConfigError, match=field):
            ImportLimits(**{field: 0})
    with pytest.raises(ConfigError):
        ImportLimits(max_unpickle_seconds=float("nan"))
    assert format_size(4 << 30) == "4 GiB" and format_size(812) == "812 B" and format_size(3 << 19) == "1.5 MiB"


def test_extension_codes_never_touch_copyregs_process_wide_cache(tmp_path: Path) -> None:
    """EXT1 resolves through find_class each time; nothing is cached in copyreg._extension_cache (the stock
    unpicklers cache what find_class returned there, handing one load's objects to later loads)."""
    import copyreg

    copyreg.add_extension("models.net", "Net", 0x7B)
    try:
        p = tmp_path / "ext.pt"
        p.write_bytes(legacy_file(pkl(b"}" + s("model") + b"\x82\x7b)\x81s")))
        for _ in range(2):
            ck = inspect_checkpoint(p)
            assert ck.module_class == "models.net.Net" and ck.container == "model" and ck.state_dict == {}
        assert 0x7B not in copyreg._extension_cache  # type: ignore[attr-defined]
    finally:
        copyreg.remove_extension("models.net", "Net", 0x7B)
