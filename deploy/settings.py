"""One schema of what a mission lets you set, with one alias table.

Every place a user names a setting — a scenario file's tables (``[mission] duration``,
``[params] k_s``, ``[radio] loss``), ``antiflock run --set NAME=VALUE``, an experiment's
``[grid]`` — goes through :data:`SETTINGS` and :data:`ALIASES`, so a name means the same
everywhere and a mistake is the same one-line ``ConfigError`` naming it. The resolved
scenario (``scenario.json``, :meth:`MissionSpec.to_dict`) uses the canonical names.

Canonical names: ``uavs``, ``seed``, ``duration_s``, ``stop_coverage``, ``on_failure``,
``deadline_s``, ``policy``, ``name``, ``area`` (both sides), ``obstacles``, ``events``,
``params.<field>`` for every algorithm parameter (``antiflock params``) and
``radio.<field>`` for every field of the radio medium (:class:`RadioConfig`), plus
``radio.latency`` written as ``3t``, ``200ms``, ``uniform:100-300ms`` or ``exp:150ms``, and
``policy.<NAME>.<option>`` for an option of a policy (a scenario's ``[policy.NAME]`` table;
the policy's class checks it where it is loaded).

Aliases (user name → canonical): a parameter's bare name (``k_s`` → ``params.k_s``);
``duration``, ``mission.duration`` → ``duration_s``; ``deadline``, ``run.deadline`` →
``deadline_s``; ``mission.stop_coverage``, ``target`` → ``stop_coverage``;
``mission.on_failure`` → ``on_failure``; ``mission.area`` → ``area``; ``mission.cell`` →
``params.cell``; ``uavs.count`` → ``uavs``; ``uavs.policy`` → ``policy``;
``radio.bandwidth`` → ``radio.bandwidth_bps``; ``radio.queue`` → ``radio.queue_s``; and
``radio.range`` → ``params.Rc``: the communication range, which is both what the medium
delivers over and what the algorithm assumes (``radio.range_m`` sets the medium's range
alone, for a study of the mismatch; a radio *event* changes only the medium, so there
``range`` is ``radio.range_m``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

from antiflock_agents.errors import ConfigError
from antiflock_agents.mission import LIMITS, MIN_BANDWIDTH_BPS, RADIO_LIMITS, MissionSpec, RadioConfig
from antiflock_agents.params import Params
from antiflock_agents.policy import MAX_INT, policy_name_problem

__all__ = ["ALIASES", "SETTINGS", "Setting", "apply_settings", "canonical", "number_text", "parse_latency",
           "parse_text"]


@dataclass(frozen=True, slots=True)
class Setting:
    """One settable thing: its canonical ``name``, the ``kind`` of value it takes, and what it means."""

    name: str
    kind: str  # number, integer, bool, fraction (or off), choice, text, latency, pair, policy, list
    doc: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] = ()


def _params_settings() -> list[Setting]:
    out = []
    for f in fields(Params):
        meta = f.metadata
        kind = "bool" if f.type in ("bool", bool) else "number"
        out.append(Setting(f"params.{f.name}", kind, meta.get("doc", ""), meta.get("lo"), meta.get("hi"),
                           bool(meta.get("lo_open", False))))
    return out


_RADIO_KINDS = {"latency_ticks": ("integer", 1.0, RADIO_LIMITS["latency_ticks"]),
                "latency_ms": ("number", 0.0, RADIO_LIMITS["latency_ms"]),
                "latency_ms_max": ("number", 0.0, RADIO_LIMITS["latency_ms"]), "loss": ("number", 0.0, 1.0),
                "loss_edge": ("number", 0.0, 1.0),
                "bandwidth_bps": ("number", MIN_BANDWIDTH_BPS, RADIO_LIMITS["bandwidth_bps"]),
                "queue_s": ("number", 0.0, RADIO_LIMITS["queue_s"]),
                "range_m": ("number", 0.0, RADIO_LIMITS["range_m"])}

SETTINGS: dict[str, Setting] = {s.name: s for s in [
    Setting("uavs", "integer", "swarm size", 1, None),
    Setting("seed", "integer", "random seed", 0, LIMITS["seed"]),
    Setting("duration_s", "number", "simulated seconds at most", 0, None, lo_open=True),
    Setting("stop_coverage", "fraction", "stop at this cumulative coverage (false / 0: run the whole duration)"),
    Setting("on_failure", "choice", "a killed agent's UAV", choices=("remove", "fly_on")),
    Setting("deadline_s", "number", "lockstep: wall seconds the world waits for an answer", 0, 3600, lo_open=True),
    Setting("policy", "policy", "policy of every UAV (a built-in, package.module:Class, a plug-in's name)"),
    Setting("name", "text", "the scenario's name"),
    Setting("area", "pair", "mission area [L, W], metres"),
    Setting("obstacles", "list", "the obstacles (a grid may vary whole lists)"),
    Setting("events", "list", "the timeline (a grid may vary whole lists)"),
    Setting("radio.latency", "latency", "3t (ticks), 200ms, uniform:100-300ms or exp:150ms"),
    *(Setting(f"radio.{name}", kind, "", lo, hi, lo_open=name == "range_m")
      for name, (kind, lo, hi) in _RADIO_KINDS.items()),
    *_params_settings(),
]}

ALIASES: dict[str, str] = {
    **{f.name: f"params.{f.name}" for f in fields(Params)},
    "duration": "duration_s", "mission.duration": "duration_s",
    "deadline": "deadline_s", "run.deadline": "deadline_s",
    "target": "stop_coverage", "mission.stop_coverage": "stop_coverage",
    "mission.on_failure": "on_failure", "mission.area": "area", "mission.cell": "params.cell",
    "uavs.count": "uavs", "uavs.policy": "policy", "policies": "policy",
    "radio.bandwidth": "radio.bandwidth_bps", "radio.queue": "radio.queue_s", "radio.range": "params.Rc",
}


def canonical(name: str) -> Setting:
    """The setting a user's ``name`` means (alias or canonical), or a ConfigError listing the known ones."""
    key = ALIASES.get(name, name)
    s = SETTINGS.get(key)
    if s is None:
        if name.startswith("radio."):
            known = ", ".join(sorted(n for n in (*SETTINGS, *ALIASES) if n.startswith("radio.")))
        elif name.startswith("params."):
            known = "params.<name> of `antiflock params`"
        else:
            known = (f"{', '.join(n for n in SETTINGS if '.' not in n)}, params.<name>, radio.<field> "
                     f"(docs/scenarios.md)")
        raise ConfigError(name, f"not a setting (known: {known})")
    return s


