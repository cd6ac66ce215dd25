"""Validation of query selectors: pure functions, so every bad input has one clear answer.

Each raises QueryRefused with the message the daemon sends back in ``reply_err``; nothing else
escapes, whatever the parameters are (property-tested with hypothesis).
"""

from __future__ import annotations

from collections.abc import Mapping

from ringlocd.errors import RinglocError
from ringlocd.modes import MODES


class QueryRefused(RinglocError):
    """A query the daemon answers with reply_err; the message says why."""


def no_parameters(key: str, params: Mapping[str, str]) -> None:
    """``health`` and ``latency`` take none."""
    if params:
        raise QueryRefused(f"{key} takes no parameters, got {', '.join(sorted(params))}")


def mode_request(params: Mapping[str, str]) -> str | None:
    """The mode ``?set=`` asks for (None: just report); QueryRefused for anything else."""
    extra = sorted(set(params) - {"set"})
    if extra:
        raise QueryRefused(f"unknown parameter {extra[0]!r}; mode takes only set=<mode>")
    if "set" not in params:
        return None
    wanted = params["set"]
    if wanted not in MODES:
        raise QueryRefused(f"unknown quality mode {wanted!r}; expected one of {', '.join(MODES)}")
    return wanted
