"""onnxruntime sessions for the pipeline's models: providers with a logged fallback, metadata.

Every ONNX model the pipeline runs (YOLO, SAM encoder / decoder) is opened here.
Execution providers come from config as short names (``tensorrt``, ``cuda``, ``cpu``)
or onnxruntime's own (``TensorrtExecutionProvider``, ...); those this onnxruntime
build does not offer are skipped with a warning naming what is available, and the
CPU provider always ends the list, so a config written for a Jetson still runs on a
laptop. Model metadata (Ultralytics writes ``names``, ``imgsz``, ``stride``, ``task``
into ``metadata_props``) is parsed once into plain Python values.
"""

from __future__ import annotations

import ast
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: short provider names accepted in config
PROVIDER_ALIASES = {
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
}


class ModelError(ValueError):
    """A model file that cannot be used: missing, unreadable, or with inputs / outputs
    that do not fit the runner (the message says what was expected and what was found)."""


def resolve_providers(requested: Sequence[str], available: Sequence[str] | None = None) -> list[str]:
    """onnxruntime provider names for ``requested`` (short or full names), in order,
    keeping only those in ``available`` (default: this build's), CPU always last.

    Unknown names raise :class:`ModelError`; known but unavailable ones are logged and
    skipped.
    """
    import onnxruntime as ort

    available = list(available if available is not None else ort.get_available_providers())
    out: list[str] = []
    for name in requested:
        full = PROVIDER_ALIASES.get(name.lower(), name)
        if not full.endswith("ExecutionProvider"):
            raise ModelError(
                f"providers: unknown execution provider {name!r} (use {', '.join(PROVIDER_ALIASES)} "
                "or an onnxruntime provider name)"
            )
        if full not in available:
            log.warning(
                "execution provider %s is not available here (available: %s); skipping it",
                full,
                ", ".join(available),
            )
            continue
        if full not in out:
            out.append(full)
    if "CPUExecutionProvider" not in out:
        out.append("CPUExecutionProvider")
    return out


def parse_metadata(props: dict[str, str]) -> dict[str, Any]:
    """Model metadata with Python-literal values parsed (``names`` -> dict, ``imgsz`` ->
    list, numbers); values that are not literals stay strings."""
    out: dict[str, Any] = {}
    for k, v in props.items():
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def class_names_from_metadata(meta: dict[str, Any]) -> list[str] | None:
    """Class names in index order from ``names`` metadata (a dict ``{index: name}`` or a
    list), or None when the model has none."""
    names = meta.get("names")
    if isinstance(names, dict) and names:
        try:
            return [str(names[k]) for k in sorted(names, key=int)]
        except (TypeError, ValueError):
            return None
    if isinstance(names, (list, tuple)) and names:
        return [str(n) for n in names]
    return None


@dataclass(frozen=True)
class TensorInfo:
    """Name, shape (ints, or str / None for dynamic axes) and element type of one tensor."""

    name: str
    shape: tuple[int | str | None, ...]
    type: str


@dataclass
class OnnxModel:
    """An onnxruntime session with its inputs, outputs, metadata and providers."""

    path: Path
    session: Any
    inputs: list[TensorInfo]
    outputs: list[TensorInfo]
    metadata: dict[str, Any] = field(default_factory=dict)
    providers: list[str] = field(default_factory=list)

    def run(self, feeds: dict[str, np.ndarray], outputs: Sequence[str] | None = None) -> list[np.ndarray]:
        """Run the session; ``outputs`` None returns every output in model order."""
        return self.session.run(list(outputs) if outputs else None, feeds)

    def describe_io(self) -> str:
        """``inputs a[1,3,640,640], outputs b[1,116,8400], ...`` for error messages."""

        def fmt(ts: list[TensorInfo]) -> str:
            return ", ".join(f"{t.name}[{','.join(str(d) for d in t.shape)}]" for t in ts) or "none"

        return f"inputs {fmt(self.inputs)}; outputs {fmt(self.outputs)}"


def open_model(path: str | os.PathLike, providers: Sequence[str] = ("cpu",), threads: int = 0) -> OnnxModel:
    """Open ``path`` with onnxruntime on the first usable of ``providers``.

    ``threads`` > 0 sets the intra-op thread count (0: onnxruntime's default). A
    provider that fails to initialise (a CUDA build without the driver, TensorRT
    without its libraries) falls back to the CPU with a warning.
    """
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise ModelError(f"model: no ONNX file at {p}")
    opts = ort.SessionOptions()
    if threads > 0:
        opts.intra_op_num_threads = threads
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    wanted = resolve_providers(providers)
    try:
        session = ort.InferenceSession(str(p), sess_options=opts, providers=wanted)
    except Exception as e:  # onnxruntime raises its own types; a bad file and a bad EP look alike
        if wanted == ["CPUExecutionProvider"]:
            raise ModelError(f"model: onnxruntime cannot load {p}: {e}") from e
        log.warning("could not create a session on %s (%s); falling back to the CPU", wanted[0], e)
        try:
            session = ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e2:
            raise ModelError(f"model: onnxruntime cannot load {p}: {e2}") from e2
    used = session.get_providers()
    if used and wanted and used[0] != wanted[0]:
        log.warning("model %s runs on %s, not the requested %s", p.name, used[0], wanted[0])
    log.info("model %s on %s", p.name, ", ".join(used))

    def info(ts: Any) -> list[TensorInfo]:
        return [
            TensorInfo(t.name, tuple(d if isinstance(d, int) else d for d in t.shape), t.type) for t in ts
        ]

    meta = parse_metadata(dict(session.get_modelmeta().custom_metadata_map))
    return OnnxModel(p, session, info(session.get_inputs()), info(session.get_outputs()), meta, list(used))
