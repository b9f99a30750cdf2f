"""The figures evaluate.py draws: Fig. 3 (chosen trajectories), Fig. 5 (candidates by predicted reward), the training
curves of both stages, the paper's claims beside ours, and the real-log samples where the logged human fails NC or
DAC.

    python evaluate.py                # results/figures/{fig3_qualitative,fig5_rewards,training_curves,claims}.png
    python evaluate.py --seeds 0 1 2 --ablations   # claims.png then holds every paper claim of Tables I, IV, V, VI
    python evaluate.py --source real --show 12     # results/real/show/<token>.png

Every view is the scene's rear-axle frame drawn with forward = up and left = left (plot x = -y, plot y = x).
"""
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

import scorer  # noqa: E402
from common import PNG_STAMP  # noqa: E402
import world  # noqa: E402

OBJ_COLORS = {"vehicle": "tab:blue", "pedestrian": "tab:orange", "bicycle": "tab:cyan"}


def draw_scene(ax, scene, extent=(-10.0, 50.0, -22.0, 22.0)):
    """BEV of a scene in its rear-axle frame, drawn with forward = up and left = left (plot x = -y, plot y = x)."""
    c = scene.metric_cache
    for poly in c.drivable_polygons:
        ax.add_patch(Polygon(np.c_[-poly[:, 1], poly[:, 0]], closed=True, fc="0.88", ec="none", zorder=0))
    for poly in c.lane_polygons:
        ax.add_patch(Polygon(np.c_[-poly[:, 1], poly[:, 0]], closed=True, fc="none", ec="0.7", lw=0.4, zorder=1))
    if len(c.centerline):
        ax.plot(-c.centerline[:, 1], c.centerline[:, 0], "--", c="0.55", lw=0.8, zorder=1)
    for m, typ in enumerate(c.obj_types):
        if not c.obj_present[m, 0]:
            continue
        x, y, h, length, width = c.obj_boxes[m, 0, :5]
        corners = world.box_corners(np.asarray(x), np.asarray(y), np.asarray(h), length, width)
        col = OBJ_COLORS.get(typ, "0.35")
        ax.add_patch(Polygon(np.c_[-corners[:, 1], corners[:, 0]], closed=True, fc=col, ec="k", lw=0.4, alpha=0.8,
                             zorder=3))
        fut = c.obj_boxes[m, 1:9][c.obj_present[m, 1:9]]                     # positions 0.5..4 s
        ax.plot(-fut[:, 1], fut[:, 0], ".", c=col, ms=2, alpha=0.6, zorder=3)
    ego = world.box_corners(np.asarray(c.ego_rear_axle_to_center), np.asarray(0.0), np.asarray(0.0), c.ego_length,
                             c.ego_width)                          # the scored car
    ax.add_patch(Polygon(np.c_[-ego[:, 1], ego[:, 0]], closed=True, fc="w", ec="k", lw=1.0, zorder=4))
    x0, x1, y0, y1 = extent
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def line(ax, traj, **kw):
    """A (T, 3) trajectory drawn from the ego's origin, in draw_scene's frame."""
    t = np.vstack([[0, 0, 0], traj])
    ax.plot(-t[:, 1], t[:, 0], **kw)


