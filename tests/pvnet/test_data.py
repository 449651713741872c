"""The training data pipeline: vector-field labels, scale mapping, augmentation, the Dataset."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from pvbench.dataset.reader import BopDataset
from pvbench.dataset.synthetic import make_dataset
from pvbench.errors import PvbenchError
from pvbench.geometry.camera import LINEMOD_CAMERA, project_points
from pvbench.geometry.transforms import make_transform
from pvbench.pvnet.data import (
    AugmentConfig,
    InputSpec,
    PoseDataset,
    augment_sample,
    batch_vector_field,
    normalize_image,
    prepare_input,
    resize_label_map,
    to_input_pixels,
    to_original_pixels,
    vector_field,
)

DUCK, CAT = 9, 6
GEOMETRY_ONLY = AugmentConfig(crop_prob=1.0, blur_prob=0.0, brightness=(1.0, 1.0), contrast=(1.0, 1.0))


@pytest.fixture(scope="module")
def duck_root(tmp_path_factory, models):
    root = tmp_path_factory.mktemp("duck_data")
    make_dataset(root, models, [DUCK], n_images=6, seed=3)
    return root


@pytest.fixture(scope="module")
def duck_cat_root(tmp_path_factory, models):
    root = tmp_path_factory.mktemp("duck_cat_data")
    make_dataset(root, models, [DUCK, CAT], n_images=4, seed=5)
    return root


# --- vector fields -----------------------------------------------------------------------------


def test_vector_field_hand_computed() -> None:
    mask = torch.zeros(3, 4, dtype=torch.bool)
    mask[0, 0] = mask[1, 0] = mask[2, 3] = True
    kps = torch.tensor([[3.0, 1.0], [3.0, 4.0], [3.0, 2.0]])  # (K=3, 2) as (x, y)
    field = vector_field(mask, kps)  # (6, 3, 4)
    assert field.shape == (6, 3, 4) and field.dtype == torch.float32
    # pixel (row 1, col 0) = (x 0, y 1): to (3, 1) is (1, 0); to (3, 4) is (3, 3)/sqrt(18)
    assert field[0:2, 1, 0].tolist() == [1.0, 0.0]
    assert torch.allclose(field[2:4, 1, 0], torch.tensor([1.0, 1.0]) / math.sqrt(2))
    # pixel (row 0, col 0) = (0, 0): to (3, 4) is (0.6, 0.8)
    assert torch.allclose(field[2:4, 0, 0], torch.tensor([0.6, 0.8]))
    # pixel (row 2, col 3) = (3, 2) is keypoint 2 itself: zero; to (3, 1) is (0, -1)
    assert field[4:6, 2, 3].tolist() == [0.0, 0.0]
    assert field[0:2, 2, 3].tolist() == [0.0, -1.0]
    # zero outside the mask
    assert not field[:, ~mask].any()


def test_vector_field_unit_and_pointing_at_keypoints() -> None:
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(20, 30, generator=g) > 0.5
    kps = torch.rand(4, 2, generator=g) * torch.tensor([30.0, 20.0]) + 0.25  # never on a pixel centre
    field = vector_field(mask, kps).reshape(4, 2, 20, 30)
    ys, xs = torch.nonzero(mask, as_tuple=True)
    p = torch.stack([xs, ys], -1).float()  # (N, 2)
    for k in range(4):
        v = field[k][:, ys, xs].T  # (N, 2)
        assert torch.allclose(v.norm(dim=-1), torch.ones(len(p)), atol=1e-6)
        d = kps[k] - p
        cross = d[:, 0] * v[:, 1] - d[:, 1] * v[:, 0]
        assert torch.allclose(cross, torch.zeros_like(cross), atol=1e-4)
        assert ((d * v).sum(-1) > 0).all()


def test_batch_vector_field_multi_object_channels_are_object_major() -> None:
    labels = torch.zeros(2, 6, 8, dtype=torch.long)
    labels[:, 1:3, 1:4] = 1
    labels[:, 3:5, 4:7] = 2
    kps = torch.rand(2, 2, 3, 2) * 6  # (B, C, K, 2)
    field = batch_vector_field(labels, kps, num_classes=2)
    assert field.shape == (2, 12, 6, 8)
    for c in range(2):
        expected = vector_field(labels == c + 1, kps[:, c])
        assert torch.equal(field[:, 6 * c : 6 * (c + 1)], expected)


# --- scale mapping and the inference input ----------------------------------------------------------


def test_input_pixel_mapping_matches_camera_resized() -> None:
    cam = LINEMOD_CAMERA
    T = make_transform(np.eye(3), np.array([0.03, -0.02, 0.6]))
    pts = np.array([[0.0, 0.0, 0.0], [0.05, 0.02, 0.01], [-0.04, 0.03, -0.02]])
    uv = project_points(cam.K, T, pts)
    small = cam.resized(160, 120)
    uv_small = project_points(small.K, T, pts)
    mapped = to_input_pixels(uv, (480, 640), (120, 160))
    assert np.allclose(mapped, uv_small, atol=1e-9)
    assert np.allclose(to_original_pixels(mapped, (480, 640), (120, 160)), uv, atol=1e-9)


def test_prepare_input_resizes_pads_and_normalises() -> None:
    spec = InputSpec(input_scale=0.33)
    rgb = np.empty((480, 640, 3), np.uint8)
    rgb[:] = np.round(np.array(spec.mean) * 255).astype(np.uint8)
    p = prepare_input(rgb, spec)
    assert p.input_hw == (158, 211)
    assert tuple(p.image.shape) == (1, 3, 160, 216)
    assert p.image.abs().max() < 0.02  # the mean colour normalises to ~0, and so does the padding
    assert tuple(p.unpad(p.image).shape) == (1, 3, 158, 211)
    assert p.camera(LINEMOD_CAMERA).width == 211
    centre = np.array([[319.5, 239.5]])  # the image centre stays the centre
    assert np.allclose(p.to_input(centre), [[105.0, 78.5]], atol=1e-9)
    assert np.allclose(p.to_original(torch.tensor([[105.0, 78.5]])), centre)


def test_normalize_image_values() -> None:
    spec = InputSpec()
    x = normalize_image(np.full((2, 2, 3), 255, np.uint8), spec)
    assert x.shape == (3, 2, 2)
    assert torch.allclose(x[:, 0, 0], (1 - torch.tensor(spec.mean)) / torch.tensor(spec.std))


def test_resize_label_map_keeps_classes() -> None:
    labels = np.zeros((40, 40), np.uint8)
    labels[0:20, 0:20] = 1
    labels[20:40, 20:40] = 2
    small = resize_label_map(labels, (10, 10), 2)
    assert (small[:5, :5] == 1).all() and (small[5:, 5:] == 2).all() and (small[:5, 5:] == 0).all()


# --- augmentation ----------------------------------------------------------------------------------


def _blob_image(h: int, w: int, centres: np.ndarray, channel: int) -> np.ndarray:
    """An image whose ``channel`` holds a Gaussian blob (sigma 1.5 px) at each ``centres[k]``."""
    ys, xs = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.float32)
    for cx, cy in centres:
        img[..., channel] += 200.0 * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 1.5**2))
    return img.clip(0, 255).astype(np.uint8)


def _centroid(channel: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[0 : channel.shape[0], 0 : channel.shape[1]]
    w = channel.astype(np.float64)
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_augmentation_moves_image_mask_and_keypoints_together(seed: int) -> None:
    """Dots drawn at the keypoints land on the transformed keypoints; the mask follows the image;
    the vectors of every object pixel point at the keypoints seen in the warped image."""
    h, w = 120, 160
    labels = np.zeros((h, w), np.uint8)
    labels[40:80, 50:100] = 1
    kps = np.array([[[60.0, 50.0], [90.0, 70.0], [75.0, 60.0]]])  # (C=1, K=3, 2)
    mask_img = np.repeat((labels * 255)[..., None], 3, axis=2)
    out_mask_img, out_labels, out_kp, affine = augment_sample(
        mask_img, labels, kps, 0, (64, 64), GEOMETRY_ONLY, np.random.default_rng(seed)
    )
    assert out_labels.shape == (64, 64) and out_labels.any()
    # the image and the label map went through the same warp
    agree = ((out_mask_img[..., 0] > 127) == (out_labels == 1)).mean()
    assert agree > 0.99
    # a keypoint drawn into the image ends where the returned keypoint is
    seen = []
    for k in range(3):
        img = _blob_image(h, w, kps[0, k : k + 1], channel=0)
        out_img, _, _, _ = augment_sample(img, labels, kps, 0, (64, 64), GEOMETRY_ONLY, np.random.default_rng(seed))
        if out_img[..., 0].sum() < 0.9 * img[..., 0].sum():  # the dot left the crop: nothing to compare
            seen.append(None)
            continue
        c = _centroid(out_img[..., 0])
        assert np.allclose(c, out_kp[0, k], atol=0.3), (k, c, out_kp[0, k])
        seen.append(c)
    assert np.allclose(out_kp[0], kps[0] @ affine[:, :2].T + affine[:, 2])
    # vectors from the warped mask point at the keypoints found in the warped image
    mask_t = torch.from_numpy(out_labels == 1)
    ys, xs = torch.nonzero(mask_t, as_tuple=True)
    field = vector_field(mask_t, torch.from_numpy(out_kp[0]).float()).reshape(3, 2, 64, 64)
    for k, c in enumerate(seen):
        if c is None:
            continue
        d = torch.tensor(c, dtype=torch.float32) - torch.stack([xs, ys], -1).float()
        far = d.norm(dim=-1) > 4
        v = field[k][:, ys, xs].T
        cos = (d[far] * v[far]).sum(-1) / d[far].norm(dim=-1)
        assert cos.min() > math.cos(math.radians(6)), float(cos.min())


def test_augmentation_rotation_scale_crop_ranges() -> None:
    labels = np.zeros((120, 160), np.uint8)
    labels[50:70, 70:90] = 1
    kps = np.array([[[80.0, 60.0], [85.0, 60.0]]])
    angles, scales = [], []
    for seed in range(40):
        _, out_labels, out_kp, m = augment_sample(
            np.zeros((120, 160, 3), np.uint8), labels, kps, 0, (64, 64), AugmentConfig(), np.random.default_rng(seed)
        )
        a = m[:, :2]
        scales.append(math.sqrt(abs(np.linalg.det(a))))
        angles.append(math.degrees(math.atan2(-a[0, 1], a[0, 0])))
        # the whole (small) object fits: it is entirely inside the crop
        assert out_labels.sum() > 0.75 * labels.sum() * scales[-1] ** 2
        assert (out_kp >= -0.5).all() and (out_kp <= 63.5).all()
    assert max(abs(x) for x in angles) <= 30.0 + 1e-9 and max(abs(x) for x in angles) > 15
    assert min(scales) >= 0.8 - 1e-9 and max(scales) <= 1.2 + 1e-9
    assert sum(abs(s - 1) < 1e-12 for s in scales) > 5  # crop (rescale) with probability 0.5 only


def test_photometric_augmentation_leaves_geometry_alone() -> None:
    rng_img = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    labels = np.zeros((120, 160), np.uint8)
    labels[40:80, 50:100] = 1
    kps = np.array([[[60.0, 50.0], [90.0, 70.0]]])
    photometric = dataclasses.replace(GEOMETRY_ONLY, blur_prob=1.0, brightness=(0.9, 1.1), contrast=(0.9, 1.1))
    a = augment_sample(rng_img, labels, kps, 0, (64, 64), GEOMETRY_ONLY, np.random.default_rng(7))
    b = augment_sample(rng_img, labels, kps, 0, (64, 64), photometric, np.random.default_rng(7))
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert not np.array_equal(a[0], b[0])
    assert b[0].min() >= 0 and b[0].max() <= 255


def test_the_colour_jitter_casts_colours_within_its_ranges_and_is_off_by_default() -> None:
    from pvbench.pvnet.augment import colour_jitter

    img = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    labels = np.zeros((120, 160), np.uint8)
    labels[40:80, 50:100] = 1
    kps = np.array([[[60.0, 50.0], [90.0, 70.0]]])
    # off (every profile's default): not one draw more, so every sample stays as it was
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    a = augment_sample(img, labels, kps, 0, (64, 64), AugmentConfig(), rng_a)
    b = augment_sample(img, labels, kps, 0, (64, 64), AugmentConfig(colour_prob=0.0), rng_b)
    assert AugmentConfig().colour_prob == 0.0 and np.array_equal(a[0], b[0]) and rng_a.random() == rng_b.random()
    # on: the geometry is the same, the colours are not
    c = augment_sample(img, labels, kps, 0, (64, 64), dataclasses.replace(GEOMETRY_ONLY, colour_prob=1.0),
                       np.random.default_rng(7))
    g = augment_sample(img, labels, kps, 0, (64, 64), GEOMETRY_ONLY, np.random.default_rng(7))
    assert np.array_equal(c[1], g[1]) and np.array_equal(c[2], g[2]) and not np.array_equal(c[0], g[0])
    # on a grey image the saturation does nothing: each channel is the grey times its gain plus its offset
    cfg = AugmentConfig(colour_gain=(0.6, 1.4), colour_offset=25.0)
    grey = np.full((8, 8, 3), 100.0, np.float32)
    channel_means = []
    for seed in range(200):
        out = colour_jitter(grey, cfg, np.random.default_rng(seed))
        assert out.shape == grey.shape and np.ptp(out.reshape(-1, 3), axis=0).max() < 1e-3  # one value per channel
        channel_means.append(out[0, 0])
    v = np.array(channel_means)
    assert v.min() >= 0.6 * 100 - 25 - 1e-3 and v.max() <= 1.4 * 100 + 25 + 1e-3
    assert v.min() < 50 and v.max() > 150  # the ranges are used
    assert np.corrcoef(v[:, 0], v[:, 2])[0, 1] < 0.3  # each channel its own gain: a colour cast, not a brightness
    # the saturation scales the colours about each pixel's grey: 0 makes the image grey
    flat = AugmentConfig(saturation=(0.0, 0.0), colour_gain=(1.0, 1.0), colour_offset=0.0)
    out = colour_jitter(img.astype(np.float32), flat, np.random.default_rng(1))
    assert np.ptp(out, axis=2).max() < 1e-3
    assert np.allclose(out[..., 0], img.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32), atol=1e-3)
    for bad, match in ((dict(colour_prob=1.5), "'colour_prob' must be in \\[0, 1\\], got 1.5"),
                       (dict(colour_gain=(1.4, 0.6)), "'colour_gain' must be \\(low, high\\)"),
                       (dict(saturation=(-0.1, 1.0)), "'saturation' must be \\(low, high\\) with 0 <= low"),
                       (dict(colour_offset=300.0), "'colour_offset' must be in \\[0, 255\\] levels, got 300.0")):
        with pytest.raises(PvbenchError, match=match):
            AugmentConfig(**bad)


def test_augment_config_validates() -> None:
    with pytest.raises(PvbenchError, match="crop_prob"):
        AugmentConfig(crop_prob=1.5)
    with pytest.raises(PvbenchError, match="brightness"):
        AugmentConfig(brightness=(1.1, 0.9))


# --- the Dataset ---------------------------------------------------------------------------------------


def test_dataset_sample_is_consistent(duck_root) -> None:
    """Each augmented sample: unit vectors on the mask pointing at its keypoints; the mask covers the
    object's flat colour in the image (the synthetic data paints the visible object in one colour)."""
    spec = InputSpec(0.5)
    ds = PoseDataset(BopDataset(duck_root, "train"), [DUCK], spec, (64, 64), AugmentConfig(blur_prob=0.0), seed=1)
    assert len(ds) == 6 and ds.num_classes == 1
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s = ds[i]
            assert s["image"].shape == (3, 64, 64) and s["image"].dtype == torch.float32
            assert s["mask"].shape == (64, 64) and s["mask"].dtype == torch.bool
            assert s["keypoints_2d"].shape == (9, 2) and s["vertex"].shape == (18, 64, 64)
            mask = s["mask"]
            assert mask.sum() > 20
            v = s["vertex"].reshape(9, 2, 64, 64)
            assert torch.allclose(v.norm(dim=1)[:, mask], torch.ones(9, int(mask.sum())), atol=1e-5)
            assert not s["vertex"][:, ~mask].any()
            ys, xs = torch.nonzero(mask, as_tuple=True)
            p = torch.stack([xs, ys], -1).float()
            for k in range(9):
                d = s["keypoints_2d"][k] - p
                vk = v[k][:, ys, xs].T
                cross = d[:, 0] * vk[:, 1] - d[:, 1] * vk[:, 0]
                assert cross.abs().max() < 1e-3 * max(1.0, float(d.norm(dim=-1).max()))
            # image vs mask: inside the (eroded) mask the colour is flat, outside it is noise
            rgb = s["image"] * torch.tensor(spec.std).view(3, 1, 1) + torch.tensor(spec.mean).view(3, 1, 1)
            inner = mask.clone()
            inner[1:] &= mask[:-1]; inner[:-1] &= mask[1:]; inner[:, 1:] &= mask[:, :-1]; inner[:, :-1] &= mask[:, 1:]  # noqa: E702
            colour = rgb[:, inner].median(dim=1).values
            inside = (rgb[:, inner] - colour[:, None]).abs().max(dim=0).values
            assert (inside < 0.08).float().mean() > 0.9


