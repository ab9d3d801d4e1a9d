"""Speed profiles and inflow of a run, as the paper's Fig. 4 (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def speed_plot(name: str, logs: dict[str, dict], path: Path, window: int = 10) -> Path:
    """Inflow (products/min per lane) and box belt speed of one or more controllers.

    Args:
        name: scenario name (title).
        logs: controller label -> per-second log (``eval.runs.LOG_KEYS``).
        path: PNG file to write.
        window: seconds of the inflow moving sum.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1, ax2) = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    first = next(iter(logs.values()))
    t = np.arange(len(first["speed"]))
    kernel = np.ones(window) * (60.0 / window)
    for lane in (0, 1):
        ax0.plot(t, np.convolve(first[f"inflow{lane}"], kernel, "same"), label=f"lane {lane}")
    ax0.set_ylabel("inflow [1/min]")
    ax0.legend(loc="lower right")
    for label, log in logs.items():
        ax1.plot(t, log["speed"], label=label, lw=1)
        ax2.plot(t, log["lost"], label=f"{label}: lost products", lw=1)
        ax2.plot(t, log["partial"], ls="--", lw=1, label=f"{label}: partly filled boxes")
    ax1.set_ylabel("v_B [m/s]")
    ax1.legend(loc="lower right")
    ax2.set_ylabel("cumulative")
    ax2.set_xlabel("t [s]")
    ax2.legend(loc="upper left", fontsize=7)
    ax0.set_title(name)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
