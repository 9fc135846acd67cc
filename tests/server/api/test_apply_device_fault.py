"""Apply with a device that does not answer: a 503 naming the device, nothing moved, the console keeps serving."""

from drivers.sim.epos_twin import EposFault
from tests.server.api.test_api import request, true_selection

# `console` is conftest's module-scoped console: this file's own, so the silenced servo touches no other test.


def test_apply_with_a_silent_servo_is_refused_naming_it_and_the_console_keeps_serving(console):
    lab = console.services.lab
    assert request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).status_code == 200
    twin = lab.twins["servo_2"]
    twin.inject(EposFault.NO_ANSWER, count=10_000)  # silent until cleared (the console's sampler reads it too)
    try:
        answer = request(console, "POST", "/api/v1/apply", "operator")
        assert answer.status_code == 503, answer.text
        assert "servo2" in answer.json()["detail"] and "nothing was moved" in answer.json()["detail"]
        assert request(console, "GET", "/api/v1/state", "viewer").status_code == 200
        assert request(console, "GET", "/api/v1/jobs", "viewer").json()["jobs"] == []
    finally:
        twin._faults.clear()  # noqa: SLF001 - the twin has no public clear for injected link faults
