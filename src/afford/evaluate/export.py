"""Export a trained run to ONNX and check it against PyTorch with onnxruntime.

The exported graph is the model followed by its decoding, so its outputs are in
LABEL UNITS, one output per name: ``heading_angle`` degrees in (-180, 180],
``distance_to_intersection`` metres, ``num_lanes`` int64 1..3 and
``num_lanes_proba`` ``(N, 3)``, binary tasks the probability of class 1. The
input ``image`` is float32 ``(N, 3, S, S)`` RGB in [0, 1] at the model's input
size ``S``; the batch axis is dynamic. The same facts are stored in the file's
metadata (``afford_*`` keys), with the run's training config as JSON.

The legacy TorchScript exporter (``dynamo=False``) is used: the dynamo exporter
needs ``onnxscript``, which is not a dependency here.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from afford._errors import InputError
from afford._io import atomic_path, check_out_file, file_above

MIN_OPSET = 17


def _wrap(model: Any):
    import torch

    class LabelUnits(torch.nn.Module):
        """``model`` then ``model.decode``: raw images in [0, 1] -> predictions in label units (a tuple)."""

        def __init__(self, inner: torch.nn.Module, names: list[str]):
            super().__init__()
            self.inner = inner
            self.names = names

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
            out = self.inner.decode(self.inner(x))
            return tuple(out[k] for k in self.names)

    return LabelUnits


def _register_symbolics(opset: int) -> None:
    """Teach the legacy exporter the few ops of the heads' decoding it lacks (``rad2deg``)."""
    import math

    import torch

    def rad2deg(g, x):
        return g.op("Mul", x, g.op("Constant", value_t=torch.tensor(180.0 / math.pi, dtype=torch.float32)))

    torch.onnx.register_custom_op_symbolic("aten::rad2deg", rad2deg, opset)


def max_opset() -> int:
    """The highest opset the installed PyTorch exporter can write."""
    try:
        from torch.onnx import _constants

        return int(_constants.ONNX_MAX_OPSET)
    except (ImportError, AttributeError):  # a private module: newer PyTorch may move it
        return 10**6


def check_export_args(path: str | Path, *, opset: int = MIN_OPSET, tolerance: float = 1e-3,
                      run_dir: str | Path | None = None) -> None:
    """Raise :class:`InputError` for an opset outside ``[17, max_opset()]``, a tolerance that is not a
    number >= 0, or an output path that cannot become a file (an existing folder, or below a file, or
    not ``.onnx``, or a file of ``run_dir``: its checkpoint would be written over); cheap, so callers
    check before loading a run."""
    if not tolerance >= 0:  # also NaN
        raise InputError(f"tolerance must be >= 0, got {tolerance:g}")
    top = max_opset()
    if not MIN_OPSET <= opset <= top:
        raise InputError(f"opset must be between {MIN_OPSET} and {top} (this PyTorch's exporter), got {opset}")
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder; give the .onnx file to write", path=path)
    if (blocker := file_above(path)) is not None:
        raise InputError(f"cannot write below {blocker}: it is a file, not a folder", path=path)
    if path.suffix.lower() != ".onnx":
        raise InputError("the ONNX file's name must end in .onnx", path=path)
    run_files = [] if run_dir is None else [p for p in Path(run_dir).iterdir() if p.is_file()]
    check_out_file(path, option="--onnx", give="the .onnx file to write", inputs=run_files)


