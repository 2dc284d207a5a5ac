"""Single-run figures (PNG), the counterparts of the paper's figures 2-11.

Every axis is labelled with its unit and every constraint is drawn as a line: the
±0.5° tracking band after settling, |δ| ≤ δmax, |ω| ≤ 60 °/s, the LMI angle bound.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on these machines
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ..study import Study  # noqa: E402

_BAND = 0.5  # the paper's tracking requirement, deg


def _title(base: str, fig: int) -> str:
    return f"{base} (cf. paper Fig. {fig})" if fig else base


def _limits(ax, bound, label):
    ax.axhline(bound, color="r", ls="--", lw=1, label=label)
    ax.axhline(-bound, color="r", ls="--", lw=1)


def _tracking(ax, t, y, yc, settle, name, unit="deg"):
    ax.plot(t, y, label=f"{name}")
    ax.plot(t, yc, "k:", label=f"{name} command")
    after = t >= settle
    ax.fill_between(t[after], (yc - _BAND)[after], (yc + _BAND)[after], color="g", alpha=0.15,
                    label=f"±{_BAND}° requirement after {settle:g} s")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(f"{name} [{unit}]")


def write_figures(traj: pd.DataFrame, study: Study, out: Path) -> list[str]:
    """Write the run's figures into ``out``; return their file names."""
    out = Path(out)
    t = traj["t_s"].to_numpy()
    figs = study.figures
    nonlinear = study.sim.plant == "nonlinear"
    dmax = study.mpc.delta_max_deg
    written = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(name)

    fig, ax = plt.subplots(figsize=(7, 4))
    _tracking(ax, t, traj["alpha_deg"].to_numpy(), traj["alpha_cmd_deg"].to_numpy(),
              study.sim.settle_s, "angle of attack α")
    amax = study.model.alpha.angle_max_deg
    if study.mpc.output_bounds:
        _limits(ax, amax, f"|α| ≤ {amax:g}° (LMI bound)")
    top = amax + 0.5 if study.mpc.output_bounds else traj["alpha_deg"].max() + 0.5
    ax.set_ylim(min(-0.5, traj["alpha_deg"].min() - 0.5), max(top, traj["alpha_deg"].max() + 0.5))
    ax.set_title(_title("Angle-of-attack tracking", figs.alpha_tracking))
    ax.legend(fontsize=8)
    save(fig, "alpha_tracking.png")

    surfaces = [("de", "elevator δe")] + ([("da", "aileron δa"), ("dr", "rudder δr")]
                                         if nonlinear else [])
    fig, axs = plt.subplots(len(surfaces), 1, figsize=(7, 2.6 * len(surfaces) + 0.6),
                            squeeze=False, sharex=True)
    for ax, (s, label) in zip(axs[:, 0], surfaces):
        ax.plot(t, traj[f"{s}_cmd_deg"], lw=1, label="commanded")
        ax.plot(t, traj[f"{s}_deg"], lw=1, ls="--", label="applied (saturated)")
        _limits(ax, dmax, f"|δ| ≤ {dmax:g}°")
        ax.set_ylabel(f"{label} [deg]")
        ax.legend(fontsize=8)
    axs[-1, 0].set_xlabel("time t [s]")
    axs[0, 0].set_title(_title("Control input", figs.control_input))
    save(fig, "control_input.png")

    rates = [("wy", "pitch rate ωy")] + ([("wx", "roll rate ωx"), ("wz", "yaw rate ωz")]
                                        if nonlinear else [])
    fig, axs = plt.subplots(len(rates), 1, figsize=(7, 2.6 * len(rates) + 0.6),
                            squeeze=False, sharex=True)
    for ax, (w, label) in zip(axs[:, 0], rates):
        ax.plot(t, traj[f"{w}_deg_s"], lw=1, label=label if nonlinear else "(α(k) − α(k−1))/T")
        _limits(ax, 60.0, "|ω| ≤ 60 °/s")
        ax.set_ylabel(f"{label} [deg/s]")
        ax.legend(fontsize=8)
    axs[-1, 0].set_xlabel("time t [s]")
    axs[0, 0].set_title(_title("Angular rate", figs.angular_rate))
    save(fig, "angular_rate.png")

    if nonlinear:
        fig, axs = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True)
        _tracking(axs[0], t, traj["beta_deg"].to_numpy(), traj["beta_cmd_deg"].to_numpy(),
                  study.sim.settle_s, "sideslip β")
        axs[0].set_title(_title("Sideslip angle", figs.sideslip))
        axs[0].legend(fontsize=8)
        _tracking(axs[1], t, traj["phi_deg"].to_numpy(), traj["phi_cmd_deg"].to_numpy(),
                  study.sim.settle_s, "roll angle φ")
        axs[1].legend(fontsize=8)
        save(fig, "sideslip_roll.png")

    chans = study.channels
    fig, axs = plt.subplots(3, len(chans), figsize=(4 * len(chans), 7), squeeze=False,
                            sharex=True)
    for j, ch in enumerate(chans):
        for i, p in enumerate(("f1", "f2", "g")):
            ax = axs[i, j]
            ax.plot(t, traj[f"{ch}_{p}_hat"], lw=1, label="identified")
            ax.plot(t, traj[f"{ch}_{p}_true"], "k:", label="true")
            ax.set_ylabel(f"{ch} {p} [-]")
            if i == 0:
                ax.set_title(f"{ch} channel")
                ax.legend(fontsize=8)
        axs[-1, j].set_xlabel("time t [s]")
    save(fig, "identification.png")
    return written