def qualitative(path, scenes, picks, plans, scores, candidates):
    """Fig. 3 style: map, objects, expert, candidates (EMPlan's refined anchors) and each method's chosen trajectory."""
    styles = {"TransFuser-like": dict(c="tab:purple", ls="--"), "Hydra-MDP-like": dict(c="tab:orange", ls=":"),
              "EMPlan w/o FT (paper recipe)": dict(c="tab:blue", ls="-."),
              "EMPlan (paper recipe)": dict(c="tab:red", ls="-"), "EMPlan (--recipe ours)": dict(c="k", ls="--")}
    fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 5.6), squeeze=False)
    for ax, i in zip(axes[0], picks):
        draw_scene(ax, scenes[i])
        if candidates is not None:
            for cand in candidates[i]:
                line(ax, cand, c="tab:gray", lw=0.3, alpha=0.25, zorder=2)
        line(ax, scenes[i].expert, c="tab:green", lw=2.5, label="Human (expert)", zorder=5)
        for name, st in styles.items():
            if name in plans:
                line(ax, plans[name][i], lw=1.8, zorder=6, label=f"{name} ({100 * scores[name][i]:.0f})", **st)
        ax.set_title(f"{scenes[i].family}\n{scenes[i].token}", fontsize=9)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, fontsize=6.5, frameon=False)
    fig.suptitle("Chosen trajectories on challenging test scenes (per-scene PDMS in brackets; grey: EMPlan's "
                 "refined candidates)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=130, bbox_inches="tight", metadata=PNG_STAMP)
    plt.close(fig)


def rewards(path, scenes, picks, V_hat, R, unsafe):
    """Fig. 5 style: candidates coloured by predicted reward R; unsafe ones (scorer NC = 0 or DAC = 0) marked."""
    fig, axes = plt.subplots(1, len(picks), figsize=(4.6 * len(picks), 5.6), squeeze=False)
    vmin, vmax = np.percentile(R[picks], 5), R[picks].max()
    cmap, norm = plt.get_cmap("viridis"), plt.Normalize(vmin, vmax)
    for ax, i in zip(axes[0], picks):
        draw_scene(ax, scenes[i])
        for k in np.argsort(R[i]):                                            # high rewards drawn last (on top)
            line(ax, V_hat[i, k], c=cmap(norm(R[i, k])), lw=0.9, alpha=0.9, zorder=2)
        bad = np.flatnonzero(unsafe[i])
        ax.scatter(-V_hat[i, bad, -1, 1], V_hat[i, bad, -1, 0], marker="x", c="red", s=12, lw=0.8, zorder=5,
                   label=f"unsafe (NC or DAC = 0): {len(bad)}")
        line(ax, scenes[i].expert, c="tab:green", lw=2.0, ls="--", zorder=6, label="expert")
        best = int(R[i].argmax())
        line(ax, V_hat[i, best], c="red", lw=2.0, zorder=7, label="chosen (max R)")
        ax.set_title(f"{scenes[i].family}\n{scenes[i].token}", fontsize=9)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, fontsize=6.5, frameon=False)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes[0].tolist(), shrink=0.8,
                 label="predicted reward R (Eq. 6)")
    fig.suptitle("EMPlan: candidates coloured by predicted reward", fontsize=10)
    fig.savefig(path, dpi=130, bbox_inches="tight", metadata=PNG_STAMP)
    plt.close(fig)


def curves(path, hist1, hist2):
    """Training curves of Stage I (losses, val PDMS) and Stage II (losses, z0, rewards of D+/D-, set sizes, val PDMS)."""
    fig, ax = plt.subplots(2, 3, figsize=(14, 7))

    def plot(a, hist, keys, title, log=False):
        for k in keys:
            pts = [(r["epoch"], r[k]) for r in hist if k in r and np.isfinite(r[k])]
            if pts:
                a.plot(*zip(*pts), "o-", ms=3, label=k)
        a.set_title(title, fontsize=10)
        a.set_xlabel("epoch")
        if log:
            a.set_yscale("log")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    if hist1:
        plot(ax[0, 0], hist1, ["loss", "L_map", "L_traj", "L_im", "L_sim"], "Stage I losses (Eq. 5)", log=True)
        plot(ax[0, 1], hist1, ["val_PDMS"], "Stage I validation PDMS (%)")
    if hist2:
        plot(ax[0, 2], hist2, ["val_PDMS"], "Stage II validation PDMS (%)")
        plot(ax[1, 0], hist2, ["loss", "L_KTO", "L_sup"], "Stage II losses")
        plot(ax[1, 1], hist2, ["z0", "rewards_desirable", "rewards_undesirable", "R_star_pos", "R_star_neg"],
             "Stage II: z0, beta*r and evaluator reward R* of D+ / D-")
        plot(ax[1, 2], hist2, ["n_pos", "n_neg", "n_ref"], "Stage II: |D+|, |D-|, |D_ref| per epoch")
    fig.tight_layout()
    fig.savefig(path, dpi=120, metadata=PNG_STAMP)
    plt.close(fig)


