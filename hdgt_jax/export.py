"""The batch inference of a trained run as a self-contained program (``jax.export``).

  python -m hdgt_jax.commands.export --workdir W --out DIR [--batch-size B] [--checkpoint C]
      [--platforms cpu,cuda]

writes into DIR:

* ``predict.jaxexport``: the serialised StableHLO of ``program(params, inputs) -> outputs``
  for a fixed batch size B and the run's padding (``jax.export``, one program per listed
  platform). ``params`` is a flat dict ``{"agent_encoder/...": array}``, ``inputs`` a flat
  dict of the model inputs of a ``Batch`` (``cache.records.graph_to_arrays`` names, e.g.
  ``agent_hist``, ``edges/lane2agent/pose``; labels and bookkeeping fields are not inputs),
  ``outputs`` ``{"trajectories", "probabilities", "target_mask"}`` as in ``Prediction``.
* ``params.npz``: the checkpoint's parameters, saved beside the program rather than baked in
  as constants, so the program stays small and another checkpoint of the same run can be
  swapped in.
* ``signature.json``: every input, parameter and output (name, shape, dtype), the graph
  config (padding sizes, in-edge caps), dt, history / future lengths, K, B, the run and the
  jax version that wrote it.

``load(DIR)`` runs it without the model code: it needs jax and numpy, and ``hdgt_jax.scene``
/ ``hdgt_jax.data`` to turn scenes into inputs, never ``hdgt_jax.model``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hdgt_jax import files, host_memory
from hdgt_jax.batch import Batch, Prediction, SceneGraph, collate
from hdgt_jax.data.cache import records
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.scene import Scene

FORMAT_VERSION = 2  # 2: SHA-256 of the program, the parameters and the signature
PROGRAM_FILE = "predict.jaxexport"
PARAMS_FILE = "params.npz"
SIGNATURE_FILE = "signature.json"
OUTPUTS = ("trajectories", "probabilities", "target_mask")
# Batch fields the model never reads (``model.inputs.NOT_INPUTS``: labels and bookkeeping); the
# program fills them with zeros, so callers need not give them.
NOT_FED = (
    "agent_future",
    "agent_future_mask",
    "agent_future_state",
    "agent_id",
    "scene_index",
    "scene_origin",
)


# ----------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------


def export(predictor: Any, out_dir: str, *, platforms: Sequence[str] | None = None) -> dict:
    """Writes the program, parameters and signature of a ``hdgt_jax.Predictor`` (its batch
    size) into ``out_dir``; returns the signature."""
    if os.path.isdir(out_dir):  # replaced as a whole below: only an export may stand there
        others = sorted(set(os.listdir(out_dir)) - {PROGRAM_FILE, PARAMS_FILE, SIGNATURE_FILE})
        if others:
            raise ValueError(
                f"{out_dir}: not an export directory (it holds {others[:5]}); export into a "
                "new or empty directory, or one a previous export wrote"
            )
    elif os.path.exists(out_dir):
        raise ValueError(f"{out_dir}: exists and is not a directory")
    template = records.graph_to_arrays(predictor.example_batch())
    inputs = {k: v for k, v in template.items() if _is_input(k)}
    params = flatten_params(jax.device_get(predictor.params))
    from hdgt_jax import inference  # here: ``load`` runs without the model code

    # The model's function itself, not the jitted predict_fn: a jit inside the exported
    # program may not carry compiler options (the CPU's classic emitters), and the program
    # is compiled again where it is loaded.
    program = _program(inference.predict_function(predictor.model), template)
    platforms = tuple(platforms or (jax.export.default_export_platform(),))
    exported = jax.export.export(program, platforms=platforms)(_specs(params), _specs(inputs))
    outputs = jax.tree.unflatten(exported.out_tree, exported.out_avals)
    signature = {
        "format": FORMAT_VERSION,
        "jax_version": jax.__version__,
        "platforms": list(exported.platforms),
        "calling_convention_version": exported.calling_convention_version,
        "batch_size": predictor.batch_size,
        "dt": predictor.dt,
        "num_history": predictor.num_history,
        "num_future": predictor.num_future,
        "num_modes": predictor.num_modes,
        "graph_config": dataclasses.asdict(predictor.graph_config),
        "inputs": _describe(inputs),
        "params": _describe(params),
        "outputs": [
            {"name": k, "shape": list(outputs[k].shape), "dtype": str(outputs[k].dtype)}
            for k in OUTPUTS
        ],
        "files": {"program": PROGRAM_FILE, "params": PARAMS_FILE},
        "run": {
            "workdir": predictor.workdir,
            "step": predictor.step,
            "model": predictor.config.model.to_dict(),
            "dataset": predictor.config.data.dataset,
        },
    }
    program_bytes = bytes(exported.serialize())
    buffer = io.BytesIO()
    np.savez(buffer, **params)
    params_bytes = buffer.getvalue()
    # Checksums: of the two files, and of the signature itself (its fields, e.g. dt, are
    # not in the program): ``load`` refuses a damaged file or a hand-edited signature.
    signature["sha256"] = {
        "program": _sha256(program_bytes),
        "params": _sha256(params_bytes),
        "signature": _signature_sha256(signature),
    }
    # The directory as a whole: a failing (re-)export leaves a previous export as it was.
    with files.atomic_directory(out_dir) as tmp:
        with open(os.path.join(tmp, PROGRAM_FILE), "wb") as f:
            f.write(program_bytes)
        with open(os.path.join(tmp, PARAMS_FILE), "wb") as f:
            f.write(params_bytes)
        with open(os.path.join(tmp, SIGNATURE_FILE), "w") as f:
            json.dump(signature, f, indent=1)
    return signature


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _signature_sha256(signature: Mapping[str, Any]) -> str:
    """Of the signature's fields other than the checksums, as canonical JSON."""
    rest = {k: v for k, v in signature.items() if k != "sha256"}
    return _sha256(json.dumps(rest, sort_keys=True).encode())


