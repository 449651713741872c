"""Engines of one process share the EGL display: closing one leaves the others working."""

from __future__ import annotations

import numpy as np

from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.geometry.transforms import make_transform


def _duck_engine(models):
    from pvbench.render.engine import Engine

    eng = Engine(LINEMOD_CAMERA)
    eng.add_mesh("obj-9", models.mesh(9))
    eng.place("obj-9", make_transform(np.eye(3), [0.0, 0.0, 0.6]))
    return eng


def test_an_engine_renders_the_same_after_another_is_closed(models):
    first = _duck_engine(models)
    before = first.render_depth(["obj-9"])
    assert (before > 0).sum() > 1000  # the duck is in view
    _duck_engine(models).close()  # one made and closed while the first lives
    np.testing.assert_array_equal(first.render_depth(["obj-9"]), before)
    last = _duck_engine(models)
    first.close()  # the first closed while a later one lives
    np.testing.assert_array_equal(last.render_depth(["obj-9"]), before)
    last.close()
    again = _duck_engine(models)  # and one made after every other closed
    np.testing.assert_array_equal(again.render_depth(["obj-9"]), before)
    again.close()
