"""Event records (coteach/runtime/events.py): each kind renders the runtime's sentence, round-trips through
JSON, and refuses fields that do not match its spec; nobody reports an event as a bare string."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from coteach.runtime.events import SPECS, EventError, EventKind, RunEvent, UnknownKind, fit, from_dict, render

ROOT = Path(__file__).resolve().parents[2]
K = EventKind

# one record of every kind and the sentence it has always been logged as
SENTENCES = [
    (RunEvent.of(K.COORDINATOR_STARTED, endpoint="ipc:///tmp/c/coordinator", security="no CURVE", peers=3,
                 logs="runs/r/logs"),
     "coordinator at ipc:///tmp/c/coordinator (no CURVE); starting 3 peers (logs in runs/r/logs)"),
    (RunEvent.of(K.COORDINATOR_WAITING, endpoint="tcp://0.0.0.0:5555", security="CURVE, 2 allow-listed keys",
                 peers=2, join_timeout_s=120.0, command="coteach worker --connect tcp://h:5555 --task toy --rank RANK"),
     "coordinator listening at tcp://0.0.0.0:5555 (CURVE, 2 allow-listed keys); waiting 120 s for 2 peers: on each "
     "host run `coteach worker --connect tcp://h:5555 --task toy --rank RANK`"),
    (RunEvent.of(K.CURVE_REFUSED, key=repr(b"abcdefgh")),
     "refused a CURVE client whose key is not in the allow-list (b'abcdefgh'...)"),
    (RunEvent.of(K.PEER_JOINED, peer=1, pid=4242, host="node7"), "peer 1 joined (pid 4242 on node7)"),
    (RunEvent.of(K.PEER_REFUSED, host="h", reason="task 'flow' is not this run's 'toy'", count=2),
     "rejected a peer from h: task 'flow' is not this run's 'toy'"),
    (RunEvent.of(K.PEER_REFUSED, host="h", reason="bad", count=1000),
     "rejected a peer from h: bad (1000 HELLOs rejected so far)"),
    (RunEvent.of(K.MESSAGE_REJECTED, peer=2, code="size", detail="frame too big"),
     "rejected a message from peer 2 (size: frame too big)"),
    (RunEvent.of(K.REJECTED_COUNTS, counts={"stale": 3, "hello": 1}), "rejected messages: {'hello': 1, 'stale': 3}"),
    (RunEvent.of(K.FAULT, peer=1, step=10, cause="process exited with status -9"),
     "fault: peer 1 at step 10: process exited with status -9"),
    (RunEvent.of(K.FAULT, peer=0, step=-1, cause="unreachable (Host unreachable)"),
     "fault: peer 0 at step -1: unreachable (Host unreachable)"),
    (RunEvent.of(K.RESTART, step=5, restarts=1, max_restarts=2, incarnation=1),
     "restart 1/2: incarnation 1, continuing at step 5"),
    (RunEvent.of(K.INTERRUPTED_JOINING, joined=1, peers=2),
     "interrupted while waiting for peers to join (1 of 2 had joined)"),
    (RunEvent.of(K.INTERRUPTED, step=7), "interrupted: checkpointing step 7"),
    (RunEvent.of(K.PEER_LEAVING, peer=1, step=7, signal="SIGTERM"),
     "peer 1 was sent SIGTERM at step 7: the run stops after this step, with a checkpoint"),
    (RunEvent.of(K.NONFINITE_LOSSES, peer=0, step=3, names=["loss", "loss_ph"]),
     "peer 0 reports non-finite loss, loss_ph at step 3 (diverged?); no checkpoint is committed while it does"),
    (RunEvent.of(K.NO_CHECKPOINT, step=4, peers=[0], losses=[["loss"]]),
     "no checkpoint at step 4: non-finite losses from peer 0 (loss)"),
    (RunEvent.of(K.NO_CHECKPOINT, step=4, peers=[0, 2], losses=[["loss"], ["loss", "loss_sm"]]),
     "no checkpoint at step 4: non-finite losses from peer 0 (loss), peer 2 (loss, loss_sm)"),
    (RunEvent.of(K.NO_CHECKPOINT, step=6, peers=[1, 0]),
     "no checkpoint at step 6: non-finite losses from peer(s) [0, 1]"),
    (RunEvent.of(K.CHECKPOINT, step=5, path="runs/r/checkpoints/step_00000005"),
     "checkpoint at step 5: runs/r/checkpoints/step_00000005"),
    (RunEvent.of(K.PEERS_RESTORED, step=5), "peers restored from step 5"),
    (RunEvent.of(K.RESUMED, step=8), "resumed from step 8"),
    (RunEvent.of(K.WARNING, category="UserWarning", message="careful", where="x.py:3"),
     "warning: UserWarning: careful (x.py:3)"),
    (RunEvent.of(K.TELEMETRY_DROPPED, count=10), "dropped 10 invalid telemetry message(s)"),
    (RunEvent.of(K.TELEMETRY_SILENT, seconds=0.5), "no valid telemetry for 0.5 s; giving up"),
]


@pytest.mark.parametrize("event, sentence", SENTENCES,
                         ids=[f"{e.kind.value}-{i}" for i, (e, _) in enumerate(SENTENCES)])
def test_a_record_renders_the_runtime_sentence(event, sentence):
    assert render(event) == event.text == str(event) == sentence


def test_every_kind_has_a_spec_a_sentence_and_a_test():
    assert set(SPECS) == set(EventKind) == {e.kind for e, _ in SENTENCES}


@pytest.mark.parametrize("event", [e for e, _ in SENTENCES], ids=lambda e: e.kind.value)
def test_a_record_round_trips_through_json(event):
    wire = json.loads(json.dumps(event.to_dict(), allow_nan=False))
    assert set(wire) == {"kind", "peer", "step", "fields"} and wire["kind"] == event.kind.value
    back = from_dict(wire)
    assert back == event and back.text == event.text


def test_records_are_frozen():
    e = RunEvent.of(K.CHECKPOINT, step=5, path="x")
    with pytest.raises(AttributeError):
        e.step = 6  # type: ignore[misc]
    with pytest.raises(TypeError):
        e.fields["path"] = "y"  # type: ignore[index]


@pytest.mark.parametrize("make", [
    lambda: RunEvent("checkpoint", None, 5, {"path": "x"}),                  # a string, not a kind
    lambda: RunEvent.of(K.CHECKPOINT, path="x"),                               # no step
    lambda: RunEvent.of(K.CHECKPOINT, step=5, peer=0, path="x"),               # a peer it has none of
    lambda: RunEvent.of(K.CHECKPOINT, step=5),                                 # a field missing
    lambda: RunEvent.of(K.CHECKPOINT, step=5, path="x", size=3),               # an unknown field
    lambda: RunEvent.of(K.CHECKPOINT, step=True, path="x"),                    # a bool is no step
    lambda: RunEvent.of(K.CHECKPOINT, step=-2, path="x"),
    lambda: RunEvent.of(K.PEER_JOINED, peer=0, pid="12", host="h"),            # a field of the wrong type
    lambda: RunEvent.of(K.PEER_JOINED, peer=-1, pid=12, host="h"),
    lambda: RunEvent.of(K.TELEMETRY_SILENT, seconds=float("inf")),
    lambda: RunEvent.of(K.REJECTED_COUNTS, counts={"size": "many"}),
    lambda: RunEvent.of(K.NONFINITE_LOSSES, peer=0, step=1, names="loss"),     # a string is not a list of names
])
def test_a_record_that_does_not_match_its_kind_is_refused(make):
    with pytest.raises(EventError):
        make()


def test_from_dict_refuses_unknown_kinds_and_oversized_input():
    with pytest.raises(UnknownKind):
        from_dict({"kind": "meteor_strike", "peer": None, "step": None, "fields": {}})
    with pytest.raises(EventError):
        from_dict({"kind": "checkpoint", "peer": None, "step": 5, "fields": {"path": "x" * 5000}})
    with pytest.raises(EventError):
        from_dict({"kind": "checkpoint", "peer": None, "step": 5, "fields": {"path": "x"}, "text": "hi"})
    # made here, a long text is fine (bounds are for input from elsewhere)
    assert RunEvent.of(K.CHECKPOINT, step=5, path="x" * 5000).step == 5


def test_fit_brings_a_record_within_the_bounds_of_from_dict():
    big = RunEvent.of(K.WARNING, category="UserWarning", message="m" * 10000, where="x.py:1")
    with pytest.raises(EventError):
        from_dict(big.to_dict())
    sent = from_dict(fit(big).to_dict())
    assert len(sent.fields["message"]) == 4096 and sent.fields["message"].endswith("…")
    many = RunEvent.of(K.NO_CHECKPOINT, step=1, peers=list(range(100)), losses=[["x" * 100]] * 100)
    sent = from_dict(fit(many).to_dict())
    assert len(sent.fields["peers"]) == 64 and len(sent.fields["losses"][0][0]) == 64
    small = RunEvent.of(K.CHECKPOINT, step=5, path="x")
    assert fit(small) is small


def _on_event_calls(path: Path):
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("on_event", "event") and node.args):
            yield node


def test_nobody_reports_an_event_as_a_sentence():
    """Every ``on_event(...)`` / ``state.event(...)`` in coteach/ and launcher/ passes a record, not a string."""
    bad, seen = [], 0
    for folder in ("coteach", "launcher"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for call in _on_event_calls(path):
                seen += 1
                arg = call.args[0]
                if isinstance(arg, (ast.JoinedStr, ast.BinOp)) or (isinstance(arg, ast.Constant)
                                                                   and isinstance(arg.value, str)):
                    bad.append(f"{path.relative_to(ROOT)}:{call.lineno}")
    assert seen >= 20 and bad == [], (seen, bad)
