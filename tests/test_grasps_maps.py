"""Training targets (centre-third rectangles) and the decoder (smoothing + peak_local_max)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from graspsam.structures.grasp_maps import decode_grasp_maps, draw_grasp_maps
from graspsam.structures.grasps import Grasps
from graspsam.structures.map_filters import find_peaks, gaussian_blur, max_filter


def test_centre_third_is_filled_with_full_opening_and_angle():
    g = Grasps([[50, 40]], 0.0, width=30, jaw=10, quality=1)
    m = draw_grasp_maps(g, (80, 100), width_scale=60)
    rows, cols = np.nonzero(m.quality)
    # The third of a 30-px opening is 10 px along x; the jaw 10 px along y (inclusive boundaries).
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (45, 55, 35, 45)
    assert np.allclose(m.width[m.quality > 0], 0.5)  # 30 / 60, the full opening
    assert np.allclose(m.angle_cos[m.quality == 0], 1) and np.allclose(m.angle_sin[m.quality == 0], 0)


def test_later_rectangles_overwrite_and_width_is_clipped():
    g = Grasps([[20, 20], [20, 20]], [0.0, np.pi / 4], [30, 300], [10, 10], 1)
    m = draw_grasp_maps(g, (40, 40), width_scale=100)
    assert np.isclose(m.angle_sin[20, 20], 1.0)  # sin(2 * 45 deg): the second grasp won
    assert m.width.max() == 1.0


def test_narrowest_overlap_keeps_the_narrowest_grasp_at_each_pixel():
    # A short-axis grasp (90 deg, 24 px) then a long-axis one (0 deg, 60 px), same centre: file order
    # lets the wide one win at the centre; "narrowest" keeps the narrow one there, and the wide one's
    # cells that the narrow one does not cover keep the wide grasp.
    g = Grasps([[30, 30], [30, 30]], [np.pi / 2, 0.0], [24, 60], [12, 12], 1)
    last = draw_grasp_maps(g, (60, 60), width_scale=100)
    narrow = draw_grasp_maps(g, (60, 60), width_scale=100, overlap="narrowest")
    assert np.isclose(last.width[30, 30], 0.6) and np.isclose(last.angle_cos[30, 30], 1.0)
    assert np.isclose(narrow.width[30, 30], 0.24) and np.isclose(narrow.angle_cos[30, 30], -1.0)
    assert np.isclose(narrow.width[30, 39], 0.6)  # 9 px along x: inside the wide grasp's third only
    assert (narrow.quality == last.quality).all()
    # Reversing the file order changes nothing for "narrowest".
    flipped = Grasps(g.center[::-1], g.angle[::-1], g.width[::-1], g.jaw[::-1], 1)
    again = draw_grasp_maps(flipped, (60, 60), width_scale=100, overlap="narrowest")
    assert np.array_equal(again.stacked(), narrow.stacked())
    with pytest.raises(ValueError, match="overlap"):
        draw_grasp_maps(g, (60, 60), width_scale=100, overlap="first")


def test_stride_maps_sample_input_pixel_centres():
    g = Grasps([[401.5, 201.5]], 0.0, width=120, jaw=40, quality=1)
    m = draw_grasp_maps(g, (128, 128), width_scale=512, stride=4)
    rows, cols = np.nonzero(m.quality)
    assert np.isclose(cols.mean(), 100) and np.isclose(rows.mean(), 50)
    assert np.isclose(m.width.max(), 120 / 512)  # width stays in input pixels / width_scale


def test_mask_zeroes_targets_outside_the_object():
    g = Grasps([[20, 20]], 0.3, 30, 12, 1)
    mask = np.zeros((40, 40), bool)
    mask[:, :20] = True
    m = draw_grasp_maps(g, (40, 40), width_scale=50, mask=mask)
    assert m.quality[:, 20:].sum() == 0 and m.quality[:, :20].sum() > 0
    assert (m.angle_cos[:, 20:] == 1).all() and (m.width[:, 20:] == 0).all()
    with pytest.raises(ValueError, match="mask shape"):
        draw_grasp_maps(g, (40, 40), width_scale=50, mask=mask[:10])


def test_blur_and_max_filter_match_scipy():
    x = torch.rand(2, 37, 53, generator=torch.Generator().manual_seed(0))
    for sigma in (1.0, 2.0):
        ref = ndimage.gaussian_filter(x[0].double().numpy(), sigma, mode="nearest", truncate=4.0)
        np.testing.assert_allclose(gaussian_blur(x, sigma)[0].numpy(), ref, atol=1e-5)
    ref = ndimage.maximum_filter(x[1].numpy(), size=9, mode="nearest")
    np.testing.assert_array_equal(max_filter(x, 4)[1].numpy(), ref)


def _reference_peaks(img: np.ndarray, md: int, thr: float, k: int, exclude_border: bool = True) -> list:
    """skimage.feature.peak_local_max's rules, restated with scipy (skimage is not a dependency)."""
    peak = img == ndimage.maximum_filter(img, size=2 * md + 1, mode="nearest")
    if peak.all():
        return []
    peak &= img > thr
    if exclude_border:
        peak[:md] = peak[-md:] = False
        peak[:, :md] = peak[:, -md:] = False
    coords = np.argwhere(peak)
    coords = coords[np.argsort(-img[peak], kind="stable")]
    out: list = []
    for c in coords:
        if all(np.abs(c - a).max() >= md for a in out):
            out.append(c)
        if len(out) == k:
            break
    return [tuple(int(v) for v in c) for c in out]


