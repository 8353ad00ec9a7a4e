"""One way to load what the safe-grasp pipeline runs: resolve a zoo spec → load the network → load a patch → check
that the patch fits those weights.

Every command that takes ``--weights`` (and ``--patch``) goes through :func:`load_network` and :func:`load_patch`,
and so does :class:`maqp.SafeGrasper`:

>>> from maqp import load_network, load_patch
>>> net = load_network("zoo:grconvnet_synth_rgbd_ch16")        # a bundled zoo model (or a .safetensors path)
>>> net.arch, net.in_channels, net.input_size
('grconvnet', 4, 224)
>>> patch = load_patch(net.zoo_patch(), net)                 # its bundled patch; refused if trained on other weights
>>> patch.size, patch.modalities
(224, 'rgbd')

A patch fits a network when its side is the network's input size, its modalities fit the input channels and — when
its sidecar records the network it was trained on — the architecture and the weights match: the file's SHA-256, the
SHA-256 of the training file it was exported from (``trained_sha256``), or the digest of its tensors
(:func:`maqp.weights.identity.weights_identity`). ``allow_other_network=True`` evaluates a transfer.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from maqp.core.patchpair import CHANNEL_MODALITIES, channels_name  # noqa: F401 - re-exported
from maqp.errors import WeightsError

if TYPE_CHECKING:  # pragma: no cover
    from maqp.models import GraspModel
    from maqp.patch import PatchPair

__all__ = ["LoadedNetwork", "load_network", "load_patch", "check_patch_fits", "channels_name", "CHANNEL_MODALITIES"]

@dataclass
class LoadedNetwork:
    """A grasp network with where it came from.

    Attributes:
        model: the network (eval mode, float32, on the CPU as loaded).
        path: the weight file (``zoo:NAME`` resolved to the bundled / on-demand file).
        spec: the weights as given (``'zoo:NAME'`` or a path).
        zoo_name: the zoo model's name when ``spec`` was ``zoo:NAME``, else None.
    """

    model: GraspModel
    path: Path
    spec: str
    zoo_name: str | None = None

    @property
    def arch(self) -> str:
        return str(self.model.config.name)

    @property
    def in_channels(self) -> int:
        return int(self.model.config.in_channels)

    @property
    def input_size(self) -> int:
        return int(self.model.config.input_size)

    @property
    def modalities(self) -> str:
        """``'rgbd'``, ``'depth'`` or ``'rgb'`` (:func:`channels_name`)."""
        return channels_name(self.in_channels)

    @cached_property
    def identity(self) -> dict[str, Any]:
        """``weights_sha256``, ``trained_sha256`` and ``weights_tensor_sha256`` of the file (computed once, on first
        use: :func:`maqp.weights.identity.weights_identity`)."""
        from maqp.weights.identity import weights_identity

        return weights_identity(self.path, self.model)

    def zoo_patch(self) -> Path | None:
        """The bundled patch of this zoo model (:func:`maqp.zoo.zoo_patch_path`), None for a non-zoo network or a
        zoo model without a patch."""
        if self.zoo_name is None:
            return None
        from maqp.zoo import zoo_patch_path

        return zoo_patch_path(self.zoo_name)


def load_network(weights: str | os.PathLike[str], *, arch: str | None = None, what: str = "--weights") -> LoadedNetwork:
    """Load the network of ``weights``: a ``.safetensors`` file (with its JSON sidecar) or ``'zoo:NAME'``.

    ``arch`` overrides the architecture of the sidecar (:func:`maqp.weights.load_model`). ``what`` names the
    argument in errors. Raises ConfigError for an unknown zoo name, WeightsError for a missing or unloadable file
    (the message names it).

    >>> net = load_network("zoo:ggcnn2_synth_rgbd")
    >>> net.zoo_name, net.path.name, net.modalities
    ('ggcnn2_synth_rgbd', 'ggcnn2_synth_rgbd.safetensors', 'rgbd')
    """
    from maqp.weights import load_model
    from maqp.zoo import ZOO_PREFIX, resolve_zoo_spec

    spec = os.fspath(weights)
    path = resolve_zoo_spec(spec)  # 'zoo:NAME' → the bundled / on-demand file
    if not path.is_file():
        raise WeightsError(f"{what}: no such file {path}")
    model = load_model(path, arch=arch)
    zoo_name = spec[len(ZOO_PREFIX):] if spec.startswith(ZOO_PREFIX) else None
    return LoadedNetwork(model, path, spec, zoo_name)


def check_patch_fits(patch: PatchPair, network: LoadedNetwork, *, input_size: int | None = None,
                     allow_other_network: bool = False, source: str = "patch") -> None:
    """ConfigError (naming ``source``) unless ``patch`` fits ``network`` run at ``input_size`` (default: its own)
    — module docstring; :func:`maqp.patch.check_patch_for_network` does the comparison."""
    from maqp.patch import check_patch_for_network

    ident = None if allow_other_network else network.identity
    check_patch_for_network(patch, int(input_size or network.input_size), network.in_channels, arch=network.arch,
                            weights_sha256=None if ident is None else ident["weights_sha256"],
                            allow_other_network=allow_other_network, source=source, weights_identity=ident)


def load_patch(path: str | os.PathLike[str], network: LoadedNetwork | None = None, *, input_size: int | None = None,
               allow_other_network: bool = False, source: str | None = None) -> PatchPair:
    """Load a patch pair (a folder with ``patch.safetensors`` or a ``.safetensors`` file,
    :func:`maqp.patch.load_patch`) and, given ``network``, check that it fits (:func:`check_patch_fits`).

    >>> p = load_patch(load_network("zoo:ggcnn2_synth_rgbd").zoo_patch())
    >>> p.size
    300
    """
    from maqp.patch import load_patch as _load_patch

    if path is None:
        raise WeightsError(f"{source or 'patch'}: no patch given")
    patch = _load_patch(path)
    if network is not None:
        check_patch_fits(patch, network, input_size=input_size, allow_other_network=allow_other_network,
                         source=source or str(path))
    return patch
