"""The report's figure helpers draw the pictures matplotlib's own path draws, pixel for pixel, only cheaper."""

from __future__ import annotations

import io

import numpy as np
import pytest

from piezo_ident.report.common import pyplot, save_figure


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


def _constrained_figure(dpi_hint: float):
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(6, 4.5), constrained_layout=True)
    t = np.linspace(0.0, 1.0, 500)
    for k, ax in enumerate(axs.flat):
        ax.plot(t, np.sin(2 * np.pi * (k + 1) * t) * 10 ** k, lw=0.8)
        ax.set_title(f"panel {k}: a long title to push the margins", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"y{k} [µm]")
    axs[1, 1].set_xscale("log")
    fig.suptitle(f"constrained layout at {dpi_hint:g} dpi")
    return fig


@pytest.mark.parametrize("dpi", [80, 110, 120])
def test_save_figure_lays_out_once_and_draws_the_same_pixels(tmp_path, dpi):
    """save_figure runs the constrained layout itself (no draw without output first): same pixels as savefig."""
    plt = pyplot()
    ref = _constrained_figure(dpi)
    buf = io.BytesIO()
    ref.savefig(buf, dpi=dpi, format="png")
    plt.close(ref)
    fig = _constrained_figure(dpi)
    draws = []
    fig.canvas.mpl_connect("draw_event", lambda event: draws.append(event))
    path = save_figure(fig, tmp_path / "f.png", dpi=dpi)
    assert len(draws) == 1                      # one draw, the one that made the file
    a, b = _pixels(buf.getvalue()), _pixels(path.read_bytes())
    assert a.shape == b.shape
    assert np.array_equal(a, b)


def test_save_figure_without_layout_engine_unchanged(tmp_path):
    plt = pyplot()
    figs = []
    for _ in range(2):
        fig, ax = plt.subplots(figsize=(4, 3))
        ax.plot([0, 1, 2], [1, 3, 2])
        fig.subplots_adjust(left=0.15, bottom=0.15)
        figs.append(fig)
    buf = io.BytesIO()
    figs[0].savefig(buf, dpi=110, format="png")
    plt.close(figs[0])
    path = save_figure(figs[1], tmp_path / "g.png")
    assert np.array_equal(_pixels(buf.getvalue()), _pixels(path.read_bytes()))


def test_png_opaque_figure_written_as_rgb_same_pixels(tmp_path):
    """An opaque figure's PNG is RGB (no alpha channel to compress) with savefig's pixels and dpi."""
    from PIL import Image

    plt = pyplot()
    ref, fig = _constrained_figure(110), _constrained_figure(110)
    buf = io.BytesIO()
    ref.savefig(buf, dpi=110, format="png")
    plt.close(ref)
    path = save_figure(fig, tmp_path / "f.png")
    with Image.open(path) as im:
        assert im.mode == "RGB"
        assert tuple(round(d) for d in im.info["dpi"]) == (110, 110)
    assert np.array_equal(_pixels(buf.getvalue()), _pixels(path.read_bytes()))


def test_png_transparent_figure_keeps_its_alpha(tmp_path):
    from PIL import Image

    plt = pyplot()
    figs = []
    for _ in range(2):
        fig, ax = plt.subplots(figsize=(3, 2))
        fig.patch.set_alpha(0.0)
        ax.patch.set_alpha(0.3)
        ax.plot([0, 1], [0, 1], color="C1")
        figs.append(fig)
    buf = io.BytesIO()
    figs[0].savefig(buf, dpi=90, format="png")
    plt.close(figs[0])
    path = save_figure(figs[1], tmp_path / "t.png", dpi=90)
    with Image.open(path) as im:
        assert im.mode == "RGBA"
    a = _pixels(buf.getvalue())
    assert a[..., 3].min() < 255
    assert np.array_equal(a, _pixels(path.read_bytes()))


def test_other_formats_still_go_through_savefig(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(3, 2), constrained_layout=True)
    ax.plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "f.svg")
    assert path.read_text().lstrip().startswith("<?xml")