def test_dataset_is_seeded_per_sample(duck_root) -> None:
    source = BopDataset(duck_root, "train")
    a = PoseDataset(source, [DUCK], InputSpec(0.25), (32, 32), AugmentConfig(), seed=4)
    b = PoseDataset(source, [DUCK], InputSpec(0.25), (32, 32), AugmentConfig(), seed=4, cache=True)
    for key in ("image", "mask", "keypoints_2d", "vertex"):
        assert torch.equal(a[2][key], b[2][key])
        assert torch.equal(a[2][key], a[2][key])
    b.set_epoch(1)
    assert not torch.equal(a[2]["keypoints_2d"], b[2]["keypoints_2d"])
    # an (epoch, index) key draws that epoch's sample whatever the current epoch
    assert torch.equal(b[2]["image"], a[(1, 2)]["image"]) and torch.equal(a[(0, 2)]["image"], a[2]["image"])


def test_step_batches_resume_and_workers_give_the_same_batches(duck_root) -> None:
    from torch.utils.data import DataLoader

    from pvbench.pvnet.determinism import epoch_batches
    from pvbench.pvnet.loop import StepBatches

    whole = list(StepBatches(10, 3, 5, 3, 0, 8))
    assert len(whole) == 8 and whole[:3] == [[(0, i) for i in b] for b in epoch_batches(10, 3, 5, 0)]
    assert whole[3] == [(1, i) for i in epoch_batches(10, 3, 5, 1)[0]]
    assert list(StepBatches(10, 3, 5, 3, 4, 8)) == whole[4:] and len(StepBatches(10, 3, 5, 3, 4, 8)) == 4
    ds = PoseDataset(BopDataset(duck_root, "train"), [DUCK], InputSpec(0.25), (32, 32), AugmentConfig(), seed=4)
    sampler = StepBatches(len(ds), 2, 0, len(ds) // 2, 0, len(ds) // 2 + 2)  # into the second epoch
    serial = list(DataLoader(ds, batch_sampler=sampler))
    worker = list(DataLoader(ds, batch_sampler=sampler, num_workers=1))
    assert len(serial) == len(worker) == len(sampler)
    for x, y in zip(serial, worker):
        assert torch.equal(x["image"], y["image"]) and torch.equal(x["index"], y["index"])


def test_dataset_without_crop_is_the_padded_inference_input(duck_root) -> None:
    source = BopDataset(duck_root, "train")
    spec = InputSpec(0.33)
    ds = PoseDataset(source, [DUCK], spec, None, None)
    s = ds[0]
    sample = source.load(source.labels[ds.items[0].label_index], depth=False)
    p = prepare_input(sample.rgb, spec)
    assert s["image"].shape == p.image.shape[1:]
    assert torch.allclose(s["image"], p.image[0], atol=1e-6)
    kp_full = source.keypoints_2d(sample.label, 0)
    assert np.allclose(s["keypoints_2d"].numpy(), p.to_input(kp_full), atol=1e-4)


def test_dataset_several_objects(duck_cat_root) -> None:
    source = BopDataset(duck_cat_root, "train")
    ds = PoseDataset(source, [DUCK, CAT], InputSpec(0.25), (64, 64), AugmentConfig(), seed=0)
    s = ds[0]
    assert s["mask"].dtype == torch.int64 and set(s["mask"].unique().tolist()) <= {0, 1, 2}
    assert s["keypoints_2d"].shape == (2, 9, 2) and s["vertex"].shape == (36, 64, 64)
    for c in range(2):
        expected = vector_field(s["mask"] == c + 1, s["keypoints_2d"][c])
        assert torch.equal(s["vertex"][18 * c : 18 * (c + 1)], expected)


def test_dataset_without_images_of_the_object(tmp_path, models) -> None:
    make_dataset(tmp_path, models, [DUCK], n_images=2, seed=0)
    models.subset([CAT, DUCK]).write(tmp_path / "models")  # cat is a model, but in no image
    source = BopDataset(tmp_path, "train")
    with pytest.raises(PvbenchError, match=r"no image of 'cat' \(id 6\).*objects annotated: duck \(9\)"):
        PoseDataset(source, [CAT], InputSpec(0.25), (32, 32))
