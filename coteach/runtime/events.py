"""What happens during a run, as typed records: :class:`RunEvent` (kind, peer, step, fields).

The runtime (coordinator, local runtime) and the launcher report events to their observer as records;
text is made only at the edge, by :func:`render` (the plain log, the console's event panel,
TensorBoard). Whoever needs to act on an event (the console's peer table, a test) reads ``kind``,
``peer``, ``step`` and ``fields``, never the sentence.

Every kind declares in :data:`SPECS` whether it has a peer and a step, and the exact names and types of
its fields; a record that does not match is refused when it is made (:class:`EventError`), so
:func:`render` never fails. :func:`from_dict` rebuilds a record from its JSON form (:meth:`RunEvent.to_dict`,
what telemetry carries) and also checks sizes: it is safe on input from a socket; :func:`fit` cuts a
record to those sizes before it is sent.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Mapping

#: Bounds checked by :func:`from_dict` (input from elsewhere): one text field, one list, one mapping.
MAX_TEXT = 4096
MAX_ITEMS = 64
MAX_NAME = 64
_INT_LIMIT = 2**53


class EventError(ValueError):
    """A record that does not match its kind's spec (or JSON that is not a record)."""


class UnknownKind(EventError):
    """JSON naming a kind this version does not know (a newer or a hostile sender)."""


class EventKind(str, enum.Enum):
    """The closed set of event kinds; the value is the name on the wire."""

    # the launcher, before the run
    COORDINATOR_STARTED = "coordinator_started"
    COORDINATOR_WAITING = "coordinator_waiting"
    CURVE_REFUSED = "curve_refused"
    # membership and bad input
    PEER_JOINED = "peer_joined"
    PEER_REFUSED = "peer_refused"
    MESSAGE_REJECTED = "message_rejected"
    REJECTED_COUNTS = "rejected_counts"
    # faults and stops
    FAULT = "fault"
    RESTART = "restart"
    INTERRUPTED_JOINING = "interrupted_joining"
    INTERRUPTED = "interrupted"
    PEER_LEAVING = "peer_leaving"
    NONFINITE_LOSSES = "nonfinite_losses"
    # checkpoints
    NO_CHECKPOINT = "no_checkpoint"
    CHECKPOINT = "checkpoint"
    PEERS_RESTORED = "peers_restored"
    RESUMED = "resumed"
    # the console's own (a Python warning; coteach monitor)
    WARNING = "warning"
    TELEMETRY_DROPPED = "telemetry_dropped"
    TELEMETRY_SILENT = "telemetry_silent"


# -- field types ---------------------------------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and -_INT_LIMIT <= v <= _INT_LIMIT


def _is_str(v: Any, bounded: bool, limit: int = MAX_TEXT) -> bool:
    return isinstance(v, str) and (not bounded or len(v) <= limit)


def _is_list(v: Any, bounded: bool) -> bool:
    return isinstance(v, (list, tuple)) and (not bounded or len(v) <= MAX_ITEMS)


def _t_str(v: Any, bounded: bool) -> Any:
    return v if _is_str(v, bounded) else None


def _t_int(v: Any, bounded: bool) -> Any:
    return v if _is_int(v) else None


def _t_num(v: Any, bounded: bool) -> Any:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    return v if ok else None


def _t_strs(v: Any, bounded: bool) -> Any:
    ok = _is_list(v, bounded) and all(_is_str(s, bounded, MAX_NAME) for s in v)
    return tuple(v) if ok else None


def _t_ints(v: Any, bounded: bool) -> Any:
    ok = _is_list(v, bounded) and all(_is_int(i) for i in v)
    return tuple(v) if ok else None


def _t_str_lists(v: Any, bounded: bool) -> Any:
    if not _is_list(v, bounded):
        return None
    items = [_t_strs(s, bounded) for s in v]
    return None if any(i is None for i in items) else tuple(items)


def _t_counts(v: Any, bounded: bool) -> Any:
    ok = (isinstance(v, Mapping) and (not bounded or len(v) <= MAX_ITEMS)
          and all(_is_str(k, bounded, MAX_NAME) and _is_int(n) and n >= 0 for k, n in v.items()))
    return MappingProxyType(dict(v)) if ok else None


#: A field's type: its checker returns the (immutable) value, or None when the value does not fit.
TYPES: dict[str, Callable[[Any, bool], Any]] = {
    "str": _t_str, "int": _t_int, "num": _t_num, "strs": _t_strs, "ints": _t_ints,
    "str_lists": _t_str_lists, "counts": _t_counts,
}


@dataclass(frozen=True)
class Spec:
    """What a kind carries: a peer, a step, and its fields (name -> type name); ``optional`` may be left out."""

    peer: bool
    step: bool
    fields: Mapping[str, str]
    optional: frozenset[str] = frozenset()


def _spec(peer: bool = False, step: bool = False, optional: tuple[str, ...] = (), **fields: str) -> Spec:
    return Spec(peer, step, MappingProxyType(fields), frozenset(optional))


