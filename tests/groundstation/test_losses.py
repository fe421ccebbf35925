"""MCL trajectory-diversity loss, obstacle loss, relaxed WTA, confidence targets, head wins."""

from __future__ import annotations

import math

import pytest
import torch

from groundstation.training.losses import (
    TPNetLossWeights,
    assignment_loss,
    confidence_targets,
    dilate_paths,
    end_loss,
    end_targets,
    head_win_counts,
    mcl_loss,
    obstacle_loss,
    pair_losses,
    sample_goal,
    tpnet_loss,
    waypoint_loss,
    wta_epsilon,
)


def _logits_from_prob(p: torch.Tensor) -> torch.Tensor:
    """(N, k, H, W) traversable probability -> (N, k, 2, H, W) logits with that softmax."""
    return torch.stack([torch.zeros_like(p), torch.log(p) - torch.log1p(-p)], dim=2)


class TestPairLosses:
    def test_known_value(self) -> None:
        # one 1x2 grid: cell 0 on the path, p_trav = 0.8 there and 0.3 on cell 1
        p = torch.tensor([[[[0.8, 0.3]]]])
        y = torch.tensor([[[[1.0, 0.0]]]])
        got = pair_losses(_logits_from_prob(p), y, pos_weight=5.0)
        want = -(5.0 * math.log(0.8) + math.log(0.7)) / 2
        assert got.shape == (1, 1, 1)
        assert float(got) == pytest.approx(want, rel=1e-5)

    def test_every_pair(self) -> None:
        p = torch.rand(2, 3, 4, 4) * 0.9 + 0.05
        y = (torch.rand(2, 5, 4, 4) > 0.5).float()
        got = pair_losses(_logits_from_prob(p), y, 2.0)
        for n in range(2):
            for k in range(3):
                for g in range(5):
                    ce = -(2.0 * y[n, g] * p[n, k].log() + (1 - y[n, g]) * (1 - p[n, k]).log()).mean()
                    assert float(got[n, k, g]) == pytest.approx(float(ce), rel=1e-4)

    def test_bad_shapes(self) -> None:
        with pytest.raises(ValueError, match="logits"):
            pair_losses(torch.zeros(1, 2, 3, 4, 4), torch.zeros(1, 1, 4, 4), 1.0)
        with pytest.raises(ValueError, match="targets"):
            pair_losses(torch.zeros(1, 2, 2, 4, 4), torch.zeros(1, 1, 5, 4), 1.0)


class TestMCL:
    def test_picks_the_minimum_over_k(self) -> None:
        pairs = torch.tensor([[[3.0, 9.0], [1.0, 8.0], [2.0, 0.5]]])  # (N=1, k=3, G=2)
        loss, winners = mcl_loss(pairs, torch.tensor([0]), torch.tensor([True]), epsilon=0.0)
        assert float(loss) == pytest.approx(1.0) and winners.tolist() == [1]
        loss, winners = mcl_loss(pairs, torch.tensor([1]), torch.tensor([True]), epsilon=0.0)
        assert float(loss) == pytest.approx(0.5) and winners.tolist() == [2]

    def test_relaxed_wta_gives_losers_epsilon(self) -> None:
        pairs = torch.tensor([[[3.0], [1.0], [2.0]]])
        loss, _ = mcl_loss(pairs, torch.tensor([0]), torch.tensor([True]), epsilon=0.2)
        assert float(loss) == pytest.approx(0.8 * 1.0 + 0.1 * 3.0 + 0.1 * 2.0)

    def test_gradient_only_to_winner_without_relaxation(self) -> None:
        pairs = torch.tensor([[[3.0], [1.0], [2.0]]], requires_grad=True)
        loss, _ = mcl_loss(pairs, torch.tensor([0]), torch.tensor([True]), epsilon=0.0)
        loss.backward()
        assert pairs.grad is not None
        assert pairs.grad[0, :, 0].tolist() == [0.0, 1.0, 0.0]

    def test_scenes_without_goals_are_ignored(self) -> None:
        pairs = torch.tensor([[[1.0]], [[100.0]]])
        loss, winners = mcl_loss(pairs, torch.tensor([0, 0]), torch.tensor([True, False]), 0.0)
        assert float(loss) == pytest.approx(1.0) and winners.tolist() == [0, -1]

    def test_sample_goal_stays_in_range(self) -> None:
        n_goals = torch.tensor([0, 1, 3, 8] * 50)
        g = sample_goal(n_goals, torch.Generator().manual_seed(0))
        assert bool((g < n_goals.clamp_min(1)).all()) and bool((g >= 0).all())
        assert set(g[n_goals == 3].tolist()) == {0, 1, 2}


