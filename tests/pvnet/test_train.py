"""Training: the tiny profile learns, determinism, resume, checkpoints, the vc-head and frozen-encoder strategies, bad input."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import pytest
import torch

import pvbench.dataset.atomic as atomic
from pvbench.cli import main as cli_main
from pvbench.dataset.synthetic import make_dataset
from pvbench.errors import PvbenchError
from pvbench.pvnet import train as train_mod
from pvbench.pvnet.checkpoint import (
    CHECKPOINT_FILE,
    LOG_FILE,
    MODEL_JSON,
    CheckpointMeta,
    default_model_dir,
    discover_models,
    load_checkpoint,
    load_model,
    save_checkpoint,
)
from pvbench.pvnet.data import prepare_input
from pvbench.pvnet.loop import TrainingLoop
from pvbench.pvnet.profiles import PROFILES, Profile
from pvbench.pvnet.registry import create_model, get_variant, list_variants
from pvbench.pvnet.resnet import ResNet18Encoder
from pvbench.pvnet.train import (
    TrainOptions,
    get_profile,
    learning_rate,
    resolve_device,
    train,
)

VARIANTS = list_variants()
DUCK, CAT = 9, 6
#: Very short runs for everything but the tiny-profile test.
SHORT = {"steps": 3, "batch_size": 4, "crop": (32, 32)}


@pytest.fixture(scope="module")
def data(tmp_path_factory, models) -> Path:
    """16 synthetic images of the duck, shared by every test of this module."""
    root = tmp_path_factory.mktemp("tiny_duck")
    make_dataset(root, models, [DUCK], n_images=16, seed=11)
    return root


def _opts(data: Path, out: Path, variant: str = "pvnet", **kw) -> TrainOptions:
    overrides = {**SHORT, **kw.pop("overrides", {})}
    return TrainOptions(variant=variant, objects=("duck",), data=data, profile="tiny", out=out,
                        overrides=overrides, progress=False, **kw)


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / LOG_FILE).read_text().splitlines()]


def _state(out: Path) -> dict[str, torch.Tensor]:
    return torch.load(out / CHECKPOINT_FILE, weights_only=True)["model"]


# --- the tiny profile --------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
def test_tiny_profile_lowers_the_loss(variant: str, data: Path, tmp_path: Path) -> None:
    """The CI profile as it is: the loss ends far below where it started."""
    out = tmp_path / variant
    result = train(TrainOptions(variant=variant, objects=("duck",), data=data, profile="tiny", out=out,
                                progress=False, deterministic=True))
    log = _log(out)
    assert [r["step"] for r in log] == list(range(1, get_profile("tiny").steps + 1))
    start = log[0]["total"]
    end = sum(r["total"] for r in log[-10:]) / 10
    assert end < 0.6 * start, f"{variant}: loss {start:.3f} -> {end:.3f}"
    assert all(math.isfinite(r["total"]) and r["images_per_s"] > 0 for r in log)
    expected_terms = {"total", "vec", "sem"} | ({"e"} if get_variant(variant).extra_loss is not None else set())
    assert expected_terms <= set(log[0])
    desc = json.loads((out / MODEL_JSON).read_text())
    assert desc["variant"] == variant and desc["object"] == "duck" and desc["object_id"] == DUCK
    assert desc["num_keypoints"] == 9 and desc["profile"] == "tiny" and desc["input_scale"] == 0.25
    assert desc["finished"] and desc["steps"] == result.steps == result.total_steps
    assert desc["data"]["manifest_hash"] and desc["data"]["root"] == str(data.resolve())
    assert desc["final_losses"]["total"] < desc["initial_losses"]["total"]
    # the checkpoint is plain data: it loads with weights_only=True and rebuilds the network
    raw = torch.load(out / CHECKPOINT_FILE, weights_only=True)
    assert raw["meta"]["variant"] == variant and raw["meta"]["step"] == result.steps
    model, meta = load_model(out, variant=variant, num_classes=1)
    rgb = (torch.rand(480, 640, 3) * 255).to(torch.uint8).numpy()
    p = prepare_input(rgb, meta.input)
    with torch.no_grad():
        pred = model(p.image)
    assert pred["seg"].shape[-2:] == (120, 160)


# --- determinism and resume --------------------------------------------------------------------------


def test_deterministic_runs_are_bit_identical(data: Path, tmp_path: Path) -> None:
    a = train(_opts(data, tmp_path / "a", deterministic=True, variant="cos-pvnet"))
    b = train(_opts(data, tmp_path / "b", deterministic=True, variant="cos-pvnet"))
    sa, sb = _state(a.out_dir), _state(b.out_dir)
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [r["total"] for r in _log(a.out_dir)] == [r["total"] for r in _log(b.out_dir)]
    c = train(_opts(data, tmp_path / "c", deterministic=True, variant="cos-pvnet", seed=1))
    assert not all(torch.equal(sa[k], _state(c.out_dir)[k]) for k in sa)


@pytest.mark.parametrize("ema", [0.0, 0.8])
def test_resume_continues_from_the_saved_step(data: Path, tmp_path: Path, monkeypatch, ema: float) -> None:
    """Interrupted after a checkpoint at step 2, resumed: the same weights as one uninterrupted run
    (with a weight average: the same average and the same optimised weights)."""
    kw = {"deterministic": True, "checkpoint_every": 2, "overrides": {"steps": 4, "ema_decay": ema}}
    whole = train(_opts(data, tmp_path / "whole", **kw))

    original = TrainingLoop._step

    def interrupt_at_3(self, batch, step):
        if step == 2:  # 0-based: the third update
            raise KeyboardInterrupt
        return original(self, batch, step)

    monkeypatch.setattr(TrainingLoop, "_step", interrupt_at_3)
    with pytest.raises(KeyboardInterrupt):
        train(_opts(data, tmp_path / "part", **kw))
    monkeypatch.setattr(TrainingLoop, "_step", original)
    assert load_checkpoint(tmp_path / "part").meta.step == 2
    resumed = train(_opts(data, tmp_path / "part", resume=True, **kw))
    assert resumed.start_step == 2 and resumed.steps == 4
    assert [r["step"] for r in _log(tmp_path / "part")] == [1, 2, 3, 4]
    sw, sr = _state(whole.out_dir), _state(resumed.out_dir)
    assert all(torch.equal(sw[k], sr[k]) for k in sw)
    tw, tr = (load_checkpoint(d).trained_state for d in (whole.out_dir, resumed.out_dir))
    if ema:
        assert all(torch.equal(tw[k], tr[k]) for k in tw)
        # the average lags the optimised weights
        assert any(not torch.equal(tw[k], sw[k]) for k in tw if tw[k].is_floating_point())
    else:
        assert tw is None and tr is None
    # resuming a finished run does nothing
    again = train(_opts(data, tmp_path / "part", resume=True, **kw))
    assert again.start_step == again.total_steps == 4


def test_resume_refuses_other_settings(data: Path, tmp_path: Path) -> None:
    train(_opts(data, tmp_path / "m"))
    with pytest.raises(PvbenchError, match=r"other settings.*profile\.lr: 0\.005 -> 0\.001"):
        train(_opts(data, tmp_path / "m", resume=True, overrides={"lr": 1e-3}))
    with pytest.raises(PvbenchError, match=r"other settings.*seed: 0 -> 5"):
        train(_opts(data, tmp_path / "m", resume=True, seed=5))
    with pytest.raises(PvbenchError, match="variant 'pvnet', not 'cos-pvnet'"):
        train(_opts(data, tmp_path / "m", resume=True, variant="cos-pvnet"))
    with pytest.raises(PvbenchError, match="already holds a checkpoint; pass --resume"):
        train(_opts(data, tmp_path / "m"))
    with pytest.raises(PvbenchError, match="nothing to resume"):
        train(_opts(data, tmp_path / "empty", resume=True))
    train(_opts(data, tmp_path / "m", overwrite=True))  # --overwrite starts again
    assert [r["step"] for r in _log(tmp_path / "m")] == [1, 2, 3]


# --- checkpoints -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pvnet_run(data: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pvnet_run")
    train(_opts(data, out, overrides={"steps": 4}))
    return out


def test_bad_checkpoints_are_clear_errors(pvnet_run: Path, tmp_path: Path) -> None:
    ckpt = pvnet_run / CHECKPOINT_FILE
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint")
    with pytest.raises(PvbenchError, match=r"garbage\.pt: cannot read the checkpoint"):
        load_checkpoint(garbage)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    with pytest.raises(PvbenchError, match=r"truncated\.pt: cannot read the checkpoint"):
        load_checkpoint(truncated)
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "pvbench.pvnet.checkpoint", "x": io.StringIO("code")}, pickled)
    with pytest.raises(PvbenchError, match=r"pickled\.pt: cannot read.*weights_only"):
        load_checkpoint(pickled)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, foreign)
    with pytest.raises(PvbenchError, match="not a pvbench PVNet checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(PvbenchError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(PvbenchError, match="of variant 'pvnet', not 'cos-pvnet'"):
        load_checkpoint(ckpt, variant="cos-pvnet")
    with pytest.raises(PvbenchError, match=r"predicts 1 object \(duck\); this run needs 2 objects \(duck, cat\)"):
        load_checkpoint(ckpt, num_classes=2, objects=["duck", "cat"])
    with pytest.raises(PvbenchError, match="not 1 object"):
        load_checkpoint(ckpt, objects=["cat"])
    # an edited checkpoint whose weights do not fit its config
    raw = torch.load(ckpt, weights_only=True)
    raw["meta"]["model_config"]["width"] = 0.5
    edited = tmp_path / "edited.pt"
    torch.save(raw, edited)
    with pytest.raises(PvbenchError, match=r"edited\.pt: the weights do not fit the network \(wrong shape"):
        load_model(edited)


def test_interrupted_checkpoint_write_keeps_the_old_file(pvnet_run: Path, tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / CHECKPOINT_FILE
    path.write_bytes((pvnet_run / CHECKPOINT_FILE).read_bytes())
    before = path.read_bytes()
    loaded = load_checkpoint(path)
    meta = CheckpointMeta.from_dict({**loaded.meta.to_dict(), "step": 99})
    model = create_model("pvnet", **loaded.meta.model_config)

    def killed(src, dst):
        raise KeyboardInterrupt  # the process dies between writing the temporary file and renaming it

    monkeypatch.setattr(atomic.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, model, meta)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert load_checkpoint(path).meta.step == loaded.meta.step
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_FILE]  # no temporary left behind
    save_checkpoint(path, model, meta)
    assert load_checkpoint(path).meta.step == 99


def test_workspace_layout(pvnet_run: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path / "ws"))
    assert default_model_dir("cos-pvnet", ["duck"], "cpu") == tmp_path / "ws" / "models" / "cos-pvnet-duck-cpu"
    target = default_model_dir("pvnet", ["duck"], "tiny")
    target.mkdir(parents=True)
    (target / CHECKPOINT_FILE).write_bytes((pvnet_run / CHECKPOINT_FILE).read_bytes())
    (tmp_path / "ws" / "models" / "empty").mkdir()
    assert discover_models() == [target]


# --- the pvnet-vc strategy ------------------------------------------------------------------------------------


def test_vc_head_strategy_freezes_everything_but_the_head(pvnet_run: Path, data: Path, tmp_path: Path) -> None:
    src = _state(pvnet_run)
    out = tmp_path / "vc"
    train(_opts(data, out, variant="pvnet-vc", strategy="vc-head", init_from=pvnet_run / CHECKPOINT_FILE,
                overrides={"steps": 4}))
    got = _state(out)
    body = [k for k in got if not k.startswith("head.")]
    assert len(body) > 100
    assert all(torch.equal(got[k], src[k]) for k in body)  # parameters and BN buffers, bit for bit
    assert got["head.weight"].shape[0] == src["head.weight"].shape[0] + 9
    assert not torch.equal(got["head.weight"][: src["head.weight"].shape[0]], src["head.weight"])
    meta = load_checkpoint(out).meta
    assert meta.train_config["profile"]["lr"] == 5e-3 and meta.train_config["strategy"] == "vc-head"


def test_vc_head_strategy_needs_a_fitting_init(pvnet_run: Path, data: Path, tmp_path: Path) -> None:
    with pytest.raises(PvbenchError, match="--init-from"):
        train(_opts(data, tmp_path / "a", variant="pvnet-vc", strategy="vc-head"))
    with pytest.raises(PvbenchError, match="weights .* do not fit this network"):
        train(_opts(data, tmp_path / "b", variant="cos-pvnet", strategy="vc-head",
                    init_from=pvnet_run / CHECKPOINT_FILE))
    with pytest.raises(PvbenchError, match="width"):
        train(_opts(data, tmp_path / "c", variant="pvnet-vc", strategy="vc-head",
                    init_from=pvnet_run / CHECKPOINT_FILE, overrides={"width": 0.5}))


def test_frozen_encoder_strategy_trains_all_but_the_encoder(pvnet_run: Path, data: Path, tmp_path: Path) -> None:
    src = _state(pvnet_run)
    out = tmp_path / "frozen"
    train(_opts(data, out, strategy="frozen-encoder", init_from=pvnet_run / CHECKPOINT_FILE, overrides={"steps": 4}))
    got = _state(out)
    encoder = [k for k in got if k.startswith("encoder.")]
    rest = [k for k in got if not k.startswith("encoder.") and got[k].is_floating_point()]
    assert len(encoder) > 50 and len(rest) > 10
    assert all(torch.equal(got[k], src[k]) for k in encoder)  # weights and BN statistics, bit for bit
    assert not torch.equal(got["head.weight"], src["head.weight"])
    assert sum(not torch.equal(got[k], src[k]) for k in rest if k.startswith("decoder.")) > 5
    assert load_checkpoint(out).meta.train_config["strategy"] == "frozen-encoder"


def test_frozen_encoder_strategy_refuses_a_random_encoder(data: Path, tmp_path: Path) -> None:
    with pytest.raises(PvbenchError, match="'frozen-encoder' keeps the encoder .* --encoder"):
        train(_opts(data, tmp_path / "r", strategy="frozen-encoder"))
    assert not (tmp_path / "r").exists()


def test_backbone_weights_initialise_the_encoder(data: Path, tmp_path: Path) -> None:
    encoder = ResNet18Encoder(width=1.0)
    path = tmp_path / "resnet18.pth"
    torch.save({k: v + 0.5 for k, v in encoder.state_dict().items()}, path)
    out = tmp_path / "bb"
    train(_opts(data, out, backbone_weights=path,
                overrides={"width": 1.0, "steps": 1, "batch_size": 2, "lr": 1e-9}))
    got = _state(out)
    ref = torch.load(path, weights_only=True)
    assert torch.allclose(got["encoder.conv1.weight"], ref["conv1.weight"], atol=1e-6)
    with pytest.raises(PvbenchError, match="backbone weights file not found"):
        train(_opts(data, tmp_path / "bb2", backbone_weights=tmp_path / "nope.pth"))


# --- bad input -----------------------------------------------------------------------------------------


def test_bad_input_is_a_clear_error(data: Path, tmp_path: Path, models) -> None:
    with pytest.raises(PvbenchError, match="unknown network variant 'nope'; known variants: cos-pvnet, pvnet, pvnet-vc"):
        train(_opts(data, tmp_path / "x", variant="nope"))
    with pytest.raises(PvbenchError, match="missing: dataset folder not found"):
        train(_opts(tmp_path / "missing", tmp_path / "x"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(PvbenchError, match="empty: no images"):
        train(_opts(tmp_path / "empty", tmp_path / "x"))
    cat_only = tmp_path / "cat_only"
    make_dataset(cat_only, models, [CAT], n_images=2, seed=0)
    models.subset([CAT, DUCK]).write(cat_only / "models")
    with pytest.raises(PvbenchError, match=r"no image of 'duck' \(id 9\)"):
        train(_opts(cat_only, tmp_path / "x"))
    with pytest.raises(PvbenchError, match="unknown object 'zebra'"):
        train(TrainOptions(variant="pvnet", objects=("zebra",), data=data, profile="tiny", out=tmp_path / "x"))
    with pytest.raises(PvbenchError, match="unknown training profile 'huge'; known profiles: tiny, cpu, paper"):
        train(TrainOptions(variant="pvnet", objects=("duck",), data=data, profile="huge", out=tmp_path / "x"))
    with pytest.raises(PvbenchError, match="multiple of 8"):
        train(_opts(data, tmp_path / "x", overrides={"crop": (30, 30)}))
    with pytest.raises(PvbenchError, match="CUDA is not available|only"):
        if torch.cuda.is_available():
            resolve_device(f"cuda:{torch.cuda.device_count()}")
        resolve_device("cuda")
    with pytest.raises(PvbenchError, match="not a torch device"):
        resolve_device("toaster")


def test_cli(data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    argv = ["train", "--variant", "pvnet", "--objects", "duck", "--profile", "tiny", "--data", str(data),
            "--out", str(out), "--steps", "2", "--batch-size", "4", "--crop", "32x32", "--no-progress"]
    assert cli_main(argv) == 0
    assert "loss" in capsys.readouterr().out
    assert (out / CHECKPOINT_FILE).is_file() and (out / MODEL_JSON).is_file()
    assert cli_main(argv) == 2
    assert "already holds a checkpoint" in capsys.readouterr().err
    assert cli_main([*argv, "--resume", "--lr", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "other settings" in err
    assert cli_main(["train", "--variant", "bad", "--data", str(data)]) == 2
    assert "known variants: cos-pvnet, pvnet, pvnet-vc" in capsys.readouterr().err
    assert cli_main(["train", "--list"]) == 0
    assert "paper" in capsys.readouterr().out


# --- profiles and schedules ------------------------------------------------------------------------------


def test_paper_profile_follows_the_papers() -> None:
    paper = get_profile("paper")
    assert (paper.input_scale, paper.crop, paper.width) == (1.0, (480, 640), 1.0)
    pv, cos = paper.for_variant("pvnet"), paper.for_variant("cos-pvnet")
    assert (pv.batch_size, pv.epochs, pv.lr) == (32, 200, 1e-3)
    assert (cos.batch_size, cos.epochs, cos.lr) == (20, 100, 1e-3)
    aug = paper.augment
    assert (aug.rotation_deg, aug.crop_prob, aug.blur_prob, aug.brightness, aug.contrast) == (
        30.0, 0.5, 0.5, (0.9, 1.1), (0.9, 1.1))
    # halved every 20 epochs
    spe = 10
    assert learning_rate(pv, 199, spe, 2000) == pytest.approx(1e-3)
    assert learning_rate(pv, 200, spe, 2000) == pytest.approx(5e-4)
    assert learning_rate(pv, 401, spe, 2000) == pytest.approx(2.5e-4)
    tiny = get_profile("tiny")
    assert learning_rate(tiny, 0, 2, tiny.steps) == pytest.approx(tiny.lr / tiny.warmup_steps)
    assert learning_rate(tiny, tiny.steps - 1, 2, tiny.steps) == pytest.approx(tiny.lr * tiny.lr_final_factor)
    assert get_profile("cpu").with_overrides(epochs=3).steps is None
    with pytest.raises(PvbenchError, match="unknown profile settings"):
        tiny.with_overrides(colour="red")


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("profile", PROFILES.names())
def test_a_variant_s_profile_settings_come_from_its_entry(variant: str, profile: str) -> None:
    base = get_profile(profile)
    options = get_variant(variant).profile_options(profile)
    applied = base.for_variant(variant)
    assert applied == (base.with_overrides(**options) if options else base)
    if "model_options" in options:
        assert dict(applied.model_options) == dict(options["model_options"])


def test_cos_pvnet_s_dilations_per_profile() -> None:
    rates = {p: dict(get_profile(p).for_variant("cos-pvnet").model_options).get("wsl_rates") for p in PROFILES}
    assert rates == {"tiny": (1, 2, 3), "cpu": (1, 2, 4), "paper": None}


def test_profiles_registry() -> None:
    assert PROFILES.names()[:3] == ["tiny", "cpu", "paper"]
    with pytest.raises(PvbenchError, match="already registered"):
        train_mod.register_profile(get_profile("tiny"))
    p = Profile(name="x", description="", input_scale=0.25, crop=(32, 32), width=0.25, batch_size=2,
                epochs=None, steps=1, lr=1e-3, model_options={"wsl_rates": (1, 2)})
    assert p.model_options == (("wsl_rates", (1, 2)),)  # a mapping is kept as pairs


def test_several_objects_in_one_model(models, tmp_path: Path) -> None:
    root = tmp_path / "duck_cat"
    make_dataset(root, models, [DUCK, CAT], n_images=4, seed=2)
    out = tmp_path / "multi"
    train(TrainOptions(variant="cos-pvnet", objects=("duck", "cat"), data=root, profile="tiny", out=out,
                       overrides=SHORT, progress=False))
    meta = load_checkpoint(out, objects=["duck", "cat"], num_classes=2).meta
    assert meta.num_classes == 2 and [o.id for o in meta.objects] == [DUCK, CAT]
    assert _state(out)["head.weight"].shape[0] == 3 + 2 * 18 + 2 * 9  # seg C+1, vertex 2KC, conf KC
    assert math.isfinite(_log(out)[-1]["total"])
    with pytest.raises(PvbenchError, match=r"predicts 2 objects \(duck, cat\); this run needs 1 object"):
        train(_opts(root, out, variant="cos-pvnet", resume=True))


def test_cli_default_data_is_the_rendered_dataset(tmp_path: Path, monkeypatch) -> None:
    from pvbench.commands.train import default_data

    ws = tmp_path / "ws"
    with pytest.raises(PvbenchError, match="holds no dataset; run pvbench render or pass --data"):
        default_data(ws, ("duck",))
    (ws / "datasets" / "duck-cat-occ0.4").mkdir(parents=True)
    assert default_data(ws, ("duck",)) == ws / "datasets" / "duck-cat-occ0.4"
    (ws / "datasets" / "ape-occ0.2").mkdir()
    assert default_data(ws, ("cat",)) == ws / "datasets" / "duck-cat-occ0.4"
    (ws / "datasets" / "duck-occ0.0").mkdir()
    with pytest.raises(PvbenchError, match="several datasets for duck .*choose one with --data"):
        default_data(ws, ("duck",))


def test_e_rampup_scales_the_confidence_weight() -> None:
    from pvbench.pvnet.train import e_weight_at

    w = {"l_vec": 0.5, "l_sem": 1.0, "l_e": 0.2}
    tiny = get_profile("tiny")
    assert tiny.e_rampup == 1.0 and get_profile("cpu").e_rampup == 0.0 and get_profile("paper").e_rampup == 0.0
    ramp = tiny.with_overrides(e_rampup=0.5)
    assert e_weight_at(w, ramp, 0, 100)["l_e"] == 0.0
    assert e_weight_at(w, ramp, 25, 100) == {"l_vec": 0.5, "l_sem": 1.0, "l_e": pytest.approx(0.1)}
    assert e_weight_at(w, ramp, 50, 100)["l_e"] == pytest.approx(0.2)
    assert e_weight_at(w, ramp, 99, 100)["l_e"] == pytest.approx(0.2)
    assert e_weight_at(w, get_profile("cpu"), 0, 100) == w
    assert w["l_e"] == 0.2  # not modified in place
    with pytest.raises(PvbenchError, match="e_rampup must be a fraction in"):
        tiny.with_overrides(e_rampup=1.5)


def test_the_paper_profile_without_imagenet_weights_says_so(tmp_path):
    from pvbench.pvnet.train import TrainOptions, get_profile, run_deviations

    base = dict(variant="pvnet", objects=("duck",), data=tmp_path)
    notes = run_deviations(TrainOptions(**base), get_profile("paper"))
    assert len(notes) == 1 and "ImageNet" in notes[0] and "--backbone-weights" in notes[0]
    assert run_deviations(TrainOptions(**base, backbone_weights=tmp_path / "r18.pth"), get_profile("paper")) == []
    assert run_deviations(TrainOptions(**base), get_profile("cpu")) == []


def test_a_variant_with_fewer_steps_in_a_profile_says_so(tmp_path):
    """cos-pvnet's cpu run is shorter than the other variants' (about the same time on a CPU with native
    bf16): said, with the ratio, and the numbers come from the profile, so they cannot drift from what is
    trained."""
    from pvbench.pvnet.train import TrainOptions, _resolve_profile, get_profile, run_deviations

    base = dict(objects=("duck",), data=tmp_path, profile="cpu")
    cos = TrainOptions(variant="cos-pvnet", **base)
    profile = _resolve_profile(cos)
    assert profile.steps < get_profile("cpu").steps == _resolve_profile(TrainOptions(variant="pvnet", **base)).steps
    (note,) = run_deviations(cos, profile)
    assert f"{profile.steps:,} steps" in note and f"{get_profile('cpu').steps:,}" in note
    assert f"{profile.steps / get_profile('cpu').steps:.2g}x" in note and "model.json" in note
    # the user's own length is not the profile's budget: nothing to say
    own = TrainOptions(variant="cos-pvnet", overrides={"steps": 100}, **base)
    assert run_deviations(own, _resolve_profile(own)) == []


def test_sigterm_saves_a_checkpoint_that_resumes(data: Path, tmp_path: Path) -> None:
    """`kill` (SIGTERM) stops `pvbench train` as Ctrl-C does: the state is saved and --resume finishes the run."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    args = [sys.executable, "-m", "pvbench.cli", "train", "--variant", "pvnet", "--objects", "duck", "--profile", "tiny",
            "--data", str(data), "--out", str(out), "--steps", "300", "--batch-size", "2", "--crop", "32x32",
            "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / LOG_FILE
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not log.is_file() or len(log.read_text().splitlines()) < 3):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted; continue with the same options and --resume" in err and "Traceback" not in err
    killed = load_checkpoint(out).meta
    assert 3 <= killed.step < 300, killed.step
    assert killed.cpu_s > 0 and killed.elapsed_s > 0
    done = subprocess.run([*args, "--resume"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    meta = load_checkpoint(out).meta
    assert meta.step == 300
    # wall and CPU time add up over the resume, and model.json reports both
    assert meta.cpu_s > killed.cpu_s and meta.elapsed_s > killed.elapsed_s
    described = json.loads((out / "model.json").read_text())
    assert described["cpu_time_s"] == round(meta.cpu_s, 3) and described["wall_time_s"] == round(meta.elapsed_s, 3)
    assert [r["step"] for r in _log(out)] == list(range(1, 301))


def test_a_setting_added_later_at_its_default_is_no_difference() -> None:
    from pvbench.pvnet.train import added_setting_defaults, config_differences

    old = {"profile": {"lr": 0.001}, "loss": {"weights": {"l_vec": 1.0}}}
    new = {"profile": {"lr": 0.001, "proxy_weight": 0.0}, "loss": {"weights": {"l_vec": 1.0, "l_proxy": 0.0}}}
    assert config_differences(old, new, added_setting_defaults()) == []
    on = {"profile": {"lr": 0.001, "proxy_weight": 0.05}, "loss": {"weights": {"l_vec": 1.0, "l_proxy": 0.05}}}
    assert config_differences(old, on, added_setting_defaults()) == [
        "loss.weights.l_proxy: (unset) -> 0.05", "profile.proxy_weight: (unset) -> 0.05"]
    assert config_differences(old, new) == ["loss.weights.l_proxy: (unset) -> 0.0", "profile.proxy_weight: (unset) -> 0.0"]


def test_several_datasets_are_pooled(data: Path, models, tmp_path: Path) -> None:
    """`--data A --data B`: the images of both, recorded as lists; a dataset without the object is refused."""
    other = tmp_path / "other"
    make_dataset(other, models, [DUCK], n_images=6, seed=12)
    out = tmp_path / "pooled"
    result = train(_opts([data, other], out))
    meta = json.loads((out / MODEL_JSON).read_text())
    assert meta["data"]["images"] == 16 + 6
    assert [Path(r) for r in meta["data"]["root"]] == [data.resolve(), other.resolve()]
    assert len(meta["data"]["manifest_hash"]) == 2
    again = train(_opts([data, other], out, resume=True))
    assert again.start_step == result.steps  # finished: the same sources resume
    cats = tmp_path / "cats"
    make_dataset(cats, models, [CAT], n_images=2, seed=13)
    with pytest.raises(PvbenchError, match="no image of|no model of"):
        train(_opts([data, cats], tmp_path / "bad"))
