"""Training losses for TPNet (multiple-choice trajectory diversity loss) and TSNet (L2 on waypoints).

TPNet, as in the paper: for every sample one ground-truth path P_i of the scene is drawn at random;
the weighted cross entropy between P_i and every proposal R_k is computed and the minimum over k is
taken (multiple choice learning). The obstacle loss -O log(1 - R_k^trav) penalises traversable
probability on occupied cells; L = L_td + lambda * L_obs, and the same L_td on the deep-supervision
head. Winner-takes-all leaves "dead" heads; the fix here is relaxed WTA (losers get eps / (k-1) of
their loss) with eps annealed from a large to a small value over training (`wta_epsilon`).
Beyond the paper: a confidence logit per head, trained with BCE to predict "this head is the best
match of some ground-truth path of the scene"; and an end map per head (`end_loss`): the cross
entropy of its softmax over cells against a small Gaussian at the end of the ground-truth path the
head was matched to.

All shapes are in the docstrings; logits are (N, k, 2, H, W) with channel 1 = traversable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch.nn import functional as F


@dataclass
class TPNetLossWeights:
    pos_weight: float = 10.0  # weight of path cells in the cross entropy (paths are ~2 % of the grid)
    obstacle_lambda: float = 1.0
    aux_weight: float = 1.0  # deep-supervision head
    conf_weight: float = 0.1
    end_weight: float = 0.02  # end maps (cross entropy over ~16 k cells: ~10 nats at the start, ~5 trained)
    end_sigma_cells: float = 1.5  # spread of the end target


def dilate_paths(path_masks: torch.Tensor, radius_cells: int) -> torch.Tensor:
    """(N, G, H, W) {0,1} -> float (N, G, H, W), paths widened by a square of `radius_cells`."""
    masks = path_masks.float()
    if radius_cells <= 0:
        return masks
    return F.max_pool2d(masks, 2 * radius_cells + 1, stride=1, padding=radius_cells)


def pair_losses(logits: torch.Tensor, targets: torch.Tensor, pos_weight: float) -> torch.Tensor:
    """Weighted cross entropy of every proposal against every ground-truth path.

    logits (N, k, 2, H, W), targets (N, G, H, W) float in [0, 1] -> (N, k, G), mean over cells.
    Computed with two einsums so k x G pairs cost about as much as one.
    """
    if logits.ndim != 5 or logits.shape[2] != 2:
        raise ValueError(f"logits: expected (N, k, 2, H, W), got {tuple(logits.shape)}")
    if targets.ndim != 4 or targets.shape[0] != logits.shape[0] or targets.shape[2:] != logits.shape[3:]:
        raise ValueError(f"targets: expected (N, G, H, W) matching logits, got {tuple(targets.shape)}")
    log_p = F.log_softmax(logits.float(), dim=2)
    log_blocked, log_trav = log_p[:, :, 0], log_p[:, :, 1]
    cells = targets.shape[2] * targets.shape[3]
    pos = torch.einsum("nghw,nkhw->nkg", targets, log_trav)
    neg = log_blocked.sum(dim=(2, 3)).unsqueeze(2) - torch.einsum("nghw,nkhw->nkg", targets, log_blocked)
    return -(pos_weight * pos + neg) / cells


def obstacle_loss(logits: torch.Tensor, occupied: torch.Tensor) -> torch.Tensor:
    """Mean of -log(1 - p_trav) over occupied cells and proposals. logits (N,k,2,H,W), occupied (N,H,W)."""
    log_blocked = F.log_softmax(logits.float(), dim=2)[:, :, 0]
    occ = occupied.float().unsqueeze(1)
    return -(log_blocked * occ).sum() / (occ.sum() * logits.shape[1]).clamp_min(1.0)


def sample_goal(n_goals: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One random valid goal index per sample. n_goals (N,) int -> (N,) int64 (0 where n_goals == 0)."""
    u = torch.rand(n_goals.shape, generator=generator).to(n_goals.device)  # a CPU generator, on any device
    return (u * n_goals.clamp_min(1)).long().clamp_max(n_goals.clamp_min(1) - 1)


