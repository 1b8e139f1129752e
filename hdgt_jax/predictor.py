"""A trained run as a predictor: scenes in, K global-frame trajectories per target out.

``Predictor.from_workdir(W)`` restores what ``train.py`` saved in ``W`` (``config.json``, the
model, a checkpoint's parameters); ``predict(scenes)`` builds every scene's padded graph with
the run's graph config, runs the jitted batch inference of ``hdgt_jax.inference`` in batches
of a fixed size (the last one padded, so one compilation serves any number of scenes) and
returns one ``ScenePrediction`` per scene, in input order.

Like ``train_loop.py`` it reads the run's config (through ``run_config``); it runs on one
device.
"""

from __future__ import annotations

import collections
import dataclasses
import os
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np
import tqdm

from hdgt_jax import run_config, sharding
from hdgt_jax.batch import Batch, Prediction, SceneGraph, collate
from hdgt_jax.checkpoints import Checkpoints
from hdgt_jax.data import graph as graph_lib
from hdgt_jax.data.datasets import registry
from hdgt_jax.data.datasets import synthetic as synthetic_dataset
from hdgt_jax.enums import AgentType
from hdgt_jax.inference import make_predict_fn
from hdgt_jax.scene import Agents, Scene

# ``SceneGraph.num_truncated`` kinds that are not padding cuts: agents never observed in the
# history have no node in any padding.
_NOT_PADDING = ("agents_unobserved",)


@dataclasses.dataclass(frozen=True)
class ScenePrediction:
    """The predictions for the N target agents of one scene (global frame of the scene).

    Attributes:
      scene_id: the scene's id.
      agent_ids: int64 [N]            dataset track ids of the targets, in scene order.
      agent_types: int32 [N]          ``AgentType`` values.
      trajectories: float64 [N, K, F, 2]  positions in the dataset's global frame, m (float64:
                                      map-projection coordinates are millions of metres);
                                      modes sorted most likely first.
      probabilities: float32 [N, K]   mode probabilities (sum 1 per target), descending.
      timestamps: float64 [F]         seconds after the last observed step: (1..F) * dt.
      truncation: what graph building cut, per kind (``SceneGraph.num_truncated``: "agents",
        "lanes", "signs", one entry per edge type, "agents_unobserved"); all 0 when the
        scene fit the run's padding; for a scene predicted in parts (``target_parts``) the
        most any part cut. Scenes without targets are not built: empty.
    """

    scene_id: str
    agent_ids: np.ndarray
    agent_types: np.ndarray
    trajectories: np.ndarray
    probabilities: np.ndarray
    timestamps: np.ndarray
    truncation: Mapping[str, int]

    @property
    def num_targets(self) -> int:
        return int(self.agent_ids.shape[0])

    @property
    def truncated(self) -> bool:
        """Whether the padding cut nodes or in-edges of the scene (the far field, targets
        never); agents never observed in the history do not count."""
        return any(v for k, v in self.truncation.items() if k not in _NOT_PADDING)

    def type_names(self) -> list[str]:
        """The targets' agent types as lower-case names ("vehicle", "pedestrian", ...)."""
        return [AgentType(int(t)).name.lower() for t in self.agent_types]


