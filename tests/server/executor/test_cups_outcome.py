"""A job's outcome counts the cups on their teats and gives each missed cup its reason."""

from server.executor.cups import cups_outcome


def _cups(*states, verified=True):
    return [{"cup": n + 1, "state": s, "verified": verified} for n, s in enumerate(states)]


def test_four_on_is_complete_with_nothing_missed():
    outcome = cups_outcome(_cups("attached", "attached", "attached", "attached"))
    assert outcome == {"cups_on": 4, "cups": 4, "complete": True, "missed": [], "summary": "4 of 4 cups on"}


def test_each_missed_cup_has_its_state_reason_and_retries():
    reattach = {"attempts": [{"attempt": 1, "missed_cups": [2, 4]}, {"attempt": 2, "missed_cups": [2]}]}
    outcome = cups_outcome(_cups("attached", "dropped", "held", "attached"), reattach)
    assert outcome["cups_on"] == 2 and not outcome["complete"]
    assert [m["cup"] for m in outcome["missed"]] == [2, 3]
    assert outcome["missed"][0]["reason"] == "released but not on its teat (it fell) after 2 re-attach attempt(s)"
    assert outcome["missed"][1]["reason"] == "still on its vacuum pad (never released)"
    assert outcome["summary"].startswith("2 of 4 cups on: cup 2 released") and "cup 3 still on its vacuum pad" in \
        outcome["summary"]


def test_without_a_cup_sensor_the_reason_says_it_was_inferred():
    outcome = cups_outcome(_cups("dropped", "attached", "attached", "attached", verified=False))
    assert "no cup sensor" in outcome["missed"][0]["reason"]