def _is_input(name: str) -> bool:
    return name not in NOT_FED and not name.startswith("num_truncated/")


def _program(predict_fn: Any, template: Mapping[str, np.ndarray]) -> Any:
    """``program(params, inputs) -> outputs`` over flat dicts, around ``predict_fn``."""

    def program(params: dict, inputs: dict) -> dict:
        arrays = {
            k: inputs[k]
            if _is_input(k)
            else jnp.zeros(v.shape, jax.dtypes.canonicalize_dtype(v.dtype))
            for k, v in template.items()
        }
        pred = predict_fn(unflatten_params(params), records.arrays_to_graph(arrays))
        return {k: getattr(pred, k) for k in OUTPUTS}

    return jax.jit(program)


def flatten_params(tree: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """``{"a": {"b": x}}`` -> ``{"a/b": x}`` (numpy)."""
    out: dict[str, np.ndarray] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(flatten_params(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = np.asarray(value)
    return out


def unflatten_params(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of ``flatten_params``."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split("/")
        node = out
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return out


def _specs(arrays: Mapping[str, np.ndarray]) -> dict[str, jax.ShapeDtypeStruct]:
    return {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in arrays.items()}


def _describe(arrays: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    return [{"name": k, "shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()]


# ----------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------


class ExportedPredictor:
    """An exported program with its parameters, callable on a batch of up to B scenes.

    ``predictor(batch)`` takes a ``Batch`` (``collate`` of ``build_graph`` results with
    ``graph_config``; ``batch_of(scenes)`` builds one) or a mapping of input arrays named as
    in ``signature["inputs"]`` (extra names are ignored), with 1..B scenes on the leading
    axis; fewer than B are padded. Returns a numpy ``Prediction`` for those scenes: the
    program's trajectories are in each scene's frame (float32); where the batch holds
    ``scene_origin`` (graphs always do) it is added on the host, which gives the dataset's
    global frame in float64.

    Attributes:
      signature: the content of ``signature.json``.
      graph_config, dt, num_history, num_future, num_modes, batch_size: from the signature.
    """

    def __init__(self, directory: str):
        path = os.path.join(directory, SIGNATURE_FILE)
        if not os.path.exists(path):
            raise ValueError(
                f"{path} does not exist: is {directory!r} a directory written by "
                "python -m hdgt_jax.commands.export?"
            )
        try:
            with open(path) as f:
                self.signature = sig = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not a readable signature ({e}); export again") from None
        if not isinstance(sig, dict) or sig.get("format") != FORMAT_VERSION:
            got = sig.get("format") if isinstance(sig, dict) else None
            raise ValueError(f"{path}: export format {got} != {FORMAT_VERSION}; export again")
        sums = sig.get("sha256", {})
        if sums.get("signature") != _signature_sha256(sig):
            raise ValueError(
                f"{path}: the signature was edited or is damaged (its checksum does not match "
                "its fields); export again"
            )
        platform = jax.export.default_export_platform()
        if platform not in sig["platforms"]:
            raise ValueError(
                f"{directory} was exported for {sig['platforms']}, this machine runs "
                f"{platform!r}: export again with --platforms {','.join(sig['platforms'])},"
                f"{platform}"
            )
        program_bytes = _checked_file(directory, sig, "program")
        try:
            exported = jax.export.deserialize(bytearray(program_bytes))
        except Exception as e:  # noqa: BLE001 (jax raises several kinds on bad bytes)
            raise ValueError(
                f"{os.path.join(directory, sig['files']['program'])}: not a readable exported "
                f"program ({type(e).__name__}); export again"
            ) from None
        with np.load(io.BytesIO(_checked_file(directory, sig, "params"))) as data:
            self._params = jax.device_put({k: data[k] for k in data.files})
        # Compiled as the library's own programs are (``host_memory.compile_options``).
        self._call = jax.jit(exported.call, compiler_options=host_memory.compile_options())
        self._inputs = {d["name"]: d for d in sig["inputs"]}
        self.batch_size = int(sig["batch_size"])
        self.dt = float(sig["dt"])
        self.num_history, self.num_future = int(sig["num_history"]), int(sig["num_future"])
        self.num_modes = int(sig["num_modes"])
        cfg = dict(sig["graph_config"])
        cfg["radius_buffer_m"] = {int(k): v for k, v in cfg["radius_buffer_m"].items()}
        self.graph_config = GraphConfig(**cfg)

    def batch_of(self, scenes: Sequence[Scene]) -> Batch:
        """The padded graphs of 1..B scenes as a batch (``graph_config``)."""
        from hdgt_jax.data.graph import build_graph

        return collate(
            [build_graph(s, self.graph_config, scene_index=i) for i, s in enumerate(scenes)]
        )

    def __call__(self, batch: Batch | Mapping[str, np.ndarray]) -> Prediction:
        arrays = records.graph_to_arrays(batch) if isinstance(batch, SceneGraph) else batch
        missing = sorted(set(self._inputs) - set(arrays))
        if missing:
            raise ValueError(f"exported program: missing inputs {missing}")
        n = int(np.shape(arrays["agent_mask"])[0])
        if not 1 <= n <= self.batch_size:
            raise ValueError(
                f"exported program: {n} scenes, expected 1..{self.batch_size} (the exported "
                "batch size; export again with --batch-size to change it)"
            )
        inputs = {name: self._input(name, np.asarray(arrays[name]), n) for name in self._inputs}
        out = {
            k: np.asarray(v)[:n]
            for k, v in jax.device_get(self._call(self._params, inputs)).items()
        }
        pred = Prediction(**out)  # the program's scene frame
        if "scene_origin" in arrays:  # -> the global frame, on the host in float64
            pred = pred.in_global_frame(arrays["scene_origin"])
        return pred

    def _input(self, name: str, value: np.ndarray, n: int) -> np.ndarray:
        spec = self._inputs[name]
        want = (self.batch_size, *spec["shape"][1:])
        if value.shape[1:] != want[1:] or str(value.dtype) != spec["dtype"]:
            raise ValueError(
                f"exported program: input {name!r} is {value.dtype} {list(value.shape)}, "
                f"expected {spec['dtype']} [n<={want[0]}, {', '.join(map(str, want[1:]))}] "
                "(build graphs with the exported graph_config)"
            )
        if n == self.batch_size:
            return value
        # Padding rows copy the first scene without its targets.
        pad = np.repeat(value[:1], self.batch_size - n, axis=0)
        if name == "agent_is_target":
            pad[:] = False
        return np.concatenate([value, pad])


def _checked_file(directory: str, sig: Mapping[str, Any], kind: str) -> bytes:
    """The bytes of the export's ``kind`` file ("program" | "params"), checked against the
    signature's SHA-256; ValueError naming the file."""
    path = os.path.join(directory, sig["files"][kind])
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the exported {kind} ({e.strerror})") from None
    if _sha256(data) != sig["sha256"][kind]:
        raise ValueError(
            f"{path}: the exported {kind} is damaged (its SHA-256 does not match the "
            "signature's); export again"
        )
    return data


def load(directory: str) -> ExportedPredictor:
    """The exported program in ``directory`` as a callable (see ``ExportedPredictor``)."""
    return ExportedPredictor(directory)