class Predictor:
    """A model with its parameters and the run's graph config, ready to predict scenes.

    Build it with ``Predictor.from_workdir``; the constructor takes the pieces directly.

    Attributes:
      config: the run's configuration (``config.json``).
      graph_config: how scenes become padded graphs (sizes, in-edge caps, steps).
      dt: step length of the run's data, s.
      num_history, num_future: H and F; every scene must have exactly these.
      num_modes: K.
      batch_size: scenes per call of the jitted function (the last batch is padded).
      params: the model parameters; step: the checkpoint's training step.
      predict_fn: the jitted ``predict(params, batch) -> Prediction``
        (``hdgt_jax.inference.make_predict_fn``).
    """

    def __init__(
        self,
        config: ml_collections.ConfigDict,
        params: Any,
        *,
        batch_size: int | None = None,
        step: int | None = None,
        workdir: str = "",
    ):
        self.config = config
        self.dt, self.num_history, self.num_future = run_steps(config)
        # Every target of a scene: no bound on targets per graph (``run_config.BOUNDED_SPLIT``),
        # and a scene with more targets than agent slots is cut into parts (``target_parts``).
        self.graph_config = run_config.graph_config(
            config.data, self.num_history, self.num_future, split="predict"
        )
        self.model = run_config.eval_model(config, self.num_future)
        bound = int(config.data.get("max_targets", 0))
        self.targets_per_part = min(
            bound or self.graph_config.max_agents // 2 or 1, self.graph_config.max_agents
        )
        self.num_modes = int(config.model.num_modes)
        self.batch_size = int(batch_size or config.train.eval_batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        self.params = params
        self.step = step
        self.workdir = workdir
        self.predict_fn = make_predict_fn(self.model)
        self.timestamps = np.arange(1, self.num_future + 1) * self.dt

    @classmethod
    def from_workdir(
        cls, workdir: str, checkpoint: str | int = "latest", *, batch_size: int | None = None
    ) -> Predictor:
        """Restores the run in ``workdir``: its config, model and the parameters of
        ``checkpoint`` ("latest", "best" or a step number).

        Raises:
          ValueError: naming the path when ``workdir`` holds no run or no such checkpoint.
        """
        workdir = os.path.abspath(workdir)
        if not os.path.isdir(workdir):
            raise ValueError(f"workdir {workdir!r} does not exist: give the --workdir of train.py")
        config = run_config.load_run_config(workdir)
        directory = os.path.join(workdir, "checkpoints")
        if not os.path.isdir(directory):
            raise ValueError(
                f"{directory} does not exist: the run in {workdir!r} saved no checkpoint yet"
            )
        predictor = cls(config, None, batch_size=batch_size, workdir=workdir)
        predictor.params, predictor.step = _restore_params(predictor, directory, checkpoint)
        return predictor

    # ------------------------------------------------------------------------------------

    def build_graph(self, scene: Scene, scene_index: int = 0) -> SceneGraph | None:
        """The scene's padded graph with the run's graph config; None for a scene without
        targets. Raises ValueError naming the scene when its steps or dt differ from the
        run's, when it is invalid (``Scene.validate``), or when its targets do not fit one
        graph (``build_graphs`` cuts such a scene into parts)."""
        graphs = self.build_graphs(scene, scene_index)
        if len(graphs) > 1:
            raise ValueError(
                f"scene {scene.scene_id!r}: {int(np.sum(scene.agents.is_target))} targets do "
                f"not fit one graph of max_agents={self.graph_config.max_agents}; "
                "build_graphs gives its parts"
            )
        return graphs[0] if graphs else None

    def build_graphs(self, scene: Scene, scene_index: int = 0) -> list[SceneGraph]:
        """The scene's padded graphs: one, or with more targets than the padding's agent slots
        one per part of ``targets_per_part`` targets (``target_parts``); [] for a scene
        without targets. Raises ValueError as ``build_graph``."""
        self.check_scene(scene)
        if not np.asarray(scene.agents.is_target).any():
            return []
        parts = [scene]
        if int(np.sum(scene.agents.is_target)) > self.graph_config.max_agents:
            parts = target_parts(scene, self.targets_per_part)
        return [
            graph_lib.build_graph(part, self.graph_config, scene_index=scene_index)
            for part in parts
        ]

    def check_scene(self, scene: Scene) -> None:
        """Raises ValueError when the scene's history / future lengths or dt are not the run's."""
        steps = (scene.current_step + 1, scene.agents.num_steps - scene.current_step - 1)
        if steps != (self.num_history, self.num_future):
            raise ValueError(
                f"scene {scene.scene_id!r} has {steps[0]} history and {steps[1]} future steps, "
                f"but the model was trained on {self.num_history} history and "
                f"{self.num_future} future steps (run {self.workdir or '<in memory>'}, dataset "
                f"{self.config.data.dataset!r}); give scenes of that layout (future steps "
                "that are unknown stay in the arrays with valid=False)"
            )
        if not np.isclose(scene.dt, self.dt, rtol=0, atol=1e-6):
            raise ValueError(
                f"scene {scene.scene_id!r} has dt={scene.dt} s, but the model was trained at "
                f"dt={self.dt} s; resample the scene to the run's step length"
            )

    def predict(self, scenes: Iterable[Scene], *, progress: bool = False) -> list[ScenePrediction]:
        """One ``ScenePrediction`` per scene, in order (``[]`` for no scenes)."""
        return [p for p, _ in self.predict_with_graphs(scenes, progress=progress)]

    def predict_iter(
        self, scenes: Iterable[Scene], *, progress: bool = False
    ) -> Iterator[ScenePrediction]:
        """``predict`` as a stream: scenes are read and answered a batch at a time."""
        for prediction, _ in self.predict_with_graphs(scenes, progress=progress):
            yield prediction

    def predict_with_graphs(
        self, scenes: Iterable[Scene], *, progress: bool = False
    ) -> Iterator[tuple[ScenePrediction, SceneGraph | None]]:
        """``predict_iter`` that also yields each scene's graph (None without targets), e.g.
        to draw it. While one batch runs on the device the next one's graphs are built."""
        bar = tqdm.tqdm(
            scenes,
            desc="predict",
            unit="scene",
            disable=not progress,
            total=_length(scenes),
        )
        # Scenes with their graphs (a scene cut into parts has several) wait until every one
        # of their graphs has run; a batch holds ``batch_size`` graphs of one or more scenes.
        waiting: collections.deque[tuple[Scene, list[SceneGraph]]] = collections.deque()
        graphs: list[SceneGraph] = []  # not yet dispatched
        outputs: collections.deque = collections.deque()  # (host batch, row) per graph run
        pending = None  # the last dispatched batch, not yet read back
        for scene in bar:
            parts = self.build_graphs(scene)
            waiting.append((scene, parts))
            graphs += parts
            while len(graphs) >= self.batch_size:
                # Dispatch first: the device runs this batch while the last one is read back.
                dispatched = self._dispatch(graphs[: self.batch_size]), graphs[: self.batch_size]
                graphs = graphs[self.batch_size :]
                if pending is not None:
                    outputs.extend(_read_back(*pending))
                pending = dispatched
                yield from self._answer(waiting, outputs)
        last = (self._dispatch(graphs), graphs) if graphs else None
        for item in (pending, last):
            if item is not None:
                outputs.extend(_read_back(*item))
        yield from self._answer(waiting, outputs)
        assert not waiting and not outputs

    def example_batch(self) -> Batch:
        """A batch of ``batch_size`` placeholder scenes without targets: the shapes and dtypes
        of every input of ``predict_fn``."""
        scene = placeholder_scene(self.dt, self.num_history, self.num_future)
        graph = graph_lib.build_graph(scene, self.graph_config)
        return collate([_as_padding(graph)] * self.batch_size)

    # ------------------------------------------------------------------------------------

    def _dispatch(self, graphs: list[SceneGraph]) -> Prediction:
        graphs = graphs + [_as_padding(graphs[0])] * (self.batch_size - len(graphs))
        return self.predict_fn(self.params, collate(graphs))  # runs asynchronously

    def _answer(
        self, waiting: collections.deque, outputs: collections.deque
    ) -> Iterator[tuple[ScenePrediction, SceneGraph | None]]:
        """Answers the leading waiting scenes whose graphs have all been read back
        (``outputs`` holds one (host batch, row) per graph, in the order of ``waiting``)."""
        while waiting and len(outputs) >= len(waiting[0][1]):
            scene, parts = waiting.popleft()
            if not parts:
                yield self._empty(scene), None
                continue
            rows = [outputs.popleft() for _ in parts]
            yield self._scene_prediction(scene, parts, rows), parts[0]

    def _scene_prediction(
        self,
        scene: Scene,
        parts: list[SceneGraph],
        rows: list[tuple[Prediction, int]],
    ) -> ScenePrediction:
        """The prediction of a scene from its graphs (graph i: row ``rows[i][1]`` of the host
        batch ``rows[i][0]``), in the scene's target order."""
        targets = np.asarray(scene.agents.is_target)
        ids = np.asarray(scene.agents.ids, np.int64)[targets]
        trajectories, probabilities, truncation = [], [], {}
        for graph, (pred, row) in zip(parts, rows, strict=True):
            slots = np.flatnonzero(graph.agent_is_target)
            trajectories.append(pred.trajectories[row, slots])  # global frame (_read_back)
            probabilities.append(np.asarray(pred.probabilities[row, slots], np.float32))
            for k, v in graph.num_truncated.items():
                truncation[k] = max(truncation.get(k, 0), int(v))
        got = np.concatenate([g.agent_id[g.agent_is_target] for g in parts])
        # Targets are never dropped and keep their order: part by part, slot i is its i-th.
        assert np.array_equal(got, ids), scene.scene_id
        return ScenePrediction(
            scene_id=str(scene.scene_id),
            agent_ids=ids,
            agent_types=np.asarray(scene.agents.types, np.int32)[targets],
            trajectories=np.concatenate(trajectories),
            probabilities=np.concatenate(probabilities),
            timestamps=self.timestamps,
            truncation=truncation,
        )

    def _empty(self, scene: Scene) -> ScenePrediction:
        k, f = self.num_modes, self.num_future
        return ScenePrediction(
            scene_id=str(scene.scene_id),
            agent_ids=np.zeros(0, np.int64),
            agent_types=np.zeros(0, np.int32),
            trajectories=np.zeros((0, k, f, 2), np.float64),
            probabilities=np.zeros((0, k), np.float32),
            timestamps=self.timestamps,
            truncation={},
        )


def run_steps(config: ml_collections.ConfigDict) -> tuple[float, int, int]:
    """(dt, num_history, num_future) of a run's data source, without reading any data."""
    data = config.data
    if data.dataset == "synthetic":
        source = synthetic_dataset.SyntheticSource(
            split="test",
            num_scenes=1,
            seed=config.seed,
            preset=data.preset,
            overrides=data.synthetic.to_dict(),
        )
        return source.dt, source.num_history, source.num_future
    module = registry.dataset_module(data.dataset)
    return float(module.DT), int(module.NUM_HISTORY), int(module.NUM_FUTURE)


def placeholder_scene(dt: float, num_history: int, num_future: int) -> Scene:
    """One standing vehicle on an empty map: a valid scene of the given layout (to trace the
    model's shapes)."""
    t = num_history + num_future
    agents = Agents(
        ids=np.zeros(1, np.int64),
        types=np.full(1, int(AgentType.VEHICLE), np.int32),
        xy=np.zeros((1, t, 2)),
        vel=np.zeros((1, t, 2)),
        heading=np.zeros((1, t)),
        length=np.full((1, t), 4.5),
        width=np.full((1, t), 2.0),
        valid=np.ones((1, t), bool),
        is_target=np.ones(1, bool),
    )
    return Scene(scene_id="placeholder", dt=dt, current_step=num_history - 1, agents=agents)


def target_parts(scene: Scene, size: int) -> list[Scene]:
    """Copies of ``scene`` that each mark ``size`` of its targets (the last part the rest),
    in target order: together they mark every target once. Everything else is shared."""
    targets = np.flatnonzero(np.asarray(scene.agents.is_target))
    size = max(int(size), 1)
    parts = []
    for start in range(0, len(targets), size):
        mask = np.zeros_like(np.asarray(scene.agents.is_target, bool))
        mask[targets[start : start + size]] = True
        parts.append(
            dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, is_target=mask))
        )
    return parts


