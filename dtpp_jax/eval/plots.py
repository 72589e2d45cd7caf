"""Plots people would rather look at than read: the ego trajectory tree with its predicted
scenario tree (like the paper's Fig. 4), and closed-loop rollouts. matplotlib, PNG output."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_map(ax, scene) -> None:
    lanes, valid = np.asarray(scene.lanes), np.asarray(scene.lanes_valid)
    for lane, mask in zip(lanes, valid):
        if mask.any():
            ax.plot(lane[mask, 0], lane[mask, 1], color="0.82", lw=0.8, zorder=0)
    crosswalks, cvalid = np.asarray(scene.crosswalks), np.asarray(scene.crosswalks_valid)
    for cw, mask in zip(crosswalks, cvalid):
        if mask.any():
            ax.fill(cw[mask, 0], cw[mask, 1], color="0.9", zorder=0)


def plot_tree(ax, scene, output, truth=None, *, max_agents: int = 10,
              title: str | None = None) -> None:
    """Draw one planned tree on `ax`.

    scene: Scene (unbatched, numpy or jax); output: planner.plan.PlanOutput (unbatched);
    truth: optional GroundTruth. Stage-1 nodes grey (kept ones blue), stage-2 branches light
    blue, the plan red; the agents' predicted futures for the chosen branch orange, their
    recorded futures dotted; the recorded ego future green.
    """
    tree = output.tree
    _draw_map(ax, scene)
    first, fvalid = np.asarray(tree.first_stage.traj), np.asarray(tree.first_stage.valid)
    kept = set(np.asarray(tree.kept_index)[np.asarray(tree.kept_valid)].tolist())
    for i, (traj, ok) in enumerate(zip(first, fvalid)):
        if ok:
            ax.plot(traj[:, 0], traj[:, 1], color="tab:blue" if i in kept else "0.6",
                    lw=1.2 if i in kept else 0.6, zorder=2)
    second, svalid = np.asarray(tree.second_stage.traj), np.asarray(tree.second_stage.valid)
    for traj, ok in zip(second, svalid):
        if ok:
            ax.plot(traj[30:, 0], traj[30:, 1], color="lightsteelblue", lw=0.6, zorder=1)
    plan = np.asarray(output.plan)
    ax.plot(plan[:, 0], plan[:, 1], color="tab:red", lw=2.2, zorder=4, label="plan")
    child = int(np.asarray(tree.best_child))
    agents_valid = np.asarray(scene.agents_valid)
    if child >= 0:
        predicted = np.asarray(tree.second_aux.predictions)[child]
        for a in range(min(max_agents, predicted.shape[0])):
            if agents_valid[a]:
                ax.plot(predicted[a, :, 0], predicted[a, :, 1], color="tab:orange", lw=1.0,
                        zorder=3, label="predicted agents" if a == 0 else None)
    present = np.asarray(scene.agents_past)[:, -1]
    ax.scatter(present[agents_valid, 0], present[agents_valid, 1], s=12, color="k", zorder=5)
    if truth is not None:
        ego_future = np.asarray(truth.ego_future)[np.asarray(truth.ego_future_valid)]
        ax.plot(ego_future[:, 0], ego_future[:, 1], "--", color="tab:green", lw=1.5, zorder=4,
                label="recorded ego")
        fut, fvalid_agents = np.asarray(truth.agents_future), np.asarray(truth.agents_future_valid)
        for a in range(min(max_agents, fut.shape[0])):
            if fvalid_agents[a].any():
                ax.plot(fut[a, fvalid_agents[a], 0], fut[a, fvalid_agents[a], 1], ":",
                        color="tab:brown", lw=0.8, zorder=3)
    ax.scatter([0], [0], marker="s", color="tab:red", zorder=6)
    ax.set_aspect("equal")
    reach = max(float(np.abs(plan[:, :2]).max()) + 15.0, 30.0)
    ax.set_xlim(-20, reach)
    ax.set_ylim(-reach / 2, reach / 2)
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="upper left")


def save_tree_figure(path: str | Path, items: list[tuple], *, columns: int = 2) -> None:
    """Save a grid of trees; items are (scene, output, truth, title) tuples."""
    plt = _pyplot()
    rows = max(1, -(-len(items) // columns))
    fig, axes = plt.subplots(rows, columns, figsize=(6 * columns, 4.2 * rows), squeeze=False)
    for ax, (scene, output, truth, title) in zip(axes.ravel(), items):
        plot_tree(ax, scene, output, truth, title=title)
    for ax in axes.ravel()[len(items):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_rollout_figure(path: str | Path, rollouts: list[dict], *, columns: int = 3) -> None:
    """Closed-loop rollouts: each item has 'ego' (T, 2+) simulated, 'expert' (T, 2+) logged,
    'objects' (N, T, 2+) with 'objects_valid' (N, T), optional 'lanes' (L, Q, 2+) with
    'lanes_valid' (L, Q), and 'title' (world frame, metres)."""
    plt = _pyplot()
    rows = max(1, -(-len(rollouts) // columns))
    fig, axes = plt.subplots(rows, columns, figsize=(5 * columns, 4.5 * rows), squeeze=False)
    for ax, item in zip(axes.ravel(), rollouts):
        if "lanes" in item:
            for lane, mask in zip(np.asarray(item["lanes"]), np.asarray(item["lanes_valid"])):
                if mask.any():
                    ax.plot(lane[mask, 0], lane[mask, 1], color="0.85", lw=0.7, zorder=0)
        objects, ovalid = np.asarray(item["objects"]), np.asarray(item["objects_valid"])
        for traj, mask in zip(objects, ovalid):
            if mask.any():
                ax.plot(traj[mask, 0], traj[mask, 1], color="0.5", lw=0.6, zorder=1)
        expert, ego = np.asarray(item["expert"]), np.asarray(item["ego"])
        ax.plot(expert[:, 0], expert[:, 1], "--", color="tab:green", lw=1.4, label="expert")
        ax.plot(ego[:, 0], ego[:, 1], color="tab:red", lw=2.0, label="ego (simulated)")
        ax.scatter(ego[:1, 0], ego[:1, 1], color="tab:red", zorder=5)
        centre = ego[len(ego) // 2, :2]
        spread = max(float(np.ptp(ego[:, :2], axis=0).max()),
                     float(np.ptp(expert[:, :2], axis=0).max()))
        reach = spread / 2 + 20
        ax.set_xlim(centre[0] - reach, centre[0] + reach)
        ax.set_ylim(centre[1] - reach, centre[1] + reach)
        ax.set_aspect("equal")
        ax.set_title(item.get("title", ""), fontsize=9)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(rollouts):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_decision(ax, scene, plan, output=None, *, title: str | None = None) -> None:
    """What a closed-loop planner saw and chose at one step, in that step's ego frame: the
    map, the reference paths (dashed: path 0 black, others grey), the tree when `output`
    (planner.plan.PlanOutput) is given (plot_tree's colours), and the plan (80, 3) red; with a
    tree, a driven `plan` that is not the tree's (the fallback) is drawn purple."""
    if output is not None:
        plot_tree(ax, scene, output, title=title)
        driven = np.asarray(plan)
        if not np.allclose(driven, np.asarray(output.plan), atol=0.05):  # the fallback drove
            ax.plot(driven[:, 0], driven[:, 1], color="tab:purple", lw=2.2, zorder=5,
                    label="driven plan (fallback)")
    else:
        _draw_map(ax, scene)
        plan = np.asarray(plan)
        ax.plot(plan[:, 0], plan[:, 1], color="tab:red", lw=2.2, zorder=4, label="plan")
        ax.scatter([0], [0], marker="s", color="tab:red", zorder=6)
        ax.set_aspect("equal")
        ax.set_xlim(-30, 60)
        ax.set_ylim(-45, 45)
        if title:
            ax.set_title(title, fontsize=9)
    paths, valid = np.asarray(scene.paths), np.asarray(scene.paths_valid)
    for p, (path, mask) in enumerate(zip(paths, valid)):
        if mask.any():
            ax.plot(path[mask, 0], path[mask, 1], "--", color="k" if p == 0 else "0.45",
                    lw=0.9, zorder=3, label=f"path {p}")
    ax.legend(fontsize=6, loc="upper left")


def save_failure_figure(path: str | Path, items: list[dict]) -> None:
    """One row per failing test: the rollout (save_rollout_figure's item keys, plus 'step'
    (int) and optionally 'route' (R, 2)) with the failing step marked, and the decision there
    (plot_decision: item keys 'scene', 'plan' (80, 3) ego frame, optional 'output')."""
    plt = _pyplot()
    fig, axes = plt.subplots(max(len(items), 1), 2, figsize=(11, 5 * max(len(items), 1)),
                             squeeze=False)
    for (left, right), item in zip(axes, items):
        step = int(item["step"])
        for lane, mask in zip(np.asarray(item["lanes"]), np.asarray(item["lanes_valid"])):
            if mask.any():
                left.plot(lane[mask, 0], lane[mask, 1], color="0.85", lw=0.7, zorder=0)
        if "route" in item:
            route = np.asarray(item["route"])
            left.plot(route[:, 0], route[:, 1], ":", color="tab:olive", lw=1.2, label="route")
        expert, ego = np.asarray(item["expert"]), np.asarray(item["ego"])
        left.plot(expert[:, 0], expert[:, 1], "--", color="tab:green", lw=1.4, label="expert")
        left.plot(ego[:, 0], ego[:, 1], color="tab:red", lw=2.0, label="ego (simulated)")
        left.scatter(ego[step, 0], ego[step, 1], s=60, marker="x", color="k", zorder=6,
                     label=f"step {step}")
        reach = float(np.ptp(np.concatenate([ego[:, :2], expert[:, :2]]), axis=0).max()) / 2 + 20
        centre = 0.5 * (ego[:, :2].min(axis=0) + ego[:, :2].max(axis=0))
        left.set_xlim(centre[0] - reach, centre[0] + reach)
        left.set_ylim(centre[1] - reach, centre[1] + reach)
        left.set_aspect("equal")
        left.set_title(item.get("title", ""), fontsize=9)
        left.legend(fontsize=6)
        plot_decision(right, item["scene"], item["plan"], item.get("output"),
                      title=f"step {step}: what the planner saw and chose (ego frame)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