def claims(path, rows):
    """The paper's claims beside ours: for each pair A - B that a table measured and the paper reports, the paper's
    PDMS difference (an open diamond) and ours (a dot and its 95 % paired bootstrap CI: green where the CI lies above
    0, red below, grey across it). rows: (table, A, B, paper, here, CI low, CI high), drawn top to bottom."""
    fig, ax = plt.subplots(figsize=(10, 0.42 * len(rows) + 1.3))
    y = np.arange(len(rows))[::-1]                                             # the first row on top
    for yi, (_, _, _, paper, here, lo, hi) in zip(y, rows):
        colour = "tab:green" if lo > 0 else ("tab:red" if hi < 0 else "tab:gray")
        ax.plot([lo, hi], [yi, yi], color=colour, lw=3, solid_capstyle="butt")
        ax.plot(here, yi, "o", color=colour, ms=6)
        ax.plot(paper, yi, "D", mfc="none", mec="black", ms=6)
    ax.axvline(0, color="black", lw=0.8)
    ax.set_yticks(y, [f"{table}: {a} − {b}" for table, a, b, *_ in rows], fontsize=8)
    ax.set_xlabel("PDMS difference A − B (points)")
    ax.plot([], [], "o-", color="tab:gray", label="here: paired per-scene difference, 95 % CI")
    ax.plot([], [], "D", mfc="none", mec="black", label="the paper (navtest)")
    fig.tight_layout()                                                         # the axis label inside the figure
    fig.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2)  # and the legend under it
    ax.grid(axis="x", alpha=0.3)
    ax.set_title("The paper's claims on the paper's recipe (green holds, red reversed, grey not shown)", fontsize=10)
    fig.savefig(path, dpi=130, bbox_inches="tight", metadata=PNG_STAMP)
    plt.close(fig)


def human_failures(out, scenes, human, n):
    """PNGs of the first n samples where the human fails NC or DAC: map, objects at t = 0, the logged expert and the
    scorer's re-simulated human (LQR + bicycle) with its ego box every 0.4 s. Returns the failing indices."""
    out.mkdir(parents=True, exist_ok=True)
    bad = [i for i, r in enumerate(human) if r.no_at_fault_collisions[0] < 1 or r.drivable_area_compliance[0] < 1]
    for i in bad[:n]:
        s, r = scenes[i], human[i]
        sim = scorer.simulate(s.metric_cache, s.expert[None])[0][::4]         # (11, 11) states every 0.4 s
        fig, ax = plt.subplots(figsize=(5, 6))
        draw_scene(ax, s)
        line(ax, s.expert, c="tab:green", marker="o", ms=3, label="logged expert")
        c, h = s.metric_cache, sim[:, 2]
        centre = sim[:, :2] + c.ego_rear_axle_to_center * np.c_[np.cos(h), np.sin(h)]
        for k, b in enumerate(world.box_corners(*centre.T, h, c.ego_length, c.ego_width)):
            ax.fill(-b[:, 1], b[:, 0], fc="none", ec="tab:red", lw=0.6, label=None if k else "re-simulated (scored)")
        ax.set_title(f"{s.token}: NC {r.no_at_fault_collisions[0]:g}, DAC {r.drivable_area_compliance[0]:g}",
                     fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
        fig.savefig(out / f"{s.token}.png", dpi=110, metadata=PNG_STAMP)
        plt.close(fig)
    return bad