def number_text(text: str, integer: bool = False) -> float:
    """A number written as text — the command line, ``--set``, a list of ids — in ASCII
    digits alone (``int`` and ``float`` also take other scripts' digits, ``1_000`` and
    surrounding blanks); raises ``ValueError`` for anything else."""
    if not text.isascii() or "_" in text or text != text.strip() or len(text) > 4000:
        raise ValueError(text)
    return int(text) if integer else float(text)


_MS = r"([0-9]{1,4000}(?:\.[0-9]{0,4000})?)"  # ms: ASCII digits, fewer than Python refuses to convert


def parse_latency(text: Any) -> dict[str, Any]:
    """``3`` or ``3t`` (ticks), ``200ms`` (constant), ``uniform:100-300ms``, ``exp:150ms``."""
    t = str(text).strip().lower()
    if m := re.fullmatch(r"([0-9]{1,4000})t?", t):
        return {"latency": "ticks", "latency_ticks": int(m[1])}
    if m := re.fullmatch(rf"(?:constant:)?{_MS}ms", t):
        return {"latency": "constant", "latency_ms": float(m[1])}
    if m := re.fullmatch(rf"uniform:{_MS}-{_MS}ms", t):
        return {"latency": "uniform", "latency_ms": float(m[1]), "latency_ms_max": float(m[2])}
    if m := re.fullmatch(rf"exp(?:onential)?:{_MS}ms", t):
        return {"latency": "exponential", "latency_ms": float(m[1])}
    raise ConfigError("radio.latency", f"cannot read {text!r:.40}: use 3t, 200ms, uniform:100-300ms or exp:150ms")


