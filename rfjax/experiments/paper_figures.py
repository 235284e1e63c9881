"""Figures of the paper's formation experiment (PNG, matplotlib's Agg backend).

Figs. 1-5 follow the paper's list (graph, 3-D trajectories, position errors, velocities,
attitudes); the others show the learning: policy-iteration convergence, learned against
oracle, the discount trade-off that sets γ, and the discount's steady-state error against
the learned output regulator's. Every figure is drawn from the results of
:func:`rfjax.experiments.paper_scenario.compute` and stands on its own (title, units, legend).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rfjax.oracle import gain_error  # noqa: E402
from rfjax.rotorcraft import N_STATE  # noqa: E402

from .paper_scenario import (  # noqa: E402
    CONTROLLER_LABELS,
    CONTROLLERS,
    UNKNOWNS,
    position_metrics,
    predicted_error,
)

DPI = 110
COLORS = plt.get_cmap("tab10").colors[:5]
AXES = ("x", "y", "z")


def draw_all(directory: Path, scenario, results) -> list[str]:
    """Write every figure into ``directory``; returns the file names, in order."""
    drawings = [
        ("fig1_graph.png", _graph),
        ("fig2_trajectories_3d.png", _trajectories),
        ("fig3_position_errors.png", _position_errors),
        ("fig4_velocities.png", _velocities),
        ("fig5_attitudes.png", _attitudes),
        ("fig6_pi_convergence.png", _convergence),
        ("fig7_learned_vs_oracle.png", _learned_vs_oracle),
        ("fig8_gamma_tradeoff.png", _tradeoff),
        ("fig9_regulator_vs_discount.png", _regulator_vs_discount),
    ]
    names = []
    for name, draw in drawings:
        fig = draw(scenario, results)
        fig.savefig(Path(directory) / name, dpi=DPI)
        plt.close(fig)
        names.append(name)
    return names


def _learned(results):
    """The several-episode learned controller's flight (index 0 of CONTROLLERS)."""
    import jax

    return jax.tree.map(lambda a: a[0], results.flights)


def _graph(s, r):
    layout = {0: (0.0, 0.0), 1: (1.0, 0.8), 2: (2.0, 0.8), 3: (3.0, 0.0), 4: (1.0, -0.8), 5: (2.0, -0.8)}
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    W, g = np.asarray(s.graph.W), np.asarray(s.graph.g)
    for sender, receiver in s.graph.edges():
        weight = g[receiver - 1] if sender == 0 else W[receiver - 1, sender - 1]
        (x0, y0), (x1, y1) = layout[sender], layout[receiver]
        ax.annotate(
            "",
            xy=(x1, y1),
            xytext=(x0, y0),
            arrowprops=dict(arrowstyle="-|>", lw=1.6, color="0.3", shrinkA=17, shrinkB=17, mutation_scale=16),
        )
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + 0.07, f"{weight:g}", ha="center", fontsize=8, color="0.3")
    for node, (x, y) in layout.items():
        color = "black" if node == 0 else COLORS[node - 1]
        ax.scatter([x], [y], s=900, color=color, zorder=3)
        ax.text(x, y, str(node), ha="center", va="center", color="white", fontsize=12, weight="bold", zorder=4)
        label = "virtual leader" if node == 0 else s.names[node - 1].split(": ", 1)[1]
        ax.text(x, y - 0.3 if y <= 0 else y + 0.24, label, ha="center", fontsize=8)
    ax.set_title("Fig. 1  Communication digraph (arrow: sender → receiver, weight on the arrow)", fontsize=10)
    ax.set_xlim(-0.5, 3.5)
    ax.set_ylim(-1.35, 1.3)
    ax.axis("off")
    fig.tight_layout()
    return fig


def _positions(x):
    """Positions [..., 3] from follower states [..., 12] (p_x, p_y, p_z at 2, 6, 8)."""
    return x[..., [2, 6, 8]]


