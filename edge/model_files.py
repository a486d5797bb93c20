"""The exported model files as the edge reads them: names, format version, metadata, manifest.

``lif export`` (in ``export/``) writes these files; the drone only reads them, so the
format facts live here, on the torch-free side, and the exporter imports them.

Metadata (``metadata_props``): ``lif_version`` is plain text (:data:`LIF_FORMAT_VERSION`);
every other key holds JSON (see :mod:`export.onnx_export` for the list).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from lifcore.errors import LifError

# 2: the encoder samples a camera atlas (sample_grid in slots, sample_count)
# 3: 9 regression channels (yaw axis + direction bin), the fusion's BoBEV layout in its metadata
LIF_FORMAT_VERSION = "3"
ENCODER_FILE = "encoder.onnx"
SHIPPED_MODELS = Path(__file__).resolve().parent / "models" / "default"  # `lif export` of the shipped weights
MANIFEST_FILE = "manifest.json"

ENCODER_INPUTS = ("images", "sample_grid", "sample_count")
ENCODER_OUTPUTS = ("bev_feat", "heatmap", "reg", "det2d_heat", "det2d_reg")
FUSION_INPUTS = ("bev_feat", "vpe_map", "bobev")
FUSION_OUTPUTS = ("heatmap", "reg")


class ModelFileError(LifError, ValueError):
    """A model file that is missing, unreadable or not a LIF export of the format this code reads."""


def fusion_file(variant: str) -> str:
    """File name of a fusion variant's model (``fusion_full.onnx``, ...)."""
    return f"fusion_{variant}.onnx"


def int8_file(name: str) -> str:
    """``encoder.onnx`` -> ``encoder_int8.onnx``."""
    return name.removesuffix(".onnx") + "_int8.onnx"


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The LIF metadata of an exported model.

    Raises ModelFileError naming the file for a missing or unreadable file, a model without
    ``lif_version``, or a format version this code does not read.
    """
    import onnx

    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"model file not found: {p}")
    try:
        model = onnx.load(str(p), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError and others for a file that is not a model
        raise ModelFileError(f"{p} is not a readable ONNX model ({type(exc).__name__}: {exc})") from None
    props = {q.key: q.value for q in model.metadata_props}
    version = props.get("lif_version")
    if version is None:
        raise ModelFileError(f"{p} has no lif_version in its metadata: not a lif export model")
    if version != LIF_FORMAT_VERSION:
        raise ModelFileError(f"{p} is LIF model format {version!r}; this code reads {LIF_FORMAT_VERSION!r} "
                             "(re-export it with this version's `lif export`)")
    out: dict[str, Any] = {}
    for key, text in props.items():
        try:
            out[key] = text if key == "lif_version" else json.loads(text)
        except json.JSONDecodeError:
            raise ModelFileError(f"{p}: metadata {key!r} is not JSON: {text[:80]!r}") from None
    return out


def sha256_of(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