def _number(s: Setting, v: Any, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise ConfigError(s.name, f"must be {'an integer' if integer else 'a number'}, got {v!r:.40}")
    if isinstance(v, float) and not math.isfinite(v):  # an integer is compared exactly, however large
        raise ConfigError(s.name, f"must be finite, got {v!r}")
    if s.lo is not None and (v <= s.lo if s.lo_open else v < s.lo):
        raise ConfigError(s.name, f"must be {'>' if s.lo_open else '>='} {s.lo:g}, got {v!r:.40}")
    if s.hi is not None and v > s.hi:
        raise ConfigError(s.name, f"must be <= {s.hi:g}, got {v!r:.40}")
    if isinstance(v, int) and not integer and abs(v) > MAX_INT:  # a float conversion would overflow
        raise ConfigError(s.name, f"must be a number within ±{MAX_INT}, got an integer of {v.bit_length()} bits")
    return v


def check(s: Setting, v: Any) -> Any:
    """A typed value (from TOML, a grid, JSON) checked for ``s``; returns it normalised."""
    if s.kind == "number":
        return float(_number(s, v))
    if s.kind == "integer":
        return int(_number(s, v, integer=True))
    if s.kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(s.name, f"must be true or false, got {v!r:.40}")
        return v
    if s.kind == "fraction":
        if v is False or v is None or (not isinstance(v, bool) and isinstance(v, (int, float)) and v == 0):
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 < v <= 1):
            raise ConfigError(s.name, f"must be in (0, 1], or false to run the whole duration, got {v!r:.40}")
        return float(v)
    if s.kind == "policy":
        if why := policy_name_problem(v):
            raise ConfigError(s.name, why)
        return str(v)
    if s.kind == "choice":
        if v not in s.choices:
            raise ConfigError(s.name, f"must be one of {', '.join(s.choices)}, got {v!r:.40}")
        return str(v)
    if s.kind == "text":
        if not isinstance(v, str) or len(v) > 200:
            raise ConfigError(s.name, f"must be a string of at most 200 characters, got {v!r:.40}")
        return v
    if s.kind == "latency":
        return parse_latency(v)
    if s.kind == "pair":
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) and c > 0
                           for c in v)):
            raise ConfigError(s.name, f"must be a list of 2 numbers > 0, got {v!r:.40}")
        return (float(v[0]), float(v[1]))
    if not isinstance(v, (list, tuple)):
        raise ConfigError(s.name, f"must be a list, got {v!r:.40}")
    return tuple(v)


def parse_text(s: Setting, text: str) -> Any:
    """A value written as text (``--set``) read by the setting's kind, then checked."""
    t = text.strip()
    if s.kind in ("number", "integer"):
        try:
            value: Any = number_text(t, s.kind == "integer")
        except ValueError:
            raise ConfigError(s.name, f"must be {'an integer' if s.kind == 'integer' else 'a number'}, "
                                      f"got {text!r:.40}") from None
        return check(s, value)
    if s.kind in ("bool", "fraction"):
        low = t.lower()
        if low in ("1", "true", "yes", "on") and s.kind == "bool":
            return True
        if low in ("0", "false", "no", "off"):
            return False if s.kind == "bool" else None
        if s.kind == "bool":
            raise ConfigError(s.name, f"must be true or false, got {text!r:.40}")
        try:
            return check(s, number_text(t))
        except ValueError:
            raise ConfigError(s.name, f"must be a number in (0, 1] or off, got {text!r:.40}") from None
    if s.kind == "pair":
        parts = [p for p in re.split(r"[x×, ]+", t) if p]
        try:
            return check(s, [number_text(p) for p in parts])
        except ValueError:
            raise ConfigError(s.name, f"must be two numbers (2000x1500), got {text!r:.40}") from None
    if s.kind in ("list",):
        raise ConfigError(s.name, "cannot be set from text (use a scenario file)")
    return check(s, t)


Change = tuple[str, Any]


def _option_default(policy: str, key: str) -> Any:
    """The default of option ``key`` of ``policy`` (None when the class cannot be loaded
    here or has no such option: the policy's own check names the problem later)."""
    from antiflock_agents.policy import load_policy

    try:
        return getattr(load_policy(policy), "options", {}).get(key)
    except ConfigError:
        return None


def _option_text(text: Any, default: Any = None) -> Any:
    """A policy option written as text, read by its default's type when that is known (a
    string option keeps the text as it is); else guessed: true/false, an integer, a number,
    else the string."""
    t = str(text).strip()
    if isinstance(default, str):
        return str(text)
    if isinstance(default, bool) and t.lower() not in ("true", "false"):
        return t  # the policy's check says "must be bool"
    if isinstance(default, float) and not isinstance(default, bool):
        try:
            return number_text(t)
        except ValueError:
            return t
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    for integer in (True, False):
        try:
            return number_text(t, integer)
        except ValueError:
            pass
    return t


