"""``maqp weights import`` / ``maqp weights info``: convert foreign checkpoints safely, describe weight files."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any, Optional

import typer

from maqp.cli._common import MaqpError, fail, print_json


_MAX_SIZE_HELP = ("Refuse a checkpoint whose storages, or the tensors it would materialise, total more than this "
                  "(e.g. 8GiB, 500MB; default 4GiB).")


def _limits(max_size: str | None) -> Any:
    from maqp.weights.limits import ImportLimits, parse_size

    return None if max_size is None else ImportLimits(max_bytes=parse_size(max_size))


def _describe(path: Path, max_size: str | None = None) -> dict[str, Any]:
    """Summary of a maqp safetensors file (sidecar + tensor counts) or of a foreign torch checkpoint."""
    from maqp.errors import WeightsError
    from maqp.weights import count_parameters, infer_architecture, inspect_checkpoint, load_weights
    from maqp.weights.limits import one_line

    limits = _limits(max_size)
    try:
        if not path.is_file():
            raise WeightsError(f"no such file: {one_line(path)}")
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as e:
        raise WeightsError(f"cannot read {one_line(path)}: {one_line(e.strerror or e, 120)}") from None
    is_torch = head[:2] == b"PK" or head[:1] == b"\x80"
    if is_torch:
        ck = inspect_checkpoint(path, limits=limits)
        sd = ck.state_dict
        info: dict[str, Any] = {
            "file": str(path),
            "kind": f"torch checkpoint ({ck.format} format)",
            "container": ck.container or None,
            "module_class": ck.module_class,
            "module_attributes": ck.module_attributes,
            "extra_keys": ck.extra_keys,
        }
    else:
        sd, meta = load_weights(path)
        info = {"file": str(path), "kind": "safetensors", "sidecar": meta or None}
    try:
        guess: dict[str, Any] | None = infer_architecture(sd)
    except MaqpError:
        guess = None
    info.update(
        {
            "tensors": len(sd),
            "parameters": count_parameters(sd),
            "elements": int(sum(t.numel() for t in sd.values())),
            "dtypes": sorted({str(t.dtype).replace("torch.", "") for t in sd.values()}),
            "inferred": guess,
        }
    )
    return info


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="Weight files: safe import of torch checkpoints, inspection.", no_args_is_help=True)

    @sub.command("import")
    def import_cmd(
        src: Path = typer.Argument(..., help="Torch checkpoint (.pt/.pth, legacy or zip; state dict or module)."),
        arch: str = typer.Option(..., "--arch", help="Network name (ggcnn, ggcnn2, ggcnn2tc, grconvnet, fcgnet, "
                                 "seresunet) or 'auto'."),
        out: Path = typer.Option(..., "--out", help="Output FILE.safetensors (a FILE.json sidecar is written too)."),
        in_channels: Optional[int] = typer.Option(None, "--in-channels", help="Default: read off the weights."),
        channel_size: Optional[int] = typer.Option(None, "--channel-size", help="Default: read off the weights."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file and sidecar."),
        max_size: Optional[str] = typer.Option(None, "--max-size", help=_MAX_SIZE_HELP),
        as_json: bool = typer.Option(False, "--json", help="Print the sidecar as one JSON object."),
    ) -> None:
        """Convert a foreign torch checkpoint to safetensors + sidecar without executing anything it contains.

        Reading is bounded (see --max-size); an existing --out is kept unless --overwrite.
        """
        from maqp.weights import import_checkpoint, read_sidecar

        parts = ["maqp weights import", shlex.quote(str(src)), "--arch", shlex.quote(arch), "--out",
                 shlex.quote(str(out))]
        if in_channels is not None:
            parts += ["--in-channels", str(in_channels)]
        if channel_size is not None:
            parts += ["--channel-size", str(channel_size)]
        if max_size is not None:
            parts += ["--max-size", shlex.quote(max_size)]
        command = " ".join(parts)
        try:
            path = import_checkpoint(src, arch, out, in_channels=in_channels, channel_size=channel_size,
                                     command=command, overwrite=overwrite, limits=_limits(max_size))
            meta = read_sidecar(path)
        except MaqpError as e:
            fail(str(e))
        if as_json:
            print_json({"out": str(path), "sidecar": meta})
        else:
            typer.echo(
                f"wrote {path} (+ {path.with_suffix('.json').name}): {meta['arch']} in_channels={meta['in_channels']}"
                f" channel_size={meta['channel_size']} from {meta['provenance']['source_format']} checkpoint "
                f"{src} (sha256 {meta['provenance']['sha256'][:12]}…)"
            )

    @sub.command("info")
    def info_cmd(
        file: Path = typer.Argument(..., help="A .safetensors weight file or a torch checkpoint."),
        max_size: Optional[str] = typer.Option(None, "--max-size", help=_MAX_SIZE_HELP),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    ) -> None:
        """Describe a weight file: sidecar, tensor count, parameter count, recognised architecture."""
        try:
            info = _describe(file, max_size)
        except MaqpError as e:
            fail(str(e))
        if as_json:
            print_json(info)
            return
        typer.echo(f"{info['file']}: {info['kind']}")
        for key in ("container", "module_class", "module_attributes", "extra_keys"):
            if info.get(key):
                typer.echo(f"  {key}: {info[key]}")
        typer.echo(f"  tensors: {info['tensors']}  parameters: {info['parameters']:,}  elements: "
                   f"{info['elements']:,}  dtypes: {', '.join(info['dtypes'])}")
        g = info["inferred"]
        typer.echo("  recognised as: " + (f"{g['arch']} (in_channels={g.get('in_channels')}, channel_size="
                                          f"{g.get('channel_size')})" if g else "unknown architecture"))
        if "sidecar" in info:
            side = info["sidecar"]
            if side:
                typer.echo("  sidecar:")
                for line in json.dumps(side, indent=2).splitlines()[1:-1]:
                    typer.echo("  " + line)
            else:
                typer.echo("  sidecar: none")

    app.add_typer(sub, name="weights")