_K = EventKind
SPECS: Mapping[EventKind, Spec] = MappingProxyType({
    _K.COORDINATOR_STARTED: _spec(endpoint="str", security="str", peers="int", logs="str"),
    _K.COORDINATOR_WAITING: _spec(endpoint="str", security="str", peers="int", join_timeout_s="num", command="str"),
    _K.CURVE_REFUSED: _spec(key="str"),
    _K.PEER_JOINED: _spec(peer=True, pid="int", host="str"),
    _K.PEER_REFUSED: _spec(host="str", reason="str", count="int"),
    _K.MESSAGE_REJECTED: _spec(peer=True, code="str", detail="str"),
    _K.REJECTED_COUNTS: _spec(counts="counts"),
    _K.FAULT: _spec(peer=True, step=True, cause="str"),
    _K.RESTART: _spec(step=True, restarts="int", max_restarts="int", incarnation="int"),
    _K.INTERRUPTED_JOINING: _spec(joined="int", peers="int"),
    _K.INTERRUPTED: _spec(step=True),
    _K.PEER_LEAVING: _spec(peer=True, step=True, signal="str"),
    _K.NONFINITE_LOSSES: _spec(peer=True, step=True, names="strs"),
    _K.NO_CHECKPOINT: _spec(step=True, optional=("losses",), peers="ints", losses="str_lists"),
    _K.CHECKPOINT: _spec(step=True, path="str"),
    _K.PEERS_RESTORED: _spec(step=True),
    _K.RESUMED: _spec(step=True),
    _K.WARNING: _spec(category="str", message="str", where="str"),
    _K.TELEMETRY_DROPPED: _spec(count="int"),
    _K.TELEMETRY_SILENT: _spec(seconds="num"),
})


def _check(kind: Any, peer: Any, step: Any, fields: Any, bounded: bool) -> Mapping[str, Any]:
    """The checked, immutable fields of a record (EventError if it does not match ``kind``'s spec)."""
    if not isinstance(kind, EventKind):
        raise EventError(f"kind {kind!r} is not an EventKind")
    spec = SPECS[kind]
    for name, value, wanted, lo in (("peer", peer, spec.peer, 0), ("step", step, spec.step, -1)):
        if wanted != (value is not None):
            raise EventError(f"{kind.value}: {name} must be {'an int' if wanted else 'None'}, not {value!r}")
        if value is not None and not (_is_int(value) and value >= lo):
            raise EventError(f"{kind.value}: {name} {value!r} is not an int >= {lo}")
    if not isinstance(fields, Mapping):
        raise EventError(f"{kind.value}: fields must be a mapping")
    keys = set(fields)
    missing = set(spec.fields) - spec.optional - keys
    extra = keys - set(spec.fields)
    if missing or extra:
        raise EventError(f"{kind.value}: fields {sorted(map(str, keys))} (missing {sorted(missing)}, "
                         f"unknown {sorted(map(str, extra))})")
    out = {}
    for name, value in fields.items():
        checked = TYPES[spec.fields[name]](value, bounded)
        if checked is None:
            raise EventError(f"{kind.value}: field {name} is not a valid {spec.fields[name]}")
        out[name] = checked
    return MappingProxyType(out)


