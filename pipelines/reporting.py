"""What the report pages share (`map report` / `map build`'s ``pipelines.report`` and `map
relocalize`'s ``pipelines.relocalize_report``): matplotlib figures without pyplot, the map
raster, the page templates (``pipelines/templates``, jinja2 with autoescaping) and the
images-then-page publishing.

A page is a template rendered with plain values; every value is HTML-escaped unless a template
marks it otherwise, so a bag path or a loop reason can hold any character.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PAGE_NAME = "report.html"
IMAGE_PREFIX = "report_"
MAP_IMAGE_PIXELS = 900
TEMPLATES = Path(__file__).parent / "templates"


# -- figures ----------------------------------------------------------------------------

def figure(width: float, height: float, *, left: float = 0.9, right: float = 0.3, bottom: float = 0.6,
           top: float = 0.45, hspace: float = 0.12, wspace: float = 0.3) -> Figure:
    """A matplotlib figure without pyplot (Agg rendering, no global backend or figure
    registry), ``width`` x ``height`` inches with these margins in inches. Margins are given,
    not laid out by matplotlib: the pages' figures have fixed, known decorations."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(left=left / width, right=1 - right / width, bottom=bottom / height,
                        top=1 - top / height, hspace=hspace, wspace=wspace)
    return fig


def save_png(fig: Figure, path: Path, dpi: int) -> None:
    """Write ``fig`` as a PNG at a light deflate level (the images are viewed, not archived)."""
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": 1})


def figure_style():
    """The rcParams every report figure is drawn under (a context manager): titles at a fixed
    height, since no figure of the pages puts tick labels above its axes."""
    import matplotlib

    return matplotlib.rc_context({"axes.titley": 1.0})


def map_figure(points: np.ndarray, trajectory: np.ndarray) -> Figure:
    """Bird's-eye raster of the map: the highest point per cell, coloured by height, with the
    trajectory over it (the figure's first line, which callers may restyle)."""
    # The few far returns would shrink the mapped area to a dot: keep the bulk of the map
    # and all of the trajectory.
    low = np.minimum(np.percentile(points[:, :2], 0.5, axis=0), trajectory[:, :2].min(axis=0) - 5.0)
    high = np.maximum(np.percentile(points[:, :2], 99.5, axis=0), trajectory[:, :2].max(axis=0) + 5.0)
    points = points[np.all((points[:, :2] >= low) & (points[:, :2] <= high), axis=1)]
    xy = points[:, :2]
    cell = max(float((high - low).max()) / MAP_IMAGE_PIXELS, 1e-3)
    shape = np.floor((high - low) / cell).astype(int) + 1
    ij = np.floor((xy - low) / cell).astype(int)
    flat = ij[:, 1] * shape[0] + ij[:, 0]
    # The highest point per cell, in one unbuffered pass over the points.
    image = np.full(shape[1] * shape[0], -np.inf)
    np.maximum.at(image, flat, points[:, 2])
    image[np.isneginf(image)] = np.nan
    image = image.reshape(shape[1], shape[0])
    vmin, vmax = np.nanpercentile(image, [2, 98])
    aspect = shape[1] / shape[0]
    fig = figure(9, float(np.clip(9 * aspect, 3.5, 11)), right=0.2)
    ax = fig.subplots()
    # Resampling the heights by nearest neighbour before colouring them gives the image that
    # resampling their colours would.
    shown = ax.imshow(image, origin="lower", cmap="viridis", vmin=vmin, vmax=vmax, interpolation="nearest",
                      interpolation_stage="data",
                      extent=(low[0], low[0] + shape[0] * cell, low[1], low[1] + shape[1] * cell))
    ax.plot(trajectory[:, 0], trajectory[:, 1], color="red", lw=0.7, alpha=0.8, label="optimized trajectory")
    fig.colorbar(shown, ax=ax, label="highest point (m)", shrink=0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"corrected map from above ({len(points):,} points, {cell:.2f} m cells)")
    ax.legend(loc="upper right", fontsize=8)
    return fig


def read_map(path: Path) -> np.ndarray | None:
    """(N,3) float64 points of a ``map.ply``, or None when there is none (or it has no points)."""
    if not path.is_file():
        return None
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        return None
    return cloud.point.positions.numpy().astype(np.float64)


# -- the page ---------------------------------------------------------------------------

def number(value: float | None, digits: int = 3, unit: str = "") -> str:
    """``value`` with ``digits`` decimals and ``unit``; a dash for None, NaN or infinity."""
    if value is None or not np.isfinite(value):
        return "–"
    return f"{value:.{digits}f}{unit}"


def render_page(template: str, **context: Any) -> str:
    """The template ``pipelines/templates/<template>`` rendered with ``context``, every value
    escaped (autoescape), the filter ``number`` available."""
    import jinja2

    environment = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES), autoescape=True,
        undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
    )
    environment.filters["number"] = number
    return environment.get_template(template).render(**context)


def publish(scratch: Path, out_dir: Path, page: str, images: dict[str, str]) -> Path:
    """Move the ``images`` (file names in ``scratch``) into ``out_dir``, then write the page
    there as ``report.html``: each by rename, images first, so the page never points at a
    missing image. Returns the page's path."""
    (scratch / PAGE_NAME).write_text(page, encoding="utf-8")
    for name in images.values():
        os.replace(scratch / name, out_dir / name)
    os.replace(scratch / PAGE_NAME, out_dir / PAGE_NAME)
    return out_dir / PAGE_NAME
