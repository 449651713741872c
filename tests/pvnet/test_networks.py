"""Tests of the registered networks, parametrized over the registry."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from pvbench.errors import PvbenchError
from pvbench.pvnet.losses import pixel_grid, total_loss
from pvbench.pvnet.filters import PIXEL_FILTERS
from pvbench.pvnet.profiles import PROFILES
from pvbench.pvnet.registry import VARIANTS as VARIANT_REGISTRY
from pvbench.pvnet.registry import create_model, get_variant, list_variants, register_variant
from pvbench.pvnet.resnet import ResNet18Encoder, load_backbone_weights

VARIANTS = list_variants()
SMALL = {"width": 0.25, "num_keypoints": 3}
#: torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in ``fc``.
RESNET18_WITHOUT_FC = 11_689_512 - 513_000


def _n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _expected_channels(model: nn.Module, k: int, c: int) -> dict[str, int]:
    out = {"seg": c + 1, "vertex": 2 * k * c}
    if model.conf_range is not None:
        out["conf"] = k * c
    return out


def _batch(b: int, k: int, h: int, w: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Labels for one object: an ellipse mask, random keypoints, unit vectors to them."""
    g = torch.Generator().manual_seed(seed)
    xy = pixel_grid(h, w)  # (H, W, 2)
    centre = torch.tensor([w / 2, h / 2])
    mask = (((xy - centre) / torch.tensor([w / 3, h / 3])) ** 2).sum(-1) < 1  # (H, W)
    mask = mask.expand(b, h, w).clone()
    kps = torch.rand(b, k, 2, generator=g) * torch.tensor([w, h])  # (B, K, 2)
    diff = kps[:, :, None, None, :] - xy[None, None]  # (B, K, H, W, 2)
    unit = diff / diff.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    vertex = unit.permute(0, 1, 4, 2, 3).reshape(b, 2 * k, h, w) * mask[:, None]
    return {"mask": mask, "vertex": vertex, "keypoints_2d": kps}


@pytest.mark.parametrize("name", VARIANTS)
def test_forward_shapes_dtypes_finite(name: str) -> None:
    model = create_model(name, **SMALL).eval()
    with torch.no_grad():
        out = model(torch.randn(2, 3, 32, 48))
    expected = _expected_channels(model, k=3, c=1)
    assert set(out) == set(expected)
    for key, channels in expected.items():
        assert out[key].shape == (2, channels, 32, 48), key
        assert out[key].dtype == torch.float32, key
        assert torch.isfinite(out[key]).all(), key


@pytest.mark.parametrize("name", VARIANTS)
def test_conf_in_documented_range(name: str) -> None:
    model = create_model(name, **SMALL).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 32, 32) * 5)
    if model.conf_range is None:
        assert "conf" not in out
        return
    lo, hi = model.conf_range
    assert out["conf"].min() >= lo and out["conf"].max() <= hi


@pytest.mark.parametrize("name", VARIANTS)
def test_several_objects_channel_layout(name: str) -> None:
    model = create_model(name, width=0.25, num_keypoints=2, num_classes=3).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 16, 24))
    for key, channels in _expected_channels(model, k=2, c=3).items():
        assert out[key].shape == (1, channels, 16, 24), key


@pytest.mark.parametrize("name", VARIANTS)
def test_backward_reaches_every_parameter(name: str) -> None:
    torch.manual_seed(0)
    model = create_model(name, **SMALL).train()
    batch = _batch(2, 3, 64, 64)
    out = model(torch.randn(2, 3, 64, 64))
    total_loss(name, out, batch)["total"].backward()
    for pname, p in model.named_parameters():
        assert p.requires_grad
        assert p.grad is not None, f"{pname}: no gradient"
        assert torch.isfinite(p.grad).all(), f"{pname}: non-finite gradient"
        assert p.grad.abs().sum() > 0, f"{pname}: all-zero gradient"


