"""Figures of the recordings and the report page (Markdown and self-contained HTML).

The figures follow the paper's: static characteristics and coupling (fig. 2),
open-loop steps (fig. 3).  Fits and closed-loop figures come from the modules
that make them; :func:`write_report` assembles everything into ``report.md`` and
``report.html`` (PNG figures embedded, so the page is one file).
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

AXES = ("y", "z")
#: zlib level of the PNGs (1 fastest .. 9 smallest): 3 writes an opaque figure's RGB in about 60 % of the time
#: matplotlib's RGBA at its 6 takes, into a file about 5 % smaller
PNG_COMPRESS_LEVEL = 3
#: the report figures' major ticks per linear axis at most (:func:`fixed_layout`)
MAX_TICKS = 7


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a figure atomically (:func:`piezo_ident.io.files.atomic_path`: no half-written PNG), then close it.

    The format follows the name's suffix (PNG without one); the file gets the mode ``open()``
    would give it; an OSError (read-only or full disk) is an InputError naming the file.  A PNG is
    :func:`_png_bytes`: the pixels savefig would write.
    """
    from piezo_ident.io.files import atomic_path, write_bytes_atomic

    path = Path(path)
    fmt = path.suffix[1:].lower() or "png"
    try:
        _lay_out_once(fig, dpi)
        if fmt == "png":
            write_bytes_atomic(path, _png_bytes(fig, dpi))
        else:
            with atomic_path(path) as tmp:
                fig.savefig(tmp, dpi=dpi, format=fmt)
    finally:
        pyplot().close(fig)
    return path


def fixed_layout(fig, *, left: float = 1.1, right: float = 0.2, bottom: float = 0.6, top: float = 0.5,
                 wspace: float = 1.15, hspace: float = 0.75, max_ticks: int | None = MAX_TICKS) -> None:
    """Place the figure's grid of axes with margins and gaps given in inches (no layout engine).

    A layout engine (constrained or tight layout) measures every tick label, title and legend of the figure
    before it is drawn: about a third of a report figure's time.  The report's figures have known contents
    (their labels' font sizes, one- or two-line titles), so margins in inches that hold them are given
    instead; in inches, not fractions of the figure, so that they hold for any figure size.  The default
    left margin and column gap hold a y label beside the widest tick labels matplotlib writes before it
    switches to an offset (``-0.00015``, ``-150000``: eight characters at 10 points).

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        Its axes on one grid (``plt.subplots`` or ``fig.add_gridspec``).
    left, right, bottom, top : float
        Space in inches between the figure's edge and the grid (tick labels, axis labels, titles).
    wspace, hspace : float
        Space in inches between neighbouring columns / rows of axes.
    max_ticks : int or None
        At most this many major ticks on each axis with matplotlib's default linear locator (None: its own
        choice, up to about one per inch): every tick is a handful of artists laid out and drawn.
    """
    if max_ticks is not None:
        limit_ticks(fig, max_ticks)
    width, height = fig.get_size_inches()
    grids = [ax.get_subplotspec().get_gridspec() for ax in fig.axes if ax.get_subplotspec() is not None]
    nrows, ncols = grids[0].get_geometry() if grids else (1, 1)
    lo_x, hi_x = left / width, 1.0 - right / width
    lo_y, hi_y = bottom / height, 1.0 - top / height
    # subplots_adjust takes the gaps as fractions of the mean axes width / height
    ax_w = max(((hi_x - lo_x) * width - (ncols - 1) * wspace) / ncols, 1e-3)
    ax_h = max(((hi_y - lo_y) * height - (nrows - 1) * hspace) / nrows, 1e-3)
    fig.subplots_adjust(left=lo_x, right=hi_x, bottom=lo_y, top=hi_y, wspace=wspace / ax_w, hspace=hspace / ax_h)


def limit_ticks(fig, max_ticks: int = MAX_TICKS) -> None:
    """At most ``max_ticks`` major ticks on each axis of ``fig`` with matplotlib's default linear locator (a
    log axis keeps its decades): matplotlib gives about one per inch, and every tick is a handful of artists
    made, laid out and drawn."""
    from matplotlib.ticker import AutoLocator

    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            if type(axis.get_major_locator()) is AutoLocator:
                axis.get_major_locator().set_params(nbins=max_ticks - 1)


