"""pvbench.workspace: one root for every default path (``~`` expanded, empty or unset: ./workspace)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pvbench import workspace


@pytest.fixture
def home(tmp_path: Path, monkeypatch) -> Path:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    return tmp_path / "home"


def _every_default_root() -> dict[str, Path]:
    """The workspace root as each user of a default path sees it."""
    from pvbench.benchmark.protocols import get_protocol
    from pvbench.commands.train import default_data
    from pvbench.errors import PvbenchError
    from pvbench.pvnet.checkpoint import default_model_dir, discover_models, workspace_root

    roots = {
        "workspace.root": workspace.root(),
        "checkpoint.workspace_root": workspace_root(),
        "checkpoint.default_model_dir": default_model_dir("pvnet", ["duck"], "cpu").parent.parent,
        "protocol.dataset_dir": get_protocol("lm").dataset_dir("duck").parent.parent.parent,
        "results_file": workspace.results_file().parent.parent,
    }
    with pytest.raises(PvbenchError) as err:  # names the folder it looked in
        default_data(None, ("duck",))
    roots["train.default_data"] = Path(str(err.value).split(" holds no dataset")[0].split("and ", 1)[1]).parent
    assert discover_models() == []
    return roots


@pytest.mark.parametrize(
    "value, expected",
    [("~/ws", "home/ws"), ("", "workspace"), ("   ", "workspace"), (None, "workspace"), ("rel/ws", "rel/ws")],
    ids=["tilde", "empty", "blank", "unset", "relative"],
)
def test_every_default_path_uses_one_root(home: Path, monkeypatch, value: str | None, expected: str) -> None:
    if value is None:
        monkeypatch.delenv(workspace.ENV, raising=False)
    else:
        monkeypatch.setenv(workspace.ENV, value)
    want = home.parent / expected
    roots = _every_default_root()
    assert roots == {k: want for k in roots}
    assert want.is_absolute()


def test_layout_under_an_explicit_root(tmp_path: Path) -> None:
    assert workspace.dataset_dir("duck-occ0.4", tmp_path) == tmp_path / "datasets" / "duck-occ0.4"
    assert workspace.model_dir("pvnet", ["duck", "cat"], "tiny", tmp_path) == tmp_path / "models" / "pvnet-duck+cat-tiny"
    assert workspace.protocol_dir("lmo", "cat", tmp_path) == tmp_path / "protocols" / "lmo" / "cat"
    assert workspace.results_file(tmp_path) == tmp_path / "results" / "results.csv"
    assert workspace.overlays_dir(tmp_path / "r", "lm", "pvnet", "pvnet-duck-tiny") == (
        tmp_path / "r" / "overlays" / "lm" / "pvnet" / "pvnet-duck-tiny"
    )


def test_render_writes_its_default_dataset_under_the_workspace(home: Path, monkeypatch) -> None:
    """``pvbench render`` without --out: ``<workspace>/datasets/<objects>-occ<occlusion>``, ``~`` expanded."""
    from pvbench.cli import main

    monkeypatch.setenv(workspace.ENV, "~/ws")
    code = main(["render", "--objects", "duck", "--occlusion", "0", "--count", "1", "--split", "test",
                 "--size", "160x120", "--no-check"])
    assert code == 0
    assert (home / "ws" / "datasets" / "duck-occ0" / "test" / "000000" / "scene_gt.json").is_file()
    assert not (home.parent / "~").exists()
