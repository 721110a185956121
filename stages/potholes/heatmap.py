"""Elevation heatmap: a top view of the road's height relative to its fitted surface, potholes labelled
(and, given the distress table, every other distress by its kind).

The grid is the one the pothole stage measured on (height above the tile planes minus the smooth local
surface), so what the picture shows is what the numbers were computed from. Long roads are split into
stacked panels so a 60 m road stays legible. The same grid goes to the recording as a depth image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.potholes.road_grid import colour_limit_mm
from storage.atomic import atomic_path
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows


@dataclass(frozen=True)
class HeatmapParams:
    panel_length_m: float = 20.0
    range_mm: float = 0.0  # colour range +-; 0: from the deepest pothole (at least 20 mm)
    dpi: int = 110


def load_grid(path) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    with np.load(path) as z:
        elevation, counts, g = z["elevation"], z["counts"], z["grid"]
    return np.where(counts > 0, elevation, np.nan), counts, (float(g[0]), float(g[1]), float(g[2]))


KIND_COLOURS = {"rut": "darkorange", "depression": "royalblue", "patch": "dimgrey", "manhole": "purple",
                "water": "teal"}


def render(elevation: np.ndarray, origin: tuple[float, float, float], potholes: list[dict], params: HeatmapParams,
           path, distresses: list[dict] = ()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, y0, cell = origin
    ny, nx = elevation.shape
    length = nx * cell
    n_panels = max(1, math.ceil(length / params.panel_length_m - 1e-9))
    span = length / n_panels
    mm = elevation * 1000.0
    vmax = colour_limit_mm([p["max_depth_m"] for p in potholes], params.range_mm)
    width = ny * cell
    panel_in = 0.6 + 10.5 * width / span  # the panels keep the map's aspect on a 12-inch-wide page
    fig, axes = plt.subplots(n_panels, 1, figsize=(12, max(2.5, 0.6 + n_panels * panel_in)), squeeze=False,
                             constrained_layout=True)
    image = None
    for i, ax in enumerate(axes[:, 0]):
        c0, c1 = int(i * span / cell), int(min(nx, (i + 1) * span / cell + 1))
        image = ax.imshow(mm[:, c0:c1], origin="lower", cmap="RdBu", vmin=-vmax, vmax=vmax, interpolation="nearest",
                          extent=(x0 + c0 * cell, x0 + c1 * cell, y0, y0 + ny * cell), aspect="equal")
        ax.set_facecolor("0.85")  # no data
        ax.set_ylabel("t (m)")
        for p in potholes:
            if x0 + c0 * cell <= p["s_m"] < x0 + c1 * cell:
                ax.annotate(f"{p['pothole_id']}\n{p['max_depth_m'] * 1000:.0f} mm", (p["s_m"], p["t_m"]),
                            fontsize=7, ha="center", va="bottom", xytext=(0, 6), textcoords="offset points",
                            arrowprops={"arrowstyle": "-", "lw": 0.5})
        for d in distresses:  # the other distresses, by kind (potholes are labelled above)
            if d["kind"] != "pothole" and x0 + c0 * cell <= d["s_m"] < x0 + c1 * cell:
                ax.annotate(d["kind"], (d["s_m"], d["t_m"]), fontsize=6, ha="center", va="top", xytext=(0, -6),
                            textcoords="offset points", color=KIND_COLOURS.get(d["kind"], "black"),
                            arrowprops={"arrowstyle": "-", "lw": 0.5, "color": KIND_COLOURS.get(d["kind"], "black")})
    axes[-1, 0].set_xlabel("s along the road (m)")
    axes[0, 0].set_title("elevation relative to the fitted road surface (grey: no data)")
    bar = fig.colorbar(image, ax=axes[:, 0].tolist(), shrink=min(0.9, 3.0 / n_panels + 0.2), pad=0.01)
    bar.set_label("mm")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=params.dpi)
    plt.close(fig)


def heatmap(io: StageIO, params: HeatmapParams) -> None:
    """Render heatmap.png from the pothole stage's surface grid and pothole table."""
    elevation, _, origin = load_grid(io.input("grid"))
    if not np.isfinite(elevation).any():
        raise StageError("heatmap: the surface grid has no data")
    potholes = read_rows(io.input("potholes"))
    distresses = read_rows(io.inputs["distresses"]) if "distresses" in io.inputs else []
    path = io.output("heatmap", "heatmap.png", kind="image")
    render(elevation, origin, potholes, params, path, distresses)
    io.metric("grid_shape", list(elevation.shape))
    io.rec.heatmap("heatmap/elevation_mm", elevation * 1000.0,
                   colour_limit_mm([p["max_depth_m"] for p in potholes], params.range_mm), unit="mm")
    io.rec.image("heatmap/png", path)


STAGE = Stage(name="heatmap", fn=heatmap, params=HeatmapParams, inputs=("grid", "potholes"), outputs=("heatmap",),
              optional_inputs=("distresses",), doc="Elevation heatmap PNG with pothole ids and the other distresses by kind.")

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
