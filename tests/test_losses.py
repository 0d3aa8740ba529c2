"""AP loss and attention decorrelation loss: exactness, gradients, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from supergf.losses import ap_loss, attention_decorrelation_loss, quantised_ap


def exact_ap(similarities: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """AP of binary labels (B, M) ranked by similarities (B, M): mean precision at each positive."""
    order = np.argsort(-similarities, axis=1)
    ranked = np.take_along_axis(labels, order, axis=1)
    precision = ranked.cumsum(axis=1) / np.arange(1, labels.shape[1] + 1)
    return (precision * ranked).sum(axis=1) / ranked.sum(axis=1)


@pytest.fixture
def random_rankings(rng):
    similarities = rng.uniform(-1, 1, size=(64, 100)).astype(np.float32)
    labels = (rng.uniform(size=(64, 100)) < 0.2).astype(np.float32)
    labels[:, 0] = 1.0  # every query has a positive
    return similarities, labels


def test_quantised_ap_approaches_exact_ap_as_bins_grow(random_rankings):
    similarities, labels = random_rankings
    exact = exact_ap(similarities, labels)
    errors = [
        np.abs(quantised_ap(torch.from_numpy(similarities), torch.from_numpy(labels), bins=b).numpy() - exact).mean()
        for b in (10, 100, 1000)
    ]
    assert errors[0] > errors[1] > errors[2]
    # The triangular kernel leaves a small bias (an item's own mass in the bin above it), see docs/model.md.
    assert errors[2] < 0.015


def test_perfect_and_reversed_rankings():
    labels = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    perfect = torch.tensor([[0.9, 0.5, -0.2, -0.8]])
    assert quantised_ap(perfect, labels, bins=25).item() == pytest.approx(1.0, abs=1e-6)
    assert ap_loss(perfect, labels).item() == pytest.approx(0.0, abs=1e-6)
    assert ap_loss(-perfect, labels).item() > 0.4


def test_gradients_are_finite_and_push_positives_up(random_rankings):
    similarities, labels = random_rankings
    s = torch.from_numpy(similarities).requires_grad_(True)
    y = torch.from_numpy(labels)
    loss = ap_loss(s, y)
    loss.backward()
    assert torch.isfinite(s.grad).all()
    assert s.grad[y == 1].mean() < 0 < s.grad[y == 0].mean()
    with torch.no_grad():
        stepped = ap_loss((s - 0.05 * s.grad / s.grad.abs().max()).clamp(-1, 1), y)
    assert stepped < loss


def test_graded_labels_reward_ranking_by_overlap():
    labels = torch.tensor([[1.0, 0.6, 0.3, 0.0]])
    by_overlap = torch.tensor([[0.9, 0.6, 0.2, -0.5]])
    against_overlap = torch.tensor([[-0.5, 0.2, 0.6, 0.9]])
    assert ap_loss(by_overlap, labels) < ap_loss(against_overlap, labels)


def test_ap_loss_ignores_queries_without_positive_and_is_zero_without_any():
    s = torch.tensor([[0.9, 0.1], [0.3, 0.2]], requires_grad=True)
    y = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    assert torch.isfinite(ap_loss(s, y))
    none = ap_loss(s, torch.zeros(2, 2))
    none.backward()
    assert none.item() == 0.0 and torch.equal(s.grad, torch.zeros(2, 2))


def test_ap_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="must both be"):
        ap_loss(torch.zeros(2, 3), torch.zeros(2, 4))


def test_decorrelation_zero_for_disjoint_one_for_identical():
    disjoint = torch.eye(4).unsqueeze(0)  # slot i attends only to keypoint i
    assert attention_decorrelation_loss(disjoint).item() == pytest.approx(0.0, abs=1e-6)
    identical = torch.rand(1, 1, 10).expand(2, 5, 10)
    assert attention_decorrelation_loss(identical).item() == pytest.approx(1.0, abs=1e-6)


def test_decorrelation_ignores_padded_keypoints():
    maps = torch.tensor([[[1.0, 0.0, 5.0], [0.0, 1.0, 5.0]]])  # overlap only on the padded column
    mask = torch.tensor([[True, True, False]])
    assert attention_decorrelation_loss(maps, mask).item() == pytest.approx(0.0, abs=1e-6)
    assert attention_decorrelation_loss(maps).item() > 0.9


def test_decorrelation_finite_without_keypoints():
    loss = attention_decorrelation_loss(torch.zeros(2, 8, 0))
    assert loss.item() == 0.0


def test_adaptive_range_sees_the_order_inside_one_bin():
    """Similarities squeezed into [0.97, 0.99] (one fixed bin) still rank when the range adapts."""
    torch.manual_seed(0)
    wide = torch.rand(6, 30) * 2 - 1
    labels = (torch.rand(6, 30) < 0.2).float()
    labels[:, 0] = 1.0
    wide[:, 0], wide[:, 1] = 1.0, -1.0  # every list spans [-1, 1]
    squeezed = 0.98 + 0.01 * wide
    exact_range = quantised_ap(wide, labels, bins=25)
    torch.testing.assert_close(quantised_ap(squeezed, labels, bins=25, adaptive_range=True), exact_range)
    fixed = quantised_ap(squeezed, labels, bins=25)
    assert (fixed - labels.sum(1) / labels.shape[1]).abs().max() < 0.05  # fixed bins: about the base rate
