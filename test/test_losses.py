"""Hand-made cases for the place-recognition and re-ranking losses."""

import math

import torch
import torch.nn.functional as F

from hotfloc_core.train import losses


def _unit(*rows):
    return F.normalize(torch.tensor(rows, dtype=torch.float32), dim=1)


def _masks(groups):
    """groups[i] = place id; positives share a place, all others are negatives."""
    g = torch.tensor(groups)
    same = g[:, None] == g[None, :]
    eye = torch.eye(len(groups), dtype=torch.bool)
    return same & ~eye, ~same


def test_pairwise_distance_matches_cdist():
    x = F.normalize(torch.randn(6, 5, generator=torch.Generator().manual_seed(0)), dim=1)
    assert torch.allclose(losses.pairwise_distance(x), torch.cdist(x, x), atol=2e-6)


def test_triplet_zero_when_margins_hold():
    # Places 0 and 1 far apart (distance ~1.41), positives nearly identical.
    desc = _unit([1, 0], [0.999, 0.01], [0, 1], [0.01, 0.999])
    pos, neg = _masks([0, 0, 1, 1])
    loss, trip = losses.batch_hard_triplet(desc, pos, neg, margin=0.2)
    assert float(loss) == 0.0
    assert len(trip.anchor) == 4


def test_triplet_value_when_margin_violated():
    # Anchor 0's positive is farther than its negative: d_ap = sqrt(2), d_an = 0.
    desc = _unit([1, 0], [0, 1], [1, 0])
    pos = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)
    neg = torch.tensor([[0, 0, 1], [0, 0, 1], [1, 1, 0]], dtype=torch.bool)
    loss, trip = losses.batch_hard_triplet(desc, pos, neg, margin=0.2)
    # anchors 0 and 1: each max(0, sqrt2 - min(d_an, d_pn) + 0.2) with min(...) = 0.
    assert trip.anchor.tolist() == [0, 1]
    assert math.isclose(float(loss), math.sqrt(2) + 0.2, rel_tol=1e-4)


def test_triplet_gradient_pulls_positive_closer():
    desc = _unit([1, 0, 0], [0.6, 0.8, 0], [0.9, 0, 0.43]).requires_grad_(True)
    pos = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)
    neg = torch.tensor([[0, 0, 1], [0, 0, 1], [1, 1, 0]], dtype=torch.bool)
    opt = torch.optim.SGD([desc], lr=0.05)
    before = float(losses.pairwise_distance(desc.detach())[0, 1])
    for _ in range(5):
        opt.zero_grad()
        losses.batch_hard_triplet(desc, pos, neg)[0].backward()
        opt.step()
    assert float(losses.pairwise_distance(desc)[0, 1]) < before


def test_hard_mining_picks_farthest_positive_and_closest_negative():
    dist = torch.tensor([[0.0, 0.3, 0.9, 0.5, 0.7],
                         [0.3, 0.0, 0.2, 0.6, 0.4],
                         [0.9, 0.2, 0.0, 0.1, 0.8],
                         [0.5, 0.6, 0.1, 0.0, 0.3],
                         [0.7, 0.4, 0.8, 0.3, 0.0]])
    pos = torch.zeros(5, 5, dtype=torch.bool)
    pos[0, [1, 2]] = True
    neg = torch.zeros(5, 5, dtype=torch.bool)
    neg[0, [3, 4]] = True
    neg[1, 4] = True       # anchor 1 has no positive -> dropped
    trip = losses.mine_hard_triplets(dist, pos, neg)
    assert trip.anchor.tolist() == [0]
    assert trip.positive.tolist() == [2] and trip.negative.tolist() == [3]
    assert math.isclose(float(trip.d_ap[0]), 0.9, rel_tol=1e-6)
    assert math.isclose(float(trip.d_an[0]), 0.5, rel_tol=1e-6)


def test_select_rerank_triplets_keeps_hardest_negatives():
    trip = losses.HardTriplets(torch.tensor([0, 1, 2, 3]), torch.tensor([4, 5, 6, 7]),
                               torch.tensor([8, 9, 10, 11]), torch.ones(4),
                               torch.tensor([0.9, 0.1, 0.5, 0.3]))
    sel = losses.select_rerank_triplets(trip, 2)
    assert sel.anchor.tolist() == [1, 3]
    assert sel.negative.tolist() == [9, 11]


def test_tsap_perfect_ranking_is_zero_and_reversed_is_worst():
    # Two places; positives identical, negatives opposite.
    desc = _unit([1, 0], [1, 0], [-1, 0], [-1, 0])
    pos, neg = _masks([0, 0, 1, 1])
    good = losses.truncated_smooth_ap(desc, pos, neg, tau=0.01)
    assert float(good) < 1e-4
    # Reversed: every positive is farther than the (single) negative -> AP = 1 / 2.
    bad_desc = _unit([1, 0], [-1, 0], [1, 0.01], [-1, 0.01])
    pos_b = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]],
                         dtype=torch.bool)
    neg_b = torch.tensor([[0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0]],
                         dtype=torch.bool)
    bad = losses.truncated_smooth_ap(bad_desc, pos_b, neg_b, tau=0.01)
    assert math.isclose(float(bad), 0.5, abs_tol=1e-3)


def test_tsap_ignores_non_negatives_and_is_differentiable():
    desc = _unit([1, 0], [0.8, 0.6], [0.0, 1.0]).requires_grad_(True)
    pos = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)
    none = torch.zeros(3, 3, dtype=torch.bool)       # third cloud neither pos nor neg
    loss = losses.truncated_smooth_ap(desc, pos, none)
    assert float(loss) < 1e-6                        # nothing competes with the positive
    neg = torch.tensor([[0, 0, 1], [0, 0, 1], [1, 1, 0]], dtype=torch.bool)
    loss = losses.truncated_smooth_ap(desc, pos, neg, tau=0.5)
    loss.backward()
    assert desc.grad is not None and torch.isfinite(desc.grad).all()
    assert float(desc.grad.abs().sum()) > 0


def test_rerank_bce_values():
    perfect = losses.rerank_bce(torch.tensor([1.0, 1.0]), torch.tensor([0.0, 0.0]))
    assert float(perfect) < 1e-5
    unsure = losses.rerank_bce(torch.tensor([0.5]), torch.tensor([0.5]))
    assert math.isclose(float(unsure), math.log(2), rel_tol=1e-5)
    wrong = losses.rerank_bce(torch.tensor([0.1]), torch.tensor([0.9]))
    assert float(wrong) > float(unsure)


def test_rerank_bce_logits_matches_probability_form():
    lp, ln = torch.tensor([2.0, -0.5]), torch.tensor([-1.0, 0.3])
    a = losses.rerank_bce_logits(lp, ln)
    b = losses.rerank_bce(torch.sigmoid(lp), torch.sigmoid(ln))
    assert math.isclose(float(a), float(b), rel_tol=1e-5)
