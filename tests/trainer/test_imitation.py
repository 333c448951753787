"""The one imitation loop (trainer.lab.imitation): the schedule, the order of its steps, and what
each round records."""

import pytest

from trainer.lab.imitation import imitate


class Recorder:
    def __init__(self):
        self.calls = []

    def collect(self, index, beta):
        self.calls.append(("collect", index, beta))
        return 10 * (index + 1)

    def fit(self, index):
        self.calls.append(("fit", index))
        return [1.0 / (index + 1)]

    def report(self, done, started):
        self.calls.append(("report", done.index, done.samples, done.losses))


def test_rounds_collect_fit_report_in_order_with_a_halving_teacher_share():
    student = Recorder()
    history = imitate(student, rounds=3, beta_decay=0.5)
    assert student.calls == [
        ("collect", 0, 1.0), ("fit", 0), ("report", 0, 10, [1.0]),
        ("collect", 1, 0.5), ("fit", 1), ("report", 1, 20, [0.5]),
        ("collect", 2, 0.25), ("fit", 2), ("report", 2, 30, [1 / 3])]
    assert [r.beta for r in history] == [1.0, 0.5, 0.25]
    assert all(r.seconds >= 0 for r in history)


def test_one_round_is_behaviour_cloning_the_teacher_alone():
    student = Recorder()
    (only,) = imitate(student, rounds=1, beta_decay=0.0)
    assert only.beta == 1.0 and student.calls[0] == ("collect", 0, 1.0)


@pytest.mark.parametrize("rounds, decay, field", [(0, 0.5, "rounds"), (2, 1.5, "beta_decay")])
def test_bad_settings_name_the_field(rounds, decay, field):
    with pytest.raises(ValueError, match=field):
        imitate(Recorder(), rounds, decay)


def test_a_resumed_loop_starts_after_the_rounds_done():
    student = Recorder()
    history = imitate(student, rounds=4, beta_decay=0.5, start=2)
    assert [r.index for r in history] == [2, 3]
    assert student.calls[0] == ("collect", 2, 0.25)
    with pytest.raises(ValueError, match="start = 4: must be in 0..3"):
        imitate(Recorder(), rounds=4, start=4)
