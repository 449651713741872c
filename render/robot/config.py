"""What the robot scene accepts: :func:`check_config` (cheap: no GL, no MuJoCo world), and its limits.

Options in ``RenderConfig.extra`` (part of the dataset's identity):
``turbidity`` (1.0), ``caustics`` (0.3), ``particles`` (60) for the
underwater image model (:mod:`pvbench.render.robot.underwater`), ``waves``
(total amplitude of the surface's waves, 0.012 m, at most 0.038; 0 for a flat
sea). ``views``, ``max_inplane_deg``, ``lights`` and ``backgrounds`` belong
to the object scene and are ignored here: the environment sets orientations,
light and background.
"""

from __future__ import annotations

from pvbench.dataset.models import ModelSet
from pvbench.errors import PvbenchError
from pvbench.render.config import RenderConfig
from pvbench.render.robot.model import ENVIRONMENTS
from pvbench.render.robot.underwater import WaterOptics

#: The largest model the robot's world takes (m): twice the robot's diameter.
MAX_TARGET_DIAMETER = 0.6
#: The nearest target distance (m): the camera sits in a hull of radius 0.15 m.
MIN_DISTANCE = 0.25
#: Nothing is placed nearer to the camera than this (m).
MIN_CLEARANCE = 0.12
#: A target with fewer in-image pixels is drawn again.
MIN_PIXELS = 30
#: Total amplitude (m) of the surface's waves unless ``extra["waves"]`` says otherwise.
DEFAULT_WAVES = 0.012


def check_config(config: RenderConfig, models: ModelSet) -> None:
    """Raise :class:`PvbenchError` when the robot scene cannot render ``config`` (no GL needed)."""
    if config.env not in ENVIRONMENTS:
        raise PvbenchError(f"unknown environment '{config.env}'; expected one of {', '.join(ENVIRONMENTS)}")
    ids = [models.id_of(n) for n in config.objects]
    cam = config.camera
    lo, hi = config.distance
    if lo < MIN_DISTANCE:
        raise PvbenchError(
            f"--distance {lo}:{hi}: the robot scene needs targets at least {MIN_DISTANCE} m away "
            "(the camera sits in a hull of radius 0.15 m)"
        )
    for obj_id in ids:
        info = models.info(obj_id)
        d = models.mesh(obj_id).diameter
        if d > MAX_TARGET_DIAMETER:
            raise PvbenchError(
                f"object '{info.name}' ({d:.2f} m across) does not fit the robot scene: targets may be at most "
                f"{MAX_TARGET_DIAMETER} m across (the robot is 0.30 m); scale the model or use the object scene"
            )
        if d * min(cam.fx, cam.fy) / hi > 0.9 * min(cam.width, cam.height):
            raise PvbenchError(
                f"object '{info.name}' ({d:.2f} m across) does not fit in the robot's {cam.width}x{cam.height} view "
                f"even at the far end of --distance ({hi} m); use a larger --distance"
            )
    problems = WaterOptics.from_extra(config.extra).problems() if config.env == "underwater" else []
    if problems:
        raise PvbenchError("underwater options: " + "; ".join(problems))
