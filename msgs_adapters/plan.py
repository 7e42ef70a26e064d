"""Plan dictionaries <-> ``std_msgs/String`` holding JSON (the ``/plan`` topic).

A plan is a JSON object. The planner's fields (documented in the contract): ``plan_id``,
``skills`` (tool names, in order), ``feasibility`` (one per skill), ``predicted_reward``,
``planning_time`` (s). Extra keys pass through. numpy scalars and arrays are converted to JSON
numbers and lists; NaN and infinity are rejected because JSON has no spelling for them.
"""

from __future__ import annotations

import json
from typing import Any, Mapping

import numpy as np

from msgs_adapters.errors import AdapterError, msg_class


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def plan_to_string(plan: Mapping[str, Any], *, msg_cls: Any = None,
                   required: tuple[str, ...] = ()) -> Any:
    """Serialise a plan to a String message (compact, sorted keys).

    Args:
        plan: the plan mapping.
        msg_cls: the String class (default ``std_msgs.msg.String``).
        required: keys that must be present.

    Raises:
        AdapterError: not a mapping, a required key missing, or not JSON serialisable (NaN too).
    """
    if not isinstance(plan, Mapping):
        raise AdapterError(f"a plan must be a mapping, got {type(plan).__name__}")
    missing = [k for k in required if k not in plan]
    if missing:
        raise AdapterError(f"plan lacks keys {missing}")
    try:
        text = json.dumps(dict(plan), default=_plain, allow_nan=False, sort_keys=True, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise AdapterError(f"plan is not JSON serialisable: {exc}") from exc
    msg = msg_class(msg_cls, "std_msgs.msg", "String")()
    msg.data = text
    return msg


def string_to_plan(msg: Any, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Parse a String message holding a JSON object into a dict.

    Raises:
        AdapterError: invalid JSON, not an object, or a required key missing.
    """
    try:
        plan = json.loads(msg.data)
    except (TypeError, ValueError) as exc:
        raise AdapterError(f"/plan is not valid JSON: {exc}") from exc
    if not isinstance(plan, dict):
        raise AdapterError(f"/plan must hold a JSON object, got {type(plan).__name__}")
    missing = [k for k in required if k not in plan]
    if missing:
        raise AdapterError(f"plan lacks keys {missing}")
    return plan
