"""The control channel's codec: what a request line becomes, and what the API reads back."""

from __future__ import annotations

import json
import math

import pytest

from labd.daemon.channel import (
    OPS,
    ArmRequest,
    ChannelRefusal,
    Reply,
    SetpointRequest,
    SetpointUpdate,
    StatusUpdate,
    Telemetry,
    decode_from_control,
    decode_request,
    encode_refusal,
    encode_reply,
    encode_request,
    encode_snapshot,
    encode_status,
)
from labd.runs import Snapshot, State


def test_a_request_survives_the_line_it_is_sent_as() -> None:
    sent = SetpointRequest(args=SetpointUpdate(theta_rad=0.4, ramp_s=2.0))
    incoming = decode_request(encode_request(7, sent, "dashboard (127.0.0.1:5123)"))
    assert incoming.id == 7 and incoming.client == "dashboard (127.0.0.1:5123)"
    assert incoming.request == sent


def test_every_op_of_the_union_is_known_once() -> None:
    assert len(OPS) == len(set(OPS)) == 11
    assert {"estop", "arm", "setpoint", "run_start", "subscribe"} <= set(OPS)


@pytest.mark.parametrize(("line", "status", "detail"), [
    (b"not json\n", 400, "bad request line"),
    (b"[1, 2]\n", 400, "a request is a JSON object"),
    (b'{"id": 3, "op": "launch"}\n', 400, "unknown op 'launch'"),
    (b'{"id": 3, "op": "arm", "args": [1]}\n', 400, "args must be an object"),
])
def test_a_malformed_line_is_refused_saying_why(line: bytes, status: int, detail: str) -> None:
    with pytest.raises(ChannelRefusal) as refused:
        decode_request(line)
    assert refused.value.status == status and detail in str(refused.value.detail)


def test_a_bad_argument_is_a_422_naming_the_field_and_keeps_the_request_id() -> None:
    line = json.dumps({"id": 9, "op": "setpoint", "args": {"theta_rad": 99}}).encode()
    with pytest.raises(ChannelRefusal) as refused:
        decode_request(line)
    assert refused.value.status == 422 and refused.value.request_id == 9
    assert refused.value.detail["field"] == "theta_rad"


def test_requests_without_arguments_ignore_any_given_and_clip_the_client() -> None:
    line = json.dumps({"id": 1, "op": "arm", "args": {"x": 1}, "client": "c" * 500}).encode()
    incoming = decode_request(line)
    assert isinstance(incoming.request, ArmRequest) and incoming.client == "c" * 200


def test_telemetry_is_read_back_as_the_text_it_was_sent_as() -> None:
    snapshot = Snapshot(t=1.5, tick=60, state=State.RUNNING, theta=0.3, theta_d=0.4,
                        theta_dot=math.nan, phi=0.0, phi_d=0.0, u=0.01, q=(0.1, 0.1, 0.1))
    line = encode_snapshot(snapshot.to_json())
    decoded = decode_from_control(line)
    assert isinstance(decoded, Telemetry)
    assert decoded.text == json.dumps(snapshot.to_json(), allow_nan=False)
    assert decoded.message["theta_dot"] is None  # JSON has no NaN
    again = Snapshot.from_json(decoded.message)
    assert again.tick == 60 and again.state is State.RUNNING and again.q == (0.1, 0.1, 0.1)
    assert math.isnan(again.theta_dot)


def test_replies_refusals_and_statuses_are_told_apart() -> None:
    done = decode_from_control(encode_reply(4, {"state": "ARMED"}, {"state": "ARMED"}))
    assert done == Reply(4, True, {"state": "ARMED"}, status={"state": "ARMED"})
    refused = decode_from_control(encode_refusal(5, 409, "arm needs IDLE"))
    assert isinstance(refused, Reply) and not refused.ok
    assert (refused.error_status, refused.error_detail) == (409, "arm needs IDLE")
    assert decode_from_control(encode_status({"state": "IDLE"})) == StatusUpdate({"state": "IDLE"})
