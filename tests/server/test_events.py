"""The event bus's JSON conversion."""

from __future__ import annotations

import json

import numpy as np

from server.events import as_plain, jsonable


def test_as_plain_keeps_plain_json_and_converts_the_rest_as_jsonable():
    plain = {"a": [1, 2.5, None, "x", True], "b": {"c": []}}
    assert as_plain(plain) is plain  # nothing to convert: the same object, no walk
    for value in ({"n": float("nan")}, {"a": np.arange(3)}, {"i": np.int64(4)}, [np.bool_(True)],
                  {"deep": [[1.0, float("inf")]]}, {1: "int key"}, (1, 2)):
        # the same JSON on the wire (json turns an int key into a string, as jsonable does)
        assert json.dumps(as_plain(value), allow_nan=False) == json.dumps(jsonable(value), allow_nan=False)
