"""`companion replay --plot DIR`: the figures an engineer tunes with (matplotlib, PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.nav.rotation import wrap_pi


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def state_figure(t, E):
    """Attitude, velocity, gyro and accelerometer bias, each with its ±3σ band (from the filter covariance)."""
    plt = _plt()

    def arr(f):
        return np.array([f(e) for e in E])

    groups = [
        ("attitude", "deg", arr(lambda e: np.degrees(e.euler_rad)), arr(lambda e: np.degrees(e.sd_euler_rad)),
         ["roll", "pitch", "yaw"]),
        ("velocity", "m/s", arr(lambda e: e.vel_n_mps), arr(lambda e: e.sd_vel_n_mps), ["north", "east", "down"]),
        ("gyro bias", "deg/s", arr(lambda e: np.degrees(e.bias_gyro_rps)),
         arr(lambda e: np.degrees(e.sd_bias_gyro_rps)), ["x", "y", "z"]),
        ("accelerometer bias", "m/s²", arr(lambda e: e.bias_accel_mps2), arr(lambda e: e.sd_bias_accel_mps2),
         ["x", "y", "z"]),
    ]  # fmt: skip
    fig, axes = plt.subplots(len(groups), 3, figsize=(14, 11), sharex=True)
    for row, (name, unit, val, sd, labels) in enumerate(groups):
        for k in range(3):
            ax = axes[row, k]
            v = val[:, k]
            ax.plot(t, v, lw=0.8)
            if sd is not None:
                lo, hi = v - 3 * sd[:, k], v + 3 * sd[:, k]
                ax.fill_between(t, lo, hi, alpha=0.2, label="±3σ")
            ax.set_title(f"{name} {labels[k]} [{unit}]", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("sensor time [s]")
    fig.tight_layout()
    return fig, axes


def plot_all(res, out: Path, compare_after: float = 60.0) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    files: list[Path] = []
    if not res.estimates:
        return files
    t = np.array([x for x, _ in res.estimates])
    E = [e for _, e in res.estimates]

    def arr(f):
        return np.array([f(e) for e in E])

    fig, _ = state_figure(t, E)
    p = out / "state.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    files.append(p)

    # Position (NED from the first estimate) with 3σ.
    e0 = E[0]
    from companion.nav import earth

    ned = np.array([earth.ned_offset(e.lat_rad, e.lon_rad, e.alt_m, e0.lat_rad, e0.lon_rad, e0.alt_m) for e in E])
    sdp = arr(lambda e: e.sd_pos_n_m)
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.5))
    for k, name in enumerate(["north", "east", "down"]):
        axes[k].plot(t, ned[:, k], lw=0.8)
        axes[k].fill_between(t, ned[:, k] - 3 * sdp[:, k], ned[:, k] + 3 * sdp[:, k], alpha=0.2)
        axes[k].set_title(f"position {name} from the first estimate [m]", fontsize=9)
        axes[k].set_xlabel("sensor time [s]")
    fig.tight_layout()
    p = out / "position.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    files.append(p)

    # Innovations and test ratios per aid source.
    sources = sorted({s.source for s in res.statuses if len(s.innovation)})
    if sources:
        fig, axes = plt.subplots(len(sources), 2, figsize=(14, 3 * len(sources)), squeeze=False)
        for i, src in enumerate(sources):
            ss = [s for s in res.statuses if s.source == src and len(s.innovation)]
            ts = np.array([s.time_s for s in ss])
            dim = max(len(s.innovation) for s in ss)
            inn = np.array([np.pad(s.innovation, (0, dim - len(s.innovation)), constant_values=np.nan) for s in ss])
            fused = np.array([s.fused for s in ss])
            for k in range(dim):
                axes[i, 0].plot(ts, inn[:, k], ".", ms=2, label=f"component {k}")
            axes[i, 0].set_title(f"{src} innovation", fontsize=9)
            tr = np.array([s.test_ratio for s in ss])
            axes[i, 1].semilogy(ts[fused], tr[fused], ".", ms=2, label="fused")
            axes[i, 1].semilogy(ts[~fused], tr[~fused], "x", ms=3, label="rejected")
            axes[i, 1].axhline(1.0, color="k", lw=0.5)
            axes[i, 1].set_title(f"{src} test ratio (NIS / gate)", fontsize=9)
            axes[i, 1].legend(fontsize=7)
        fig.tight_layout()
        p = out / "innovations.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        files.append(p)

    # Difference to the log's own reference (truth in simulator logs, the autopilot's attitude otherwise).
    if res.reference:
        fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
        eul = np.unwrap(np.array([e.euler_rad for e in E]), axis=0)
        for name, ref in res.reference.items():
            r = np.array(ref, dtype=float)
            r = r[np.isfinite(r[:, 0]) & (r[:, 0] >= t[0]) & (r[:, 0] <= t[-1])]
            if not len(r):
                continue
            for k, axis in enumerate(["roll", "pitch", "yaw"]):
                d = np.degrees(wrap_pi(np.interp(r[:, 0], t, eul[:, k]) - r[:, k + 1]))
                axes[k].plot(r[:, 0], d, lw=0.8, label=f"ours − {name}")
                axes[k].set_ylabel(f"{axis} difference [deg]")
        for ax in axes:
            ax.axvline(t[0] + compare_after, color="k", lw=0.5, ls="--")
            ax.legend(fontsize=7)
        axes[-1].set_xlabel("sensor time [s] (dashed: start of the convergence-excluded comparison)")
        fig.tight_layout()
        p = out / "reference_difference.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        files.append(p)
    return files
