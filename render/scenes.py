"""Scene kinds by name: ``object`` (pyrender) and ``robot`` (MuJoCo).

Every scene is one :class:`SceneKind` in :data:`SCENES`, a
:class:`~pvbench.registry.Registry`. An entry carries a cheap config check
(no GL, nothing written: it runs before a dataset folder is touched) and the
factory of the renderer. Both import their scene's modules only when called,
so importing this module is cheap (``pvbench render --scene`` takes its
choices from here at argument-parsing time).

A scene renderer has ``cfg`` (its :class:`~pvbench.render.config.RenderConfig`),
``render(split, index) -> Sample``, ``gl_info() -> dict`` and ``close()``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from pvbench.errors import PvbenchError
from pvbench.registry import Registry

if TYPE_CHECKING:
    from pvbench.dataset.labels import Sample
    from pvbench.dataset.models import ModelSet
    from pvbench.render.config import RenderConfig


class Scene(Protocol):
    """What the dataset generator needs of a scene renderer (one instance per process)."""

    cfg: RenderConfig

    def render(self, split: str, index: int) -> Sample: ...

    def gl_info(self) -> dict: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SceneKind:
    """A registered scene.

    Attributes:
        name: the ``--scene`` value and ``RenderConfig.scene``.
        check: ``check(config, models)`` raises :class:`PvbenchError` when the
            scene cannot render ``config``; cheap (no GL, nothing written).
        build: ``build(config, models)`` -> the scene renderer.
    """

    name: str
    check: Callable[[RenderConfig, ModelSet], None]
    build: Callable[[RenderConfig, ModelSet], Scene]


#: Every scene kind, by name, in registration order.
SCENES: Registry[SceneKind] = Registry("scene")


def register_scene(name: str, check: Callable, build: Callable) -> SceneKind:
    """Add a scene kind (``check`` and ``build`` as in :class:`SceneKind`)."""
    return SCENES.register(name, SceneKind(name, check, build))


def scene_kind(name: str) -> SceneKind:
    """The registered scene ``name``.

    Raises:
        PvbenchError: for an unknown name, listing the available ones.
    """
    if name not in SCENES:
        raise PvbenchError(f"unknown scene '{name}'; available: {', '.join(SCENES)}")
    return SCENES.get(name)


def check_scene(config: RenderConfig, models: ModelSet) -> None:
    """Raise :class:`PvbenchError` when ``config`` cannot be rendered (cheap: no GL, nothing written).

    Meant to run before a dataset folder is touched.
    """
    scene_kind(config.scene).check(config, models)


def make_scene(config: RenderConfig, models: ModelSet) -> Scene:
    """A renderer of ``config.scene`` with ``render(split, index) -> Sample``.

    In a worker process a scene that cannot be built is returned as a
    stand-in whose ``render`` raises the error: an exception in a ``Pool``
    initializer would make the pool respawn workers forever instead of
    reporting it.
    """
    kind = scene_kind(config.scene)
    try:
        return kind.build(config, models)
    except PvbenchError as exc:
        import multiprocessing

        if multiprocessing.parent_process() is None:
            raise
        return _Unavailable(config, str(exc))


class _Unavailable:
    """A scene that could not be built in a worker: its first use reports why."""

    def __init__(self, config: RenderConfig, message: str):
        self.cfg = config
        self.message = message

    def render(self, split: str, index: int) -> Sample:
        raise PvbenchError(self.message)

    def gl_info(self) -> dict:
        return {}

    def close(self) -> None:
        pass


# --- the built-in scenes ------------------------------------------------------------


def _check_object(config: RenderConfig, models: ModelSet) -> None:
    """The object scene renders any config that parses."""


def _build_object(config: RenderConfig, models: ModelSet) -> Scene:
    from pvbench.render.object_scene import ObjectScene

    return ObjectScene(config, models)


def _check_robot(config: RenderConfig, models: ModelSet) -> None:
    from pvbench.render.robot.config import check_config

    check_config(config, models)


def _build_robot(config: RenderConfig, models: ModelSet) -> Scene:
    from pvbench.render.robot.scene import RobotScene

    return RobotScene(config, models)


register_scene("object", _check_object, _build_object)
register_scene("robot", _check_robot, _build_robot)