def apply_settings(spec: MissionSpec, changes: Sequence[Change], *, parse: Callable[[Setting, Any], Any] = check,
                   where: str = "") -> MissionSpec:
    """``spec`` with every (name, value) applied, in order: names go through the alias table,
    values through the setting's check (or ``parse``, e.g. :func:`parse_text`). The first
    problem is a ConfigError naming the user's own key (``where`` prefixes it)."""
    params: dict[str, Any] = {}
    radio: dict[str, Any] = {}
    top: dict[str, Any] = {}
    user_name: dict[str, str] = {}
    options = {k: dict(v) for k, v in spec.policy_options.items()}
    for name, raw in changes:
        if name.startswith("policy."):  # policy.NAME.option (NAME may hold dots: pkg.mod:Class)
            pname, dot, key = name[7:].rpartition(".")
            if not dot or not pname or not key.isidentifier():
                raise ConfigError(f"{where}{name}", "a policy option is named policy.NAME.OPTION")
            value = _option_text(raw, _option_default(pname, key)) if parse is parse_text else raw
            options.setdefault(pname, {})[key] = value
            continue
        try:
            s = canonical(name)
            value = parse(s, raw)
        except ConfigError as exc:
            raise ConfigError(f"{where}{name}", exc.reason) from None
        user_name[s.name] = name
        if s.name.startswith("params."):
            params[s.name[7:]] = value
            if s.name in ("params.area_w", "params.area_h", "params.cell"):
                user_name[s.name[7:]] = name
            else:
                user_name[s.name[7:]] = name
        elif s.name == "radio.latency":
            radio.update(value)
            for k in value:
                user_name[k] = name
        elif s.name.startswith("radio."):
            radio[s.name[6:]] = value
            user_name[s.name[6:]] = name
        elif s.name == "area":
            params["area_w"], params["area_h"] = value
            user_name["area_w"] = user_name["area_h"] = name
        else:
            top[s.name] = value
    try:
        p = replace(spec.params, **params) if params else spec.params
    except ConfigError as exc:
        raise ConfigError(f"{where}{user_name.get(exc.field, 'params.' + exc.field)}", exc.reason) from None
    try:
        r = replace(spec.radio, **radio) if radio else spec.radio
    except ConfigError as exc:
        field = exc.field.split(".", 1)[-1]
        raise ConfigError(f"{where}{user_name.get(field, exc.field)}", exc.reason) from None
    kw: dict[str, Any] = {"params": p, "radio": r}
    if options != spec.policy_options:
        kw["policy_options"] = options
    if "uavs" in top:
        kw["uavs"] = top["uavs"]
        if spec.initial is not None and len(spec.initial) != top["uavs"]:
            kw["initial"] = None
        if len(spec.policies) > 1:
            kw["policies"] = (spec.policies[0],)
    for key in ("seed", "duration_s", "stop_coverage", "on_failure", "deadline_s", "name", "obstacles", "events"):
        if key in top:
            kw[key] = top[key]
    if "policy" in top:
        kw["policies"] = (top["policy"],)
    try:
        return replace(spec, **kw)
    except ConfigError as exc:
        raise ConfigError(f"{where}{user_name.get(exc.field, exc.field)}", exc.reason) from None


def radio_event_changes(table: dict[str, Any]) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """The medium's changes a radio *event* asks for (``latency``, ``loss``, ``loss_edge``,
    ``bandwidth``, ``range`` — here the medium's own range, ``radio.range_m``), and the
    problems as (key, reason)."""
    out: dict[str, Any] = {}
    problems: list[tuple[str, str]] = []
    for key, value in table.items():
        name = "radio.range_m" if key == "range" else f"radio.{key}"
        try:
            s = canonical(name)
            v = check(s, value)
        except ConfigError as exc:
            problems.append((key, exc.reason))
            continue
        if s.name == "radio.latency":
            out.update(v)
        else:
            out[s.name[6:]] = v
    if out and not problems:
        try:
            RadioConfig(**out)
        except ConfigError as exc:
            problems.append((exc.field.split(".", 1)[-1], exc.reason))
    return out, problems
