"""Random-shift augmentation of the policies' (observation, goal) training pairs."""

import pytest
import torch
from torch.nn import functional as F

from diffskill_ros.train.augment import random_shift


def _shifted(x: torch.Tensor, dy: int, dx: int, pad: int) -> torch.Tensor:
    """x (C, H, W) shifted by (dy, dx) in [-pad, pad] with edge replication, by plain slicing."""
    H, W = x.shape[1:]
    p = F.pad(x[None], (pad, pad, pad, pad), mode="replicate")[0]
    return p[:, pad + dy: pad + dy + H, pad + dx: pad + dx + W]


def test_every_sample_is_one_shift_of_itself_shared_by_obs_and_goal():
    g = torch.Generator().manual_seed(3)
    obs, goal = torch.rand(16, 4, 9, 11, generator=g), torch.rand(16, 4, 9, 11, generator=g)
    pad = 2
    a, b = random_shift([obs, goal], pad, torch.Generator().manual_seed(0))
    assert a.shape == obs.shape and b.shape == goal.shape
    seen = set()
    for i in range(16):
        match = [(dy, dx) for dy in range(-pad, pad + 1) for dx in range(-pad, pad + 1)
                 if torch.equal(a[i], _shifted(obs[i], dy, dx, pad))]
        assert len(match) == 1, f"sample {i}: {match}"
        assert torch.equal(b[i], _shifted(goal[i], *match[0], pad)), "the goal moved differently"
        seen.add(match[0])
    assert len(seen) > 3  # offsets are drawn per sample


def test_no_shift_and_bad_input():
    x = torch.rand(2, 4, 8, 8)
    assert random_shift([x], 0)[0] is x
    half = random_shift([x.half()], 1)[0]
    assert half.dtype == torch.float16
    with pytest.raises(ValueError, match=">= 0"):
        random_shift([x], -1)
    with pytest.raises(ValueError, match="share"):
        random_shift([x, torch.rand(3, 4, 8, 8)], 1)


def test_the_same_generator_gives_the_same_shifts():
    x = torch.rand(8, 4, 16, 16)
    a = random_shift([x], 3, torch.Generator().manual_seed(1))[0]
    b = random_shift([x], 3, torch.Generator().manual_seed(1))[0]
    assert torch.equal(a, b) and not torch.equal(a, x)
