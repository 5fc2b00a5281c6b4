"""``ctl-train export``: a stage checkpoint's ensemble T as one ONNX graph, for a robot's runtime.

The graph takes ``phi`` (N x phi columns) and ``v`` (N x velocity inputs), float32, in the
checkpoint's column order (any N), z-scores them with the stage-1 constants, runs the M members
as batched matrix products (the weights' leading member axis, as :class:`VectorEnsemble`) and
writes ``mean``, ``var_ale`` and ``var_epi`` (N x label columns, label units): the numbers of
``ctl-train predict`` (:func:`ctl_data.train.evaluate.predict_file`), ``var_epi`` the population
variance (1/M) of the members' means as :func:`ctl_data.train.ensemble.ensemble_moments`.

The graph is built node by node with ``onnx.helper`` rather than traced by ``torch.onnx.export``:
in torch 2.13 the default (dynamo) exporter needs ``onnxscript``, a further dependency, and the
TorchScript one (``dynamo=False``) is deprecated since torch 2.9. The ensemble is nine kinds of
node; ``tests/train/test_export.py`` holds the graph to the torch model on a dataset's rows.
The checkpoint's meta (columns and their order, units, tau, velocity limits, provenance) goes
into the model's ``metadata_props`` under ``ctl.*`` keys, JSON-encoded.

``onnx`` is an optional dependency (``pip install 'ctl[export]'``); ``onnxruntime`` only checks
and measures the exported file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ctl_data import __version__
from ctl_data.atomic import atomic_path, file_sha256
from ctl_data.errors import ConfigError, OutputError
from ctl_data.layout import STATE_INPUT_LIMITS
from ctl_data.train.checkpoints import T_FILE, StageCheckpoint, load_stage

if TYPE_CHECKING:
    from types import ModuleType

    from onnx import ModelProto

#: Export formats ``ctl-train export --format`` knows.
FORMATS = ("onnx",)
#: The ONNX opset the graph is written in (13..17 have every node it uses with attributes of
#: the same meaning; 17 is what ONNX Runtime 1.14 and newer, e.g. JetPack 5's, run).
OPSET = 17
#: Inputs and outputs of the graph, in order.
INPUTS = ("phi", "v")
OUTPUTS = ("mean", "var_ale", "var_epi")
#: Units of the velocity inputs, by the robot limit that bounds them.
_LIMIT_UNITS = {"v_limits": "m/s", "w_limits": "rad/s"}


def _onnx() -> ModuleType:
    """The ``onnx`` module, or one error line saying how to install it."""
    try:
        import onnx
    except ImportError:
        raise ConfigError("--format onnx needs the onnx package: pip install 'ctl[export]' "
                          "(or pip install onnx==1.24.0)") from None
    return onnx


def column_units(ck: StageCheckpoint) -> dict[str, str]:
    """The unit of every input and output column of the checkpoint (``schemas/samples.json``)."""
    cols = ck.columns
    units = {c: "layer value (contacts.layers)" for c in cols["phi_columns"]}
    units |= {c: _LIMIT_UNITS.get(STATE_INPUT_LIMITS.get(c, ""), "as in the samples")
              for c in cols["v_columns"]}
    units |= {c: "1 (traction: achieved / commanded)" for c in cols["label_columns"]}
    return units


def model_metadata(ck: StageCheckpoint) -> dict[str, str]:
    """``metadata_props`` of the exported model: what a runtime needs to feed it and to read
    its outputs, each value a JSON text."""
    meta, cols = ck.meta, ck.columns
    y_std = [float(s) for s in ck.norm.y_std]
    props: dict[str, Any] = {
        "ctl.software_version": __version__,
        "ctl.inputs": {"phi": cols["phi_columns"], "v": cols["v_columns"]},
        "ctl.outputs": {o: cols["label_columns"] for o in OUTPUTS},
        "ctl.units": column_units(ck),
        "ctl.output_units": {"mean": "label units", "var_ale": "label units squared",
                             "var_epi": "label units squared"},
        "ctl.variance": "var_ale: mean over members of their variances; var_epi: population "
                        "variance (1/M) of the members' means; total = var_ale + var_epi",
        "ctl.members": int(ck.ensemble.members),
        "ctl.tau": float(ck.config.method.tau),
        "ctl.tau_rule": "unfamiliar where max over outputs of (var_ale + var_epi) / y_std^2 "
                        ">= tau (z-scored units of the first stage)",
        "ctl.y_std": y_std,
        "ctl.velocity_limits": {"columns": cols["v_columns"],
                                "low": meta["velocity_limits"]["low"],
                                "high": meta["velocity_limits"]["high"]},
        "ctl.method": meta["method"], "ctl.seed": meta["seed"], "ctl.stage": meta["stage"],
        "ctl.env": meta["env"], "ctl.normalised_at": meta["normalised_at"],
        "ctl.label_timing": ck.config.label_timing,
        "ctl.weights_sha256": meta["files"][T_FILE],
    }
    return {k: json.dumps(v) for k, v in props.items()}


def ensemble_graph(ck: StageCheckpoint, opset: int = OPSET) -> ModelProto:
    """The checkpoint's ensemble, its z-scoring and de-normalisation as an ONNX model (see the
    module docstring), checked by ``onnx.checker``."""
    onnx = _onnx()
    from onnx import TensorProto, helper, numpy_helper

    ens, norm, cols = ck.ensemble, ck.norm, ck.columns
    n_phi, n_v, n_out = len(cols["phi_columns"]), len(cols["v_columns"]), len(cols["label_columns"])
    inits: list[Any] = []
    nodes: list[Any] = []

    def const(name: str, value: np.ndarray, dtype: type = np.float32) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value, dtype), name))
        return name

    def node(op: str, ins: list[str], out: str, **attrs: Any) -> str:
        nodes.append(helper.make_node(op, ins, [out], name=out, **attrs))
        return out

    def layer(h: str, w: Any, b: Any, name: str) -> str:
        # (1 or M, N, fan_in) @ (M, fan_in, fan_out) + (M, 1, fan_out): torch.baddbmm's sum
        wn = const(f"{name}.weight", w.detach().numpy())
        bn = const(f"{name}.bias", b.detach().numpy())
        return node("Add", [node("MatMul", [h, wn], f"{name}.matmul"), bn], f"{name}.out")

    x = node("Concat", ["phi", "v"], "x", axis=1)
    xz = node("Div", [node("Sub", [x, const("x_mean", norm.x_mean)], "x_centred"),
                      const("x_std", norm.x_std)], "x_z")
    # (N, D) -> (1, N, D): every member reads the same rows (axes an input since opset 13)
    h = node("Unsqueeze", [xz, const("axes0", np.zeros(1), np.int64)], "x_members")
    for i, (w, b) in enumerate(zip(ens.weights, ens.biases, strict=True)):
        h = node("LeakyRelu", [layer(h, w, b, f"hidden{i}")], f"hidden{i}.act",
                 alpha=float(ens.negative_slope))
    mu_m = layer(h, ens.w_mu, ens.b_mu, "mu_head")
    z = layer(h, ens.w_var, ens.b_var, "var_head")
    # softplus as ctl's: relu(z) + log(1 + exp(-|z|)), no overflow for a large z
    neg_abs = node("Neg", [node("Abs", [z], "var_abs")], "var_negabs")
    log1p = node("Log", [node("Add", [node("Exp", [neg_abs], "var_exp"),
                                      const("one", np.ones(1))], "var_1p")], "var_log1p")
    sp = node("Add", [node("Relu", [z], "var_relu"), log1p], "var_softplus")
    s2_m = node("Add", [sp, const("min_variance", np.full(1, ens.min_variance))], "s2_members")
    mu_k = node("ReduceMean", [mu_m], "mu_z_keep", axes=[0], keepdims=1)
    dev = node("Sub", [mu_m, mu_k], "mu_dev")
    epi = node("ReduceMean", [node("Mul", [dev, dev], "mu_dev2")], "var_epi_z", axes=[0],
               keepdims=0)
    mu = node("ReduceMean", [mu_m], "mean_z", axes=[0], keepdims=0)
    ale = node("ReduceMean", [s2_m], "var_ale_z", axes=[0], keepdims=0)
    y_std, y_mean = const("y_std", norm.y_std), const("y_mean", norm.y_mean)
    y_var = const("y_var", norm.y_std ** 2)  # float32 squares, as predict_file's
    node("Add", [node("Mul", [mu, y_std], "mean_scaled"), y_mean], "mean")
    node("Mul", [ale, y_var], "var_ale")
    node("Mul", [epi, y_var], "var_epi")

    def io(name: str, width: int) -> Any:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", width])

    graph = helper.make_graph(nodes, "ctl_traversability_ensemble",
                              [io("phi", n_phi), io("v", n_v)],
                              [io(o, n_out) for o in OUTPUTS], inits)
    model = helper.make_model(graph, producer_name="ctl", producer_version=__version__,
                              opset_imports=[helper.make_opsetid("", opset)],
                              doc_string=f"ctl traversability ensemble ({ens.members} members) "
                              f"of {ck.meta['method']} seed {ck.meta['seed']} stage "
                              f"{ck.meta['stage']} {ck.meta['env']}")
    model.ir_version = min(model.ir_version, 8)  # what older runtimes read with opset 17
    helper.set_model_props(model, model_metadata(ck))
    onnx.checker.check_model(model, full_check=True)
    return model


def export_checkpoint(checkpoint: str | Path, out: str | Path, fmt: str = "onnx") -> Path:
    """Write the checkpoint's ensemble as ``fmt`` to ``out`` (atomically; replaced if it exists).

    Args:
        checkpoint: a stage checkpoint folder (``runs/ID/METHOD/seed-S/stage-I-NAME``).
        out: the file to write, e.g. ``model.onnx``.
        fmt: one of :data:`FORMATS`.

    Returns:
        ``out``.

    Raises:
        ConfigError: an unknown format, or the onnx package is not installed.
        OutputError: ``out`` is a folder.
        CheckpointError: the checkpoint cannot be read (:func:`load_stage`).
    """
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    dest = Path(out)
    if dest.is_dir():
        raise OutputError(f"--out {out}: is a folder; give the .onnx file to write")
    onnx = _onnx()
    model = ensemble_graph(load_stage(checkpoint))
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest) as tmp:
        onnx.save_model(model, str(tmp))
    return dest


def exported_sha256(path: str | Path) -> str:
    """The sha256 of an exported file (printed by the command, for a robot's deployment log)."""
    return file_sha256(Path(path))
