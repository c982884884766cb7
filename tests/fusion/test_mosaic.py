"""IMX250MZR mosaics: both demosaics against exact synthetic truth, the edge-aware one the more
accurate at edges, and the real polarizer image's angles as the project quotes them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from fusion.mosaic import ANGLES_DEG, IMX250MZR_OFFSETS, demosaic, split
from fusion.polar_recipe import analyse_mosaic
from fusion.polarization import dop_aop, stokes
from tests.fusion.test_cli_fusion import _write
from tests.fusion.test_polarization import POLA_DISCS, _circ_diff_deg


def _scene(h: int = 192, w: int = 256):
    """Sharp intensity edges at several orientations over smoothly varying polarization."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    c, s = np.cos(0.4), np.sin(0.4)
    square = (np.abs((xx - 70) * c + (yy - 96) * s) < 40) & (np.abs(-(xx - 70) * s +
                                                                    (yy - 96) * c) < 40)
    disc = (xx - 190) ** 2 + (yy - 96) ** 2 < 45**2
    s0 = 60 + 120 * square + 90 * disc + 40 * ((xx // 9) % 2) * (yy > 150)
    dop = 0.25 + 0.2 * np.sin(xx / 60)
    aop_deg = 40 + 30 * np.cos(yy / 50)
    images = np.stack([0.5 * s0 * (1 + dop * np.cos(2 * np.deg2rad(aop_deg - a)))
                       for a in ANGLES_DEG]).astype(np.float32)
    return images, dop, aop_deg


def _mosaic_of(images: np.ndarray) -> np.ndarray:
    raw = np.empty(images.shape[1:], images.dtype)
    for k, (i, j) in enumerate(IMX250MZR_OFFSETS):
        raw[i::2, j::2] = images[k][i::2, j::2]
    return raw


def _errors(method: str) -> tuple[float, float, float]:
    images, dop, aop_deg = _scene()
    got = demosaic(_mosaic_of(images), method=method)  # type: ignore[arg-type]
    d, a = dop_aop(stokes(got, ANGLES_DEG))
    da = (a - aop_deg + 90.0) % 180.0 - 90.0
    return (float(np.sqrt(np.mean((got - images) ** 2))), float(np.sqrt(np.mean((d - dop) ** 2))),
            float(np.sqrt(np.mean(da**2))))


def test_edge_aware_beats_bilinear_on_exact_synthetic_truth():
    bil, edge = _errors("bilinear"), _errors("edge-aware")
    # Measured: intensity RMS 3.50 → 2.15 DN, DoP RMS 0.046 → 0.035, AoP RMS 4.5° → 3.2°.
    assert edge[0] < 0.7 * bil[0]
    assert edge[1] < 0.85 * bil[1]
    assert edge[2] < 0.85 * bil[2]


@pytest.mark.parametrize("method", ["bilinear", "edge-aware"])
def test_samples_are_kept_and_flat_fields_are_exact(method, rng):
    raw = rng.uniform(10, 250, (16, 20)).astype(np.float32)
    out = demosaic(raw, method=method)
    for k, (i, j) in enumerate(IMX250MZR_OFFSETS):
        np.testing.assert_allclose(out[k][i::2, j::2], raw[i::2, j::2], rtol=1e-6)
    # A uniform, partly polarized field: every angle constant, so every pixel is exact.
    flat = _mosaic_of(np.stack([np.full((16, 20), 50.0 + 30.0 * np.cos(np.deg2rad(2 * a - 60)),
                                        np.float32) for a in ANGLES_DEG]))
    np.testing.assert_allclose(demosaic(flat, method=method),
                               np.stack([np.full((16, 20), 50.0 + 30.0 * np.cos(
                                   np.deg2rad(2 * a - 60))) for a in ANGLES_DEG]), rtol=1e-5)


def test_split_is_the_layout_of_the_sensor():
    raw = np.arange(16, dtype=np.uint8).reshape(4, 4)
    # (0,0) = 90°, (0,1) = 45°, (1,0) = 135°, (1,1) = 0°; returned as 0°, 45°, 90°, 135°.
    np.testing.assert_array_equal(split(raw)[:, 0, 0], [5, 1, 0, 4])
    with pytest.raises(ValueError, match="even size"):
        demosaic(np.zeros((5, 8)))


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bilinear", "edge-aware"])
def test_real_polarizer_mosaic_gives_the_quoted_angles(shared_data: Path, method):
    from app.io_images import read_gray

    raw = read_gray(shared_data / "pola-imx250mzr" / "polarizer_IMX250MZR.png")
    res = analyse_mosaic(raw, demosaic=method)
    dop, aop = res.dop, res.aop_deg
    assert 0.10 < np.isnan(dop).mean() < 0.20  # 13 % of the samples are saturated, and spread
    yy, xx = np.mgrid[: dop.shape[0], : dop.shape[1]]
    for (x, y), aop_ref, dop_ref in POLA_DISCS:
        disc = ((xx - x) ** 2 + (yy - y) ** 2 <= 100**2) & np.isfinite(dop)
        z = np.exp(2j * np.deg2rad(aop[disc].astype(np.float64))).mean()
        # SOURCE.md's figures: polanalyser's bilinear demosaic over 100-px discs, to 0.1°.
        assert abs(_circ_diff_deg(np.rad2deg(np.angle(z)) / 2 % 180, aop_ref)) < 0.3
        assert np.median(dop[disc]) == pytest.approx(dop_ref, abs=0.01)


def test_polar_mosaic_command_and_its_refusals(tmp_path: Path, capsys):
    images, _, _ = _scene(64, 80)
    raw = _mosaic_of(np.clip(images, 0, 255).astype(np.uint8))
    raw[10, 10] = 255  # one saturated sample
    path = _write(tmp_path / "m.png", raw)
    out = tmp_path / "o"
    assert main(["polar", "--mosaic", path, "--out", str(out)]) == 0
    dop = np.load(out / "dop.npy")
    assert dop.shape == (64, 80)
    # The saturated sample spoils the pixels the edge-aware demosaic reaches from it, no more.
    assert np.isnan(dop[6:15, 6:15]).all() and np.isfinite(dop[20:, 20:]).all()
    capsys.readouterr()
    for args, expect in (
        (["--mosaic", path, path], "--mosaic: give one mosaic image"),
        (["--mosaic", _write(tmp_path / "odd.png", raw[:, :79])], "--mosaic"),
        ([], "IMG: give the exposures"),
    ):
        assert main(["polar", *args, "--out", str(tmp_path / "p")]) == 2
        err = capsys.readouterr().err.strip()
        assert expect in err and len(err.splitlines()) == 1, err
