"""The report figures' fixed layout (report.common.fixed_layout): margins in inches, every label on the canvas."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ident.report.common import figure_static_characteristics, fixed_layout, pyplot


@pytest.mark.parametrize("size", [(6.0, 4.0), (9.0, 7.5), (14.0, 10.0)])
@pytest.mark.parametrize("grid", [(1, 1), (2, 2), (3, 1), (1, 3)])
def test_fixed_layout_margins_and_gaps_are_the_inches_given(size, grid):
    plt = pyplot()
    fig, axs = plt.subplots(*grid, figsize=size, squeeze=False)
    try:
        fixed_layout(fig, left=0.9, right=0.3, bottom=0.6, top=0.7, wspace=0.8, hspace=0.5)
        w, h = size
        boxes = [[axs[r, c].get_position() for c in range(grid[1])] for r in range(grid[0])]
        assert boxes[0][0].x0 * w == pytest.approx(0.9)
        assert (1.0 - boxes[0][-1].x1) * w == pytest.approx(0.3)
        assert boxes[-1][0].y0 * h == pytest.approx(0.6)
        assert (1.0 - boxes[0][0].y1) * h == pytest.approx(0.7)
        for r in range(grid[0]):
            for c in range(grid[1] - 1):
                assert (boxes[r][c + 1].x0 - boxes[r][c].x1) * w == pytest.approx(0.8)
        for r in range(grid[0] - 1):
            assert (boxes[r][0].y0 - boxes[r + 1][0].y1) * h == pytest.approx(0.5)
    finally:
        plt.close(fig)


class _Rec(dict):
    """A recording as the figure reads it: columns by name."""


@pytest.mark.parametrize("scale", [1.0, -1.5e-4, 1e-4, 1e4, -1.5e5])
def test_static_characteristics_labels_stay_on_the_canvas(tmp_path, scale, monkeypatch):
    """Tick labels of very small or large outputs (wide labels) are not cut at the figure's edges."""
    import piezo_ident.report.common as common

    drawn = {}
    save = common.save_figure

    def keep(fig, path, dpi=110):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        canvas = fig.bbox
        def shown(axis):          # the tick labels drawn: those of ticks inside the view
            lo, hi = sorted(axis.get_view_interval())
            return [t for loc, t in zip(axis.get_majorticklocs(), axis.get_majorticklabels()) if lo <= loc <= hi]

        texts = [t for ax in fig.axes for t in (ax.yaxis.label, ax.xaxis.label, ax.title,
                                                *shown(ax.yaxis), *shown(ax.xaxis)) if t.get_text()]
        drawn["outside"] = [t.get_text() for t in texts
                            if not canvas.contains(*t.get_window_extent(renderer).p0)
                            or not canvas.contains(*t.get_window_extent(renderer).p1)]
        return save(fig, path, dpi)

    monkeypatch.setattr(common, "save_figure", keep)
    u = 10.0 * np.sin(np.linspace(0.0, 6.0, 500))
    rec = _Rec(u_y=u, u_z=0.0 * u, y=scale * (1.0 + u), z=-scale * 0.01 * u)
    common.figure_static_characteristics({"y": rec}, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
    assert drawn["outside"] == []


def test_fixed_layout_limits_the_linear_axes_ticks_and_leaves_log_axes_alone():
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(14.0, 4.0))
    try:
        a.plot(np.linspace(0.0, 3700.0, 50), np.linspace(-27.0, 27.0, 50))
        b.loglog([1.0, 1e4], [1e-3, 10.0])
        fixed_layout(fig, max_ticks=7)
        fig.canvas.draw()
        for axis in (a.xaxis, a.yaxis):
            lo, hi = axis.get_view_interval()
            shown = [t for t in axis.get_majorticklocs() if lo <= t <= hi]
            assert 2 <= len(shown) <= 7
        assert len([t for t in b.xaxis.get_majorticklocs() if 1.0 <= t <= 1e4]) == 5     # every decade, as before
    finally:
        plt.close(fig)