@pytest.mark.parametrize("name", VARIANTS)
def test_encoder_output_stride_8(name: str) -> None:
    model = create_model(name, **SMALL).eval()
    with torch.no_grad():
        f = model.encoder(torch.randn(1, 3, 32, 48))
    enc = model.encoder
    assert f.s2.shape == (1, enc.s2_channels, 16, 24)
    assert f.s4.shape == (1, enc.s4_channels, 8, 12)
    assert f.s8.shape == (1, enc.s8_channels, 4, 6)
    assert f.out.shape == (1, enc.out_channels, 4, 6)


@pytest.mark.parametrize("name", VARIANTS)
@pytest.mark.parametrize("shape", [(1, 3, 30, 48), (1, 3, 32, 44)])
def test_input_not_divisible_by_8(name: str, shape: tuple[int, ...]) -> None:
    model = create_model(name, **SMALL)
    with pytest.raises(PvbenchError, match="divisible by 8"):
        model(torch.zeros(shape))


@pytest.mark.parametrize("name", VARIANTS)
def test_wrong_input_channels(name: str) -> None:
    with pytest.raises(PvbenchError, match=r"\(B, 3, H, W\)"):
        create_model(name, **SMALL)(torch.zeros(1, 1, 32, 32))


def test_unknown_variant_lists_known_names() -> None:
    with pytest.raises(PvbenchError) as info:
        create_model("no-such-net")
    message = str(info.value)
    assert "no-such-net" in message
    for name in VARIANTS:
        assert name in message


def test_unknown_config_key_is_clear() -> None:
    with pytest.raises(PvbenchError, match="widht"):
        create_model("pvnet", widht=0.5)
    with pytest.raises(PvbenchError, match="width"):
        create_model("pvnet", width=0)


def test_duplicate_registration_refused() -> None:
    with pytest.raises(PvbenchError, match="already registered"):
        register_variant("pvnet")(lambda **cfg: nn.Identity())


def test_builtin_variants_and_extra_losses() -> None:
    assert VARIANT_REGISTRY.names()[:3] == ["pvnet", "pvnet-vc", "cos-pvnet"]  # the tables' order
    assert get_variant("pvnet").extra_loss is None
    assert get_variant("pvnet-vc").extra_loss is not None
    assert get_variant("cos-pvnet").extra_loss is not None


@pytest.mark.parametrize("name", VARIANTS)
def test_every_entry_names_a_filter_and_labels_what_it_reads(name: str) -> None:
    entry = get_variant(name)
    flt = PIXEL_FILTERS.get(entry.pixel_filter)
    assert (entry.oracle_conf is not None) == flt.needs_conf  # the oracle can feed the filter
    assert (entry.extra_loss is not None) == (create_model(name, **SMALL).conf_range is not None)
    assert set(entry.profiles) <= set(PROFILES)


def test_register_variant_checks_the_filter_and_unregisters() -> None:
    with pytest.raises(PvbenchError, match="unknown pixel filter 'nope'"):
        register_variant("x-net", pixel_filter="nope")
    register_variant("x-net", profiles={"tiny": {"batch_size": 2}})(lambda **cfg: nn.Identity())
    try:
        assert VARIANT_REGISTRY.names()[-1] == "x-net" and get_variant("x-net").pixel_filter == "plain"
        assert get_variant("x-net").profile_options("tiny") == {"batch_size": 2}
        assert get_variant("x-net").profile_options("cpu") == {}
    finally:
        VARIANT_REGISTRY.unregister("x-net")
    assert "x-net" not in VARIANT_REGISTRY


@pytest.mark.parametrize("name", VARIANTS)
def test_width_multiplier_scales_parameters(name: str) -> None:
    full = _n_params(create_model(name, width=1.0))
    half = _n_params(create_model(name, width=0.5))
    quarter = _n_params(create_model(name, width=0.25))
    # Convolutions dominate and scale with width^2.
    assert 0.24 < half / full < 0.26
    assert 0.055 < quarter / full < 0.07


def test_encoder_parameter_count_matches_resnet18() -> None:
    assert _n_params(ResNet18Encoder(width=1.0)) == RESNET18_WITHOUT_FC


