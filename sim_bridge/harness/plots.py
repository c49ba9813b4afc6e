"""Paper-style figures (Fig. 1-7) from a flight record: a dict of arrays keyed like
``sim_bridge.harness.runner`` records them (t, position, position_ref, thrusts, xi, xi_hat, ...).

Used by tools/reproduce_paper.py and tools/plot_log.py.  matplotlib is imported lazily with the
non-interactive Agg backend, so nothing here needs a screen.
"""
from __future__ import annotations

from pathlib import Path

XI_LABELS = ("z [m]", "phi [rad]", "theta [rad]", "psi [rad]")


class MissingExtraError(RuntimeError):
    """An optional dependency is not installed; the message says how to install it."""


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise MissingExtraError("figures need matplotlib: pip install -e '.[figures]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def trajectory_3d(record: dict, path: Path, title: str) -> None:
    """Fig. 1 / Fig. 6: the flown 3-D trajectory against the reference, and the x-y track."""
    plt = _pyplot()
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    p, r = record["position"], record["position_ref"]
    ax.plot(r[:, 0], r[:, 1], r[:, 2], "k--", lw=1, label="reference")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], "C0", lw=1.2, label="flown")
    ax.set_xlabel("x (north) [m]"), ax.set_ylabel("y (west) [m]"), ax.set_zlabel("z (up) [m]")
    ax.legend(loc="upper left")
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.plot(r[:, 0], r[:, 1], "k--", lw=1, label="reference")
    ax2.plot(p[:, 0], p[:, 1], "C0", lw=1.2, label="flown")
    ax2.set_aspect("equal"), ax2.grid(True, alpha=0.3)
    ax2.set_xlabel("x (north) [m]"), ax2.set_ylabel("y (west) [m]"), ax2.set_title("x-y track")
    ax2.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rotor_thrusts(record: dict, path: Path, title: str) -> None:
    """Fig. 2 / 4 / 7: the four rotor thrusts."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4))
    t = record["t"][:, 0]
    for i in range(4):
        ax.plot(t, record["thrusts"][:, i], lw=0.8, label=f"T{i + 1}")
    ax.set_xlabel("t [s]"), ax.set_ylabel("thrust [N]"), ax.set_title(title)
    ax.grid(True, alpha=0.3), ax.legend(ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def state_observer(record: dict, path: Path, title: str) -> None:
    """Fig. 3 / 5: xi and the observer's xi_hat per channel, with the estimation error e_D."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 2, figsize=(11, 8), sharex=True)
    t = record["t"][:, 0]
    for i in range(4):
        axes[i, 0].plot(t, record["xi"][:, i], "C0", lw=1.2, label="xi")
        axes[i, 0].plot(t, record["xi_hat"][:, i], "C1--", lw=1, label="xi_hat")
        axes[i, 0].set_ylabel(XI_LABELS[i])
        axes[i, 1].plot(t, record["observer_error"][:, i], "C3", lw=0.8)
        axes[i, 1].set_ylabel(f"e_D {XI_LABELS[i].split()[0]}")
        for a in axes[i]:
            a.grid(True, alpha=0.3)
    axes[0, 0].legend(), axes[0, 1].set_title("observer error e_D = xi_hat - xi")
    axes[-1, 0].set_xlabel("t [s]"), axes[-1, 1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def disturbance_estimate(record: dict, path: Path, title: str) -> None:
    """The lumped estimate Delta_hat + D_hat against the true xi_ddot - F - B u, per channel."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    t = record["t"][:, 0]
    estimate = record["nn_estimate"] + record["disturbance_estimate"]
    for i in range(4):
        axes[i].plot(t, record["true_disturbance"][:, i], "k", lw=0.6, alpha=0.7, label="true")
        axes[i].plot(t, estimate[:, i], "C1", lw=1, label="Delta_hat + D_hat")
        axes[i].plot(t, record["disturbance_estimate"][:, i], "C2", lw=0.7, alpha=0.8, label="D_hat")
        axes[i].set_ylabel(f"{XI_LABELS[i].split()[0]} [1/s^2]")
        axes[i].grid(True, alpha=0.3)
    axes[0].legend(ncol=3, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def tracking_errors(records: dict, path: Path, title: str) -> None:
    """Position error norm and xi errors over time for several labelled records."""
    import numpy as np
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for label, rec in records.items():
        t = rec["t"][:, 0]
        axes[0].plot(t, np.linalg.norm(rec["position"] - rec["position_ref"], axis=1), lw=0.9, label=label)
        axes[1].plot(t, np.linalg.norm(rec["xi"] - rec["xi_des"], axis=1), lw=0.9, label=label)
    axes[0].set_ylabel("|p - p_ref| [m]"), axes[1].set_ylabel("|xi - xi_des|")
    axes[1].set_yscale("log"), axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3), a.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
