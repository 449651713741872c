"""Camera effects (`pvbench render --effects`): seeded, optional, applied after the labels, which stay exact."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.cli import main
from pvbench.dataset import BopDataset
from pvbench.errors import PvbenchError
from pvbench.render import effects as fx
from helpers import tree_digest

BASE = ["render", "--objects", "duck", "--size", "320x240", "--distance", "0.35:0.6", "--split", "train",
        "--occlusion", "0.3", "--count", "6", "--seed", "4"]


def _image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((96, 128, 3), np.uint8)
    img[:, :64] = 200
    img[30:60, 20:100] = rng.integers(0, 255, (30, 80, 3))
    return img


def _with(name: str, **draws) -> np.ndarray:
    """``_image()`` through one effect, with the seed found that applies it."""
    img = _image()
    for seed in range(50):
        out = fx.apply_effects(img, (name,), seed)
        if not np.array_equal(out, img):
            return out
    raise AssertionError(f"{name} was never applied in 50 seeds")


def test_each_effect_does_what_it_says():
    img = _image().astype(np.float64)
    noisy = _with("noise").astype(np.float64)
    assert 0.5 < np.std((noisy - img)[:20, :20]) < 8  # a flat patch: read and shot noise
    for blur in ("defocus", "motion"):
        out = _with(blur).astype(np.float64)
        edge = lambda a: np.abs(np.diff(a, axis=1)).sum()  # noqa: E731
        assert edge(out) < edge(img)  # less high-frequency energy
        assert abs(out.mean() - img.mean()) < 2  # a blur keeps the brightness
    exposed = _with("exposure").astype(np.float64)
    gain = exposed[:20, :20].mean() / 200  # a flat bright patch
    assert exposed[:, 100:].max() == 0 and 2 ** -0.71 <= gain <= min(2 ** 0.71, 255 / 200) and abs(gain - 1) > 0.02
    wb = _with("white-balance").astype(np.float64)
    assert np.ptp(wb[:5, :5].reshape(-1, 3).mean(0)) > 3  # the grey patch is tinted
    jpeg = _with("jpeg")
    assert 0 < np.abs(jpeg.astype(int) - img).mean() < 10


def test_effects_are_seeded_and_optional():
    img = _image()
    assert fx.apply_effects(img, (), 3) is img
    a, b = fx.apply_effects(img, fx.EFFECTS, 3), fx.apply_effects(img, fx.EFFECTS, 3)
    assert np.array_equal(a, b)
    outs = {fx.apply_effects(img, fx.EFFECTS, s).tobytes() for s in range(8)}
    assert len(outs) >= 7  # per-image strengths (and an image left clean now and then)
    assert fx.parse_effects("all") == fx.EFFECTS and fx.parse_effects("none") == ()
    assert fx.parse_effects("jpeg, noise") == ("noise", "jpeg")  # in the camera's order
    with pytest.raises(PvbenchError, match="unknown effect blurr"):
        fx.parse_effects("noise,blurr")


@pytest.mark.slow
def test_rendered_effects_keep_the_labels_and_the_guarantees(tmp_path):
    clean, degraded, again = tmp_path / "clean", tmp_path / "fx", tmp_path / "fx2"
    assert main([*BASE, "--out", str(clean), "--no-check"]) == 0
    assert main([*BASE, "--effects", "all", "--out", str(degraded)]) == 0  # with the dataset check
    assert main([*BASE, "--effects", "all", "--workers", "2", "--out", str(again), "--no-check"]) == 0
    assert tree_digest(again) == tree_digest(degraded)  # the same bytes with 1 or 2 workers
    a, b = tree_digest(clean), tree_digest(degraded)
    changed = [k for k in a if a[k] != b.get(k)]
    assert changed and all("/rgb/" in k for k in changed if k.endswith(".png"))  # only colour images differ
    assert {k for k in changed if not k.endswith(".png")} == {"pvbench_manifest.json"}  # labels identical
    ds = BopDataset(degraded, "train")
    assert len(ds) == 6
    assert main([*BASE, "--effects", "noise,smear", "--out", str(tmp_path / "bad")]) == 2
