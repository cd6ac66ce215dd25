"""Validation of query selectors: pure functions, so every bad input has one clear answer.

Each raises QueryRefused with the message the daemon sends back in ``reply_err``; nothing else
escapes, whatever the parameters are (property-tested with hypothesis).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from ringlocd.errors import RinglocError
from ringlocd.modes import MODES

QUOTE_MAX = 80  # characters of an offending value a refusal quotes


class QueryRefused(RinglocError):
    """A query the daemon answers with reply_err; the message says why."""


def quote(value: str) -> str:
    """``value`` as a refusal quotes it: at most QUOTE_MAX characters of it (a refusal names the
    problem; it does not echo whatever payload came with it)."""
    if len(value) <= QUOTE_MAX:
        return repr(value)
    return f"{value[:QUOTE_MAX]!r}... ({len(value)} characters)"


def parameters(pairs: Iterable[tuple[str, str]]) -> dict[str, str]:
    """The selector's parameters, one value each; a repeated one is refused, naming it (which
    value would win is not something a caller should have to guess)."""
    out: dict[str, str] = {}
    for k, v in pairs:
        if k in out:
            raise QueryRefused(f"parameter {quote(k)} is given more than once; give it once")
        out[k] = v
    return out


def no_parameters(key: str, params: Mapping[str, str]) -> None:
    """``health`` and ``latency`` take none."""
    if params:
        names = sorted(params)
        more = f" and {len(names) - 3} more" if len(names) > 3 else ""
        raise QueryRefused(
            f"{key} takes no parameters, got {', '.join(quote(n) for n in names[:3])}{more}"
        )


def mode_request(params: Mapping[str, str]) -> str | None:
    """The mode ``?set=`` asks for (None: just report); QueryRefused for anything else."""
    extra = sorted(set(params) - {"set"})
    if extra:
        raise QueryRefused(f"unknown parameter {quote(extra[0])}; mode takes only set=<mode>")
    if "set" not in params:
        return None
    wanted = params["set"]
    if wanted not in MODES:
        raise QueryRefused(
            f"unknown quality mode {quote(wanted)}; expected one of {', '.join(MODES)}"
        )
    return wanted