class TestAssignment:
    def test_distinct_heads_even_when_one_head_is_best_for_both(self) -> None:
        # head 0 is best for both goals; the assignment must still give goal 1 to head 1
        pairs = torch.tensor([[[1.0, 2.0], [5.0, 3.0]]])  # (N=1, k=2, G=2)
        loss, head_of = assignment_loss(pairs, torch.tensor([2]), epsilon=0.0)
        assert head_of.tolist() == [[0, 1]]
        assert float(loss) == pytest.approx((1.0 + 3.0) / 2)

    def test_minimum_total_cost(self) -> None:
        pairs = torch.tensor([[[1.0, 2.0], [2.0, 10.0]]])  # greedy (0->0) would cost 1 + 10
        loss, head_of = assignment_loss(pairs, torch.tensor([2]), epsilon=0.0)
        assert head_of.tolist() == [[1, 0]] and float(loss) == pytest.approx(2.0)

    def test_more_goals_than_heads_and_invalid_slots(self) -> None:
        pairs = torch.tensor([[[1.0, 4.0, 2.0, 0.0]]])  # k=1, G=4, 3 valid goals
        loss, head_of = assignment_loss(pairs, torch.tensor([3]), epsilon=0.0)
        assert head_of.tolist() == [[0, 0, 0, -1]]
        assert float(loss) == pytest.approx((1.0 + 4.0 + 2.0) / 3)

    def test_idle_heads_get_epsilon_of_their_nearest_goal(self) -> None:
        pairs = torch.tensor([[[1.0], [3.0], [2.0]]])  # k=3, one goal: heads 1 and 2 idle
        loss, _ = assignment_loss(pairs, torch.tensor([1]), epsilon=0.3)
        assert float(loss) == pytest.approx(1.0 + 0.3 * (3.0 + 2.0) / 3)

    def test_scene_without_goals(self) -> None:
        loss, head_of = assignment_loss(torch.ones(1, 2, 3), torch.tensor([0]), epsilon=0.5)
        assert float(loss) == 0.0 and head_of.tolist() == [[-1, -1, -1]]


class TestObstacleAndConfidence:
    def test_obstacle_loss_known_value(self) -> None:
        p = torch.tensor([[[[0.5, 0.9]], [[0.2, 0.9]]]])  # (1, k=2, 1, 2)
        occ = torch.tensor([[[1.0, 0.0]]])
        want = -(math.log(0.5) + math.log(0.8)) / 2
        assert float(obstacle_loss(_logits_from_prob(p), occ)) == pytest.approx(want, rel=1e-5)

    def test_confidence_targets_mark_best_heads_of_valid_goals(self) -> None:
        pairs = torch.tensor([[[1.0, 5.0, 0.0], [2.0, 1.0, 9.0]]])  # k=2, G=3, third goal invalid
        assert confidence_targets(pairs, torch.tensor([2])).tolist() == [[1.0, 1.0]]
        assert confidence_targets(pairs, torch.tensor([1])).tolist() == [[1.0, 0.0]]

    def test_head_win_counts(self) -> None:
        assert head_win_counts(torch.tensor([0, 2, 2, -1]), 4).tolist() == [1, 0, 2, 0]

    def test_epsilon_anneals(self) -> None:
        assert wta_epsilon(0.0, 0.5, 0.05) == pytest.approx(0.5)
        assert wta_epsilon(0.35, 0.5, 0.05) == pytest.approx(0.275)
        assert wta_epsilon(0.9, 0.5, 0.05) == pytest.approx(0.05)