def test_full_width_pvnet_parameter_count() -> None:
    # Official PVNet (ResNet-18 backbone) is about 12.9 M parameters.
    n = _n_params(create_model("pvnet"))
    assert n == 12_957_748
    # pvnet-vc: K = 9 more channels in the 1x1 head on 32 features (+ bias).
    assert _n_params(create_model("pvnet-vc")) - n == 9 * (32 + 1)


def _torchvision_style_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = {
        k: torch.randn(v.shape, generator=g) if v.is_floating_point() else v.clone()
        for k, v in ResNet18Encoder(width=1.0).state_dict().items()
        if not k.endswith("num_batches_tracked")
    }
    sd["fc.weight"] = torch.zeros(1000, 512)
    sd["fc.bias"] = torch.zeros(1000)
    return sd


def test_load_torchvision_style_state_dict(tmp_path: Path) -> None:
    sd = _torchvision_style_state_dict()
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    model = create_model("pvnet", backbone_weights=path)
    loaded = model.encoder.state_dict()
    keys = ("conv1.weight", "bn1.running_var", "layer3.0.downsample.0.weight", "layer4.1.bn2.bias")
    for key in keys:
        assert torch.equal(loaded[key], sd[key]), key


def test_bad_weights_file_is_clear(tmp_path: Path) -> None:
    encoder = ResNet18Encoder(width=1.0)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(PvbenchError, match="garbage.pth"):
        load_backbone_weights(encoder, garbage)
    with pytest.raises(PvbenchError, match="missing.pth.*not found"):
        load_backbone_weights(encoder, tmp_path / "missing.pth")


def test_weights_key_problems_are_named(tmp_path: Path) -> None:
    sd = _torchvision_style_state_dict()
    del sd["layer2.1.bn2.bias"]
    sd["head.extra"] = torch.zeros(1)
    path = tmp_path / "partial.pth"
    torch.save(sd, path)
    with pytest.raises(PvbenchError) as info:
        load_backbone_weights(ResNet18Encoder(width=1.0), path)
    assert "layer2.1.bn2.bias" in str(info.value) and "head.extra" in str(info.value)


def test_weights_for_other_width_name_the_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "full.pth"
    torch.save(_torchvision_style_state_dict(), path)
    with pytest.raises(PvbenchError, match="shape mismatch.*conv1.weight"):
        load_backbone_weights(ResNet18Encoder(width=0.25), path)


@pytest.mark.parametrize("name", list_variants())
def test_channels_last_layout_gives_the_nchw_outputs(name: str) -> None:
    """The channels-last computation is a layout choice: same outputs (to float tolerance), NCHW strides."""
    torch.manual_seed(3)
    net = create_model(name, width=0.25).eval()
    assert net.head.weight.is_contiguous(memory_format=torch.channels_last)
    ref = create_model(name, width=0.25).eval()
    ref.channels_last = False
    ref.load_state_dict(net.state_dict())
    ref.to(memory_format=torch.contiguous_format)
    x = torch.randn(2, 3, 64, 48)
    with torch.no_grad():
        a, b = net(x), ref(x)
    for k in a:
        assert a[k].stride() == b[k].stride()  # channel slices of an NCHW tensor, as without it
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("profile", PROFILES.names())
@pytest.mark.parametrize("name", VARIANTS)
@pytest.mark.parametrize("num_classes", [1, 2])
def test_head_reads_at_least_as_many_channels_as_it_writes(name: str, profile: str, num_classes: int) -> None:
    """At every profile's width (and narrower), the 1x1 head reads >= max(32, its outputs) channels."""
    prof = PROFILES.get(profile).for_variant(name)
    options = dict(prof.model_options) if getattr(prof, "model_options", None) else {}
    for width in sorted({prof.width, 0.25, 0.125}):
        model = create_model(name, width=width, num_keypoints=9, num_classes=num_classes, **options)
        head = model.head
        assert isinstance(head, nn.Conv2d) and head.kernel_size == (1, 1)
        assert head.in_channels >= max(32, head.out_channels), (
            f"{name} at width {width} ({profile}): head reads {head.in_channels}, writes {head.out_channels}"
        )