def _trajectories(s, r):
    f = _learned(r)
    p = _positions(f.x)  # [T, 5, 3]
    slots = f.leader[:, None, :3] + s.offsets[None, :, :3]  # [T, 5, 3]
    fig = plt.figure(figsize=(13, 6.2))
    grid = fig.add_gridspec(2, 5, width_ratios=(1.6, 1.6, 1, 1, 1))
    ax = fig.add_subplot(grid[:, :2], projection="3d")
    ax.plot(*f.leader[:, :3].T, "k--", lw=1.2, label="virtual leader")
    for i in range(5):
        ax.plot(*p[:, i].T, color=COLORS[i], lw=1.2, label=s.names[i])
        ax.scatter(*p[0, i], color=COLORS[i], marker="o", s=18)
    snapshots = _snapshot_indices(f.t)
    for k in snapshots:
        ring = np.concatenate([p[k], p[k][:1]])
        ax.plot(*ring.T, color="0.25", lw=1.2)
        ax.scatter(*f.leader[k, :3], color="black", marker="*", s=40)
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    ax.set_zlabel("p_z [m]")
    ax.set_title("3-D trajectories (grey: pentagon at the snapshot instants)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    snapshots = snapshots[:6]
    half = 1.1 * float(np.max(np.abs(p[snapshots, :, :2] - f.leader[snapshots, None, :2])))
    for n, k in enumerate(snapshots):
        sub = fig.add_subplot(grid[n // 3, 2 + n % 3])
        centre = f.leader[k, :2]
        slot_ring = np.concatenate([slots[k], slots[k][:1]])[:, :2] - centre
        sub.plot(*slot_ring.T, color="0.6", ls=":", lw=1.0)
        ring = np.concatenate([p[k], p[k][:1]])[:, :2] - centre
        sub.plot(*ring.T, color="0.25", lw=1.0)
        for i in range(5):
            sub.scatter(*(p[k, i, :2] - centre), color=COLORS[i], s=22, zorder=3)
        sub.scatter([0], [0], color="black", marker="*", s=50, zorder=3)
        sub.set_xlim(-half, half)
        sub.set_ylim(-half, half)
        sub.set_aspect("equal")
        sub.set_title(f"t = {f.t[k]:.1f} s, height spread {np.ptp(p[k, :, 2]):.1f} m", fontsize=8)
        sub.tick_params(labelsize=7)
        if n % 3 == 0:
            sub.set_ylabel("p_y − p_y0 [m]", fontsize=8)
        if n // 3 == 1:
            sub.set_xlabel("p_x − p_x0 [m]", fontsize=8)
    fig.suptitle(
        "Fig. 2  Formation flight with the learned gains; right: top view around the leader (★), "
        "dotted: the pentagon slots, solid: the followers",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _snapshot_indices(t):
    """Six instants: the forming pentagon early on, the held one later."""
    wanted = np.array([0.0, 1.0, 2.0, 4.0, 8.0, t[-1]])
    return np.unique(np.searchsorted(t, np.minimum(wanted, t[-1]) - 1e-9))


def _time_panels(rows, title, figsize=(7.5, 7.0)):
    fig, axes = plt.subplots(rows, 1, figsize=figsize, sharex=True)
    fig.suptitle(title, fontsize=10)
    axes[-1].set_xlabel("time [s]")
    return fig, axes


def _legend_followers(ax, s, extra=()):
    handles = [plt.Line2D([], [], color=COLORS[i], label=s.names[i]) for i in range(5)] + list(extra)
    ax.legend(handles=handles, fontsize=7, ncol=2, loc="upper right")


def _position_errors(s, r):
    f = _learned(r)
    fig, axes = _time_panels(4, "Fig. 3  Position error to the formation slot, y_i − (p_0 + Δ_i), learned gains")
    for a, ax in enumerate(axes[:3]):
        for i in range(5):
            ax.plot(f.t, f.slot_error[:, i, a], color=COLORS[i], lw=1.0)
        ax.set_ylabel(f"e_{AXES[a]} [m]")
        ax.grid(alpha=0.3)
    norm = np.linalg.norm(f.slot_error[..., :3], axis=-1)
    predicted = predicted_error(r.bias["E"], r.flights, s)[CONTROLLERS.index("oracle")]
    for i in range(5):
        axes[3].semilogy(f.t, norm[:, i], color=COLORS[i], lw=1.0)
        axes[3].axhline(np.linalg.norm(predicted[i, :3]), color=COLORS[i], ls="--", lw=0.8)
    axes[3].set_ylabel("‖e‖ [m] (log)")
    axes[3].grid(alpha=0.3, which="both")
    bias = plt.Line2D([], [], color="0.3", ls="--", label="predicted steady-state bias (oracle gains)")
    _legend_followers(axes[0], s, [bias])
    fig.tight_layout()
    return fig


def _velocities(s, r):
    f = _learned(r)
    fig, axes = _time_panels(3, "Fig. 4  Velocities of the followers (learned gains); dashed: the leader")
    for a, ax in enumerate(axes):
        for i in range(5):
            ax.plot(f.t, f.x[:, i, [3, 7, 9][a]], color=COLORS[i], lw=1.0)
        ax.plot(f.t, f.leader[:, 4 + a], "k--", lw=1.0)
        ax.set_ylabel(f"ṗ_{AXES[a]} [m/s]")
        ax.grid(alpha=0.3)
    _legend_followers(axes[0], s, [plt.Line2D([], [], color="k", ls="--", label="virtual leader")])
    fig.tight_layout()
    return fig


def _attitudes(s, r):
    f = _learned(r)
    fig, axes = _time_panels(3, "Fig. 5  Attitude angles of the followers (learned gains)")
    for ax, name, col in zip(axes, ("pitch θ", "roll φ", "yaw ψ"), (0, 4, 10)):
        for i in range(5):
            ax.plot(f.t, np.degrees(f.x[:, i, col]), color=COLORS[i], lw=1.0)
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
    _legend_followers(axes[0], s)
    fig.tight_layout()
    return fig


def _errors_along(history, K_star, columns):
    """‖K^k − K*‖/‖K*‖ on the given columns for each stored iterate (NaN after the last)."""
    d = history[..., columns] - K_star[None, :, columns]
    return np.linalg.norm(d, axis=(-2, -1)) / np.linalg.norm(K_star[:, columns])


def _convergence(s, r):
    K_star = r.oracle["K"][:, 0]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
    unknowns = int(r.episodes.stats.unknowns[0, 0])
    channel_ranks = ", ".join(f"{int(r.single_channels.stats.rank[i, 0])}" for i in range(5))
    panels = (
        (axes[0], r.episodes, slice(None), f"several episodes ({unknowns} unknowns): whole gain K = [K_f, K_s]"),
        (axes[1], r.single, slice(0, N_STATE), f"one flight, {UNKNOWNS} unknowns (rank-deficient): K_f part"),
        (axes[2], r.single_channels, slice(None), f"one flight, four channels (ranks {channel_ranks} of 82): whole K"),
    )
    for ax, result, cols, title in panels:
        for i in range(5):
            e = _errors_along(result.history[i, 0], K_star[i], cols)
            k = np.flatnonzero(np.isfinite(e))
            ax.semilogy(k, e[k], "o-", ms=3, color=COLORS[i], lw=1.0, label=s.names[i])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("policy-iteration step k")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("‖K^k − K*‖_F / ‖K*‖_F")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Policy iteration (Algorithm 1) from K⁰ = 0, γ = {s.gamma:g}", fontsize=10)
    fig.tight_layout()
    return fig


def _learned_vs_oracle(s, r):
    K_star = r.oracle["K"][:, 0]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    ax = axes[0]
    for i in range(5):
        ax.scatter(K_star[i].ravel(), r.episodes.K[i, 0].ravel(), s=9, color=COLORS[i], label=s.names[i])
    lim = np.max(np.abs(K_star)) * 1.1
    ax.plot([-lim, lim], [-lim, lim], "k-", lw=0.6, label="learned = oracle")
    ax.set_xlabel("oracle entry K*_ij")
    ax.set_ylabel("learned entry K_ij (several episodes)")
    ax.set_title("All 80 gain entries of each follower", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    ax = axes[1]
    idx = np.arange(5)
    bars = (
        (gain_error(r.episodes.K[:, 0, :, :N_STATE], K_star[..., :N_STATE]), "K_f, several episodes"),
        (gain_error(r.episodes.K[:, 0], K_star), "K, several episodes"),
        (gain_error(r.single.K[:, 0, :, :N_STATE], K_star[..., :N_STATE]), "K_f, one flight, 290 unknowns"),
        (gain_error(r.single_channels.K[:, 0], K_star), "K, one flight, four channels"),
    )
    for k, (values, label) in enumerate(bars):
        ax.bar(idx + (k - 1.5) * 0.2, values, width=0.2, label=label)
    ax.set_yscale("log")
    ax.set_xticks(idx, [str(i + 1) for i in idx])
    ax.set_xlabel("follower")
    ax.set_ylabel("relative error ‖K − K*‖_F / ‖K*‖_F")
    ax.set_title("Gain errors", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[2]
    final, _ = position_metrics(r.flights)
    predicted = np.linalg.norm(predicted_error(r.bias["E"], r.flights, s)[..., :3], axis=-1)
    width = 0.8 / len(CONTROLLERS)
    for k, name in enumerate(CONTROLLERS):
        offset = (k - (len(CONTROLLERS) - 1) / 2) * width
        ax.bar(idx + offset, np.maximum(final[k], 1e-16), width=width, label=CONTROLLER_LABELS[name])
    ax.scatter(
        idx,
        predicted[CONTROLLERS.index("oracle")],
        marker="_",
        s=400,
        color="black",
        zorder=3,
        label="predicted bias (oracle)",
    )
    ax.set_yscale("log")
    ax.set_xticks(idx, [str(i + 1) for i in idx])
    ax.set_xlabel("follower")
    ax.set_ylabel(f"final distance to slot at t = {r.flights.t[0, -1]:.0f} s [m]")
    ax.set_title("Formation flight: final position error", fontsize=9)
    ax.legend(fontsize=6)
    fig.suptitle(f"Learned against model-based, γ = {s.gamma:g}", fontsize=10)
    fig.tight_layout()
    return fig


def _tradeoff(s, r):

    tr = r.tradeoff
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.0))
    for i in range(5):
        axes[0].loglog(tr["gamma"], 100 * tr["bias_m"][i], color=COLORS[i], label=s.names[i])
        axes[1].semilogx(tr["gamma"], tr["margin"][i], color=COLORS[i])
    axes[0].set_ylabel("predicted bias at the leader's speed [cm]")
    axes[0].set_title("Discount bias (oracle gains)", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[1].axhline(0.0, color="k", lw=0.8)
    axes[1].set_ylabel("max Re λ(A_i + B_i K_fi)")
    axes[1].set_title("Closed-loop margin; γ* of eq. (20) = 0 for this plant", fontsize=9)
    order = np.argsort(r.gammas)
    g = r.gammas[order]
    err = gain_error(r.episodes.K, r.oracle["K"])[:, order]  # [5, G]
    cond = r.episodes.stats.cond[:, order]
    iterations = r.episodes.stats.iterations[:, order].max(axis=0)
    axes[2].loglog(g, err.max(axis=0), "o-", color="C0", label="max gain error ‖K − K*‖/‖K*‖ (left)")
    for gk, ek, it in zip(g, err.max(axis=0), iterations):
        axes[2].annotate(f"{it} it.", (gk, ek), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=7)
    axes[2].set_ylim(1e-9, 1e-4)
    axes[2].set_ylabel("relative gain error (policy-iteration steps marked)", color="C0")
    twin = axes[2].twinx()
    twin.loglog(g, cond.max(axis=0), "s--", color="C3", label="max regressor condition number (right)")
    twin.set_ylabel("condition number of the scaled regressor", color="C3")
    axes[2].set_title("Learned at every γ from the same episodes", fontsize=9)
    lines = axes[2].get_lines()[:1] + twin.get_lines()
    axes[2].legend(lines, [line.get_label() for line in lines], fontsize=7, loc="upper center")
    for ax in axes:
        ax.axvline(s.gamma, color="0.4", ls=":", lw=1.2)
        ax.set_xlabel("discount factor γ [1/s]")
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"Choosing γ (dotted: γ = {s.gamma:g})", fontsize=10)
    fig.tight_layout()
    return fig


def _regulator_vs_discount(s, r):
    """The discounted tracker's steady-state error against γ (predicted and flown), the learned regulator's beside it."""
    tr = r.tradeoff
    reg = r.regulator
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4), gridspec_kw={"width_ratios": (1.5, 1)})
    ax = axes[0]
    order = np.argsort(r.gammas)
    flown, _ = position_metrics(r.gamma_flights)  # [G, 5]
    regulator_final, _ = position_metrics(r.flights)
    regulator_final = regulator_final[CONTROLLERS.index("learned_regulator")]
    for i in range(5):
        ax.loglog(tr["gamma"], tr["bias_m"][i], color=COLORS[i], lw=1.0, label=s.names[i])
        ax.loglog(r.gammas[order], flown[order, i], "o", color=COLORS[i], ms=5, mfc="none")
        ax.axhline(max(regulator_final[i], 1e-16), color=COLORS[i], ls="--", lw=0.9)
    ax.axhline(1e-6, color="k", ls=":", lw=1.0)
    ax.text(tr["gamma"][0], 1.4e-6, "target 1e−6 m", fontsize=7)
    ax.axvline(s.gamma, color="0.4", ls=":", lw=1.2)
    handles = [
        plt.Line2D([], [], color="0.3", lw=1.0, label="discounted tracker, predicted (oracle gains)"),
        plt.Line2D([], [], color="0.3", marker="o", mfc="none", ls="none", label="discounted tracker, flown (learned)"),
        plt.Line2D([], [], color="0.3", ls="--", lw=0.9, label="learned regulator, flown (no discount)"),
    ]
    first = ax.legend(handles=handles, fontsize=7, loc="center right")
    ax.add_artist(first)
    ax.legend(fontsize=6, loc="lower right")
    ax.set_xlabel("discount factor γ [1/s]")
    ax.set_ylabel(f"steady-state distance to slot [m] (flown: at t = {r.flights.t[0, -1]:.0f} s)")
    ax.set_title("Discount bias against the learned output regulator", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax = axes[1]
    idx = np.arange(5)
    bars = (
        (gain_error(reg["result"].K_f, reg["K_f"]), "K_f against the CARE gain"),
        (gain_error(reg["result"].Pi, reg["Pi"]), "Π against eq. (8)"),
        (gain_error(reg["result"].Gamma, reg["Gamma"]), "Γ against eq. (8)"),
        (np.maximum(regulator_final, 1e-16), "final position error [m]"),
    )
    for k, (values, label) in enumerate(bars):
        ax.bar(idx + (k - 1.5) * 0.2, values, width=0.2, label=label)
    ax.axhline(1e-6, color="k", ls=":", lw=1.0, label="target: Π, Γ, position")
    ax.axhline(1e-7, color="k", ls="--", lw=0.8, label="target: K_f")
    ax.set_yscale("log")
    ax.set_xticks(idx, [str(i + 1) for i in idx])
    ax.set_xlabel("follower")
    ax.set_ylabel("relative error (position: metres)")
    ax.set_title("Learned regulator, model-free, against the model", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle("Exact tracking without the model: law (9) learned from data (DESIGN §7)", fontsize=10)
    fig.tight_layout()
    return fig