class TestTotal:
    def test_tpnet_loss_prefers_the_matching_head(self) -> None:
        path = torch.zeros(1, 1, 8, 8)
        path[0, 0, :, 3] = 1.0
        good = path[0, 0] * 0.9 + 0.05
        bad = path[0, 0].T * 0.9 + 0.05
        logits = _logits_from_prob(torch.stack([bad, good])[None])
        out = {"logits": logits}
        occ = torch.zeros(1, 8, 8)
        loss, parts = tpnet_loss(
            out, occ, dilate_paths(path, 0), torch.tensor([1]), 0.0, TPNetLossWeights(), mode="random"
        )
        assert parts["winners"].tolist() == [1]
        assert float(loss) == pytest.approx(float(pair_losses(logits, path, 10.0)[0, 1, 0]), rel=1e-5)

    def test_dilate_widens(self) -> None:
        m = torch.zeros(1, 1, 9, 9)
        m[0, 0, 4, 4] = 1
        assert int(dilate_paths(m, 2).sum()) == 25

    def test_waypoint_loss(self) -> None:
        pred = torch.zeros(1, 2, 2)
        target = torch.tensor([[[0.0, 0.0], [3.0, 4.0]]])
        assert float(waypoint_loss(pred, target, 2, 2)) == pytest.approx(25.0 / 2)
        with pytest.raises(ValueError):
            waypoint_loss(pred, target[:, :1], 2, 2)


class TestEndLoss:
    def test_targets_are_distributions_peaked_at_the_end(self) -> None:
        t = end_targets(torch.tensor([[10.5, 20.5], [0.5, 31.5]]), 32, 32, 1.5)
        assert torch.allclose(t.sum(dim=(1, 2)), torch.ones(2))
        assert divmod(int(t[0].argmax()), 32) == (10, 20) and divmod(int(t[1].argmax()), 32) == (0, 31)

    def test_known_values(self) -> None:
        h = w = 16
        goals = torch.tensor([[[4.5, 8.5], [12.5, 2.5]]])  # (1, G=2, 2)
        target = end_targets(goals[0], h, w, 1.5)
        logits = torch.zeros(1, 2, h, w)  # head 0 uniform
        logits[0, 1] = torch.log(target[1])  # head 1 exactly goal 1's target
        uniform = end_loss(logits, goals, torch.tensor([[0, -1]]), 1.5)
        assert float(uniform) == pytest.approx(math.log(h * w), rel=1e-5)
        exact = end_loss(logits, goals, torch.tensor([[-1, 1]]), 1.5)
        entropy = float(-(target[1] * torch.log(target[1].clamp_min(1e-30))).sum())
        assert float(exact) == pytest.approx(entropy, rel=1e-4) and float(exact) < float(uniform)
        both = end_loss(logits, goals, torch.tensor([[0, 1]]), 1.5)  # mean over matched goals
        assert float(both) == pytest.approx((float(uniform) + float(exact)) / 2, rel=1e-5)
        assert float(end_loss(logits, goals, torch.tensor([[-1, -1]]), 1.5)) == 0.0

    def test_tpnet_loss_adds_the_end_term_for_the_matched_head(self) -> None:
        h = w = 16
        prob = torch.full((1, 2, h, w), 0.05)
        prob[0, 1, :, 8] = 0.95  # head 1 matches the path
        masks = torch.zeros(1, 1, h, w)
        masks[0, 0, :, 8] = 1.0
        goals = torch.tensor([[[0.5, 8.5]]])
        end_logits = torch.zeros(1, 2, h, w)
        target = end_targets(goals[0], h, w, 1.5)[0]
        end_logits[0, 1] = torch.log(target)  # head 1's end map is right, head 0's uniform
        out = {"logits": _logits_from_prob(prob), "end_logits": end_logits}
        w_ = TPNetLossWeights(end_weight=1.0)
        _, parts = tpnet_loss(out, torch.zeros(1, h, w), masks, torch.tensor([1]), 0.0, w_, goals_rc=goals)
        entropy = float(-(target * torch.log(target.clamp_min(1e-30))).sum())
        assert float(parts["end"]) == pytest.approx(entropy, rel=1e-4)  # scored on head 1 (head 0: log(h w))
        assert entropy < math.log(h * w) - 1.0
        with pytest.raises(ValueError, match="goals_rc"):
            tpnet_loss(out, torch.zeros(1, h, w), masks, torch.tensor([1]), 0.0, w_)
