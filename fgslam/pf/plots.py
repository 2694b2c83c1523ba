"""Saving speaker grid maps: ``.npy`` arrays, grid description and PNG heat maps (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fgslam.pf.gridmap import SpeakerMap  # noqa: E402
from fgslam.tools.atomic import atomic_path, write_text  # noqa: E402
from fgslam.tools.dataset import file_stem  # noqa: E402

MAPS_DIR = "maps"


def per_ring_loglik(m: SpeakerMap) -> np.ndarray:
    """``(L - max L) / n_rings``: the mean log-likelihood per ring, 0 at the peak.

    The accumulated likelihood itself is a single bright cell after many
    rounds; per ring and in the log domain, the rings' geometry stays visible.
    """
    return (m.loglik - m.loglik.max()) / max(1, m.n_rings)


def save_maps(out_dir: Path, maps: dict[str, SpeakerMap], truth: dict[str, np.ndarray] | None = None,
              trajectory_m: np.ndarray | None = None) -> list[Path]:
    """Write ``maps/<id>.npy`` (accumulated log-likelihood), ``maps/<id>.png`` and ``maps/grid.json``.

    ``truth`` (speaker positions, for scoring) is only drawn on the heat maps.
    Returns the written paths.
    """
    folder = Path(out_dir) / MAPS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    meta = {}
    for index, (sid, m) in enumerate(maps.items()):
        stem = file_stem(sid, index)  # (ids are text: the file name must stay in the folder)
        npy = folder / f"{stem}.npy"
        with atomic_path(npy) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, m.loglik.astype(np.float32))
        png = folder / f"{stem}.png"
        heat_map(m, sid, png, None if truth is None else truth.get(sid), trajectory_m)
        written += [npy, png]
        meta[sid] = {"file": f"{stem}.npy", "origin_m": m.grid.origin_m.tolist(), "cell_m": m.grid.cell_m, "shape": list(m.grid.shape),
                     "n_rings": m.n_rings, "peak_m": m.peak_m.tolist(), "centroid99_m": m.centroid_m.tolist(),
                     "content": "accumulated ring log-likelihood, float32, C order, cell i centre = "
                                "origin_m + i * cell_m"}
    grid_json = folder / "grid.json"
    write_text(grid_json, json.dumps(meta, indent=2) + "\n")
    return written + [grid_json]


def heat_map(m: SpeakerMap, title: str, path: Path, truth_m: np.ndarray | None = None,
             trajectory_m: np.ndarray | None = None) -> None:
    """PNG heat map of one speaker's map (3D: maximum over z), peak, centroid and truth marked."""
    img = per_ring_loglik(m)
    if img.ndim == 3:
        img = img.max(axis=2)
    lo, hi = m.grid.extent_m()
    fig, ax = plt.subplots(figsize=(6, 5), dpi=110)
    shown = ax.imshow(img.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="viridis",
                      vmin=float(img.min()), vmax=0.0, interpolation="nearest")
    fig.colorbar(shown, ax=ax, label="mean log-likelihood per ring (0 = peak)")
    if trajectory_m is not None:
        ax.plot(trajectory_m[:, 0], trajectory_m[:, 1], color="white", lw=0.6, alpha=0.7, label="receiver")
    ax.plot(*m.peak_m[:2], "r+", ms=12, mew=2, label="peak (refined)")
    ax.plot(*m.centroid_m[:2], "o", mfc="none", mec="orange", ms=10, mew=1.5, label="centroid 99 %")
    if truth_m is not None:
        ax.plot(*np.asarray(truth_m)[:2], "x", color="magenta", ms=10, mew=2, label="truth")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"speaker {title}" + (" (max over z)" if m.grid.dimension == 3 else ""))
    ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
    ax.set_aspect("equal")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