@pytest.mark.parametrize("seed", range(4))
def test_peaks_match_peak_local_max_rules(seed):
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.random((120, 150)), 3).astype(np.float32)
    img = (img - img.min()) / (img.max() - img.min())
    for md, thr, k in ((20, 0.2, 5), (10, 0.5, 3), (5, 0.1, 50)):
        got = find_peaks(torch.from_numpy(img)[None], min_distance=md, threshold=thr, num_peaks=k)[0]
        assert [tuple(p) for p in got.tolist()] == _reference_peaks(img, md, thr, k)


def test_border_peak_is_excluded_by_default():
    # The field's behaviour: a 0.9 peak 10 px from the border loses to a 0.5 interior peak.
    q = np.zeros((100, 100), np.float32)
    q[10, 50], q[60, 60] = 0.9, 0.5
    q = ndimage.gaussian_filter(q, 3)
    q /= q.max()
    kw = {"width_scale": 100.0, "sigma_quality": 0.0}
    z = np.zeros_like(q)
    best = decode_grasp_maps(q, np.ones_like(q), z, z, **kw)[0]
    assert best.center.tolist() == [[60.0, 60.0]]
    best = decode_grasp_maps(q, np.ones_like(q), z, z, exclude_border=False, **kw)[0]
    assert best.center.tolist() == [[50.0, 10.0]]


def test_plateau_peaks_are_spaced_and_constant_maps_have_none():
    q = torch.zeros(1, 100, 100)
    q[0, 30:70, 30:70] = 1.0  # one flat plateau: its peaks must be 20 px apart, ties row-major
    got = find_peaks(q, min_distance=20, threshold=0.2, num_peaks=10)[0]
    assert [tuple(p) for p in got.tolist()] == [(30, 30), (30, 50), (50, 30), (50, 50)]
    assert [tuple(p) for p in got.tolist()] == _reference_peaks(q[0].numpy(), 20, 0.2, 10)
    assert len(find_peaks(torch.full((1, 50, 50), 0.7), num_peaks=3)[0]) == 0
    assert len(find_peaks(torch.full((1, 50, 50), 0.2) + torch.eye(50) * 0.0, num_peaks=3)[0]) == 0


def test_encode_decode_round_trip_recovers_the_grasp():
    g = Grasps([[300.0, 200.0]], np.radians(35), width=120, jaw=30, quality=1)
    m = draw_grasp_maps(g, (128, 128), width_scale=256, stride=4)
    t = m.as_tensors()
    (out,) = decode_grasp_maps(
        t["quality"],
        t["angle_cos"],
        t["angle_sin"],
        t["width"],
        width_scale=256,
        stride=4,
        min_distance=5,
        sigma_quality=1.0,
        sigma_angle=1.0,
        sigma_width=0.5,
    )
    assert len(out) == 1
    assert np.abs(out.center[0] - [300, 200]).max() <= 4
    assert abs(np.degrees(out.angle[0]) - 35) < 1
    assert abs(out.width[0] - 120) < 1 and np.isclose(out.jaw[0], out.width[0] / 2)


def test_batched_leading_dims_and_empty_result():
    q = torch.zeros(2, 3, 64, 64)
    q[1, 2, 28:37, 28:37] = 1.0
    z = torch.zeros_like(q)
    out = decode_grasp_maps(
        q, torch.ones_like(q), z, z + 0.5, width_scale=100, sigma_quality=1.0, min_distance=5
    )
    assert len(out) == 6 and [len(g) for g in out] == [0, 0, 0, 0, 0, 1]
    assert np.isclose(out[5].width[0], 50.0) and out[5].center.tolist() == [[32.0, 32.0]]
    with pytest.raises(ValueError, match="angle_cos"):
        decode_grasp_maps(q, z[0], z, z, width_scale=1)


