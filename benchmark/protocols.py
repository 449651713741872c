"""Evaluation protocols, registered by name in :data:`PROTOCOLS`.

A protocol fixes how its test images are made: scene, environment, occlusion,
occluder kinds, camera and seed, as typed settings parsed and validated once,
when the protocol is made. Image ``i`` of object ``o`` under a protocol is
always the same image: test sets are rendered per object (one target per
image) with the seed ``protocol.seed + obj_id``, so ``--count`` only says how
many of that fixed sequence are used (the first N).
:meth:`Protocol.render_config` is the :class:`~pvbench.render.config.RenderConfig`
of one object's test set, and :meth:`Protocol.render_test_set` (``pvbench render --protocol NAME``)
renders it.

A real LINEMOD / Occlusion-LINEMOD folder in BOP format is a protocol too:
:func:`bop_protocol` (``pvbench evaluate --bop-dir DIR``) scores every target
of its split. Which papers' numbers its tables stand beside (its reference
dataset) is read from its content (:func:`detect_reference`), never from the
folder's name, unless given explicitly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pvbench import workspace
from pvbench.errors import PvbenchError
from pvbench.objects import LMO_OBJECTS
from pvbench.occluders import OcclusionSpec, parse_kinds, parse_occlusion
from pvbench.registry import Registry

if TYPE_CHECKING:
    from pvbench.dataset.reader import BopDataset
    from pvbench.render.config import RenderConfig

#: The real datasets whose reported numbers can stand beside measured ones.
REFERENCE_DATASETS: tuple[str, ...] = ("LINEMOD", "LM-O")
#: ``reference`` argument of :func:`bop_protocol`: decide from the dataset's content.
AUTO = "auto"
#: The default occluder kinds of a protocol (those of ``pvbench render``).
ALL_OCCLUDER_KINDS: tuple[str, ...] = ("objects", "primitives", "patches")


@dataclass(frozen=True)
class Protocol:
    """A named way of making test data.

    Attributes:
        name: registry name.
        description: one line for tables.
        reference_dataset: ``"LINEMOD"`` or ``"LM-O"``: which papers' tables it
            mirrors (their reported numbers become reference columns), or None.
        occlusion: requested occlusion per target (fixed or a range).
        occluder_kinds: occluder kinds drawn from.
        scene: ``"object"`` or ``"robot"``.
        env: the robot scene's environment (``"land"`` for the object scene).
        count: test images per object by default.
        seed: base seed (``seed + obj_id`` per object).
        objects: the objects it contains.
        bop_dir / bop_split: for real BOP data, where it is (no rendering).

    Raises:
        PvbenchError: on a setting of the wrong type or value, naming the protocol.
    """

    name: str
    description: str
    reference_dataset: str | None
    occlusion: OcclusionSpec = OcclusionSpec(0.0, 0.0)
    occluder_kinds: tuple[str, ...] = ALL_OCCLUDER_KINDS
    scene: str = "object"
    env: str = "land"
    count: int = 60
    seed: int = 1000
    objects: tuple[str, ...] = LMO_OBJECTS
    bop_dir: Path | None = None
    bop_split: str = "test"

    def __post_init__(self) -> None:
        where = f"protocol '{self.name}'"
        if self.reference_dataset is not None and self.reference_dataset not in REFERENCE_DATASETS:
            raise PvbenchError(f"{where}: reference dataset '{self.reference_dataset}'; "
                               f"expected one of {', '.join(REFERENCE_DATASETS)} or None")
        if not isinstance(self.occlusion, OcclusionSpec):
            raise PvbenchError(f"{where}: occlusion {self.occlusion!r} is not an OcclusionSpec "
                               "(parse it once with pvbench.occluders.parse_occlusion)")
        if not isinstance(self.occluder_kinds, tuple):
            raise PvbenchError(f"{where}: occluder_kinds must be a tuple of names, got {self.occluder_kinds!r}")
        try:
            parse_kinds(",".join(self.occluder_kinds))
        except PvbenchError as exc:
            raise PvbenchError(f"{where}: {exc}") from None
        if self.scene == "object" and self.env != "land":
            raise PvbenchError(f"{where}: env '{self.env}' needs scene 'robot' (the object scene has no environment)")
        if self.count < 0 or (self.bop_dir is None and self.count < 1):
            raise PvbenchError(f"{where}: count {self.count}; expected a positive number of images per object")
        if not self.objects:
            raise PvbenchError(f"{where}: no objects")

    @property
    def is_real(self) -> bool:
        """Real BOP data (not rendered by pvbench)."""
        return self.bop_dir is not None

    def check_object(self, obj_name: str) -> None:
        """Raise a :class:`PvbenchError` listing the protocol's objects unless it has ``obj_name``."""
        if obj_name not in self.objects:
            raise PvbenchError(
                f"protocol '{self.name}' has no object '{obj_name}'; it contains: {', '.join(self.objects)}"
            )

    def render_config(self, obj_name: str, obj_id: int) -> RenderConfig:
        """The settings of the test set of one object (one target per image, seed ``seed + obj_id``).

        Raises:
            PvbenchError: for real BOP data, or an object the protocol does not contain.
        """
        from pvbench.render.config import RenderConfig

        if self.is_real:
            raise PvbenchError(f"protocol '{self.name}' is real BOP data in {self.bop_dir}; it is not rendered")
        self.check_object(obj_name)
        return RenderConfig(
            objects=(obj_name,), occlusion=self.occlusion, occluder_kinds=self.occluder_kinds,
            one_per_image=True, seed=self.seed + obj_id, scene=self.scene, env=self.env,
        )

    def render_test_set(self, obj_name: str, obj_id: int, count: int | None = None, *, root: Path | None = None,
                        out: Path | None = None, workers: int = 1, backend: str = "auto",
                        rerender: bool = False) -> Path:
        """Render what is missing of the first ``count`` (default: the protocol's) test images of
        ``obj_name``: the images ``pvbench evaluate`` scores. Returns the dataset folder: ``out``, or
        :meth:`dataset_dir` under ``root``.

        Raises:
            PvbenchError: for real BOP data, an object the protocol does not contain, or a folder
                rendered with other settings (``rerender`` renders it again).
        """
        from pvbench.render.generate import ConfigMismatch, RenderJob
        from pvbench.render.generate import run as run_render

        config = self.render_config(obj_name, obj_id)
        folder = Path(out) if out is not None else self.dataset_dir(obj_name, root)
        try:
            run_render(RenderJob(config, folder, {"test": count or self.count}, workers, backend,
                                 overwrite=rerender))
        except ConfigMismatch as exc:
            raise PvbenchError(
                f"protocol '{self.name}': the test set of {obj_name} in {folder} was rendered with other settings "
                f"({exc.differences}), by an older pvbench or another backend; render it again (--rerender for "
                "evaluate, --overwrite for render); results scored on the old set are not comparable with new ones"
            ) from None
        return folder

    def dataset_dir(self, obj_name: str, root: Path | None = None) -> Path:
        """Where the test set of ``obj_name`` lives: ``bop_dir``, or
        :func:`pvbench.workspace.protocol_dir` under ``root`` (default: the workspace)."""
        if self.bop_dir is not None:
            return self.bop_dir
        return workspace.protocol_dir(self.name, obj_name, root)