@dataclass(frozen=True)
class RunEvent:
    """One thing that happened: its kind, the peer and the step it concerns (None where the kind has
    none: see :data:`SPECS`) and its fields (JSON-safe: text, numbers, lists of them, counts)."""

    kind: EventKind
    peer: int | None = None
    step: int | None = None
    fields: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "fields", _check(self.kind, self.peer, self.step, self.fields, bounded=False))

    @classmethod
    def of(cls, kind: EventKind, *, peer: int | None = None, step: int | None = None, **fields: Any) -> "RunEvent":
        """``RunEvent.of(EventKind.CHECKPOINT, step=5, path="...")``."""
        return cls(kind, peer, step, fields)

    @property
    def text(self) -> str:
        """The sentence for people (:func:`render`)."""
        return render(self)

    def __str__(self) -> str:
        return render(self)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: ``{"kind", "peer", "step", "fields"}`` of plain values."""
        def plain(v: Any) -> Any:
            if isinstance(v, Mapping):
                return {k: plain(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [plain(x) for x in v]
            return v
        return {"kind": self.kind.value, "peer": self.peer, "step": self.step, "fields": plain(self.fields)}


_BY_NAME = {k.value: k for k in EventKind}
_KEYS = {"kind", "peer", "step", "fields"}


def from_dict(obj: Any) -> RunEvent:
    """A record from its JSON form, with exact keys, types and bounded sizes (for input from a socket);
    :class:`UnknownKind` for a kind this version does not know, :class:`EventError` for anything else."""
    if not isinstance(obj, dict) or set(obj) != _KEYS:
        raise EventError(f"an event is a mapping with exactly the keys {sorted(_KEYS)}")
    name = obj["kind"]
    if not isinstance(name, str) or name not in _BY_NAME:
        raise UnknownKind(f"unknown event kind {str(name)[:MAX_NAME]!r}")
    fields = obj["fields"]
    if not isinstance(fields, dict) or len(fields) > MAX_ITEMS:
        raise EventError("fields must be a small mapping")
    kind = _BY_NAME[name]
    checked = _check(kind, obj["peer"], obj["step"], fields, bounded=True)
    return RunEvent(kind, obj["peer"], obj["step"], checked)


def fit(event: RunEvent) -> RunEvent:
    """``event`` within :func:`from_dict`'s bounds, for sending elsewhere: longer texts cut (ending in
    "…"), lists and mappings shortened to :data:`MAX_ITEMS`; a record within them is returned as is."""
    def cut(v: Any, limit: int) -> Any:
        if isinstance(v, str):
            return v if len(v) <= limit else v[: limit - 1] + "…"
        if isinstance(v, tuple):
            return tuple(cut(x, MAX_NAME) for x in v[:MAX_ITEMS])
        if isinstance(v, Mapping):
            return {cut(k, MAX_NAME): x for k, x in list(v.items())[:MAX_ITEMS]}
        return v
    fields = {name: cut(value, MAX_TEXT) for name, value in event.fields.items()}
    return event if fields == dict(event.fields) else RunEvent(event.kind, event.peer, event.step, fields)


# -- text ------------------------------------------------------------------------------------------------
def _no_checkpoint(e: RunEvent) -> str:
    f = e.fields
    if "losses" in f:
        who = ", ".join(f"peer {r} ({', '.join(names)})" for r, names in zip(f["peers"], f["losses"]))
    else:
        who = f"peer(s) {sorted(f['peers'])}"
    return f"no checkpoint at step {e.step}: non-finite losses from {who}"


def _refused(e: RunEvent) -> str:
    f = e.fields
    more = f" ({f['count']} HELLOs rejected so far)" if f["count"] > 5 else ""
    return f"rejected a peer from {f['host']}: {f['reason']}{more}"


_TEXT: Mapping[EventKind, Callable[[RunEvent], str]] = MappingProxyType({
    _K.COORDINATOR_STARTED: lambda e: (f"coordinator at {e.fields['endpoint']} ({e.fields['security']}); starting "
                                      f"{e.fields['peers']} peers (logs in {e.fields['logs']})"),
    _K.COORDINATOR_WAITING: lambda e: (f"coordinator listening at {e.fields['endpoint']} ({e.fields['security']}); "
                                      f"waiting {e.fields['join_timeout_s']:.0f} s for {e.fields['peers']} peers: "
                                      f"on each host run `{e.fields['command']}`"),
    _K.CURVE_REFUSED: lambda e: f"refused a CURVE client whose key is not in the allow-list ({e.fields['key']}...)",
    _K.PEER_JOINED: lambda e: f"peer {e.peer} joined (pid {e.fields['pid']} on {e.fields['host']})",
    _K.PEER_REFUSED: _refused,
    _K.MESSAGE_REJECTED: lambda e: f"rejected a message from peer {e.peer} ({e.fields['code']}: {e.fields['detail']})",
    _K.REJECTED_COUNTS: lambda e: f"rejected messages: {dict(sorted(e.fields['counts'].items()))}",
    _K.FAULT: lambda e: f"fault: peer {e.peer} at step {e.step}: {e.fields['cause']}",
    _K.RESTART: lambda e: (f"restart {e.fields['restarts']}/{e.fields['max_restarts']}: incarnation "
                          f"{e.fields['incarnation']}, continuing at step {e.step}"),
    _K.INTERRUPTED_JOINING: lambda e: (f"interrupted while waiting for peers to join ({e.fields['joined']} of "
                                      f"{e.fields['peers']} had joined)"),
    _K.INTERRUPTED: lambda e: f"interrupted: checkpointing step {e.step}",
    _K.PEER_LEAVING: lambda e: (f"peer {e.peer} was sent {e.fields['signal']} at step {e.step}: the run stops "
                                f"after this step, with a checkpoint"),
    _K.NONFINITE_LOSSES: lambda e: (f"peer {e.peer} reports non-finite {', '.join(e.fields['names'])} at step "
                                   f"{e.step} (diverged?); no checkpoint is committed while it does"),
    _K.NO_CHECKPOINT: _no_checkpoint,
    _K.CHECKPOINT: lambda e: f"checkpoint at step {e.step}: {e.fields['path']}",
    _K.PEERS_RESTORED: lambda e: f"peers restored from step {e.step}",
    _K.RESUMED: lambda e: f"resumed from step {e.step}",
    _K.WARNING: lambda e: f"warning: {e.fields['category']}: {e.fields['message']} ({e.fields['where']})",
    _K.TELEMETRY_DROPPED: lambda e: f"dropped {e.fields['count']} invalid telemetry message(s)",
    _K.TELEMETRY_SILENT: lambda e: f"no valid telemetry for {e.fields['seconds']:g} s; giving up",
})
assert set(_TEXT) == set(EventKind) == set(SPECS)


def render(event: RunEvent) -> str:
    """The sentence for ``event``, as the plain log and the console print it."""
    return _TEXT[event.kind](event)


__all__ = ["EventError", "EventKind", "RunEvent", "SPECS", "Spec", "UnknownKind", "fit", "from_dict", "render"]