def test_vector_smoothing_avoids_the_wrap_artefact():
    # Left half at +89 deg, right half at -89 deg: both are almost vertical grasps.
    h = w = 64
    ang = np.full((h, w), np.radians(89.0))
    ang[:, w // 2 :] = np.radians(-89.0)
    q = np.zeros((h, w), np.float32)
    q[32, 32] = 1.0
    cos, sin = np.cos(2 * ang), np.sin(2 * ang)
    kw = {"width_scale": 10.0, "sigma_quality": 0.0, "min_distance": 5}
    vec = decode_grasp_maps(q, cos, sin, np.ones_like(q), **kw)[0]
    legacy = decode_grasp_maps(q, cos, sin, np.ones_like(q), angle_smoothing="angle", **kw)[0]
    assert abs(abs(np.degrees(vec.angle[0])) - 90) < 2
    assert abs(np.degrees(legacy.angle[0])) < 60  # the reference's blur pulls it towards 0


@pytest.mark.parametrize("seed", range(3))
def test_decode_matches_blur_then_peak_local_max_reference(seed):
    # Blobs of quality in part of the map (as a model outputs), noise elsewhere below the threshold.
    rng = np.random.default_rng(seed)
    q = rng.random((160, 200)).astype(np.float32) * 0.15
    for _ in range(4):
        r, c = rng.integers(0, 160), rng.integers(0, 200)
        q[max(0, r - 8) : r + 8, max(0, c - 12) : c + 12] += rng.uniform(0.3, 1.0)
    ref_q = ndimage.gaussian_filter(q.astype(np.float64), 2.0, mode="nearest", truncate=4.0)
    expected = _reference_peaks(ref_q, 20, 0.2, 6)
    ones = np.ones_like(q)
    got = decode_grasp_maps(q, ones, 0 * ones, 0.5 * ones, width_scale=100, top_k=6)[0]
    assert [(int(y), int(x)) for x, y in got.center] == expected
    np.testing.assert_allclose(got.quality, np.clip([ref_q[p] for p in expected], 0, 1), atol=1e-5)


@pytest.mark.parametrize("d", range(8))
def test_dihedral_sample_moves_image_mask_and_grasps_together(d):
    from graspsam.data.transforms import dihedral_sample

    h, w = 40, 56  # not square: the turns swap the axes
    g = Grasps([[12, 9], [40, 30]], [0.3, -1.1], [18, 24], [6, 8], 1)
    image = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    mask = np.zeros((h, w), bool)
    mask[5:20, 3:30] = True
    sample = {"image": image, "mask": mask, "depth": None, "grasps": g, "key": "k"}
    out = dihedral_sample(sample, d)
    k, mirror = d % 4, d >= 4

    def move(a):
        a = np.rot90(a, k, axes=(0, 1))
        return a[:, ::-1] if mirror else a

    assert np.array_equal(out["image"], move(image)) and np.array_equal(out["mask"], move(mask))
    assert out["depth"] is None and out["key"] == "k"
    before = draw_grasp_maps(g, (h, w), width_scale=50)
    after = draw_grasp_maps(out["grasps"], out["mask"].shape, width_scale=50)
    # The drawn targets of the moved grasps are the moved targets: same pixels, same openings, and the
    # angle turned by k * 90 deg (cos 2θ, sin 2θ flip sign per odd turn; the mirror negates sin 2θ).
    on = move(before.quality) > 0
    assert np.array_equal(after.quality, move(before.quality))
    assert np.allclose(after.width, move(before.width))
    sign = -1.0 if k % 2 else 1.0
    assert np.allclose(after.angle_cos[on], sign * move(before.angle_cos)[on], atol=1e-5)
    mirror_sign = -1.0 if mirror else 1.0
    assert np.allclose(after.angle_sin[on], sign * mirror_sign * move(before.angle_sin)[on], atol=1e-5)


def test_dihedral_index_out_of_range_is_an_error():
    from graspsam.data.transforms import dihedral_sample

    with pytest.raises(ValueError, match="dihedral index"):
        dihedral_sample({"image": np.zeros((4, 4, 3)), "grasps": Grasps.empty()}, 8)


def test_object_crop_box():
    from graspsam.data.transforms import object_crop_box

    mask = np.zeros((100, 120), bool)
    mask[40:50, 100:120] = True  # a 20 x 10 object at the right edge
    # Twice the longer side (40), centred on the box, shifted (not shrunk) to stay inside.
    assert object_crop_box(mask, 2.0, min_side=8) == (80, 25, 120, 65)
    assert object_crop_box(mask, 2.0, min_side=64) == (56, 13, 120, 77)
    assert object_crop_box(mask, 10.0) == (20, 0, 120, 100)  # capped at the shorter side
    # Points that must stay inside (the prompt) widen the box.
    x0, _, x1, _ = object_crop_box(mask, 1.0, min_side=1, include=np.array([[60.0, 45.0]]))
    assert x0 <= 60 < x1 and (x1 - x0) == 60
    with pytest.raises(ValueError, match="empty mask"):
        object_crop_box(np.zeros((8, 8), bool), 2.0)
