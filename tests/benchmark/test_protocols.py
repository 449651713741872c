"""Protocols: a registry of typed settings; every one builds a valid render config; BOP references from content."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers import make_bop_folder

from pvbench.benchmark.protocols import (
    AUTO,
    PROTOCOLS,
    Protocol,
    bop_protocol,
    detect_reference,
    get_protocol,
    parse_protocols,
    parse_reference,
    register_protocol,
)
from pvbench.errors import PvbenchError
from pvbench.objects import LINEMOD_IDS
from pvbench.occluders import OcclusionSpec, parse_occlusion
from pvbench.registry import Registry


def _cases() -> list[tuple[str, str]]:
    return [(name, obj) for name, p in PROTOCOLS.items() for obj in p.objects]


@pytest.mark.parametrize("name, obj", _cases(), ids=[f"{n}-{o}" for n, o in _cases()])
def test_every_protocol_builds_a_valid_render_config(name: str, obj: str, models) -> None:
    from pvbench.render.config import RenderConfig
    from pvbench.render.scenes import SCENES, check_scene

    p = get_protocol(name)
    cfg = p.render_config(obj, LINEMOD_IDS[obj])
    assert isinstance(cfg, RenderConfig)
    assert cfg.objects == (obj,) and cfg.one_per_image and cfg.seed == p.seed + LINEMOD_IDS[obj]
    assert cfg.occlusion == p.occlusion and cfg.occluder_kinds == p.occluder_kinds
    assert (cfg.scene, cfg.env) == (p.scene, p.env) and cfg.scene in SCENES
    check_scene(cfg, models)  # the scene accepts it (nothing rendered)
    cfg.identity()  # JSON-ready: what the manifest stores


def test_protocols_are_a_registry_of_typed_settings() -> None:
    assert isinstance(PROTOCOLS, Registry)
    assert PROTOCOLS.names()[:3] == ["lm", "lmo", "occ-mixed"]
    lmo = get_protocol("lmo")
    assert lmo.occlusion == OcclusionSpec(0.2, 0.7) and lmo.occluder_kinds == ("objects",)
    assert get_protocol("robot-underwater").scene == "robot" and get_protocol("robot-underwater").env == "underwater"
    assert [p.name for p in parse_protocols(["lmo", "lm"])] == ["lmo", "lm"]
    assert parse_protocols(None) == PROTOCOLS.values()
    with pytest.raises(PvbenchError, match="unknown protocol 'nope'; known: lm, lmo"):
        get_protocol("nope")
    with pytest.raises(PvbenchError, match="protocol 'lm' is already registered"):
        register_protocol(Protocol("lm", "again", None))
    with pytest.raises(PvbenchError, match="has no object 'bowl'; it contains: ape"):
        get_protocol("lm").render_config("bowl", 3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"occlusion": "0.2:0.6"}, "is not an OcclusionSpec"),
        ({"occluder_kinds": ("objects", "smoke")}, "unknown kind smoke"),
        ({"occluder_kinds": "objects"}, "must be a tuple of names"),
        ({"env": "underwater"}, "needs scene 'robot'"),
        ({"count": 0}, "count 0"),
        ({"reference": "YCB"}, "reference dataset 'YCB'"),
    ],
)
def test_bad_protocol_settings_are_refused_once(kwargs: dict, message: str) -> None:
    ref = kwargs.pop("reference", None)
    with pytest.raises(PvbenchError, match=rf"protocol 'x': .*{message}"):
        Protocol("x", "bad", ref, **kwargs)


def test_occlusion_is_parsed_and_validated_when_the_protocol_is_made() -> None:
    with pytest.raises(PvbenchError, match="outside"):
        Protocol("x", "bad", None, occlusion=parse_occlusion("1.5"))


def test_the_reference_of_a_bop_folder_comes_from_its_content_not_its_name(tmp_path: Path) -> None:
    from pvbench.dataset.reader import BopDataset

    single = make_bop_folder(tmp_path / "bop-lm-o", [[9], [6]])  # named like LM-O, holds LINEMOD-like images
    several = make_bop_folder(tmp_path / "lm", [[9, 6]])  # named like LINEMOD, holds LM-O-like images
    assert all(len(lab.targets) == 1 for lab in BopDataset(single, "test").labels)
    assert detect_reference(BopDataset(single, "test")) == "LINEMOD"
    assert detect_reference(BopDataset(several, "test")) == "LM-O"
    assert bop_protocol(single).reference_dataset == "LINEMOD"
    assert bop_protocol(single).name == "bop-bop-lm-o"
    assert bop_protocol(several).reference_dataset == "LM-O"
    assert bop_protocol(several, reference=None).reference_dataset is None
    assert bop_protocol(several, reference="LINEMOD").reference_dataset == "LINEMOD"
    with pytest.raises(PvbenchError, match="folder not found"):
        bop_protocol(tmp_path / "none")


@pytest.mark.parametrize("text, expected", [("LINEMOD", "LINEMOD"), ("lm-o", "LM-O"), ("none", None), (None, AUTO), ("auto", AUTO)])
def test_parse_reference(text: str | None, expected: str | None) -> None:
    assert parse_reference(text) == expected


def test_parse_reference_refuses_other_names() -> None:
    with pytest.raises(PvbenchError, match="--bop-reference 'ycbv': expected LINEMOD, LM-O, none or auto"):
        parse_reference("ycbv")


def _tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` but the manifest (it records timings), by relative path."""
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*"))
            if f.is_file() and f.name != "pvbench_manifest.json"}


