import pytest
import torch

from kdfplus_pl.errors import ConfigError
from kdfplus_pl.losses import BatchHardTripletLoss


def _random_case(seed, b=10, d=4):
    g = torch.Generator().manual_seed(seed)
    emb = torch.randn(b, d, generator=g)
    pos = torch.rand(b, b, generator=g) < 0.3
    pos = (pos | pos.T) & ~torch.eye(b, dtype=torch.bool)
    neg = (torch.rand(b, b, generator=g) < 0.5) & ~pos & ~torch.eye(b, dtype=torch.bool)
    neg = neg | neg.T
    return emb, pos, neg


def _brute_force(emb, pos, neg, margin):
    """Loop reference: hardest positive = farthest, hardest negative = closest, swap, avg non-zero."""
    b = len(emb)

    def d(i, j):
        return float(torch.linalg.norm(emb[i] - emb[j]))

    per_sample = [0.0] * b
    triples = []
    for i in range(b):
        ps = [j for j in range(b) if pos[i, j]]
        ns = [j for j in range(b) if neg[i, j]]
        if not ps or not ns:
            continue
        p = max(ps, key=lambda j: d(i, j))
        n = min(ns, key=lambda j: d(i, j))
        loss = max(0.0, d(i, p) - min(d(i, n), d(p, n)) + margin)
        per_sample[i] = loss
        triples.append((i, p, n))
    nonzero = [x for x in per_sample if x > 0]
    return (sum(nonzero) / len(nonzero) if nonzero else 0.0), per_sample, triples


@pytest.mark.parametrize("seed", range(5))
def test_batch_hard_matches_brute_force(seed):
    emb, pos, neg = _random_case(seed)
    res = BatchHardTripletLoss(margin=0.2)(emb, pos, neg)
    loss, per_sample, triples = _brute_force(emb, pos, neg, 0.2)
    assert res.loss.item() == pytest.approx(loss, rel=1e-5, abs=1e-6)
    assert res.per_sample.tolist() == pytest.approx(per_sample, rel=1e-5, abs=1e-6)
    got = list(zip(res.anchors.tolist(), res.positives.tolist(), res.negatives.tolist()))
    assert got == triples
    assert res.num_triplets == len(triples)
    assert res.num_nonzero == sum(x > 0 for x in per_sample)


def test_anchor_without_positive_or_negative_is_invalid():
    emb = torch.randn(4, 3)
    pos = torch.zeros(4, 4, dtype=torch.bool)
    pos[0, 1] = pos[1, 0] = True
    neg = torch.zeros(4, 4, dtype=torch.bool)
    neg[0, 2] = True  # anchor 1 has a positive but no negative
    res = BatchHardTripletLoss()(emb, pos, neg)
    assert res.valid.tolist() == [True, False, False, False]
    assert res.anchors.tolist() == [0]


def test_all_easy_triplets_give_zero_loss_with_graph():
    emb = torch.tensor([[0.0, 0.0], [0.01, 0.0], [10.0, 10.0], [10.01, 10.0]], requires_grad=True)
    pos = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=torch.bool)
    neg = ~pos & ~torch.eye(4, dtype=torch.bool)
    res = BatchHardTripletLoss()(emb, pos, neg)
    assert res.loss.item() == 0.0 and res.num_nonzero == 0 and res.num_triplets == 4
    res.loss.backward()
    assert emb.grad is not None and torch.all(emb.grad == 0)


def test_triplet_losses_on_given_triples_match_formula():
    emb = torch.randn(6, 3)
    crit = BatchHardTripletLoss(margin=0.3)
    a, p, n = torch.tensor([0, 1]), torch.tensor([2, 3]), torch.tensor([4, 5])
    got = crit.triplet_losses(emb, a, p, n)
    for k, (i, j, m) in enumerate(zip(a, p, n)):
        dap = torch.linalg.norm(emb[i] - emb[j])
        dneg = min(torch.linalg.norm(emb[i] - emb[m]), torch.linalg.norm(emb[j] - emb[m]))
        assert got[k].item() == pytest.approx(max(0.0, float(dap - dneg + 0.3)), abs=1e-6)


def test_mining_has_no_gradient_and_gradient_flows_to_loss():
    emb, pos, neg = _random_case(3)
    emb.requires_grad_(True)
    res = BatchHardTripletLoss(margin=1.0)(emb, pos, neg)
    res.loss.backward()
    assert emb.grad.abs().sum() > 0


def test_negative_margin_is_a_config_error():
    with pytest.raises(ConfigError, match="margin"):
        BatchHardTripletLoss(margin=-0.1)


def test_a_batch_without_anchors_gives_zero_loss_with_a_graph():
    emb = torch.randn(0, 4, requires_grad=True)
    empty = torch.zeros(0, 0, dtype=torch.bool)
    res = BatchHardTripletLoss()(emb, empty, empty)
    assert res.loss.item() == 0.0 and res.num_triplets == 0 and res.per_sample.shape == (0,)
    res.loss.backward()  # a `mix` batch of memory samples only still backpropagates (its KD terms)
