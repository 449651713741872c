"""Where an object-scene image's render time goes: renders per call site, and the colour pass.

    PYOPENGL_PLATFORM=egl python scripts/experiments/render_profile.py [COUNT] [floating|tabletop] [plain|randomised]

The scene is `pvbench bench render`'s (duck, occlusion 0.4 from two occluders;
``randomised``: its every-randomisation preset). For each image the colour
pass is run twice more on the same state: the first run pays what is new to
the GL driver (on llvmpipe, shader variants compiled for a new state), the
repeats only the drawing. One process, one worker; medians per image.
"""

from __future__ import annotations

import collections
import sys
import time

import numpy as np

from pvbench.dataset.models import open_models
from pvbench.render import engine as E
from pvbench.render.bench import bench_config
from pvbench.render.object_scene import ObjectScene


def main() -> None:
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    layout = sys.argv[2] if len(sys.argv) > 2 else "tabletop"
    randomised = (sys.argv[3] if len(sys.argv) > 3 else "randomised") == "randomised"
    counts: collections.Counter = collections.Counter()
    times: collections.Counter = collections.Counter()
    colour_first, colour_again = [], []
    for name in ("render", "render_mask", "render_depth"):
        orig = getattr(E.Engine, name)

        def timed(self, *a, _orig=orig, _name=name, **k):
            site = f"{_name} <- {sys._getframe(1).f_code.co_name}"
            t = time.perf_counter()
            out = _orig(self, *a, **k)
            dt = time.perf_counter() - t
            times[site] += dt
            counts[site] += 1
            if _name == "render":
                colour_first.append(1000 * dt)
                t = time.perf_counter()
                _orig(self, *a, **k)
                colour_again.append(1000 * (time.perf_counter() - t))
            return out

        setattr(E.Engine, name, timed)
    from pvbench.render import object_scene as OS
    from pvbench.render import tabletop

    def timed_call(module, name, label):
        orig = getattr(module, name)

        def call(*a, **k):
            t = time.perf_counter()
            out = orig(*a, **k)
            times[label] += time.perf_counter() - t
            counts[label] += 1
            return out

        setattr(module, name, call)

    timed_call(tabletop, "drop", "physics: the drop (MuJoCo)")
    timed_call(OS, "apply_effects", "camera effects")
    timed_call(OS.labelling, "make_sample", "labels (masks, boxes, keypoints)")
    scene = ObjectScene(bench_config(layout=layout, randomise=randomised), open_models())
    per_image = []
    try:
        scene.render("train", 0)  # warm-up: shaders of the first state
        counts.clear(), times.clear(), colour_first.clear(), colour_again.clear()
        for i in range(1, count + 1):
            t = time.perf_counter()
            scene.render("train", i)
            per_image.append(1000 * (time.perf_counter() - t) - colour_again[-1])
    finally:
        scene.close()
    print(f"{layout}, {'randomised' if randomised else 'plain'}: {count} images, median {np.median(per_image):.0f} ms "
          f"per image (mean {np.mean(per_image):.0f})")
    for site, c in counts.most_common():
        print(f"  {site:34s} {c / count:6.1f} per image {1000 * times[site] / count:8.1f} ms per image")
    print(f"  colour pass: first run median {np.median(colour_first):.0f} ms (max {max(colour_first):.0f}), "
          f"again on the same state {np.median(colour_again):.0f} ms")


if __name__ == "__main__":
    main()