def test_render_protocol_writes_the_images_evaluate_scores(tmp_path: Path, monkeypatch, capsys) -> None:
    from pvbench.cli import main

    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path / "ws"))
    lmo = get_protocol("lmo")
    # what `pvbench evaluate` renders: the protocol's folder in the workspace
    scored = lmo.render_test_set("duck", LINEMOD_IDS["duck"], 2)
    assert scored == tmp_path / "ws" / "protocols" / "lmo" / "duck"
    assert main(["render", "--protocol", "lmo", "--objects", "duck", "--count", "2", "--out", str(tmp_path / "cli")]) == 0
    assert "OK: 0 errors" in capsys.readouterr().out
    cli = _tree(tmp_path / "cli")
    assert any(k.endswith(".png") for k in cli) and cli == _tree(scored)
    # the default folder is evaluate's: complete already, nothing rendered again
    assert main(["render", "--protocol", "lmo", "--objects", "duck", "--count", "2", "--no-check"]) == 0
    assert "lmo/duck: 2 test images -> " in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--protocol", "lm", "--objects", "duck", "--occlusion", "0.3"], "fixes the scene; drop --occlusion"),
    (["--protocol", "lm", "--objects", "duck", "--seed", "4", "--size", "320x240"], "drop --seed, --size"),
    (["--protocol", "nope", "--objects", "duck"], "'nope': no such protocol; known: lm, lmo"),
    (["--protocol", "lm", "--objects", "banana"], "has no object 'banana'; it contains: ape"),
    (["--protocol", "lm", "--objects", "duck,cat", "--out", "x"], "holds one object's test set"),
    (["--protocol", "lm", "--objects", "duck", "--split", "train"], "a protocol has a test split only"),
    (["--protocol", "lm", "--objects", "duck", "--count", "0"], "--count must be >= 1, got 0"),
])
def test_render_protocol_refuses_what_the_protocol_fixes(argv: list[str], message: str, tmp_path: Path,
                                                         monkeypatch, capsys) -> None:
    from pvbench.cli import main

    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path / "ws"))
    monkeypatch.chdir(tmp_path)
    assert main(["render", *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "ws").exists() and not (tmp_path / "x").exists()  # nothing written


def test_render_protocol_refuses_real_bop_data(tmp_path: Path) -> None:
    p = bop_protocol(make_bop_folder(tmp_path / "bop", [[LINEMOD_IDS["duck"]]]), reference=None)
    with pytest.raises(PvbenchError, match="is real BOP data in .* it is not rendered"):
        p.render_test_set("duck", LINEMOD_IDS["duck"], 2)