def _lay_out_once(fig, dpi: float) -> None:
    """Run the figure's layout engine (constrained layout) now, at the saving dpi, and switch it off.

    With an engine set, ``savefig`` draws the whole figure once without output so the engine can run, then
    draws it again for the file; the first draw (every tick, text and transform, without the pixels) places
    nothing the engine has not placed already.  The engine run here is the one that draw would make (same
    dpi, so the same renderer and the same text sizes: the PNG is byte for byte the same); the file then
    comes from one draw.
    """
    import matplotlib

    engine = fig.get_layout_engine()
    if engine is None or not fig.axes:
        return
    fig.set_dpi(dpi)
    try:
        engine.execute(fig)
    except ValueError:          # as Figure.draw does: a figure too small for its margins is drawn as it is
        pass
    # None, not "none" (a placeholder engine would still make savefig draw twice), and None as itself whatever
    # the rc parameters say a new figure gets
    with matplotlib.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
        fig.set_layout_engine(None)


def _png_bytes(fig, dpi: float) -> bytes:
    """The figure drawn by savefig at ``dpi`` (its raw RGBA pixels), as a PNG: RGB when every pixel is opaque.

    matplotlib's own PNG keeps the alpha channel of an opaque figure and compresses at zlib level 6; the
    pixels here are the same, the file is smaller and written faster (:data:`PNG_COMPRESS_LEVEL`).
    """
    import io

    import matplotlib
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    raw = io.BytesIO()
    fig.set_dpi(dpi)                      # savefig draws at ``dpi``: the canvas's size below is the drawn one
    fig.savefig(raw, dpi=dpi, format="raw")
    width, height = fig.canvas.get_width_height(physical=True)
    if raw.getbuffer().nbytes != 4 * width * height:      # not the size drawn (a canvas of another kind)
        out = io.BytesIO()
        fig.savefig(out, dpi=dpi, format="png")
        return out.getvalue()
    rgba = np.frombuffer(raw.getbuffer(), dtype=np.uint8).reshape(height, width, 4)
    image = Image.fromarray(rgba[..., :3]) if rgba[..., 3].min() == 255 else Image.fromarray(rgba, "RGBA")
    info = PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    out = io.BytesIO()
    image.save(out, format="png", pnginfo=info, dpi=(dpi, dpi), compress_level=PNG_COMPRESS_LEVEL)
    return out.getvalue()


def draw_figures(jobs: list) -> list:
    """``[function(*args, **kwargs) for function, args, kwargs in jobs]``: figures drawn together, e.g. in a second
    interpreter (:class:`piezo_ident.io.worker.Elsewhere`) while this one draws the others."""
    return [function(*args, **kwargs) for function, args, kwargs in jobs]


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@dataclass
class Section:
    """One section of the report: a title, Markdown text, tables and figures."""

    title: str
    text: str = ""
    tables: list = field(default_factory=list)     # each: (header list, rows list of lists)
    figures: list = field(default_factory=list)    # each: (png path, caption)


def figure_static_characteristics(sines: dict, out_png: str | Path, title: str | None = None) -> Path:
    """Paper fig. 2: each output against each input for the sine experiments.

    Parameters
    ----------
    sines : dict
        ``{input_axis: Recording}`` of a sine on that input (other input at 0 V),
        with columns ``u_y``, ``u_z``, ``y``, ``z``.
    out_png : path-like
        Where to write the figure.
    title : str, optional
        The figure's title (default: the paper's sine experiment).
    """
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(9, 7.5))
    fixed_layout(fig, left=1.1, top=0.65, bottom=0.55, wspace=1.15, hspace=0.8)
    letters = {("y", "y"): "a", ("z", "y"): "b", ("y", "z"): "c", ("z", "z"): "d"}
    for col, i in enumerate(AXES):
        rec = sines.get(i)
        for row, o in enumerate(AXES):
            ax = axs[row, col]
            if rec is None:
                ax.set_visible(False)
                continue
            u, y = rec[f"u_{i}"], rec[o]
            step = max(1, u.size // 20000)
            ax.plot(u[::step], y[::step], lw=0.6, color="C0" if i == o else "C3")
            kind = "direct" if i == o else "coupling"
            ax.set_title(f"({letters[(i, o)]}) {o} vs U_{i} ({kind})", fontsize=10)
            ax.set_xlabel(f"U_{i} [V]")
            ax.set_ylabel(f"{o} [µm]")
            ax.grid(alpha=0.3)
    fig.suptitle(title or "Static characteristics: 0.1 Hz sine on one input, the other at 0 V (paper fig. 2)")
    return save_figure(fig, out_png)


def figure_open_loop_steps(steps: dict, out_png: str | Path, models: dict | None = None, *,
                           stimulus: str = "a step", title: str | None = None) -> Path:
    """Paper fig. 3: open-loop step responses, direct and coupled.

    Parameters
    ----------
    steps : dict
        ``{input_axis: Recording}`` of a voltage step (or a step train) on that input.
    out_png : path-like
        Where to write the figure.
    models : dict, optional
        ``{(input_axis, output_axis): yhat}``, model responses on the same time grid, drawn dashed.
    stimulus : str
        What the recordings are, for the panel titles (``"a step"``, ``"the step train"``).
    title : str, optional
        The figure's title (default: the paper's step experiment).
    """
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(9, 7))
    fixed_layout(fig, left=1.1, top=0.65, bottom=0.55, wspace=1.15, hspace=0.8)
    for col, i in enumerate(AXES):
        rec = steps.get(i)
        for row, o in enumerate(AXES):
            ax = axs[row, col]
            if rec is None:
                ax.set_visible(False)
                continue
            t_ms = rec.time_s * 1e3
            ax.plot(t_ms, rec[o], lw=0.8, color="C0" if i == o else "C3", label="measured")
            if models and (i, o) in models:
                ax.plot(t_ms, models[(i, o)], "k--", lw=1.0, label="model")
                ax.legend(fontsize=8)
            ax.set_title(f"{o} for {stimulus} on U_{i} ({'direct' if i == o else 'coupling'})", fontsize=10)
            ax.set_xlabel("t [ms]")
            ax.set_ylabel(f"{o} [µm]")
            ax.grid(alpha=0.3)
    fig.suptitle(title or "Open-loop step responses (paper fig. 3)")
    return save_figure(fig, out_png)