def mcl_loss(
    pairs: torch.Tensor, chosen: torch.Tensor, valid: torch.Tensor, epsilon: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Relaxed winner-takes-all over k for the chosen ground truth of each sample.

    pairs (N, k, G), chosen (N,) goal index, valid (N,) bool (sample has a goal) ->
    (scalar loss, winners (N,) int64 head index, -1 for invalid samples).
    epsilon = 0 is the paper's hard minimum; the winner gets 1 - epsilon, each loser epsilon / (k - 1).
    """
    n, k, _ = pairs.shape
    per_head = pairs[torch.arange(n, device=pairs.device), :, chosen]  # (N, k)
    winners = per_head.argmin(dim=1)
    if k == 1:
        weights = torch.ones_like(per_head)
    else:
        weights = torch.full_like(per_head, epsilon / (k - 1))
        weights.scatter_(1, winners.unsqueeze(1), 1.0 - epsilon)
    per_sample = (weights * per_head).sum(dim=1)
    mask = valid.float()
    loss = (per_sample * mask).sum() / mask.sum().clamp_min(1.0)
    return loss, torch.where(valid, winners, torch.full_like(winners, -1))


def assignment_loss(pairs: torch.Tensor, n_goals: torch.Tensor, epsilon: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Every valid goal matched to a head (distinct heads while goals <= k), relaxed for idle heads.

    pairs (N, k, G), n_goals (N,) -> (scalar loss, head per goal (N, G) int64, -1 for invalid goals).
    """
    n, k, g_max = pairs.shape
    cost = pairs.detach().cpu().numpy()
    counts = n_goals.cpu().numpy()
    head_of = np.full((n, g_max), -1, dtype=np.int64)
    for i in range(n):
        g = int(counts[i])
        if g == 0:
            continue
        heads, goals = linear_sum_assignment(cost[i, :, :g])
        head_of[i, goals] = heads
        rest = np.setdiff1d(np.arange(g), goals)
        if rest.size:  # more goals than heads: the extra ones train their best head
            head_of[i, rest] = cost[i][:, rest].argmin(axis=0)
    head_t = torch.from_numpy(head_of).to(pairs.device)
    valid = head_t >= 0
    picked = pairs.gather(1, head_t.clamp_min(0).unsqueeze(1)).squeeze(1)  # (N, G)
    per_sample = (picked * valid).sum(dim=1) / valid.sum(dim=1).clamp_min(1)
    has = n_goals > 0
    loss = (per_sample * has).sum() / has.sum().clamp_min(1)
    if epsilon > 0 and k > 1:
        used = torch.zeros(n, k, dtype=torch.bool, device=pairs.device)
        used.scatter_(1, head_t.clamp_min(0), valid)
        goal_ok = torch.arange(g_max, device=pairs.device).unsqueeze(0) < n_goals.unsqueeze(1)
        nearest = pairs.masked_fill(~goal_ok.unsqueeze(1), float("inf")).amin(dim=2)  # (N, k)
        idle = (~used) & has.unsqueeze(1)
        loss = loss + epsilon * torch.where(idle, nearest, torch.zeros_like(nearest)).sum() / (has.sum() * k).clamp_min(
            1
        )
    return loss, head_t


def confidence_targets(pairs: torch.Tensor, n_goals: torch.Tensor) -> torch.Tensor:
    """(N, k, G) pair losses -> (N, k) float: 1 where the head is the best match of some valid goal."""
    n, k, g = pairs.shape
    valid_goal = torch.arange(g, device=pairs.device).unsqueeze(0) < n_goals.unsqueeze(1)  # (N, G)
    best = pairs.argmin(dim=1)  # (N, G)
    hits = F.one_hot(best, k).float() * valid_goal.unsqueeze(2).float()  # (N, G, k)
    return hits.amax(dim=1)


def end_targets(goals_rc: torch.Tensor, h: int, w: int, sigma_cells: float) -> torch.Tensor:
    """(M, 2) end points (row, col; continuous, cell centres at +0.5) -> (M, H, W) Gaussians summing to 1."""
    rows = torch.arange(h, dtype=torch.float32, device=goals_rc.device) + 0.5
    cols = torch.arange(w, dtype=torch.float32, device=goals_rc.device) + 0.5
    d2 = (rows.view(1, h, 1) - goals_rc[:, 0].view(-1, 1, 1)) ** 2 + (
        cols.view(1, 1, w) - goals_rc[:, 1].view(-1, 1, 1)
    ) ** 2
    g = torch.exp(-d2 / (2.0 * sigma_cells**2))
    return g / g.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)