#: Every registered protocol, by name.
PROTOCOLS: Registry[Protocol] = Registry("protocol")


def register_protocol(p: Protocol) -> Protocol:
    """Add ``p`` to :data:`PROTOCOLS` under its name (a duplicate is an error)."""
    return PROTOCOLS.register(p.name, p)


def get_protocol(name: str) -> Protocol:
    """The registered protocol ``name`` (an unknown name lists the known ones)."""
    return PROTOCOLS.get(name)


def parse_protocols(names: Sequence[str] | None) -> list[Protocol]:
    """The protocols named (every registered one when ``names`` is None or empty)."""
    if not names:
        return PROTOCOLS.values()
    return [get_protocol(n) for n in names]


def registered_reference(protocol: str) -> str | None:
    """The reference dataset of a registered protocol, None for any other name."""
    return PROTOCOLS.get(protocol).reference_dataset if protocol in PROTOCOLS else None


def parse_reference(text: str | None) -> str | None:
    """``"LINEMOD"``, ``"LM-O"`` (any case), ``"none"`` -> None, ``"auto"`` / None -> :data:`AUTO`."""
    if text is None or text.lower() == AUTO:
        return AUTO
    if text.lower() == "none":
        return None
    for ref in REFERENCE_DATASETS:
        if text.upper() == ref:
            return ref
    raise PvbenchError(f"--bop-reference '{text}': expected {', '.join(REFERENCE_DATASETS)}, none or auto")


def detect_reference(ds: BopDataset) -> str:
    """LM-O when an image of the split annotates several objects, else LINEMOD.

    Occlusion-LINEMOD's test images annotate every one of its eight objects
    in the scene; LINEMOD's annotate one object per image.

    Raises:
        PvbenchError: if the split has no annotated image.
    """
    if not any(lab.targets for lab in ds.labels):
        raise PvbenchError(f"{ds.root}: split '{ds.split}' has no annotated image")
    several = any(len({t.obj_id for t in lab.targets}) > 1 for lab in ds.labels)
    return "LM-O" if several else "LINEMOD"


def bop_protocol(bop_dir: str | Path, split: str = "test", reference: str | None = AUTO,
                 name: str | None = None) -> Protocol:
    """A real BOP dataset as a protocol, named ``bop-<folder name>``.

    Args:
        reference: ``"LINEMOD"``, ``"LM-O"``, None (no reference numbers) or
            :data:`AUTO` (:func:`detect_reference` on the split's labels).
    """
    from pvbench.dataset.reader import BopDataset

    bop_dir = Path(bop_dir)
    if not bop_dir.is_dir():
        raise PvbenchError(f"--bop-dir {bop_dir}: folder not found")
    if reference == AUTO:
        reference = detect_reference(BopDataset(bop_dir, split))
    elif reference is not None and reference not in REFERENCE_DATASETS:
        raise PvbenchError(f"reference dataset '{reference}': expected {', '.join(REFERENCE_DATASETS)}, None or '{AUTO}'")
    return Protocol(name or f"bop-{bop_dir.name.lower()}", f"real BOP data in {bop_dir} ({split})", reference,
                    count=0, bop_dir=bop_dir, bop_split=split)


register_protocol(Protocol(
    "lm", "unoccluded (LINEMOD-like): one target per image, no occluders", "LINEMOD",
    occlusion=parse_occlusion("0"),
))
register_protocol(Protocol(
    "lmo", "occluded (Occlusion-LINEMOD-like): 20-70% hidden by other objects of the set", "LM-O",
    occlusion=parse_occlusion("0.2:0.7"), occluder_kinds=("objects",),
))
register_protocol(Protocol(
    "occ-mixed", "occluded 0-80% by objects, primitives and cut-out patches", "LM-O",
    occlusion=parse_occlusion("0:0.8"), occluder_kinds=("objects", "primitives", "patches"),
))
for _env, _desc in (("land", "on land: rocks and plants"), ("surface", "on the water surface"), ("underwater", "under water")):
    register_protocol(Protocol(
        f"robot-{_env}", f"the spherical robot's camera {_desc}, 0-60% occluded", None,
        occlusion=parse_occlusion("0:0.6"), scene="robot", env=_env,
    ))