def _md_table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(header: list, rows: list) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _md_to_html(text: str) -> str:
    """Paragraphs, bullet lists, inline code and links: enough for the report's prose."""
    out, items = [], []
    for block in text.strip().split("\n\n"):
        lines = [ln for ln in block.splitlines() if ln.strip()]
        if lines and all(ln.lstrip().startswith("- ") for ln in lines):
            items = "".join(f"<li>{_inline(ln.lstrip()[2:])}</li>" for ln in lines)
            out.append(f"<ul>{items}</ul>")
        elif lines:
            out.append(f"<p>{_inline(' '.join(lines))}</p>")
    return "\n".join(out)


def _inline(s: str) -> str:
    import re

    s = html.escape(s)
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", r'<a href="\2">\1</a>', s)     # [text](relative link)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", s)


_CSS = """body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}img{max-width:100%}
figure{margin:1.5em 0}figcaption{color:#555;font-size:90%}code{background:#f3f3f3;padding:0 3px}"""


def write_report(out_dir: str | Path, title: str, sections: list[Section], intro: str = "") -> tuple[Path, Path]:
    """Write ``report.md`` (figures linked) and ``report.html`` (figures embedded) into ``out_dir``.

    Figures must already be inside ``out_dir`` (or below it) so the Markdown links work.

    Returns
    -------
    (Path, Path)
        The Markdown and the HTML file.
    """
    out_dir = Path(out_dir)
    md = [f"# {title}", ""]
    if intro:
        md += [intro.strip(), ""]
    body = [f"<h1>{html.escape(title)}</h1>", _md_to_html(intro) if intro else ""]
    fig_no = 0
    for sec in sections:
        md += [f"## {sec.title}", ""]
        body.append(f"<h2>{html.escape(sec.title)}</h2>")
        if sec.text:
            md += [sec.text.strip(), ""]
            body.append(_md_to_html(sec.text))
        for header, rows in sec.tables:
            md += [_md_table(header, rows), ""]
            body.append(_html_table(header, rows))
        for png, caption in sec.figures:
            fig_no += 1
            png = Path(png)
            rel = png.resolve().relative_to(out_dir.resolve()).as_posix()
            md += [f"![Figure {fig_no}]({rel})", "", f"*Figure {fig_no}. {caption}*", ""]
            data = base64.b64encode(png.read_bytes()).decode("ascii")
            body.append(f'<figure><img alt="Figure {fig_no}" src="data:image/png;base64,{data}">'
                        f"<figcaption>Figure {fig_no}. {html.escape(caption)}</figcaption></figure>")
    from piezo_ident.io.files import write_text_atomic

    md_path, html_path = out_dir / "report.md", out_dir / "report.html"
    write_text_atomic(md_path, "\n".join(md))
    write_text_atomic(html_path, f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
                                 f"</title><style>{_CSS}</style></head><body>{''.join(body)}</body></html>\n")
    return md_path, html_path


def format_ms(t_s: float | None) -> str:
    """A time in s as "12.3 ms", or "never" for a response that does not settle (None, inf, nan)."""
    return "never" if t_s is None or not np.isfinite(t_s) else f"{t_s * 1e3:.1f} ms"