def matched_ends(
    end_logits: torch.Tensor, goals_rc: torch.Tensor, head_of: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The end logits of each goal's matched head and that goal's end point.

    end_logits (N, k, H, W); goals_rc (N, G, 2) path ends; head_of (N, G) int64 head per goal, -1 = no
    match -> (M, H, W) logits and (M, 2) float ends, one per matched goal."""
    ni, gi = torch.nonzero(head_of >= 0, as_tuple=True)
    return end_logits[ni, head_of[ni, gi]], goals_rc[ni, gi].float()


def end_loss(
    end_logits: torch.Tensor, goals_rc: torch.Tensor, head_of: torch.Tensor, sigma_cells: float
) -> torch.Tensor:
    """Cross entropy of each matched head's end map against its ground truth's end (shapes as in
    `matched_ends`) -> scalar mean over matched goals (0 when there is none)."""
    h, w = end_logits.shape[2:]
    maps, goals = matched_ends(end_logits, goals_rc, head_of)
    if maps.shape[0] == 0:
        return end_logits.sum() * 0.0
    logp = F.log_softmax(maps.reshape(-1, h * w).float(), dim=1)
    target = end_targets(goals, h, w, sigma_cells).reshape(-1, h * w)
    return -(target * logp).sum(dim=1).mean()


def wta_epsilon(progress: float, start: float, end: float) -> float:
    """Annealed relaxation: linear from `start` at progress 0 to `end` at progress >= 0.7."""
    t = min(max(progress / 0.7, 0.0), 1.0)
    return start + (end - start) * t


def tpnet_loss(
    out: dict[str, torch.Tensor],
    occupied: torch.Tensor,
    path_targets: torch.Tensor,
    n_goals: torch.Tensor,
    epsilon: float,
    w: TPNetLossWeights,
    generator: torch.Generator | None = None,
    mode: str = "assign",
    goals_rc: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total TPNet loss and its parts. out: TPNet.forward output; occupied (N,H,W); path_targets (N,G,H,W);
    goals_rc (N, G, 2): the paths' ends, needed when `out` has end_logits.

    mode: "random" (the paper: one random ground truth, min over k) or "assign" (all ground truths,
    matched to distinct heads). parts["winners"] holds the winning head of every counted match.
    """
    if mode not in ("random", "assign"):
        raise ValueError(f"mode: expected 'random' or 'assign', got {mode!r}")
    valid = n_goals > 0
    chosen = sample_goal(n_goals, generator)

    def td_of(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (loss, head per goal (N, G) with -1 where unmatched, pairs)"""
        pairs = pair_losses(logits, path_targets, w.pos_weight)
        if mode == "random":
            td, winners = mcl_loss(pairs, chosen, valid, epsilon)
            head_of = torch.full(n_goals.shape + (pairs.shape[2],), -1, dtype=torch.long, device=pairs.device)
            head_of[valid, chosen[valid]] = winners[valid]
            return td, head_of, pairs
        td, head_of = assignment_loss(pairs, n_goals, epsilon)
        return td, head_of, pairs

    td, head_of, pairs = td_of(out["logits"])
    winners = head_of.flatten() if mode == "assign" else head_of.amax(dim=1)
    obs = obstacle_loss(out["logits"], occupied)
    total = td + w.obstacle_lambda * obs
    parts = {"td": td.detach(), "obs": obs.detach(), "winners": winners}
    if "aux_logits" in out:
        aux_td, _, _ = td_of(out["aux_logits"])
        aux_obs = obstacle_loss(out["aux_logits"], occupied)
        total = total + w.aux_weight * (aux_td + w.obstacle_lambda * aux_obs)
        parts["aux_td"] = aux_td.detach()
    if "conf_logits" in out:
        conf = F.binary_cross_entropy_with_logits(out["conf_logits"], confidence_targets(pairs.detach(), n_goals))
        total = total + w.conf_weight * conf
        parts["conf"] = conf.detach()
    if "end_logits" in out:
        if goals_rc is None:
            raise ValueError("tpnet_loss: the model has an end head; pass goals_rc")
        end = end_loss(out["end_logits"], goals_rc, head_of, w.end_sigma_cells)
        total = total + w.end_weight * end
        parts["end"] = end.detach()
    return total, parts


def head_win_counts(winners: torch.Tensor, k: int) -> torch.Tensor:
    """(N,) winner indices (-1 = no goal) -> (k,) int64 counts."""
    return torch.bincount(winners[winners >= 0], minlength=k)[:k]


def waypoint_loss(pred: torch.Tensor, target: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """TSNet L2 loss: mean squared distance per waypoint in half-window units. pred, target (N, T, 2)."""
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    scale = torch.tensor([rows / 2.0, cols / 2.0], device=pred.device)
    return (((pred - target) / scale) ** 2).sum(dim=2).mean()
