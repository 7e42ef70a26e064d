"""The training stages' optimiser: Adam, with decoupled weight decay on the policies' weights.

Weight decay is a regulariser for the policies' images-to-actions maps, which fit their demos and
generalise poorly to new states (docs/RESULTS.md, session 36: the LiftSpread pin's held-out
actions shrink toward their mean). It is applied as AdamW's decoupled decay (Loshchilov and
Hutter, 2019) to the policy parameters with two or more dimensions only (conv kernels and linear
weights): biases and the heads are left alone, and at 0 the optimiser is the reference's plain
Adam, step for step.
"""

from __future__ import annotations

from typing import Iterable

import torch

from diffskill_ros.train.config import check_weight_decay


def adam_with_policy_decay(params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float = 0.0,
                           policy_params: Iterable[torch.nn.Parameter] = ()) -> torch.optim.Optimizer:
    """Adam over ``params``; with ``weight_decay`` > 0, AdamW whose decay reaches only the
    matrix-shaped members of ``policy_params`` (which must be among ``params``).

    Args:
        params: every trained parameter.
        lr: learning rate.
        weight_decay: AdamW decay coefficient per step (times lr), >= 0; 0 = plain Adam.
        policy_params: the parameters to decay.

    Raises:
        ValueError: a negative or non-finite ``weight_decay``, or a policy parameter not in ``params``.
    """
    params = list(params)
    check_weight_decay("weight_decay", weight_decay)
    if weight_decay == 0:
        return torch.optim.Adam(params, lr=lr)
    ids = {id(p) for p in params}
    decayed = {id(p) for p in policy_params if p.ndim >= 2}
    if not decayed <= ids:
        raise ValueError("every decayed policy parameter must be trained (in params)")
    groups = [{"params": [p for p in params if id(p) in decayed], "weight_decay": weight_decay},
              {"params": [p for p in params if id(p) not in decayed], "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr)
