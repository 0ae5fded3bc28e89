"""Contact sheet of the library: one small 3D scatter of surface points per object."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def render_contact_sheet(path: str | Path, split: str | None = None,
                         ids: list[str] | None = None, points_per_object: int = 1500,
                         columns: int | None = None, shared_scale: bool = False) -> Path:
    """Draw the library (or ``ids``, or one ``split``) as a PNG grid titled by object id.

    Points are subsampled (deterministically) and coloured by height; each panel keeps equal
    axis scales so shapes are not distorted. With ``shared_scale`` all panels use the largest
    object's scale so sizes compare; otherwise each object fills its panel (titles give sizes).
    """
    import matplotlib

    matplotlib.use("Agg")  # headless: no display on servers / in CI
    import matplotlib.pyplot as plt

    from .library import list_objects, load_object

    if ids is None:
        ids = [o.id for o in list_objects(split)]
    if not ids:
        raise ValueError(f"no objects to render (split={split!r})")
    assets = [load_object(i) for i in ids]
    cols = columns or min(len(assets), max(1, math.ceil(math.sqrt(len(assets) * 1.5))))
    rows = math.ceil(len(assets) / cols)
    fig = plt.figure(figsize=(2.2 * cols, 2.3 * rows), dpi=80)
    largest = 0.5 * max(a.extent_m for a in assets)
    rng = np.random.default_rng(0)
    for k, asset in enumerate(assets):
        half = largest if shared_scale else 0.5 * asset.extent_m
        n = min(points_per_object, len(asset.points))
        pts = asset.points[rng.choice(len(asset.points), n, replace=False)]
        draw_points_panel(fig.add_subplot(rows, cols, k + 1, projection="3d"), pts, half,
                          f"{asset.id}\n{asset.extent_m:.2f} m {asset.mass:.1f} kg")
    fig.tight_layout(pad=0.2)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def draw_points_panel(ax, points: np.ndarray, half: float, title: str) -> None:
    """One contact-sheet panel: ``points`` coloured by height in a cube of half side ``half``
    (equal axis scales, so shapes are not distorted), seen from the same angle everywhere."""
    ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=points[:, 2], cmap="viridis",
               s=1.0, linewidths=0, vmin=-half, vmax=half)
    for set_lim in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        set_lim(-half, half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.view_init(elev=22, azim=-60)
    ax.set_axis_off()
    ax.set_title(title, fontsize=7, pad=0)
