"""server/executor/cups.py's PadCupModel: the cups as hardware without ground truth knows them."""

from server.executor.cups import PadCupModel, count_states


def test_without_a_sensor_a_release_at_the_top_counts_as_attached_unverified_and_nothing_can_be_retried():
    model = PadCupModel()
    model.note_pads(True, at_stand=True)
    assert [c["state"] for c in model.observe()] == ["held"] * 4
    assert model.engaged() is None  # no sensor: the executor releases as planned
    model.note_pads(False, at_top=True)
    cups = model.observe()
    assert [c["state"] for c in cups] == ["attached"] * 4 and not any(c["verified"] for c in cups)


def test_the_cup_sensor_says_which_held_cups_a_teat_went_into_and_decides_the_release():
    inside = {0: True, 1: False, 2: True, 3: True}
    model = PadCupModel(cup_sensor=lambda n: inside[n])
    assert model.engaged() == [False] * 4  # on the stand: nothing is held, nothing engaged
    model.note_pads(True, at_stand=True)
    assert model.engaged() == [True, False, True, True]
    inside[1] = True  # the retry put it on
    assert model.engaged() == [True] * 4
    inside[1] = False
    model.note_pads(False, at_top=True)
    assert count_states(model.observe()) == {"on_stand": 0, "held": 0, "attached": 3, "dropped": 1}
    assert model.engaged() == [False] * 4  # released: no cup is held any more
