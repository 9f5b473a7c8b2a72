"""The service's command checks (hil.control.service.parse_command), the control plane's
list of ops against the service's, and the record of a service's gains (issue 21, point 6:
malformed payloads reach the loop as refusals, never as exceptions)."""

from __future__ import annotations

import json

import pytest

from hil.control import service
from hil.telemetry import control


def test_the_control_plane_serves_exactly_the_services_ops():
    assert control.OPS == service.OPS
    assert control.MAX_COMMAND_BYTES == service.MAX_COMMAND_BYTES


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (b"\xff\xfe", "not UTF-8"),
        (b"{", "not JSON"),
        (b"[1, 2]", "must be a JSON object"),
        (b'"gains"', "must be a JSON object"),
        (b'{"op": "fly"}', "unknown op 'fly'"),
        (b'{"op": "gains"}', 'give "set"'),
        (b'{"op": "gains", "set": {"alpha1": "high"}}', "is not a finite number"),
        (b'{"op": "gains", "set": {"alpha1": true}}', "is not a finite number"),
        (b'{"op": "stop", "category": 3}', "category 3 is not 0 or 1"),
        (b'{"op": "run", "cycles": 0}', "cycles 0 is not a positive integer"),
        (b'{"op": "run", "gains": [1]}', "gains must be a table"),
        (b'{"op": "run", "controller": 5}', "controller must be a law name"),
        (b'{"op": "hold", "id": 12}', "id: a string of at most 64"),
        (json.dumps({"op": "hold", "id": "x" * 65}).encode(), "id: a string of at most 64"),
        (b'{"op": "hold", "pad": "' + b"x" * 4000 + b'"}', "at most 3900"),
    ],
)
def test_a_malformed_command_is_refused_with_its_reason(raw, message):
    with pytest.raises(service.CommandError, match=None) as err:
        service.parse_command(raw)
    assert message in str(err.value)


def test_a_wellformed_command_passes_as_it_is():
    doc = service.parse_command(b'{"op": "gains", "set": {"alpha1": 400}, "id": "a-1"}')
    assert doc == {"op": "gains", "set": {"alpha1": 400}, "id": "a-1"}