def _max_diff(name: str, a: np.ndarray, b: np.ndarray) -> float:
    """Largest absolute difference; ``inf`` where only one side is NaN (equal values, infinities too, agree)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    with np.errstate(invalid="ignore"):
        if name == "heading_angle":
            d = np.abs((a - b + 180.0) % 360.0 - 180.0)  # on the circle: 180 and -180 agree
        else:
            d = np.abs(a - b)
    d = np.where((a == b) | (np.isnan(a) & np.isnan(b)), 0.0, d)
    d = np.where(np.isnan(d), np.inf, d)  # NaN on one side only, or inf against a finite value
    return float(d.max()) if d.size else 0.0


def export_onnx(
    run: Any, path: str | Path, *, opset: int = MIN_OPSET, tolerance: float = 1e-3, n_check: int = 3, seed: int = 0
) -> dict[str, Any]:
    """Write ``run``'s model as ONNX to ``path`` (atomically) after checking it with onnxruntime.

    Parameters
    ----------
    run
        A loaded run (``afford.train.load_run``): ``.model`` with ``decode``, ``.tasks``, ``.config``.
    path
        Output ``.onnx`` file; written only when the check passes.
    opset
        ONNX opset, at least 17.
    tolerance
        Largest allowed absolute difference between onnxruntime and PyTorch on any
        output, in label units (degrees on the circle, metres, probabilities).
    n_check
        Random images in the check batch, at least 2: the graph is traced on one image, so only a
        larger batch checks the dynamic batch axis (a batch of 1 is checked too).

    Returns
    -------
    dict
        ``input``, ``outputs``, ``max_abs_diff`` (overall) and ``per_output``, ``n_checked``, ``opset``.

    Raises
    ------
    InputError
        For an opset outside ``[17, max_opset()]``, ``n_check`` below 2, a ``path`` that is a folder, or when the outputs
        differ by more than ``tolerance`` (a NaN on one side only counts as an infinite difference).
    """
    import onnx
    import onnxruntime as ort
    import torch

    from afford import __version__

    check_export_args(path, opset=opset, tolerance=tolerance)
    if n_check < 2:
        raise InputError(f"n_check must be >= 2 (a batch of 1 leaves the dynamic batch axis unchecked), got {n_check}")
    model = run.model.eval()
    size = int(model.input_size)
    rng = np.random.default_rng(seed)
    probe = torch.from_numpy(rng.random((n_check, 3, size, size), dtype=np.float32))
    with torch.no_grad():
        names = list(model.decode(model(probe[:1])).keys())
    wrapper = _wrap(model)(model, names).eval()
    _register_symbolics(opset)
    with atomic_path(path) as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # the legacy exporter announces its own deprecation
            torch.onnx.export(
                wrapper, (probe[:1],), str(tmp), dynamo=False, opset_version=opset, input_names=["image"],
                output_names=names, dynamic_axes={"image": {0: "batch"}, **{n: {0: "batch"} for n in names}},
            )  # fmt: skip
        proto = onnx.load(str(tmp))
        meta = {
            "afford_version": __version__,
            "afford_tasks": ",".join(run.tasks),
            "afford_input": f"image: float32 (N, 3, {size}, {size}) RGB in [0, 1]",
            "afford_outputs": "heading_angle deg (-180,180]; distance_to_intersection m; num_lanes int64 1..3; "
            "num_lanes_proba (N,3); binary tasks P(class 1)",
            "afford_train_config": json.dumps(_config_dict(run.config), sort_keys=True, default=str),
        }
        for k, v in meta.items():
            proto.metadata_props.add(key=k, value=v)
        onnx.checker.check_model(proto)
        onnx.save(proto, str(tmp))
        session = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        per_output = dict.fromkeys(names, 0.0)
        for batch in (probe, probe[:1]):
            with torch.no_grad():
                ref = [t.numpy() for t in wrapper(batch)]
            got = session.run(names, {"image": batch.numpy()})
            for name, a, b in zip(names, got, ref, strict=True):
                if a.shape != b.shape:
                    raise InputError(f"ONNX output {name!r} has shape {a.shape}, PyTorch {b.shape}", path=path)
                per_output[name] = max(per_output[name], _max_diff(name, a, b))
        worst = max(per_output.values())
        if worst > tolerance:
            raise InputError(
                f"onnxruntime differs from PyTorch by {worst:.3g} (> tolerance {tolerance:g}) on "
                f"{max(per_output, key=per_output.get)}; nothing written", path=path,
            )  # fmt: skip
    return {
        "input": f"image float32 (N, 3, {size}, {size})",
        "outputs": names,
        "max_abs_diff": worst,
        "per_output": per_output,
        "n_checked": n_check + 1,
        "opset": opset,
    }


def _config_dict(config: Any) -> Any:
    import dataclasses

    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    return config
