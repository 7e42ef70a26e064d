"""The policies' weight decay (``train.optim``): plain Adam at 0; with decay only the policy
parameters' matrices shrink, by AdamW's decoupled factor; bad values are refused."""

import math

import pytest
import torch

from diffskill_ros.train.optim import adam_with_policy_decay


def _modules():
    torch.manual_seed(0)
    return torch.nn.Linear(3, 4), torch.nn.Linear(4, 2)  # a "policy" and a "head"


def test_zero_decay_is_plain_adam():
    pol, head = _modules()
    opt = adam_with_policy_decay([*pol.parameters(), *head.parameters()], 1e-3, 0.0, pol.parameters())
    assert type(opt) is torch.optim.Adam and opt.param_groups[0]["weight_decay"] == 0


def test_decay_shrinks_only_the_policy_matrices_by_the_decoupled_factor():
    pol, head = _modules()
    before = {n: p.detach().clone() for n, p in [*pol.named_parameters(prefix="pol"), *head.named_parameters(prefix="head")]}
    lr, wd = 1e-2, 0.5
    opt = adam_with_policy_decay([*pol.parameters(), *head.parameters()], lr, wd, pol.parameters())
    for p in [*pol.parameters(), *head.parameters()]:
        p.grad = torch.zeros_like(p)  # no gradient: what moves is the decay alone
    opt.step()
    after = dict([*pol.named_parameters(prefix="pol"), *head.named_parameters(prefix="head")])
    assert torch.allclose(after["pol.weight"], before["pol.weight"] * (1 - lr * wd))
    for name in ("pol.bias", "head.weight", "head.bias"):
        assert torch.equal(after[name], before[name]), name


@pytest.mark.parametrize("bad", [-1e-4, math.inf, math.nan])
def test_bad_decay_is_refused(bad):
    pol, head = _modules()
    with pytest.raises(ValueError, match="weight_decay"):
        adam_with_policy_decay(pol.parameters(), 1e-3, bad, pol.parameters())


def test_a_decayed_parameter_must_be_trained():
    pol, head = _modules()
    with pytest.raises(ValueError, match="trained"):
        adam_with_policy_decay(head.parameters(), 1e-3, 0.1, pol.parameters())
