"""A variant registered in a few lines trains, evaluates and enters the tables, with nothing else edited.

Everything runs in this process (``pvbench.cli.main``), so that the test's
registration is what the commands see.
"""

from __future__ import annotations

import json

import pytest

from pvbench.benchmark.results import read_results
from pvbench.benchmark.tables import method_order
from pvbench.cli import main
from pvbench.pvnet.checkpoint import load_checkpoint
from pvbench.pvnet.filters import get_pixel_filter
from pvbench.pvnet.registry import VARIANTS, get_variant, register_variant

TOY = "toy-pvnet"


@pytest.fixture
def toy_variant():
    """PVNet's network under another name, voting with the plain filter, batch 4 in ``tiny``."""
    register_variant(TOY, pixel_filter="plain", profiles={"tiny": {"batch_size": 4}})(get_variant("pvnet").factory)
    yield get_variant(TOY)
    VARIANTS.unregister(TOY)


def test_the_toy_entry_is_found_by_name(toy_variant):
    assert VARIANTS.names() == ["pvnet", "pvnet-vc", "cos-pvnet", TOY]
    assert get_pixel_filter(TOY).name == "plain"
    assert method_order() == ["oracle", "pvnet", "pvnet-vc", "cos-pvnet", TOY]


def test_a_registered_variant_trains_evaluates_and_enters_the_tables(toy_variant, tmp_path, monkeypatch):
    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path))
    data = tmp_path / "datasets" / "duck-train"
    assert main(["render", "--objects", "duck", "--occlusion", "0", "--split", "train", "--count", "8",
                 "--out", str(data), "--no-check"]) == 0
    assert main(["train", "--variant", TOY, "--objects", "duck", "--profile", "tiny", "--steps", "3",
                 "--data", str(data), "--no-progress"]) == 0
    model = tmp_path / "models" / f"{TOY}-duck-tiny"
    assert json.loads((model / "model.json").read_text())["variant"] == TOY
    assert load_checkpoint(model).meta.train_config["profile"]["batch_size"] == 4  # the entry's tiny setting

    assert main(["evaluate", "--protocols", "lm", "--count", "2", "--overlays", "0"]) == 0
    results = read_results(tmp_path / "results" / "results.csv")
    assert set(results["variant"]) == {"oracle", TOY} and (results["variant"] == TOY).sum() == 2

    assert main(["tables", "--quiet"]) == 0
    table = (tmp_path / "results" / "tables" / "lm-add.md").read_text()
    assert table.index("oracle (measured)") < table.index(f"{TOY} (measured)")