def _as_padding(graph: SceneGraph) -> SceneGraph:
    """A copy of ``graph`` that fills a batch slot: no targets, no labels (its rows are never
    read back), scene index -1."""
    return graph.replace(
        agent_is_target=np.zeros_like(graph.agent_is_target),
        agent_future_mask=np.zeros_like(graph.agent_future_mask),
        scene_index=np.int32(-1),
    )


def _read_back(pred: Prediction, graphs: list[SceneGraph]) -> list[tuple[Prediction, int]]:
    """(host batch in the global frame, row) for the rows of ``graphs`` in a dispatched
    batch. The program predicts in the scene frame; each graph's origin is added here, once
    per batch (the padding rows keep the first graph's)."""
    host = jax.device_get(pred)
    origins = np.zeros((len(host.target_mask), 2), np.float64)
    origins[:] = np.asarray(graphs[0].scene_origin, np.float64)
    origins[: len(graphs)] = [np.asarray(g.scene_origin, np.float64) for g in graphs]
    world = host.in_global_frame(origins)
    return [(world, row) for row in range(len(graphs))]


def _restore_params(predictor: Predictor, directory: str, checkpoint: str | int) -> tuple[Any, int]:
    config = predictor.config
    ckpts = Checkpoints(
        directory, keep=config.train.keep_checkpoints, best_metric=run_config.BEST_METRIC
    )
    try:
        mesh = sharding.make_mesh(jax.local_devices()[:1])
        state, step = run_config.restore_state(
            ckpts, config, predictor.model, predictor.example_batch(), mesh, checkpoint
        )
    finally:
        ckpts.close()
    return state.params, step


def _length(items: Iterable[Any]) -> int | None:
    try:
        return len(items)  # type: ignore[arg-type]
    except TypeError:
        return None
